"""The dense layout of :func:`kernels.occupancy.swept_occupancy`: one thread per sample and
voxel, looping over steps and links, through the same per-voxel test as the sparse layout
(so the two agree bit for bit; the tests compare them).

Its own Warp module, with the sparse module's options: a build, which takes the sparse layout,
never compiles it (the per-voxel test inlined twice doubled the module's compile time).
"""

from __future__ import annotations

import warp as wp

from ._warp import MODULE_OPTIONS
from .occupancy import Sweep, _centre, _item_voxel_on

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def sweep_dense(
    box_lo: wp.array(dtype=wp.vec3i),
    box_hi: wp.array(dtype=wp.vec3i),
    sw: Sweep,
    occ: wp.array(dtype=wp.uint8),
):
    tid = wp.tid()
    if occ[tid] != wp.uint8(0):
        return
    b = tid / sw.voxels
    v = tid % sw.voxels
    i = v / (sw.sy * sw.sz)
    j = (v / sw.sz) % sw.sy
    kk = v % sw.sz
    c_world = _centre(sw, i, j, kk)
    for s in range(sw.steps):
        for l in range(sw.num_links):
            item = (b * sw.steps + s) * sw.num_links + l
            blo = box_lo[item]
            bhi = box_hi[item]
            if i >= blo[0] and i <= bhi[0] and j >= blo[1] and j <= bhi[1] and kk >= blo[2] and kk <= bhi[2]:
                if _item_voxel_on(sw, item, c_world):
                    occ[tid] = wp.uint8(1)
                    return
