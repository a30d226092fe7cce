"""Swept-volume occupancy with NVIDIA Warp, on CUDA and CPU through the same kernels.

    meshes = LinkMeshes([(V0, F0), ...], device="cuda")   # link frames, metres
    occ = swept_occupancy(meshes, poses, grid)          # poses (B, T, L, 4, 4) -> (B, X, Y, Z)

A voxel is on when the robot occupies it at any of the T poses (the paper's Eq. 1):

- ``overlap`` (default): some link's interior or surface meets the voxel *cell*. Exact: the
  cell meets the surface when some triangle passes the exact triangle-box separating-axis
  test, found by walking the link's own tree (``kernels/bvh.py``): a node separated from the
  cell is passed, a node wholly inside it answers at once; otherwise the cell is on when its
  centre is inside the link.
- ``center``: the voxel's centre lies inside some link.

Inside tests use generalized winding numbers, on every mesh (watertight or not), within the
link's box. ``pad: (B, T)`` metres dilates every pose's test (the ``certified`` time mode): a
voxel is on when it lies within ``pad`` of the link. ``LinkMeshes(..., boxes=True)``: links that
are their own boxes take the two boxes' separating-axis test instead (box sweeps, not stores).

Two layouts compute the same function: ``sparse`` (the default; one thread per voxel of
each pose's culled link box, a prefix sum over (sample, step, link) items, launched in
coarse-to-fine rounds of steps that skip voxels already on) and ``dense`` (one thread per
sample and voxel, looping over steps and links; ``kernels/dense.py``, its own Warp module).
Both call the same per-voxel test, so they agree bit for bit; the tests check that, and CPU
against CUDA. Every pose's surface part runs before any winding number, so that the costly
sign of an open mesh is asked only of voxels that no surface reaches.
"""

from __future__ import annotations

import subprocess
import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import warp as wp

from ._warp import MODULE_OPTIONS, launch
from .bvh import build_bvh
from .grid import Grid

__all__ = ["LinkMeshes", "swept_occupancy", "pack_bits", "unpack_bits", "preload", "SEMANTICS", "LAYOUTS"]

SEMANTICS = ("overlap", "center")
LAYOUTS = ("sparse", "dense")
_MAX_THREADS = 1 << 30  # per sparse launch; keeps prefix sums in int32
_CHUNK = wp.constant(128)  # sparse threads per entry of a launch's chunk map (chunk_items)
_LOOKUP_CELLS = 24  # cells along a link's longest side in its distance (and sign) lookup
wp.set_module_options(MODULE_OPTIONS)


# ----------------------------------------------------------------------------- helpers


@wp.func
def _axis_separates(axis: wp.vec3, v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, h: float):
    # box centred at the origin with half size h on every axis
    p0 = wp.dot(axis, v0)
    p1 = wp.dot(axis, v1)
    p2 = wp.dot(axis, v2)
    r = h * (wp.abs(axis[0]) + wp.abs(axis[1]) + wp.abs(axis[2]))
    lo = wp.min(p0, wp.min(p1, p2))
    hi = wp.max(p0, wp.max(p1, p2))
    return lo > r or hi < -r


@wp.func
def tri_box_overlap(v0: wp.vec3, v1: wp.vec3, v2: wp.vec3, h: float):
    """Triangle (relative to the box centre) against the cube [-h, h]^3 (Akenine-Moller)."""
    for d in range(3):
        lo = wp.min(v0[d], wp.min(v1[d], v2[d]))
        hi = wp.max(v0[d], wp.max(v1[d], v2[d]))
        if lo > h or hi < -h:
            return False
    e0 = v1 - v0
    e1 = v2 - v1
    e2 = v0 - v2
    n = wp.cross(e0, e1)
    if _axis_separates(n, v0, v1, v2, h):
        return False
    for a in range(3):
        u = wp.vec3(0.0, 0.0, 0.0)
        u[a] = 1.0
        if _axis_separates(wp.cross(u, e0), v0, v1, v2, h):
            return False
        if _axis_separates(wp.cross(u, e1), v0, v1, v2, h):
            return False
        if _axis_separates(wp.cross(u, e2), v0, v1, v2, h):
            return False
    return True


@wp.func_native("return wp::mesh_query_winding_number(mesh, p, accuracy);")
def _winding_number(mesh: wp.uint64, p: wp.vec3, accuracy: float) -> float:
    """Warp's generalized winding number (what ``mesh_query_point_sign_winding_number`` signs
    by), without that query's nearest-point search."""
    ...


@wp.func
def _surface_meets_cube(node_lo: wp.array(dtype=wp.vec3), node_hi: wp.array(dtype=wp.vec3),
                        node_skip: wp.array(dtype=int), node_first: wp.array(dtype=int),
                        node_count: wp.array(dtype=int), tri_a: wp.array(dtype=wp.vec3),
                        tri_b: wp.array(dtype=wp.vec3), tri_c: wp.array(dtype=wp.vec3),
                        first: int, stop: int, R: wp.mat33, t: wp.vec3, c_local: wp.vec3,
                        c_world: wp.vec3, h: float):
    """Whether some triangle of one link's tree (nodes ``first..stop-1``) meets the world-axis
    cube of half size ``h`` centred at ``c_world``. Walks the stackless tree: a node whose box
    (as an oriented box in the world) is separated from the cube is passed, one wholly inside
    it answers "yes" at once, a leaf's triangles take the exact triangle-box test."""
    # the cube's box in the link frame: prunes on the link's axes
    ext = wp.vec3(
        h * (wp.abs(R[0, 0]) + wp.abs(R[1, 0]) + wp.abs(R[2, 0])),
        h * (wp.abs(R[0, 1]) + wp.abs(R[1, 1]) + wp.abs(R[2, 1])),
        h * (wp.abs(R[0, 2]) + wp.abs(R[1, 2]) + wp.abs(R[2, 2])),
    )
    qlo = c_local - ext
    qhi = c_local + ext
    i = first
    while i < stop:
        lo = node_lo[i]
        hi = node_hi[i]
        nxt = node_skip[i]
        if lo[0] <= qhi[0] and lo[1] <= qhi[1] and lo[2] <= qhi[2] and hi[0] >= qlo[0] and hi[1] >= qlo[1] \
                and hi[2] >= qlo[2]:
            # the node box in the world, relative to the cube centre: the world axes
            nh = 0.5 * (hi - lo)
            cw = R * (0.5 * (lo + hi)) + t - c_world
            ew = wp.vec3(
                wp.abs(R[0, 0]) * nh[0] + wp.abs(R[0, 1]) * nh[1] + wp.abs(R[0, 2]) * nh[2],
                wp.abs(R[1, 0]) * nh[0] + wp.abs(R[1, 1]) * nh[1] + wp.abs(R[1, 2]) * nh[2],
                wp.abs(R[2, 0]) * nh[0] + wp.abs(R[2, 1]) * nh[1] + wp.abs(R[2, 2]) * nh[2],
            )
            if wp.abs(cw[0]) <= h + ew[0] and wp.abs(cw[1]) <= h + ew[1] and wp.abs(cw[2]) <= h + ew[2]:
                if wp.abs(cw[0]) + ew[0] < h and wp.abs(cw[1]) + ew[1] < h and wp.abs(cw[2]) + ew[2] < h:
                    return True  # every triangle below lies inside the cube
                n = node_count[i]
                if n == 0:
                    nxt = i + 1  # descend
                else:
                    f = node_first[i]
                    for k in range(n):
                        # world frame, relative to the voxel centre, as the triangle-box test wants
                        va = R * tri_a[f + k] + t - c_world
                        vb = R * tri_b[f + k] + t - c_world
                        vc = R * tri_c[f + k] + t - c_world
                        if tri_box_overlap(va, vb, vc, h):
                            return True
        i = nxt
    return False


