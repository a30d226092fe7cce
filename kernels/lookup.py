"""The links' distance and sign lookups (:meth:`kernels.occupancy.LinkMeshes.lookups`), in a Warp
module of their own: they are computed on the host for every device, so that a build on a GPU
compiles this small module for the CPU, not the sweeps as well.
"""

from __future__ import annotations

import warp as wp

from ._warp import MODULE_OPTIONS

wp.set_module_options(MODULE_OPTIONS)


@wp.func_native("return wp::mesh_query_winding_number(mesh, p, accuracy);")
def _winding_number(mesh: wp.uint64, p: wp.vec3, accuracy: float) -> float:
    """Warp's generalized winding number (what ``mesh_query_point_sign_winding_number`` signs
    by), without that query's nearest-point search."""
    ...


@wp.kernel
def lookup_cells(mesh: wp.uint64, closed: int, lo: wp.vec3, cell: float, ny: int, nz: int,
                 dist: wp.array(dtype=float), sign: wp.array(dtype=wp.uint8)):
    """One link's lookup: for each cell of its box, the distance from the cell's centre to the
    surface and, for a closed link, the centre's sign (1 outside, 2 inside; off a closed
    surface the winding number is an integer, the same on the ball of that radius)."""
    tid = wp.tid()
    q = lo + wp.vec3(float(tid / (ny * nz)) + 0.5, float((tid / nz) % ny) + 0.5, float(tid % nz) + 0.5) * cell
    qn = wp.mesh_query_point_no_sign(mesh, q, 1.0e6)
    d = float(0.0)
    if qn.result:
        d = wp.length(q - wp.mesh_eval_position(mesh, qn.face, qn.u, qn.v))
    dist[tid] = d
    g = wp.uint8(0)
    if closed == 1 and d > 0.0:
        g = wp.uint8(1)
        if _winding_number(mesh, q, 2.0) > 0.5:
            g = wp.uint8(2)
    sign[tid] = g
