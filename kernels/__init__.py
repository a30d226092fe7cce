"""NVIDIA Warp kernels for swept-volume occupancy grids (CUDA and CPU, exact).

    from kernels import Grid, LinkMeshes, swept_occupancy, pack_bits
    occ = swept_occupancy(LinkMeshes(links, device="cuda"), poses, Grid(shape, voxel, origin))

Imports only Warp and numpy: it knows no other project package.
"""

from .chain import Chain, chain_poses
from .grid import Grid
from .occupancy import LAYOUTS, SEMANTICS, LinkMeshes, pack_bits, preload, swept_occupancy, unpack_bits
from .reach import Fields, box_reach, field_reach, signed_distance

__all__ = ["Chain", "Fields", "Grid", "LAYOUTS", "LinkMeshes", "SEMANTICS", "box_reach", "chain_poses", "field_reach",
           "pack_bits", "preload", "signed_distance", "swept_occupancy", "unpack_bits"]