@wp.func
def _cube_meets_box(R: wp.mat33, c_local: wp.vec3, lo: wp.vec3, hi: wp.vec3, h: float):
    """Whether the world-axis cube of half size ``h`` centred at ``c_local`` (link frame; the
    world's axes there are the rows of ``R``) meets the solid box ``lo, hi`` (link frame): the
    separating-axis test of two boxes, 15 axes, touching counts as meeting."""
    d = c_local - 0.5 * (lo + hi)
    e = 0.5 * (hi - lo)
    u0 = wp.vec3(R[0, 0], R[0, 1], R[0, 2])
    u1 = wp.vec3(R[1, 0], R[1, 1], R[1, 2])
    u2 = wp.vec3(R[2, 0], R[2, 1], R[2, 2])
    for a in range(3):  # the box's axes
        if wp.abs(d[a]) > e[a] + h * (wp.abs(u0[a]) + wp.abs(u1[a]) + wp.abs(u2[a])):
            return False
    for k in range(3):  # the cube's axes
        u = u0
        if k == 1:
            u = u1
        elif k == 2:
            u = u2
        if wp.abs(wp.dot(d, u)) > h + wp.dot(e, wp.vec3(wp.abs(u[0]), wp.abs(u[1]), wp.abs(u[2]))):
            return False
        for a in range(3):  # their cross products
            ea = wp.vec3(0.0, 0.0, 0.0)
            ea[a] = 1.0
            n = wp.cross(ea, u)
            rb = e[0] * wp.abs(n[0]) + e[1] * wp.abs(n[1]) + e[2] * wp.abs(n[2])
            rc = h * (wp.abs(wp.dot(n, u0)) + wp.abs(wp.dot(n, u1)) + wp.abs(wp.dot(n, u2)))
            if wp.abs(wp.dot(d, n)) > rb + rc:
                return False
    return True


@wp.func
def _box_link_on(R: wp.mat33, c_local: wp.vec3, lo: wp.vec3, hi: wp.vec3, w: float, pad: float, overlap: int):
    """The whole per-voxel test against a link that is its own box ``lo, hi`` (a convex solid:
    its cell meets the surface or its centre is inside exactly when the cell meets the box):
    ``overlap``, the cell dilated by the pad meets the box; ``center``, the centre lies
    within the pad of the box."""
    if overlap == 1:
        return _cube_meets_box(R, c_local, lo, hi, 0.5 * w + pad)
    q = wp.vec3(wp.clamp(c_local[0], lo[0], hi[0]), wp.clamp(c_local[1], lo[1], hi[1]),
                wp.clamp(c_local[2], lo[2], hi[2]))
    return wp.length(c_local - q) <= pad


@wp.func
def _near_reach(w: float, pad: float, overlap: int):
    """How far outside the link's box a centre may be and still be on (:func:`_near_link_box`)."""
    if overlap == 0:
        return pad + 1.0e-5
    return 0.8660254037844386 * w + pad + 1.0e-5


@wp.func
def _near_link_box(c_local: wp.vec3, lo: wp.vec3, hi: wp.vec3, w: float, pad: float, overlap: int):
    """False when the centre (link frame) is too far from the link's own box to be on: farther
    than the half diagonal (``overlap``) or than ``pad`` (``center``)."""
    reach = _near_reach(w, pad, overlap)
    for a in range(3):
        if c_local[a] < lo[a] - reach or c_local[a] > hi[a] + reach:
            return False
    return True


@wp.func
def _reach(w: float, pad: float, overlap: int):
    """How far from the centre the surface part looks: the cell's half size dilated by the
    pad (``overlap``), or the pad (``center``)."""
    if overlap == 1:
        return 0.5 * w + pad
    return pad


@wp.func
def _lookup(c_local: wp.vec3, lo: wp.vec3, start: int, dims: wp.vec3i, cell: float):
    """The link's lookup cell nearest the centre (link frame): its index and its centre."""
    i = wp.clamp(int(wp.floor((c_local[0] - lo[0]) / cell)), 0, dims[0] - 1)
    j = wp.clamp(int(wp.floor((c_local[1] - lo[1]) / cell)), 0, dims[1] - 1)
    k = wp.clamp(int(wp.floor((c_local[2] - lo[2]) / cell)), 0, dims[2] - 1)
    q = lo + wp.vec3(float(i) + 0.5, float(j) + 0.5, float(k) + 0.5) * cell
    return start + (i * dims[1] + j) * dims[2] + k, q


@wp.func
def _sign_near(dist: wp.array(dtype=float), sign: wp.array(dtype=wp.uint8), n: int, r: float):
    """Lookup cell ``n``'s sign (1 outside, 2 inside) for a point ``r`` from its centre, where
    it carries: nearer than the centre's distance from the surface; 0 elsewhere (and always for
    an open link)."""
    if dist[n] > r * 1.00001 + 1.0e-7:
        return sign[n]
    return wp.uint8(0)


@wp.func
def _inside(mesh: wp.uint64, c_local: wp.vec3, lo: wp.vec3, hi: wp.vec3, margin: float,
            start: int, dims: wp.vec3i, cell: float, dist: wp.array(dtype=float), sign: wp.array(dtype=wp.uint8)):
    """Whether the centre (link frame) is inside the link: within the link's box ``lo, hi`` and
    there by the generalized winding number (> 0.5, on every link: Warp's normal sign was wrong
    up to 5.6 cm inside Sawyer's one watertight link, and outside UR5's base box). The same
    definition for both semantics, on open and closed meshes alike.

    ``margin`` skips centres nearer than that to the box's sides; the caller passes a non-zero
    one only where it is exact: for a closed link, at a centre that no surface reaches within
    ``margin`` (the sweeps' surface part found none in the cell, which holds the ball of radius
    h). An inside point of a closed solid has the ball of its distance to the surface inside
    the solid, so inside the box; a centre within ``margin`` of the box's sides is then
    outside. An open link's winding number is not bounded by its surface: ``margin`` 0.

    A closed link's lookup (:func:`lookup_cells`) answers first where it can: a centre nearer
    a cell's centre than the cell's distance from the surface has the cell centre's sign."""
    for a in range(3):
        if c_local[a] < lo[a] + margin or c_local[a] > hi[a] - margin:
            return False
    n, q = _lookup(c_local, lo, start, dims, cell)
    g = _sign_near(dist, sign, n, wp.length(c_local - q))
    if g != wp.uint8(0):
        return g == wp.uint8(2)
    return _winding_number(mesh, c_local, 2.0) > 0.5  # Warp's signed query's threshold


@wp.kernel
def lookup_cells(mesh: wp.uint64, closed: int, lo: wp.vec3, cell: float, ny: int, nz: int, start: int,
                 dist: wp.array(dtype=float), sign: wp.array(dtype=wp.uint8)):
    """One link's lookup: for each cell of its box, the distance from the cell's centre to the
    surface and, for a closed link, the centre's sign (1 outside, 2 inside; off a closed
    surface the winding number is an integer, the same on the ball of that radius), at
    ``dist[start:]`` and ``sign[start:]``."""
    tid = wp.tid()
    q = lo + wp.vec3(float(tid / (ny * nz)) + 0.5, float((tid / nz) % ny) + 0.5, float(tid % nz) + 0.5) * cell
    qn = wp.mesh_query_point_no_sign(mesh, q, 1.0e6)
    d = float(0.0)
    if qn.result:
        d = wp.length(q - wp.mesh_eval_position(mesh, qn.face, qn.u, qn.v))
    dist[start + tid] = d
    g = wp.uint8(0)
    if closed == 1 and d > 0.0:
        g = wp.uint8(1)
        if _winding_number(mesh, q, 2.0) > 0.5:
            g = wp.uint8(2)
    sign[start + tid] = g


