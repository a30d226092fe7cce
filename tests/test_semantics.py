"""``overlap`` contains ``center`` voxel for voxel: on open meshes at fine voxels, on every
preset family at its Table I grid, and on a user robot whose visual meshes are open."""

import numpy as np
import pytest
import trimesh
from conftest import random_pose

from factory.pipeline import Generator
from factory.spec import BuildSpec
from kernels import Grid, LinkMeshes, swept_occupancy, unpack_bits


def _winding_numbers(tri: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Independent reference: generalized winding numbers (Van Oosterom and Strackee's solid
    angle of each triangle, float64) of ``points (N, 3)`` for triangles ``tri (F, 3, 3)``."""
    out = np.zeros(len(points))
    for s in range(0, len(points), 256):
        a, b, c = (tri[None, :, k] - points[s:s + 256, None] for k in range(3))   # (n, F, 3)
        la, lb, lc = (np.linalg.norm(x, axis=2) for x in (a, b, c))
        num = np.einsum("nfd,nfd->nf", a, np.cross(b, c))
        den = (la * lb * lc + np.einsum("nfd,nfd->nf", a, b) * lc
               + np.einsum("nfd,nfd->nf", a, c) * lb + np.einsum("nfd,nfd->nf", b, c) * la)
        out[s:s + 256] = 2.0 * np.arctan2(num, den).sum(1) / (4.0 * np.pi)
    return out


def test_open_tube_inside_up_to_its_box_sides(device, rng):
    # a tube without caps: its winding number passes 0.5 just inside each open end, within half
    # a voxel of the box's end sides, where no triangle reaches the cell
    tube = trimesh.creation.cylinder(radius=0.1, height=0.4, sections=48)
    keep = np.abs(tube.face_normals[:, 2]) < 0.5
    tube = trimesh.Trimesh(tube.vertices, tube.faces[keep], process=False)
    assert not tube.is_watertight
    grid = Grid(origin=(-0.36, -0.36, -0.36), voxel=0.04, shape=(18, 18, 18))
    links = [(tube.vertices, tube.faces)]
    c = grid.centers().reshape(-1, 3)
    found = 0
    for _ in range(4):
        P = random_pose(rng, spread=0.04)
        poses = P[None, None, None].astype(np.float32)
        lm = LinkMeshes(links, device=device)
        over = swept_occupancy(lm, poses, grid).numpy().reshape(-1).astype(bool)
        cent = swept_occupancy(lm, poses, grid, "center").numpy().reshape(-1).astype(bool)
        assert not (cent & ~over).any()
        local = (c - P[:3, 3]) @ P[:3, :3]
        w = _winding_numbers(np.asarray(tube.triangles), local)
        lo, hi = tube.bounds
        in_box = ((local >= lo) & (local <= hi)).all(1)
        want = in_box & (w > 0.5)
        sure = np.abs(w - 0.5) > 0.02  # Warp's far-field approximation may decide nearer 0.5
        np.testing.assert_array_equal(cent[sure], want[sure])
        # the case the fix is for: inside, within half a voxel of an end side
        near_end = (np.minimum(local[:, 2] - lo[2], hi[2] - local[:, 2]) < grid.voxel / 2)
        found += int((want & sure & near_end).sum())
    assert found > 0


# one preset of each family, a few short sweeps each
FAMILIES = ["kuka20", "kuka80", "baxter", "sawyer", "ur5", "mico", "planar", "pr", "cl"]


@pytest.mark.parametrize("robot", FAMILIES)
def test_overlap_contains_center_on_presets(robot, device):
    n = 2 if robot == "kuka80" else 4
    got = {}
    for sem in ("overlap", "center"):
        spec = BuildSpec(robot=robot, samples=n, seed=3, steps=5, semantics=sem)
        got[sem] = np.unpackbits(Generator(spec, device).compute(0, n)[2], axis=1).astype(bool)
    assert got["center"].sum() > 0
    assert not (got["center"] & ~got["overlap"]).any()


def test_overlap_contains_center_on_open_visual_meshes_at_fine_voxels(device):
    # Sawyer's arm-with-head URDF as a user robot at 0.025 m: right_l5 and right_l6 are open
    # meshes; generator revision 2 left 18 centre-inside voxels of this sample off in overlap
    from robots.presets import _sawyer_urdf

    urdf = {"path": str(_sawyer_urdf()), "base": "right_arm_base_link", "tip": ["right_l6", "head"],
            "shape": [104, 104, 104], "voxel": 0.025, "origin": [-1.3, -1.3, -0.98]}
    got = {}
    for sem in ("overlap", "center"):
        spec = BuildSpec(robot="sawyer-user", samples=1, seed=1, steps=11, semantics=sem, urdf=urdf)
        gen = Generator(spec, device)
        assert not gen.meshes.closed.all()
        got[sem] = unpack_bits(gen.compute(0, 1)[2], (104, 104, 104))
    assert got["center"].sum() > 1000
    assert not (got["center"] & ~got["overlap"]).any()