# ----------------------------------------------------------------------------- kernels


@wp.func
def _pose_parts(P: wp.mat44):
    R = wp.mat33(P[0, 0], P[0, 1], P[0, 2], P[1, 0], P[1, 1], P[1, 2], P[2, 0], P[2, 1], P[2, 2])
    return R, wp.vec3(P[0, 3], P[1, 3], P[2, 3])


@wp.func
def _world_half(R: wp.mat33, half: wp.vec3):
    """The half extents of the world box around a box of half extents ``half`` rotated by ``R``."""
    return wp.vec3(
        wp.abs(R[0, 0]) * half[0] + wp.abs(R[0, 1]) * half[1] + wp.abs(R[0, 2]) * half[2],
        wp.abs(R[1, 0]) * half[0] + wp.abs(R[1, 1]) * half[1] + wp.abs(R[1, 2]) * half[2],
        wp.abs(R[2, 0]) * half[0] + wp.abs(R[2, 1]) * half[1] + wp.abs(R[2, 2]) * half[2],
    )


@wp.func
def _voxel_range(c: wp.vec3, ext: wp.vec3, eps: float, below: float, above: float, origin: wp.vec3, w: float,
                 shape: wp.vec3i):
    """The grid's voxel index range (inclusive, clipped to ``shape``) of the world box
    ``c +- (ext + eps)``: the cells meeting it for ``below, above = 1, 0``; the voxels whose
    centre lies in it for ``1/2, 1/2`` (voxel i's centre is ``origin + (i + 1/2) w``)."""
    mn = (c - ext - wp.vec3(eps) - origin) / w
    mx = (c + ext + wp.vec3(eps) - origin) / w
    lo = wp.vec3i(wp.max(int(wp.ceil(mn[0] - below)), 0), wp.max(int(wp.ceil(mn[1] - below)), 0),
                  wp.max(int(wp.ceil(mn[2] - below)), 0))
    hi = wp.vec3i(wp.min(int(wp.floor(mx[0] - above)), shape[0] - 1),
                  wp.min(int(wp.floor(mx[1] - above)), shape[1] - 1),
                  wp.min(int(wp.floor(mx[2] - above)), shape[2] - 1))
    return lo, hi


@wp.func
def _put_range(item: int, lo: wp.vec3i, hi: wp.vec3i, repeats: bool, out_lo: wp.array(dtype=wp.vec3i),
               out_hi: wp.array(dtype=wp.vec3i), counts: wp.array(dtype=int)):
    """Stores item ``item``'s inclusive range ``lo..hi`` and its voxels to test: its size, 0 if
    empty or where the item repeats the previous step."""
    out_lo[item] = lo
    out_hi[item] = hi
    n = int(0)
    if not repeats and hi[0] >= lo[0] and hi[1] >= lo[1] and hi[2] >= lo[2]:
        n = (hi[0] - lo[0] + 1) * (hi[1] - lo[1] + 1) * (hi[2] - lo[2] + 1)
    counts[item] = n


@wp.func
def _repeats_previous_step(poses: wp.array(dtype=wp.mat44), pads: wp.array(dtype=float), item: int,
                           num_links: int, num_steps: int):
    """Whether item ``item`` (sample, step, link) has the previous step's pose and pad bit for
    bit (a link that does not move, as a fixed base): its test answers what that step's did,
    so its voxels are that step's."""
    if (item / num_links) % num_steps == 0:
        return False
    if pads[item / num_links] != pads[item / num_links - 1]:
        return False
    a = poses[item]
    b = poses[item - num_links]
    for r in range(3):
        for c in range(4):
            if a[r, c] != b[r, c]:
                return False
    return True


@wp.kernel
def item_boxes(
    poses: wp.array(dtype=wp.mat44),     # (B*T*L,) local -> world
    pads: wp.array(dtype=float),         # (B*T,)
    lo_local: wp.array(dtype=wp.vec3),   # (L,) link AABB in its frame
    hi_local: wp.array(dtype=wp.vec3),
    closed: wp.array(dtype=int),         # (L,) 1: the link's surface is closed
    link_box: wp.array(dtype=int),       # (L,) 1: the link is its own box (Sweep.link_box)
    num_links: int, num_steps: int,
    overlap: int, box_stage: int,        # as the sweep's (Sweep)
    inside: int,                         # 1: the inside part's ranges too (in_*)
    origin: wp.vec3, w: float, sx: int, sy: int, sz: int,
    box_lo: wp.array(dtype=wp.vec3i),    # (B*T*L,) voxel index range, inclusive
    box_hi: wp.array(dtype=wp.vec3i),
    counts: wp.array(dtype=int),         # (B*T*L,) voxels in the range to test, 0 if none
    in_lo: wp.array(dtype=wp.vec3i),     # (B*T*L,) the inside part's: a subrange
    in_hi: wp.array(dtype=wp.vec3i),
    in_counts: wp.array(dtype=int),
):
    """Each item's voxel ranges. The surface part's (``box_*``, ``counts``): the cells that
    meet the world box of the link's box at its pose, padded. The inside part's (``in_*``):
    the voxels whose centre lies in the link's box less the margin that :func:`_inside` asks
    (the sweep's own formula), padded alike; a link that is its own box and answers its whole
    test at this stage (``box_stage`` 1), within :func:`_near_link_box`'s reach of its box.
    No voxel to test where the item repeats the previous step (counts 0; the dense layout
    reads the surface ranges alone)."""
    tid = wp.tid()
    l = tid % num_links
    R, t = _pose_parts(poses[tid])
    pad = pads[tid / num_links]
    repeats = _repeats_previous_step(poses, pads, tid, num_links, num_steps)
    centre = 0.5 * (lo_local[l] + hi_local[l])
    c = R * centre + t
    half = 0.5 * (hi_local[l] - lo_local[l])
    ext = _world_half(R, half)
    # padded so that float rounding in culling can never drop a voxel the exact test keeps
    eps = 1.0e-3 * w + 1.0e-5 + pad
    lo, hi = _voxel_range(c, ext, eps, 1.0, 0.0, origin, w, wp.vec3i(sx, sy, sz))  # the cells meeting it
    _put_range(tid, lo, hi, repeats, box_lo, box_hi, counts)
    if inside == 0:
        return
    margin = float(0.0)
    if link_box[l] == 1 and box_stage == 1:
        margin = -(_near_reach(w, pad, overlap) + 1.0e-5)
    elif closed[l] == 1:
        margin = wp.max(_reach(w, pad, overlap) - 1.0e-5, 0.0)
    inner = half - wp.vec3(margin)
    lo = wp.vec3i(0, 0, 0)
    hi = wp.vec3i(-1, -1, -1)
    if inner[0] >= 0.0 and inner[1] >= 0.0 and inner[2] >= 0.0:
        eps = 1.0e-3 * w + 1.0e-5
        lo, hi = _voxel_range(c, _world_half(R, inner), eps, 0.5, 0.5, origin, w, wp.vec3i(sx, sy, sz))  # centres in it
    _put_range(tid, lo, hi, repeats, in_lo, in_hi, in_counts)


@wp.struct
class Sweep:
    """What every sweep kernel reads besides its own thread map: poses, links, grid."""

    poses: wp.array(dtype=wp.mat44)      # (B*T*L,) local -> world
    pads: wp.array(dtype=float)          # (B*T,) dilation (m)
    mesh_ids: wp.array(dtype=wp.uint64)  # (L,)
    lo_local: wp.array(dtype=wp.vec3)    # (L,) link AABB in its frame
    hi_local: wp.array(dtype=wp.vec3)
    node_start: wp.array(dtype=int)      # (L + 1,) link l's tree: nodes node_start[l]..node_start[l+1]-1
    node_lo: wp.array(dtype=wp.vec3)     # (N,) every link's tree, flat (kernels/bvh.py)
    node_hi: wp.array(dtype=wp.vec3)
    node_skip: wp.array(dtype=int)
    node_first: wp.array(dtype=int)
    node_count: wp.array(dtype=int)
    tri_a: wp.array(dtype=wp.vec3)       # (F,) every link's triangles, in tree order, link frame
    tri_b: wp.array(dtype=wp.vec3)
    tri_c: wp.array(dtype=wp.vec3)
    num_links: int
    steps: int
    origin: wp.vec3
    w: float
    sy: int
    sz: int
    voxels: int                          # X*Y*Z
    overlap: int                         # 1: overlap semantics, 0: center
    stage: int                           # which part of the test (_item_voxel_on)
    look_start: wp.array(dtype=int)      # (L,) link l's lookup cells in look_dist/look_sign
    look_dims: wp.array(dtype=wp.vec3i)  # (L,) its cells per axis
    look_cell: wp.array(dtype=float)     # (L,) its cell size (m)
    look_dist: wp.array(dtype=float)     # every link's cells, flat: distance to the surface
    look_sign: wp.array(dtype=wp.uint8)  # the same cells: 0 unknown (open link), 1 outside, 2 inside
    link_closed: wp.array(dtype=int)     # (L,) 1: the link's surface is closed (_closed_surfaces)
    link_box: wp.array(dtype=int)        # (L,) 1: the link is its own box, tested as one (LinkMeshes.boxes)
    box_stage: int                       # the stage at which such a link answers its whole test


@wp.func
def _last_offset_at_most(t: int, offsets: wp.array(dtype=int), lo: int, hi: int):
    """The last index in ``lo..hi`` whose offset is <= ``t`` (``offsets`` ascending, ``offsets[lo] <= t``)."""
    while lo < hi:
        mid = (lo + hi + 1) / 2
        if offsets[mid] <= t:
            lo = mid
        else:
            hi = mid - 1
    return lo


@wp.func
def _thread_voxel(tid: int, offsets: wp.array(dtype=int), items: wp.array(dtype=int), chunks: wp.array(dtype=int),
                  box_lo: wp.array(dtype=wp.vec3i), box_hi: wp.array(dtype=wp.vec3i), sy: int, sz: int):
    """The (item, voxel indices i, j, k in the sample's grid) of sparse thread ``tid``: the item whose
    range holds it (the last offset <= tid), searched between the items that hold the first
    threads of its chunk and of the next (:func:`chunk_items`)."""
    c = tid / _CHUNK
    lo = _last_offset_at_most(tid, offsets, chunks[c], chunks[c + 1])
    item = items[lo]
    k = tid - offsets[lo]
    blo = box_lo[item]
    bhi = box_hi[item]
    ny = bhi[1] - blo[1] + 1
    nz = bhi[2] - blo[2] + 1
    i = blo[0] + k / (ny * nz)
    j = blo[1] + (k / nz) % ny
    kk = blo[2] + k % nz
    return item, i, j, kk


@wp.kernel
def chunk_items(offsets: wp.array(dtype=int), num_items: int, chunks: wp.array(dtype=int)):
    """``chunks[c]``: the item (index into ``offsets``) that holds thread ``c * _CHUNK``, for
    every chunk of a launch; the last entry, one past the chunks, is the last item. A sparse
    thread's item lies between its chunk's entry and the next one's."""
    c = wp.tid()
    if c == chunks.shape[0] - 1:
        chunks[c] = num_items - 1
    else:
        chunks[c] = _last_offset_at_most(c * _CHUNK, offsets, 0, num_items - 1)


@wp.func
def _centre(sw: Sweep, i: int, j: int, kk: int):
    """The world centre of voxel (i, j, kk)."""
    return sw.origin + wp.vec3(float(i) + 0.5, float(j) + 0.5, float(kk) + 0.5) * sw.w


@wp.func
def _cell(sw: Sweep, item: int, v: int):
    """Index into the (B * X * Y * Z,) occupancy of voxel ``v`` of item ``item``'s sample."""
    return item / (sw.steps * sw.num_links) * sw.voxels + v


@wp.func
def _item_voxel_on(sw: Sweep, item: int, c_world: wp.vec3):
    """One part of the per-voxel test of the voxel centred at ``c_world`` against item ``item`` (sample, step, link);
    the voxel is on when either part says so.

    ``sw.stage`` 0, the surface part: the cell, dilated by the pose's pad, meets the link's
    surface (``center``: the centre lies within the pad of it). ``sw.stage`` 1, the inside
    part: the centre is inside the link. The sweeps run every pose's surface part before any
    inside part, so that the costly winding number is asked only of voxels no surface
    reaches. Stage 0 answers from the link's lookup (:func:`lookup_cells`) where its bounds
    decide (a closed link's lookup may answer "inside" there, which is on too), and walks the
    link's tree elsewhere."""
    l = item % sw.num_links
    R, t = _pose_parts(sw.poses[item])
    pad = sw.pads[item / sw.num_links]
    c_local = wp.transpose(R) * (c_world - t)
    lo = sw.lo_local[l]
    hi = sw.hi_local[l]
    if not _near_link_box(c_local, lo, hi, sw.w, pad, sw.overlap):
        return False
    if sw.link_box[l] == 1:
        if sw.stage != sw.box_stage:
            return False
        return _box_link_on(R, c_local, lo, hi, sw.w, pad, sw.overlap)
    mesh = sw.mesh_ids[l]
    if sw.stage == 1:
        # after every pose's surface part: a voxel still off is farther than the surface
        # part's reach (h = w/2 + pad, or the pad for center) from this link's surface here
        # (the ball of that radius); the box-depth skip is exact for closed links only, and
        # 10 um short of the reach so that float rounding in the surface part cannot widen it
        margin = float(0.0)
        if sw.link_closed[l] == 1:
            margin = wp.max(_reach(sw.w, pad, sw.overlap) - 1.0e-5, 0.0)
        return _inside(mesh, c_local, lo, hi, margin, sw.look_start[l], sw.look_dims[l], sw.look_cell[l],
                       sw.look_dist, sw.look_sign)
    if sw.overlap == 1:
        # the cell (half size h) meets the surface: the lookup decides where the distance
        # bounds do (the distance is 1-Lipschitz: d(c) lies within dq +- |c - q|), else exact,
        # through the link's own tree
        h = 0.5 * sw.w + pad
        n, q = _lookup(c_local, lo, sw.look_start[l], sw.look_dims[l], sw.look_cell[l])
        dq = sw.look_dist[n]
        r = wp.length(c_local - q)
        if dq + r < h * 0.99999:
            return True  # a surface point within h of the centre, inside the cell
        if _sign_near(sw.look_dist, sw.look_sign, n, r) == wp.uint8(2):
            return True  # the centre is inside a closed link: its interior meets the cell
        if dq - r > h * 1.7320508075688772 * 1.00001 + 1.0e-7:
            # no surface within the cell's circumscribed ball: a closed link's sign has answered
            # the inside part too
            return False
        return _surface_meets_cube(sw.node_lo, sw.node_hi, sw.node_skip, sw.node_first, sw.node_count,
                                   sw.tri_a, sw.tri_b, sw.tri_c, sw.node_start[l], sw.node_start[l + 1],
                                   R, t, c_local, c_world, h)
    if pad <= 0.0:
        return False
    # center with a pad: the centre within pad of the surface (an unsigned, bounded query)
    qn = wp.mesh_query_point_no_sign(mesh, c_local, pad + 1.0e-5)
    if not qn.result:
        return False
    return wp.length(c_local - wp.mesh_eval_position(mesh, qn.face, qn.u, qn.v)) <= pad


@wp.func
def _test_and_set(sw: Sweep, item: int, i: int, j: int, kk: int, occ: wp.array(dtype=wp.uint8)):
    """Sets voxel (i, j, kk) of item ``item``'s sample on when it is not on yet and the test says so."""
    cell = _cell(sw, item, (i * sw.sy + j) * sw.sz + kk)
    if occ[cell] == wp.uint8(0):
        if _item_voxel_on(sw, item, _centre(sw, i, j, kk)):
            occ[cell] = wp.uint8(1)


@wp.kernel
def sweep_sparse(
    offsets: wp.array(dtype=int),        # (m,) exclusive prefix sum of counts over this launch's items
    items: wp.array(dtype=int),          # (m,) the items (indices into poses)
    chunks: wp.array(dtype=int),         # (ceil(threads / _CHUNK) + 1,) chunk_items of the offsets
    box_lo: wp.array(dtype=wp.vec3i),    # (B*T*L,) culled voxel ranges, inclusive
    box_hi: wp.array(dtype=wp.vec3i),
    sw: Sweep,
    occ: wp.array(dtype=wp.uint8),       # (B * X * Y * Z,)
):
    item, i, j, kk = _thread_voxel(wp.tid(), offsets, items, chunks, box_lo, box_hi, sw.sy, sw.sz)
    _test_and_set(sw, item, i, j, kk, occ)


@wp.kernel
def round_items(counts: wp.array(dtype=int), steps: wp.array(dtype=int), links: wp.array(dtype=int),
                num_samples: int, num_steps: int, num_links: int,
                items: wp.array(dtype=int), item_counts: wp.array(dtype=wp.int64)):
    """One round's items ``(step, sample, link)``, step-major as :func:`_round_launches` orders
    them, and their voxel counts (int64, for the scan)."""
    j = wp.tid()
    nl = links.shape[0]
    s = steps[j / (num_samples * nl)]
    r = j % (num_samples * nl)
    item = ((r / nl) * num_steps + s) * num_links + links[r % nl]
    items[j] = item
    item_counts[j] = wp.int64(counts[item])


@wp.kernel
def exclusive_offsets(inclusive: wp.array(dtype=wp.int64), item_counts: wp.array(dtype=wp.int64),
                      offsets: wp.array(dtype=int)):
    """int32 exclusive offsets from an int64 inclusive scan (its total known to fit)."""
    j = wp.tid()
    offsets[j] = int(inclusive[j] - item_counts[j])


@wp.kernel
def check_poses(poses: wp.array(dtype=wp.mat44), tol: float, bad: wp.array(dtype=int)):
    tid = wp.tid()
    P = poses[tid]
    R, t = _pose_parts(P)
    E = wp.transpose(R) * R - wp.identity(n=3, dtype=float)
    err = float(0.0)
    for a in range(3):
        for b in range(3):
            err = wp.max(err, wp.abs(E[a, b]))
    last = wp.abs(P[3, 0]) + wp.abs(P[3, 1]) + wp.abs(P[3, 2]) + wp.abs(P[3, 3] - 1.0)
    finite = wp.isfinite(t) and wp.isfinite(P[0, 0] + P[1, 1] + P[2, 2] + P[0, 1] + P[0, 2]
                                           + P[1, 0] + P[1, 2] + P[2, 0] + P[2, 1])
    if not finite or err > tol or last > tol or wp.determinant(R) < 0.0:
        wp.atomic_add(bad, 0, 1)


@wp.kernel
def pack_kernel(occ: wp.array2d(dtype=wp.uint8), voxels: int, out: wp.array2d(dtype=wp.uint8)):
    b, byte = wp.tid()
    acc = int(0)
    for bit in range(8):
        v = byte * 8 + bit
        if v < voxels:
            if occ[b, v] != wp.uint8(0):
                acc = acc | (1 << (7 - bit))  # most significant bit first, as np.packbits
    out[b, byte] = wp.uint8(acc)


# ----------------------------------------------------------------------------- host side


@dataclass
class LinkMeshes:
    """Link meshes on one device, in their link frames (metres).

    ``links``: ``[(vertices (V, 3), faces (F, 3)), ...]``, watertight or not: inside tests
    use generalized winding numbers.
    ``bvh``: Warp's BVH builder, the same on every device (built on the host, then copied):
    queries walk the tree and the winding number's far-field approximation depends on it, so
    CPU and CUDA agree bit for bit only on one tree. CUDA's default LBVH caps its depth with
    very large leaves on dense visual meshes, and its cap leaves no room in Warp's 32-entry
    traversal stack.
    ``boxes``: a link whose mesh is its own box (closed, every vertex a corner of its bounding
    box, enclosing the box's volume) takes the two boxes' separating-axis test
    (:func:`_box_link_on`) instead of the triangle walk and the winding number: the same voxels
    in exact arithmetic and cheaper per voxel, but a voxel whose cell touches such a link
    within float rounding can come out otherwise, so stores keep the general test (their
    volumes are their generator revision's) and box sweeps take this one.
    Keeps every ``wp.Mesh`` alive as long as this object lives."""

    links: list
    device: str = "cpu"
    bvh: str = "sah"
    boxes: bool = False
    meshes: list = field(init=False, repr=False)
    closed: np.ndarray = field(init=False, repr=False)
    _lookups: tuple | None = field(default=None, init=False, repr=False)

    def __post_init__(self):
        if not self.links:
            raise ValueError("Expected at least one link mesh. Got none")
        self.device = str(wp.get_device(self.device))
        self.meshes, lo, hi, trees, tris = [], [], [], [], []
        for n, (v, f) in enumerate(self.links):
            v = np.asarray(v, np.float32)
            f = np.asarray(f, np.int32)
            if v.ndim != 2 or v.shape[1] != 3 or f.ndim != 2 or f.shape[1] != 3:
                raise ValueError(f"Expected link {n} vertices (V, 3) and faces (F, 3). "
                                 f"Got {v.shape} and {f.shape}")
            if len(v) == 0 or len(f) == 0:
                raise ValueError(f"Expected a non-empty mesh for link {n}. Got {len(v)} "
                                 f"vertices and {len(f)} faces")
            if not np.isfinite(v).all() or f.min() < 0 or f.max() >= len(v):
                raise ValueError(f"Expected finite vertices and faces indexing them for link {n}")
            self.meshes.append(wp.Mesh(
                points=wp.array(v, dtype=wp.vec3, device=self.device),
                indices=wp.array(f.reshape(-1), dtype=int, device=self.device),
                support_winding_number=True,
                bvh_constructor=self.bvh,
            ))
            lo.append(v.min(0))
            hi.append(v.max(0))
            trees.append(build_bvh(v, f))
            tris.append(v[f[trees[-1].order]])
        # closed surfaces: their lookups carry signs, their inside part skips a margin (_inside)
        self.closed = np.array([_closed_surfaces(np.asarray(v, np.float32), np.asarray(f, np.int64))
                                for v, f in self.links])
        self.closed_ids = wp.array(self.closed.astype(np.int32), dtype=int, device=self.device)
        self.box = np.array([bool(self.boxes) and c and _is_box(np.asarray(v, np.float32), np.asarray(f, np.int64))
                             for c, (v, f) in zip(self.closed, self.links)])
        self.box_ids = wp.array(self.box.astype(np.int32), dtype=int, device=self.device)
        self.lo = wp.array(np.array(lo), dtype=wp.vec3, device=self.device)
        self.extent = np.array(hi) - np.array(lo)  # (L, 3) on the host
        self.hi = wp.array(np.array(hi), dtype=wp.vec3, device=self.device)
        self.radius = np.array([np.linalg.norm(np.asarray(v, float), axis=1).max()
                                for v, _ in self.links])
        self.ids = wp.array([m.id for m in self.meshes], dtype=wp.uint64, device=self.device)
        # the surface test's trees (kernels/bvh.py), every link's after the one before
        sizes = np.array([len(tr) for tr in trees])
        base = np.concatenate([[0], np.cumsum(sizes)])
        tri_base = np.concatenate([[0], np.cumsum([len(x) for x in tris])])
        cat = np.concatenate
        self.node_start = wp.array(base.astype(np.int32), dtype=int, device=self.device)
        self.node_lo = wp.array(cat([tr.lo for tr in trees]), dtype=wp.vec3, device=self.device)
        self.node_hi = wp.array(cat([tr.hi for tr in trees]), dtype=wp.vec3, device=self.device)
        self.node_skip = wp.array(cat([tr.skip + b for tr, b in zip(trees, base)]).astype(np.int32),
                                  dtype=int, device=self.device)
        self.node_first = wp.array(cat([tr.first + b for tr, b in zip(trees, tri_base)]).astype(np.int32),
                                   dtype=int, device=self.device)
        self.node_count = wp.array(cat([tr.count for tr in trees]), dtype=int, device=self.device)
        corners = cat(tris)
        self.tri_a, self.tri_b, self.tri_c = (wp.array(np.ascontiguousarray(corners[:, k]), dtype=wp.vec3,
                                                       device=self.device) for k in range(3))

    def __len__(self) -> int:
        return len(self.meshes)

    def lookups(self):
        """Every link's lookup cells (:func:`lookup_cells`; built once, on the meshes' device):
        ``(start, dims, cell, dist, sign)`` device arrays. Devices may round a cell's distance
        differently; the voxels do not depend on it: every decision the sweeps take from a
        cell carries a margin, and where the margin does not decide, the exact test does."""
        if self._lookups is None:
            dev, dims, cells = self.device, [], []
            _ready(dev)
            for n in range(len(self.links)):
                cell = float(max(self.extent[n].max() / _LOOKUP_CELLS, 1e-4))
                dims.append(np.maximum(np.ceil(self.extent[n] / cell).astype(int), 1))
                cells.append(cell)
            sizes = np.array([int(d.prod()) for d in dims])
            start = np.concatenate([[0], np.cumsum(sizes)[:-1]]).astype(np.int32)
            dist = wp.empty(int(sizes.sum()), dtype=float, device=dev)
            sign = wp.empty(int(sizes.sum()), dtype=wp.uint8, device=dev)
            lo = self.lo.numpy()
            for n, (m, d) in enumerate(zip(self.meshes, dims)):
                launch(lookup_cells, dim=int(sizes[n]), inputs=[m.id, int(self.closed[n]), wp.vec3(*lo[n]),
                                                                   cells[n], int(d[1]), int(d[2]), int(start[n]),
                                                                   dist, sign], device=dev)
            self._lookups = (wp.array(start, dtype=int, device=dev),
                             wp.array(np.array(dims, np.int32), dtype=wp.vec3i, device=dev),
                             wp.array(np.array(cells, np.float32), dtype=float, device=dev), dist, sign)
        return self._lookups


def _closed_surfaces(v: np.ndarray, f: np.ndarray) -> bool:
    """Whether the mesh (vertices merged by position) has no boundary: every directed edge is
    matched by as many reverse ones (a 2-cycle; faces with a repeated vertex, of no area, left
    out). Off such a surface the winding number is an integer, piecewise constant: what the
    lookup's signs need. Bodies that touch or cross still qualify."""
    _, inv = np.unique(v, axis=0, return_inverse=True)
    g = inv.reshape(-1)[f]
    g = g[(g[:, 0] != g[:, 1]) & (g[:, 1] != g[:, 2]) & (g[:, 2] != g[:, 0])]
    if not len(g):
        return False
    e = np.concatenate([g[:, [0, 1]], g[:, [1, 2]], g[:, [2, 0]]]).astype(np.int64)
    n = int(g.max()) + 1
    return bool(np.array_equal(np.sort(e[:, 0] * n + e[:, 1]), np.sort(e[:, 1] * n + e[:, 0])))


def _is_box(v: np.ndarray, f: np.ndarray) -> bool:
    """Whether a closed mesh is its own bounding box as a solid: every vertex a corner of the
    box, and the volume it encloses the box's (a closed surface on the box's corners that
    encloses all of its volume bounds exactly the box)."""
    lo, hi = v.min(0), v.max(0)
    if not ((v == lo) | (v == hi)).all():
        return False
    a, b, c = (v[f[:, k]].astype(np.float64) for k in range(3))
    volume = np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0
    box = float(np.prod(hi.astype(np.float64) - lo))
    return box > 0 and abs(volume - box) <= 1e-6 * box


def _as_warp(x, dtype, device, n):
    """A flat ``(n,)`` warp view of float32 data (numpy, warp or any DLPack tensor).

    Returns ``(view, owner)``; keep ``owner`` alive while the view is used."""
    if not isinstance(x, (np.ndarray, wp.array)) and hasattr(x, "__dlpack__"):
        x = wp.from_dlpack(x, dtype=dtype)  # (B, T, L) mat44: Warp has at most 4 dims
    if isinstance(x, wp.array):
        if x.dtype not in (wp.float32, dtype):
            raise ValueError(f"Expected float32 poses and pads. Got {x.dtype.__name__}")
        x = x.to(device) if x.device != wp.get_device(device) else x
        x = x if x.is_contiguous else x.contiguous()
        return wp.array(ptr=x.ptr, dtype=dtype, shape=(n,), device=x.device, copy=False), x
    a = np.ascontiguousarray(x, np.float32)
    a = a.reshape((n, 4, 4) if dtype == wp.mat44 else (n,))
    return wp.array(a, dtype=dtype, device=device), a


def _validate_poses(poses, meshes: LinkMeshes):
    shape = tuple(poses.shape)
    if len(shape) != 5 or shape[2] != len(meshes) or shape[3:] != (4, 4):
        raise ValueError(f"Expected poses of shape (B, T, {len(meshes)}, 4, 4). Got {shape}")
    if shape[0] == 0 or shape[1] == 0:
        raise ValueError(f"Expected at least one sample and one step. Got poses {shape}")
    return shape[0], shape[1]


def swept_occupancy(meshes: LinkMeshes, poses, grid: Grid, semantics: str = "overlap", *,
                    pad=None, layout: str = "auto", out: wp.array | None = None,
                    check: bool = True) -> wp.array:
    """Swept occupancy of B motions. Returns a ``wp.array`` uint8 ``(B, X, Y, Z)`` on
    ``meshes.device`` (1 = on).

    ``poses: (B, T, L, 4, 4)`` float32 link-to-world (numpy, or any DLPack tensor on the
    device); ``pad: (B, T)`` metres of dilation per pose (None: 0); ``check``: reject NaN and
    non-rigid poses with ``ValueError`` (one device reduction); ``layout``: both layouts
    give the same result; ``auto`` is ``sparse`` (``dense`` is the simple reference)."""
    if layout == "auto":
        layout = "sparse"
    if semantics not in SEMANTICS:
        raise ValueError(f"Expected semantics in {SEMANTICS}. Got {semantics!r}")
    if layout not in LAYOUTS:
        raise ValueError(f"Expected layout in {LAYOUTS}. Got {layout!r}")
    if not isinstance(grid, Grid):
        raise ValueError(f"Expected a kernels.Grid. Got {type(grid).__name__}")
    B, T = _validate_poses(poses, meshes)
    L, dev = len(meshes), meshes.device
    _ready(dev)
    n = B * T * L
    if n >= 1 << 31:
        raise ValueError(f"Expected fewer than 2^31 (sample, step, link) items per call. Got {n}: "
                         f"pass fewer samples at a time")
    P, _keep_p = _as_warp(poses, wp.mat44, dev, n)
    if pad is None:
        pads, _keep_pad = wp.zeros(B * T, dtype=float, device=dev), None
    else:
        if tuple(pad.shape) != (B, T):
            raise ValueError(f"Expected pad of shape ({B}, {T}). Got {tuple(pad.shape)}")
        pads, _keep_pad = _as_warp(pad, wp.float32, dev, B * T)
    if check:
        bad = wp.zeros(1, dtype=int, device=dev)
        launch(check_poses, dim=n, inputs=[P, 1.0e-3, bad], device=dev)
        if int(bad.numpy()[0]):
            raise ValueError(f"Expected finite rigid poses (R^T R = I within 1e-3, det R > 0, "
                             f"last row 0 0 0 1). Got {int(bad.numpy()[0])} bad of {n}")
    sx, sy, sz = grid.shape
    origin = wp.vec3(*grid.origin)
    if out is None:
        out = wp.zeros(B * grid.size, dtype=wp.uint8, device=dev)
    else:
        out.zero_()
    sw = Sweep()
    sw.poses, sw.pads = P, pads
    sw.mesh_ids, sw.lo_local, sw.hi_local = meshes.ids, meshes.lo, meshes.hi
    sw.node_start, sw.node_lo, sw.node_hi = meshes.node_start, meshes.node_lo, meshes.node_hi
    sw.node_skip, sw.node_first, sw.node_count = meshes.node_skip, meshes.node_first, meshes.node_count
    sw.tri_a, sw.tri_b, sw.tri_c = meshes.tri_a, meshes.tri_b, meshes.tri_c
    sw.num_links, sw.steps = L, T
    sw.origin, sw.w, sw.sy, sw.sz, sw.voxels = origin, grid.voxel, sy, sz, grid.size
    sw.overlap = 1 if semantics == "overlap" else 0
    # the surface part of every pose first, then the inside part of the voxels still off
    stages = [0, 1] if semantics == "overlap" or pad is not None else [1]
    sw.look_start, sw.look_dims, sw.look_cell, sw.look_dist, sw.look_sign = meshes.lookups()
    sw.link_closed = meshes.closed_ids
    # a link that is its own box answers its whole test at the first stage
    sw.link_box, sw.box_stage = meshes.box_ids, stages[0]
    # the inside part asks open links, and closed links whose box is deeper than its least
    # margin (_inside) in every direction: the others cannot hold a voxel no surface reaches
    margin = max(0.5 * grid.voxel - 1e-5, 0.0) if semantics == "overlap" else 0.0
    deep = ~meshes.closed | (meshes.extent > 2.0 * margin).all(1)
    deep = np.nonzero(deep & ~(meshes.box & (stages[0] == 0)))[0]
    if not len(deep):
        stages = stages[:1] if stages[0] == 0 else []
    # each item's ranges: the surface part's, and the inside part's where the sparse layout asks
    inside = layout == "sparse" and 1 in stages
    ranges = [wp.empty(n if k < 3 or inside else 1, dtype=wp.vec3i if k % 3 < 2 else int, device=dev) for k in range(6)]
    launch(item_boxes, dim=n, inputs=[P, pads, meshes.lo, meshes.hi, meshes.closed_ids, meshes.box_ids, L, T,
                                      sw.overlap, sw.box_stage, int(inside), origin, grid.voxel, sx, sy, sz, *ranges],
           device=dev)
    box_lo, box_hi, counts = ranges[:3]
    if layout == "dense":
        from .dense import sweep_dense  # its own module: compiled only when asked for

        for sw.stage in stages:
            launch(sweep_dense, dim=B * grid.size, inputs=[box_lo, box_hi, sw, out], device=dev)
    else:
        # the inside part's threads: the voxels its margin leaves
        per_stage = {0: (counts, (box_lo, box_hi)), 1: (ranges[5], (ranges[3], ranges[4]))}
        _launch_sparse(sw, out, per_stage, stages, deep)
    return out.reshape((B, sx, sy, sz))


def step_rounds(steps: int, coarsest: int = 64) -> list[np.ndarray]:
    """Steps in coarse-to-fine rounds: every 64th (and the last), then the 32nds between, ...

    The sparse layout launches one round after another and skips voxels already on, so most
    voxels of the sweep are found at a few poses and not tested again at their neighbours."""
    s = np.arange(steps)
    done = np.zeros(steps, bool)
    rounds = []
    stride = coarsest
    while stride >= 1:
        sel = (s % stride == 0) & ~done
        if stride == coarsest:
            sel[-1] = True
        if sel.any():
            rounds.append(s[sel])
            done |= sel
        stride //= 2
    return rounds


def _launch_sparse(sw, out, per_stage, stages, deep):
    """The sparse launches of ``stages``; ``per_stage[stage] = (counts, (box_lo, box_hi))``:
    each item's voxel range and its size (``counts: (B*T*L,)``), ``deep``: the links the inside
    part asks.

    Every round's thread map is built on the device (:func:`_device_rounds`: one read of the
    rounds' totals per stage); a round of more threads than one launch takes is split on the
    host (:func:`_round_launches`). Both maps give each (item, voxel) one thread."""
    L = sw.num_links
    dev = out.device
    for sw.stage in stages:
        counts, boxes = per_stage[sw.stage]
        host = None
        # the inside part asks only links deep enough to hold a voxel no surface reaches
        links = np.arange(L) if sw.stage == 0 else deep
        for r, (mapping, total) in enumerate(_device_rounds(counts, links, sw.steps, L, boxes, dev)):
            if total < _MAX_THREADS and not _HOST_ROUNDS:
                if total > 0:
                    launch(sweep_sparse, dim=total, inputs=[*mapping, sw, out], device=dev)
                continue
            if host is None:
                host = counts.numpy().reshape(-1, sw.steps, L)
            for m, t in _round_launches(host, links, *boxes, dev, _MAX_THREADS, only=r):
                launch(sweep_sparse, dim=t, inputs=[*m, sw, out], device=dev)


_HOST_ROUNDS = False  # every round's thread map on the host (the reference the tests compare)


def _device_rounds(counts, links, steps: int, L: int, boxes, dev):
    """Per round of :func:`step_rounds`: ``(thread map, threads)`` with the map built on the
    device (items, their counts' int64 scan, int32 offsets where the total fits a launch)."""
    B = counts.shape[0] // (steps * L)
    links_d = wp.array(np.asarray(links, np.int32), dtype=int, device=dev)
    rounds, lasts = [], []
    for st in step_rounds(steps):
        n = len(st) * B * len(links)
        items = wp.empty(n, dtype=int, device=dev)
        cnt = wp.empty(n, dtype=wp.int64, device=dev)
        launch(round_items, dim=n, inputs=[counts, wp.array(st.astype(np.int32), dtype=int, device=dev),
                                              links_d, B, steps, L, items, cnt], device=dev)
        inc = wp.empty(n, dtype=wp.int64, device=dev)
        wp.utils.array_scan(cnt, inc, inclusive=True)
        rounds.append((items, cnt, inc, n))
        lasts.append(inc[n - 1:n])
    totals = wp.empty(len(rounds), dtype=wp.int64, device=dev)
    for r, last in enumerate(lasts):
        wp.copy(totals, last, dest_offset=r, count=1)
    for (items, cnt, inc, n), total in zip(rounds, totals.numpy().tolist()):
        offs = chunks = None
        if 0 < total < _MAX_THREADS:
            offs = wp.empty(n, dtype=int, device=dev)
            launch(exclusive_offsets, dim=n, inputs=[inc, cnt, offs], device=dev)
            chunks = _chunk_map(offs, n, total)
        yield [offs, items, chunks, *boxes], int(total)


def _round_launches(c, links, box_lo, box_hi, dev, limit, *, only=None):
    """The sparse launches of the items ``(b, s, l in links)``, round by round
    (:func:`step_rounds`; ``only``: that round alone), each under ``limit`` threads:
    ``(thread map, threads)``."""
    B, T, L = c.shape
    # step-major (T, B, L'): a round's counts are whole planes; a launch's items run
    # (step, sample, link), in any order the same voxels
    c = np.ascontiguousarray(c.transpose(1, 0, 2)[:, :, links])
    # int32 item indices (B*T*L < 2^31, checked by the caller); prefix sums in int32 where the
    # round's total fits, else int64 on the host (the launches stay int32)
    col = (np.arange(B, dtype=np.int32)[None, :, None] * T)
    for r, steps in enumerate(step_rounds(T)):
        if only is not None and r != only:
            continue
        items = ((col + steps.astype(np.int32)[:, None, None]) * L + links.astype(np.int32)).reshape(-1)
        counts = c[steps].reshape(-1)
        wide = int(counts.sum(dtype=np.int64)) >= 1 << 31
        ends = np.cumsum(counts, dtype=np.int64 if wide else np.int32)
        start, n = 0, len(items)
        while start < n:
            base = int(ends[start - 1]) if start else 0
            stop = max(int(np.searchsorted(ends, base + limit, side="right")), start + 1)
            total = int(ends[stop - 1]) - base
            if total > 0:
                offs = np.empty(stop - start, np.int32)
                offs[0] = 0
                offs[1:] = ends[start:stop - 1] - base
                offs = wp.array(offs, dtype=int, device=dev)
                yield ([offs, wp.array(items[start:stop], dtype=int, device=dev), _chunk_map(offs, stop - start, total),
                        box_lo, box_hi], total)
            start = stop


def _chunk_map(offsets: wp.array, num_items: int, threads: int) -> wp.array:
    """:func:`chunk_items` of a launch of ``threads`` sparse threads over ``num_items`` items."""
    chunks = wp.empty((threads + int(_CHUNK) - 1) // int(_CHUNK) + 1, dtype=int, device=offsets.device)
    launch(chunk_items, dim=chunks.shape[0], inputs=[offsets, num_items, chunks], device=offsets.device)
    return chunks


def pack_bits(occ: wp.array) -> wp.array:
    """``(B, X, Y, Z)`` uint8 0/1 -> ``(B, ceil(XYZ/8))`` uint8, MSB first (``np.packbits``)."""
    B = occ.shape[0]
    voxels = int(np.prod(occ.shape[1:]))
    flat = occ.reshape((B, voxels))
    out = wp.empty((B, (voxels + 7) // 8), dtype=wp.uint8, device=occ.device)
    _ready(str(occ.device))
    launch(pack_kernel, dim=out.shape, inputs=[flat, voxels, out], device=occ.device)
    return out


def unpack_bits(packed: np.ndarray, shape: tuple[int, int, int]) -> np.ndarray:
    """Inverse of :func:`pack_bits` on the host: ``(B, nbytes)`` -> ``(B, X, Y, Z)`` bool."""
    packed = np.asarray(packed, np.uint8)
    voxels = int(np.prod(shape))
    bits = np.unpackbits(packed, axis=-1, count=voxels)
    return bits.reshape(packed.shape[:-1] + tuple(shape)).astype(bool)


_PRELOADS: dict[str, subprocess.Popen | None] = {}  # None: the cache holds it, or it is loaded


def preload(device: str = "auto") -> str | None:
    """Compile this module and the chain's (``PRELOADED``) for ``device`` into Warp's kernel
    cache in a process of its own, so that a command's start-up (its imports, the robot's
    meshes) hides the compile: seconds on a machine whose cache is empty (where the cache holds
    them, the process only loads them). The first launch on that device waits for that process
    and loads the cached modules. ``auto``: the first CUDA device where Warp sees one, else the
    CPU; a device Warp does not know preloads nothing (the command reports it). Returns the
    device, or None.

    A process, not a thread: a command that stops early (bad input, Ctrl-C, which reaches the
    process too) returns at once, and nothing but Warp's own cache sees the compile."""
    gpus = wp.get_cuda_device_count()
    if device in ("auto", "cpu"):
        dev = "cuda:0" if device == "auto" and gpus else "cpu"
    elif device.startswith("cuda") and gpus:  # asked of a machine without one, Warp prints errors
        try:
            dev = str(wp.get_device(device))
        except (RuntimeError, ValueError):
            return None
    else:
        return None
    if dev in _PRELOADS:
        return dev
    _PRELOADS[dev] = None
    if not _cached(dev):
        if dev != "cpu":
            # this process's CUDA context first: on a GPU that admits one process at a time, the
            # preload's process is the one refused (and the first launch compiles), not this one
            _ = wp.get_device(dev).context
        root = str(Path(__file__).resolve().parents[1])  # this package, wherever it is imported from
        code = (f"import sys; sys.path.insert(0, {root!r}); import warp as wp; import {__name__}; "
                f"[wp.load_module(m, device={dev!r}) for m in {PRELOADED!r}]")
        _PRELOADS[dev] = subprocess.Popen([sys.executable, "-c", code], stdin=subprocess.DEVNULL,
                                          stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    return dev


#: the kernel modules a build launches, which :func:`preload` compiles: this one and the chain's FK
PRELOADED = (__name__, "kernels.chain")


def _cached(dev: str) -> bool:
    """Whether Warp's kernel cache holds the binaries of every ``PRELOADED`` module for ``dev``
    (no process to start)."""
    return all(_module_cached(name, dev) for name in PRELOADED)


def _module_cached(name: str, dev: str) -> bool:
    """Whether Warp's kernel cache holds module ``name``'s binary for ``dev``. Reads the cache's
    layout (a folder per module variant, a binary per target); where that layout differs,
    answers False and the preload loads what the cache holds."""
    module = wp.get_module(name)
    block = 1 if dev == "cpu" else module.options["block_dim"]
    try:
        folder = Path(wp.config.kernel_cache_dir or "", module.get_module_identifier(block))
        if dev == "cpu":
            target = ".o"
        else:  # PTX for an older architecture where the driver is newer than Warp's toolkit
            target = f".sm{wp.get_device(dev).get_cuda_compile_arch()}"
        return folder.is_dir() and any(target in p.name for p in folder.iterdir())
    except (AttributeError, TypeError, OSError):  # another Warp's cache: preload
        return False


def _ready(dev: str) -> None:
    """Wait for :func:`preload`'s compile for ``dev``, if one was started (before a launch).
    Should it have failed, the launch compiles the module itself and says why."""
    proc = _PRELOADS.get(dev)
    if proc is not None:
        proc.wait()
        _PRELOADS[dev] = None
