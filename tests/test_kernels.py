"""Occupancy kernels against analytic answers and against each other (layouts, devices)."""

import numpy as np
import pytest
import trimesh
import warp as wp
from conftest import random_pose

from kernels import Grid, LinkMeshes, pack_bits, swept_occupancy, unpack_bits
from kernels.bvh import build_bvh
from kernels.occupancy import _closed_surfaces, step_rounds

GRID = Grid(origin=(-0.6, -0.55, -0.5), voxel=0.1, shape=(12, 11, 10))


def _obb_meets_cells(P, half, grid, pad=0.0):
    """Independent reference: which axis-aligned voxel cells (grown by ``pad``) meet the box
    ``half`` at pose P (separating axis theorem for two boxes: 15 axes)."""
    c = grid.centers().reshape(-1, 3)
    R, t = P[:3, :3], P[:3, 3]
    h = grid.voxel / 2 + pad
    A = np.eye(3)
    axes = [A[i] for i in range(3)] + [R[:, i] for i in range(3)]
    axes += [np.cross(A[i], R[:, j]) for i in range(3) for j in range(3)]
    on = np.ones(len(c), bool)
    d = t[None, :] - c
    for ax in axes:
        n = np.linalg.norm(ax)
        if n < 1e-9:
            continue
        ax = ax / n
        r_cell = h * np.abs(ax).sum()
        r_box = np.sum(half * np.abs(R.T @ ax))
        on &= np.abs(d @ ax) <= r_cell + r_box
    return on.reshape(grid.shape)


def _centres_in_box(P, half, grid):
    c = grid.centers().reshape(-1, 3)
    local = (c - P[:3, 3]) @ P[:3, :3]
    return (np.abs(local) < half).all(1).reshape(grid.shape)


def _run(links, poses, grid=GRID, device="cpu", boxes=False, **kw):
    lm = LinkMeshes(links, device=device, boxes=boxes)
    return swept_occupancy(lm, np.asarray(poses, np.float32), grid, **kw).numpy().astype(bool)


@pytest.mark.parametrize("boxes", [False, True])
def test_box_at_random_poses_matches_analytic(device, rng, boxes):
    """A box link, by the general test (triangles, winding numbers) and by the boxes' test."""
    half = np.array([0.17, 0.11, 0.23])
    box = trimesh.creation.box(extents=2 * half)
    assert LinkMeshes([(box.vertices, box.faces)], boxes=boxes).box.tolist() == [boxes]
    for _ in range(6):
        P = random_pose(rng)
        poses = P[None, None, None]
        over = _run([(box.vertices, box.faces)], poses, device=device, boxes=boxes)[0]
        cent = _run([(box.vertices, box.faces)], poses, device=device, boxes=boxes, semantics="center")[0]
        np.testing.assert_array_equal(cent, _centres_in_box(P, half, GRID))
        np.testing.assert_array_equal(over, _obb_meets_cells(P, half, GRID))
        assert over.sum() > cent.sum() > 0


def test_boxes_test_with_pads_matches_analytic(device, rng):
    """The boxes' test with a pad: the general test's answer; it holds every cell within the pad
    of the box (the cube grown by pad / sqrt 3 lies within it of the cell) and no cell whose
    cube grown by the pad misses the box (``overlap``); the centre lies within the pad of the
    box (``center``)."""
    half = np.array([0.13, 0.21, 0.08])
    box = trimesh.creation.box(extents=2 * half)
    for p in (0.03, 0.12):
        P = random_pose(rng)
        pad = np.full((1, 1), p, np.float32)
        over = _run([(box.vertices, box.faces)], P[None, None, None], device=device, boxes=True, pad=pad)[0]
        np.testing.assert_array_equal(over, _run([(box.vertices, box.faces)], P[None, None, None], device=device,
                                                 pad=pad)[0])
        within = _obb_meets_cells(P, half, GRID, pad=p / np.sqrt(3))
        assert not (within & ~over).any() and not (over & ~_obb_meets_cells(P, half, GRID, pad=p)).any()
        assert over.sum() > within.sum() > 0
        cent = _run([(box.vertices, box.faces)], P[None, None, None], device=device, boxes=True, pad=pad,
                    semantics="center")[0]
        local = (GRID.centers().reshape(-1, 3) - P[:3, 3]) @ P[:3, :3]
        d = np.linalg.norm(np.maximum(np.abs(local) - half, 0), axis=1).reshape(GRID.shape)
        np.testing.assert_array_equal(cent, d <= p)


def test_boxes_test_only_for_boxes_and_same_sweeps(device, rng):
    """Only a closed mesh on its box's corners enclosing the box's volume is a box (not an open
    box, a tetrahedron on its corners, a sphere); a sweep of boxes and other links comes out the
    same by both tests, both semantics, with and without pads."""
    box = trimesh.creation.box(extents=(0.25, 0.1, 0.15))
    corners = box.vertices[[0, 3, 5, 6]]
    tet = trimesh.Trimesh(corners, trimesh.convex.convex_hull(corners).faces)
    open_box = trimesh.Trimesh(box.vertices, box.faces[2:], process=False)
    ball = trimesh.creation.icosphere(subdivisions=2, radius=0.1)
    links = [(m.vertices, m.faces) for m in (box, tet, open_box, ball, trimesh.creation.box(extents=(0.3, 0.05, 0.05)))]
    assert LinkMeshes(links, boxes=True).box.tolist() == [True, False, False, False, True]
    poses = np.stack([random_pose(rng, spread=0.3) for _ in range(2 * 9 * 5)]).reshape(2, 9, 5, 4, 4)
    pad = rng.uniform(0, 0.05, (2, 9)).astype(np.float32)
    for sem in ("overlap", "center"):
        for kw in ({}, {"pad": pad}):
            ref = _run(links, poses, device=device, semantics=sem, **kw)
            np.testing.assert_array_equal(_run(links, poses, device=device, boxes=True, semantics=sem, **kw), ref)
            np.testing.assert_array_equal(_run(links, poses, device=device, boxes=True, semantics=sem,
                                               layout="dense", **kw), ref)
            assert ref.sum() > 0


def test_sphere_bounds(device, rng):
    r = 0.31
    s = trimesh.creation.icosphere(subdivisions=4, radius=r)
    r_in = np.min(np.abs(np.einsum("ij,ij->i", s.face_normals, s.triangles[:, 0])))
    P = np.eye(4)
    P[:3, 3] = rng.uniform(-0.1, 0.1, 3)
    grid_c = GRID.centers().reshape(-1, 3) - P[:3, 3]
    dist_c = np.linalg.norm(grid_c, axis=1)
    # distance from the sphere centre to the nearest point of each cell
    h = GRID.voxel / 2
    dist_cell = np.linalg.norm(np.maximum(np.abs(grid_c) - h, 0), axis=1)
    for sem, dist in (("center", dist_c), ("overlap", dist_cell)):
        occ = _run([(s.vertices, s.faces)], P[None, None, None], device=device,
                   semantics=sem)[0].reshape(-1)
        assert occ[dist < r_in - 1e-6].all()
        assert not occ[dist > r + 1e-6].any()
        assert occ.sum() > 0


def _triangles_meet_cells(tri, centres, h):
    """Independent reference: which cubes (half size h, axis aligned) meet any triangle
    ``tri (F, 3, 3)``; numpy separating axis test over every cube and triangle."""
    out = np.zeros(len(centres), bool)
    e = np.stack([tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 1], tri[:, 0] - tri[:, 2]], 1)  # (F, 3, 3)
    axes = [np.broadcast_to(np.eye(3)[a], (len(tri), 3)) for a in range(3)]
    axes.append(np.cross(e[:, 0], e[:, 1]))
    axes += [np.cross(np.eye(3)[a], e[:, k]) for a in range(3) for k in range(3)]
    for start in range(0, len(centres), 64):
        v = tri[None] - centres[start:start + 64, None, None]             # (C, F, 3, 3)
        meets = np.ones(v.shape[:2], bool)
        for ax in axes:
            p = np.einsum("cfkd,fd->cfk", v, ax)
            r = h * np.abs(ax).sum(1)
            meets &= ~((p.min(2) > r) | (p.max(2) < -r))
        out[start:start + 64] = meets.any(1)
    return out


def test_dense_mesh_matches_brute_force(device, rng):
    # many small triangles (the visual-mesh case): the tree walk's early "node inside the
    # cell" answers and its pruning must give what testing every triangle gives
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=1.0)
    c = GRID.centers().reshape(-1, 3)
    for _ in range(4):
        ell = sphere.copy()
        ell.apply_scale(rng.uniform([0.12, 0.18, 0.25], [0.2, 0.3, 0.35]))
        P = random_pose(rng)
        tri_world = ell.triangles @ P[:3, :3].T + P[:3, 3]
        local = (c - P[:3, 3]) @ P[:3, :3]
        inside = (np.einsum("fd,cfd->cf", ell.face_normals, local[:, None] - ell.triangles[None, :, 0]) < 0).all(1)
        want = _triangles_meet_cells(tri_world, c, GRID.voxel / 2) | inside
        got = _run([(ell.vertices, ell.faces)], P[None, None, None], device=device)[0].reshape(-1)
        np.testing.assert_array_equal(got, want)
        assert 0 < inside.sum() < want.sum()


def test_bvh_invariants(rng):
    m = trimesh.creation.icosphere(subdivisions=3)
    v = m.vertices + rng.normal(0, 0.01, m.vertices.shape)
    bvh = build_bvh(v, m.faces, leaf_size=4)
    tri = np.asarray(v, np.float32)[m.faces[bvh.order]]
    assert sorted(bvh.order) == list(range(len(m.faces)))
    seen = np.zeros(len(m.faces), int)
    n = len(bvh)
    assert bvh.skip[0] == n
    for i in range(n):
        below = slice(i, bvh.skip[i])                         # the subtree, in pre-order
        assert (bvh.lo[below] >= bvh.lo[i]).all() and (bvh.hi[below] <= bvh.hi[i]).all()
        if bvh.count[i]:
            assert bvh.skip[i] == i + 1 and 1 <= bvh.count[i] <= 4
            t = tri[bvh.first[i]:bvh.first[i] + bvh.count[i]]
            assert (t.min((0, 1)) == bvh.lo[i]).all() and (t.max((0, 1)) == bvh.hi[i]).all()
            seen[bvh.first[i]:bvh.first[i] + bvh.count[i]] += 1
        else:  # two children: the first follows, the second starts where the first's subtree ends
            assert i + 1 < bvh.skip[i + 1] < bvh.skip[i] and bvh.skip[bvh.skip[i + 1]] == bvh.skip[i]
    assert (seen == 1).all()


def test_sweep_is_or_of_single_poses_and_center_in_overlap(device, rng):
    mesh = trimesh.creation.capsule(height=0.35, radius=0.08, count=[12, 12])
    T = 7
    poses = np.stack([random_pose(rng) for _ in range(2 * T)]).reshape(2, T, 1, 4, 4)
    links = [(mesh.vertices, mesh.faces)]
    for sem in ("overlap", "center"):
        swept = _run(links, poses, device=device, semantics=sem)
        single = _run(links, poses.reshape(2 * T, 1, 1, 4, 4), device=device, semantics=sem)
        np.testing.assert_array_equal(swept, single.reshape(2, T, *GRID.shape).any(1))
    over = _run(links, poses, device=device)
    cent = _run(links, poses, device=device, semantics="center")
    assert not (cent & ~over).any()
    assert over.sum() > cent.sum() > 0


def test_open_box_uses_winding_numbers(device, rng):
    half = np.array([0.2, 0.2, 0.2])
    box = trimesh.creation.box(extents=2 * half)
    keep = ~(box.face_normals[:, 2] > 0.5)  # remove the top face: no longer watertight
    open_box = trimesh.Trimesh(box.vertices, box.faces[keep], process=False)
    assert not open_box.is_watertight
    P = random_pose(rng, spread=0.05)
    got = _run([(open_box.vertices, open_box.faces)], P[None, None, None], device=device,
               semantics="center")[0]
    want = _centres_in_box(P, half, GRID)
    # away from the missing face the winding number is far from the 0.5 threshold
    local = (GRID.centers().reshape(-1, 3) - P[:3, 3]) @ P[:3, :3]
    far = (local[:, 2] < 0.05).reshape(GRID.shape)
    np.testing.assert_array_equal(got[far], want[far])
    assert want[far].sum() > 0


def test_pad_dilates(device, rng):
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    P = random_pose(rng)
    poses = P[None, None, None]
    base = _run([(box.vertices, box.faces)], poses, device=device, semantics="center")
    pad = np.full((1, 1), 0.12, np.float32)
    dil = _run([(box.vertices, box.faces)], poses, device=device, semantics="center",
               pad=pad)
    assert not (base & ~dil).any() and dil.sum() > base.sum()
    # the dilated centre test equals "distance from the box <= pad"
    local = (GRID.centers().reshape(-1, 3) - P[:3, 3]) @ P[:3, :3]
    d = np.linalg.norm(np.maximum(np.abs(local) - 0.1, 0), axis=1).reshape(GRID.shape)
    np.testing.assert_array_equal(dil[0], d <= 0.12)


def _robot_like_links(rng):
    parts = [trimesh.creation.capsule(height=0.3, radius=0.06, count=[10, 10]),
             trimesh.creation.box(extents=(0.25, 0.1, 0.15)),
             trimesh.creation.torus(0.15, 0.04, major_sections=24, minor_sections=10)]
    return [(p.vertices, p.faces) for p in parts]


def test_layouts_and_devices_agree_bit_for_bit(device, rng):
    links = _robot_like_links(rng)
    # 21 steps: the sparse layout's coarse-to-fine rounds (0, 20 | 16 | 8 | 4, 12 | ...) skip
    # voxels found on in earlier rounds; the dense layout tests every step of every voxel
    poses = np.stack([random_pose(rng, spread=0.3) for _ in range(3 * 21 * 3)]).reshape(3, 21, 3, 4, 4)
    for sem in ("overlap", "center"):
        ref = _run(links, poses, device="cpu", layout="sparse", semantics=sem)
        assert ref.sum() > 0
        for layout in ("sparse", "dense"):
            got = _run(links, poses, device=device, layout=layout, semantics=sem)
            np.testing.assert_array_equal(got, ref, err_msg=f"{device} {layout} {sem}")


def test_kernels_the_build_does_not_launch_on_its_device_are_modules_of_their_own():
    """A module compiles all its kernels at its first launch: the dense layout (a reference) is a
    module of its own, so a build compiles none of it; the lookups, computed on the build's
    device, are in the sweeps' module, so a build compiles one module, for its device alone.
    Every module rounds alike (no FMA contraction), which the bit-for-bit tests rely on."""
    from kernels import chain, dense, occupancy
    from kernels._warp import MODULE_OPTIONS

    modules = {m.__name__: wp.get_module(m.__name__) for m in (occupancy, dense, chain)}
    sweeps = set(modules["kernels.occupancy"].kernels)
    assert {"sweep_sparse", "lookup_cells"} <= sweeps and "sweep_dense" not in sweeps
    assert list(modules["kernels.dense"].kernels) == ["sweep_dense"]
    assert list(modules["kernels.chain"].kernels) == ["_chain_fk"]  # the build's FK: preloaded beside the sweeps
    for name, module in modules.items():
        for key, value in MODULE_OPTIONS.items():
            assert module.options[key] == value, (name, key)


def test_every_launch_takes_the_module_block_size():
    """Warp launches at 256 threads a block unless told, whatever the module's ``block_dim`` option
    (which names the block size a preload compiles): every launch of the package goes through
    ``kernels._warp.launch``, which passes the module's, so a build compiles the variant that
    ``kernels.preload`` put in the cache and no other (on CUDA the preload test checks the cache)."""
    import ast
    from pathlib import Path

    import kernels

    for path in Path(kernels.__file__).parent.glob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute) and node.func.attr == "launch":
                assert path.name == "_warp.py", f"{path.name}:{node.lineno} calls wp.launch directly"


def test_preload_compiles_the_variant_the_sweeps_launch(device, tmp_path):
    """``kernels.preload`` compiles into Warp's kernel cache the very module variants (block
    size, options) that the launches use: in a fresh process over an empty cache, the sweep
    and the chain's FK (which wait for the preload) load their modules from the cache instead
    of compiling them, the cache holds one variant of each, and a preload now would find them."""
    import os
    import subprocess
    import sys

    script = f"""
import numpy as np, warp as wp
import kernels
from kernels import Grid, LinkMeshes, swept_occupancy
from kernels.occupancy import _cached
print("cached before", _cached({device!r}))
dev = kernels.preload({device!r})
v = np.array([[x, y, z] for x in (-.05, .05) for y in (-.05, .05) for z in (-.05, .05)], np.float32)
f = np.array([[0,1,3],[0,3,2],[4,6,7],[4,7,5],[0,4,5],[0,5,1],[2,3,7],[2,7,6],[0,2,6],[0,6,4],[1,5,7],[1,7,3]])
lm = LinkMeshes([(v, f)], device=dev)
occ = swept_occupancy(lm, np.eye(4, dtype=np.float32).reshape(1, 1, 1, 4, 4), Grid((4, 4, 4), 0.1, (-.2, -.2, -.2)))
print("voxels", dev, int(occ.numpy().sum()))
from kernels import Chain, chain_poses
chain = Chain(np.eye(4)[None], [[0., 0., 1.]], joint=[0], kind=[1], parent=[-1], order=[0], links=[0], device=dev)
print("turn %.6f" % chain_poses(chain, *(np.array([[x]]) for x in (0.5, np.cos(0.5), np.sin(0.5)))).numpy()[0, 0, 1, 0])
print("cached after", _cached(dev))
"""
    env = dict(os.environ, WARP_CACHE_PATH=str(tmp_path), FACTORY_VERBOSE="1")
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, env=env, timeout=900)
    assert res.returncode == 0, res.stderr
    for module in ("kernels.occupancy", "kernels.chain"):  # the sweep's, and the build's FK
        loads = [line for line in res.stdout.splitlines() if line.startswith(f"Module {module} ")]
        assert len(loads) == 1 and loads[0].endswith("(cached)"), res.stdout
        assert len([p for p in tmp_path.rglob(f"wp_{module}_*") if p.is_dir()]) == 1
    # the 0.1 m cube at the centre of the 4x4x4 grid of 0.1 m cells meets its 2x2x2 centre cells
    assert f"voxels {device} 8" in res.stdout
    assert "turn 0.479426" in res.stdout  # R[1, 0] of a turn of 0.5 about z: sin(0.5)
    assert "cached before False" in res.stdout and "cached after True" in res.stdout


def test_lookups_are_distances_and_signs_and_agree_across_devices(device, rng):
    """The links' lookups, computed on the meshes' own device (a GPU build compiles nothing for the
    CPU): each cell holds its centre's distance to the surface (trimesh's closest point) and, on
    a closed link, its side (trimesh's contains), none on an open one; and every device's cells
    equal the CPU's bit for bit."""
    links = _robot_like_links(rng)
    links.append((links[0][0], links[0][1][1:]))  # an open link: no signs
    meshes = LinkMeshes(links, device=device)
    start, dims, cell, dist, sign = (a.numpy() for a in meshes.lookups())
    for n, (v, f) in enumerate(links):
        lo = np.asarray(v, np.float32).min(0)
        idx = np.stack(np.meshgrid(*(np.arange(d) for d in dims[n]), indexing="ij"), -1).reshape(-1, 3)
        q = (lo + (idx.astype(np.float32) + 0.5) * cell[n]).astype(np.float64)
        at = slice(start[n], start[n] + len(q))
        mesh = trimesh.Trimesh(v, f, process=False)
        _, d, _ = trimesh.proximity.closest_point(mesh, q)
        np.testing.assert_allclose(dist[at], d, atol=2e-6)
        if n == 3:
            assert (sign[at] == 0).all()
        else:
            clear = d > 1e-3  # contains' rays are not asked at the surface
            np.testing.assert_array_equal(sign[at][clear], np.where(mesh.contains(q[clear]), 2, 1))
            assert (sign[at] == 2).any() and (sign[at] == 1).any()
    if device != "cpu":
        for r, g in zip(LinkMeshes(links, device="cpu").lookups(), (start, dims, cell, dist, sign)):
            np.testing.assert_array_equal(g, r.numpy())


def test_thread_maps_on_the_device_the_host_and_split_agree(device, rng, monkeypatch):
    """The sparse layout's thread maps built on the device, on the host, and split into launches
    of few threads each (the host split, for rounds too large for one launch) give the same voxels."""
    import kernels.occupancy as occupancy

    links = _robot_like_links(rng)
    poses = np.stack([random_pose(rng, spread=0.3) for _ in range(2 * 13 * 3)]).reshape(2, 13, 3, 4, 4)
    pad = rng.uniform(0, 0.04, (2, 13)).astype(np.float32)
    ref = _run(links, poses, device=device, pad=pad)
    assert ref.sum() > 0
    monkeypatch.setattr(occupancy, "_HOST_ROUNDS", True)
    np.testing.assert_array_equal(_run(links, poses, device=device, pad=pad), ref)
    monkeypatch.setattr(occupancy, "_HOST_ROUNDS", False)
    monkeypatch.setattr(occupancy, "_MAX_THREADS", 97)
    np.testing.assert_array_equal(_run(links, poses, device=device, pad=pad), ref)


def test_step_rounds_partition_the_steps():
    for steps in (1, 2, 5, 16, 17, 101, 201):
        rounds = step_rounds(steps)
        allsteps = np.concatenate(rounds)
        np.testing.assert_array_equal(np.sort(allsteps), np.arange(steps))  # each step once
        assert {0, steps - 1} <= set(rounds[0].tolist())
        assert all(len(r) for r in rounds)
    assert [r.tolist() for r in step_rounds(101)[:2]] == [[0, 64, 100], [32, 96]]
    assert [r.tolist() for r in step_rounds(21, 16)[:2]] == [[0, 16, 20], [8]]


def test_pack_bits_round_trip(device, rng):
    occ = rng.random((3, 5, 4, 7)) < 0.3
    packed = pack_bits(wp.array(occ.astype(np.uint8), dtype=wp.uint8, device=device)).numpy()
    np.testing.assert_array_equal(packed, np.packbits(occ.reshape(3, -1), axis=1))
    np.testing.assert_array_equal(unpack_bits(packed, (5, 4, 7)), occ)


@pytest.mark.parametrize("bad, match", [
    (lambda P: P.reshape(1, 1, 1, 16), "shape"),
    (lambda P: np.concatenate([P, P], axis=2), "shape"),
    (lambda P: np.where(np.isnan(P), P, np.nan), "finite rigid"),
    (lambda P: P * 2.0, "finite rigid"),
])
def test_bad_poses(bad, match, rng):
    box = trimesh.creation.box(extents=(0.2, 0.2, 0.2))
    P = random_pose(rng)[None, None, None].astype(np.float32)
    with pytest.raises(ValueError, match=match):
        _run([(box.vertices, box.faces)], bad(P))


def test_bad_meshes_and_grids():
    with pytest.raises(ValueError, match="non-empty"):
        LinkMeshes([(np.zeros((0, 3)), np.zeros((0, 3), int))])
    with pytest.raises(ValueError, match="at least one"):
        LinkMeshes([])
    with pytest.raises(ValueError, match="positive sizes"):
        Grid((4, 0, 4), 0.1, (0, 0, 0))
    with pytest.raises(ValueError, match="positive voxel"):
        Grid((4, 4, 4), -0.1, (0, 0, 0))


@pytest.mark.parametrize("robot, link, voxel, margin", [("sawyer", "right_l1", 0.01, 0.03),
                                                        ("ur5", "base_link", 0.008, 0.08)])
def test_inside_on_real_watertight_links(robot, link, voxel, margin):
    # Warp's closest-normal sign called points 5.6 cm deep in Sawyer's right_l1 outside, and
    # points outside UR5's base box inside; the winding number inside the link's box does not
    from robots import load_robot

    r = load_robot(robot)
    mesh = r.meshes[r.link_names.index(link)]
    assert mesh.is_watertight
    lo, hi = mesh.bounds
    grid = Grid(origin=tuple(lo - margin), voxel=voxel,
                shape=tuple(np.ceil((hi - lo + 2 * margin) / voxel).astype(int)))
    got = _run([(mesh.vertices, mesh.faces)], np.eye(4)[None, None, None], grid=grid, semantics="center")[0]
    c = grid.centers().reshape(-1, 3)
    want = mesh.contains(c)
    # away from the surface, where float rounding cannot decide
    far = np.abs(trimesh.proximity.signed_distance(mesh, c)) > 1e-3
    np.testing.assert_array_equal(got.reshape(-1)[far], want[far])
    assert want[far].sum() > 100


def test_inside_gate_near_the_surface(device, rng):
    # centres on a fine grid around a closed polyhedron, many of them in the gate's cells next
    # to the surface: the gate may answer only where no surface crosses a cell
    s = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    s.apply_scale(rng.uniform(0.7, 1.0, 3))
    assert _closed_surfaces(np.asarray(s.vertices, np.float32), s.faces)
    grid = Grid(origin=(-0.33, -0.33, -0.33), voxel=0.015, shape=(44, 44, 44))
    c = grid.centers().reshape(-1, 3)
    want = np.ones(len(c), bool)
    for start in range(0, len(s.faces), 256):  # convex: inside every face's plane
        n, v0 = s.face_normals[start:start + 256], s.triangles[start:start + 256, 0]
        want &= ((c[:, None] - v0[None]) * n[None]).sum(2).max(1) < 0
    got = _run([(s.vertices, s.faces)], np.eye(4)[None, None, None], grid=grid, device=device,
               semantics="center")[0].reshape(-1)
    np.testing.assert_array_equal(got, want)
    assert 1000 < want.sum() < len(c) - 1000


def test_closed_surfaces():
    box = trimesh.creation.box()
    v, f = np.asarray(box.vertices, np.float32), box.faces
    assert _closed_surfaces(v, f)
    assert not _closed_surfaces(v, f[1:])                                   # a hole
    assert _closed_surfaces(np.concatenate([v, v + 0.5]), np.concatenate([f, f + 8]))  # two crossing bodies
    assert _closed_surfaces(v, np.concatenate([f, [[0, 0, 3]]]))           # a face of no area
    # split vertices (as STL stores them) merge by position
    assert _closed_surfaces(v[f.reshape(-1)], np.arange(3 * len(f)).reshape(-1, 3))


def _reach_case(seed=0, B=3, K=4, L=2, Q=200, per_motion=False):
    """Random boxes of B motions (K poses, L links) and Q points (each motion's own Q with
    ``per_motion``), and numpy's float64 answer."""
    rng = np.random.default_rng(seed)
    R = np.stack([random_pose(rng)[:3, :3] for _ in range(B * K * L)]).reshape(B, K, L, 3, 3)
    centre, half = rng.uniform(-0.3, 0.3, (B, K, L, 3)), rng.uniform(0.02, 0.2, (B, K, L, 3))
    points = rng.uniform(-0.5, 0.5, (B, Q, 3) if per_motion else (Q, 3))
    each = points[:, None, None] if per_motion else points[None, None, None]
    local = np.einsum("bklad,bklqd->bqkla", R, each - centre[..., None, :])
    d = np.abs(local) - half[:, None]
    sd = np.linalg.norm(np.maximum(d, 0), axis=-1) + np.minimum(d.max(-1), 0)  # (B, Q, K, L)
    return (centre, R, half, points), sd.min(2)


def _reach_on(device, centre, R, half, points):
    from kernels import box_reach

    K, L = centre.shape[1:3]
    arr = [wp.array(np.ascontiguousarray(a, np.float32).reshape(-1, *shape), dtype=t, device=device)
           for a, shape, t in ((centre, (3,), wp.vec3), (R, (3, 3), wp.mat33), (half, (3,), wp.vec3),
                               (points, (3,), wp.vec3))]
    Q = points.shape[-2]
    out = wp.zeros(centre.shape[0] * Q * L, dtype=float, device=device)
    return box_reach(*arr, out, poses=K, links=L, per_motion=points.ndim == 3).numpy().reshape(-1, Q, L)


def test_box_reach_is_the_least_signed_box_distance_over_the_poses():
    """box_reach: per (motion, point, link), the least over the poses of the signed distance
    to the box (negative inside), against numpy in float64; points inside and outside, shared
    by the motions or each motion's own."""
    for per_motion in (False, True):
        args, want = _reach_case(per_motion=per_motion)
        got = _reach_on("cpu", *args)
        assert (want < 0).any() and (want > 0).any()
        np.testing.assert_allclose(got, want, rtol=0, atol=2e-6)
    from kernels import box_reach

    vec = wp.zeros(12, dtype=wp.vec3)  # 2 motions of 3 poses and 2 links; 5 points
    with pytest.raises(ValueError, match="Expected out of 20 floats. Got 7"):
        box_reach(vec, wp.zeros(12, dtype=wp.mat33), vec, wp.zeros(5, dtype=wp.vec3), wp.zeros(7, dtype=float),
                  poses=3, links=2)
    with pytest.raises(ValueError, match="Expected points of 2 motions, the same count each. Got 5 points"):
        box_reach(vec, wp.zeros(12, dtype=wp.mat33), vec, wp.zeros(5, dtype=wp.vec3), wp.zeros(20, dtype=float),
                  poses=3, links=2, per_motion=True)


def _field_case(seed=0, B=2, K=3, L=2, Q=150, per_motion=False):
    """Random fields (one a link), poses of B motions (K poses, L links) and Q points, and the
    answer by scipy's trilinear interpolation: at the point clamped into the field's box, plus
    the way there: ``(B, Q, K, L)``, a value per pose."""
    from scipy.interpolate import RegularGridInterpolator

    rng = np.random.default_rng(seed)
    grids = []
    for _ in range(L):
        lo, hi = -rng.uniform(0.1, 0.3, 3), rng.uniform(0.1, 0.3, 3)
        grids.append((lo, hi, rng.uniform(-1, 1, tuple(rng.integers(2, 7, 3)))))
    R = np.stack([random_pose(rng)[:3, :3] for _ in range(B * K * L)]).reshape(B, K, L, 3, 3)
    centre = rng.uniform(-0.2, 0.2, (B, K, L, 3))
    points = rng.uniform(-0.6, 0.6, (B, Q, 3) if per_motion else (Q, 3))
    each = points[:, None, None] if per_motion else points[None, None, None]
    local = np.einsum("bklad,bklqd->bqkla", R, each - centre[..., None, :])  # (B, Q, K, L, 3)
    want = np.empty(local.shape[:-1])
    for n, (lo, hi, v) in enumerate(grids):
        f = RegularGridInterpolator([np.linspace(lo[d], hi[d], v.shape[d]) for d in range(3)], v)
        r = local[..., n, :]
        c = np.clip(r, lo, hi)
        want[..., n] = f(c.reshape(-1, 3)).reshape(c.shape[:-1]) + np.linalg.norm(r - c, axis=-1)
    return grids, (centre, R, points), want


def _field_on(device, grids, centre, R, points, travel=None):
    """field_reach's ``out`` as (B, Q, L), and with ``travel`` (B, K - 1, L) its ``bound`` too."""
    from kernels import Fields, field_reach

    K, L = centre.shape[1:3]
    arr = [wp.array(np.ascontiguousarray(a, np.float32).reshape(-1, *shape), dtype=t, device=device)
           for a, shape, t in ((centre, (3,), wp.vec3), (R, (3, 3), wp.mat33), (points, (3,), wp.vec3))]
    Q = points.shape[-2]
    out = wp.zeros(centre.shape[0] * Q * L, dtype=float, device=device)
    extra = {} if travel is None else {"travel": wp.array(np.asarray(travel, np.float32).reshape(-1), device=device),
                                       "bound": wp.zeros_like(out)}
    field_reach(*arr, out, Fields(grids, device), poses=K, per_motion=points.ndim == 3, **extra)
    got = out.numpy().reshape(-1, Q, L)
    return got if travel is None else (got, extra["bound"].numpy().reshape(-1, Q, L))


def test_field_reach_is_the_least_trilinear_field_value_over_the_poses():
    """field_reach: per (motion, point, link), the least over the poses of the link's field at
    the point in its frame (trilinear within the field's box, the clamped point's value plus
    the way there outside), against scipy in float64; shared points and each motion's own."""
    for per_motion in (False, True):
        grids, args, want = _field_case(per_motion=per_motion)
        np.testing.assert_allclose(_field_on("cpu", grids, *args), want.min(2), rtol=0, atol=2e-5)
    from kernels import Fields

    with pytest.raises(ValueError, match="Expected a field of at least 2 nodes an axis. Got shape"):
        Fields([(np.zeros(3), np.ones(3), np.zeros((2, 1, 2)))])


def test_field_reach_bounds_the_distance_between_poses():
    """field_reach with travel: beside the least over the poses, a lower bound over the motion,
    min over consecutive poses k, k+1 of min(a, b, (a + b - travel) / 2) (a, b: the field there),
    against numpy; a link that does not move (travel 0) keeps its least value, and a single
    pose has nothing between poses. A travel array of another length is refused."""
    from kernels import Fields, field_reach

    for per_motion in (False, True):
        grids, args, want = _field_case(seed=3, K=4, per_motion=per_motion)
        travel = np.random.default_rng(4).uniform(0, 0.5, (2, 3, 2))
        travel[:, :, 1] = 0
        a, b = want[:, :, :-1], want[:, :, 1:]
        bound = np.minimum(np.minimum(a, b), (a + b - travel[:, None]) / 2).min(2)
        got, got_bound = _field_on("cpu", grids, *args, travel)
        np.testing.assert_allclose(got, want.min(2), rtol=0, atol=2e-5)
        np.testing.assert_allclose(got_bound, bound, rtol=0, atol=2e-5)
        assert (got_bound[..., 0] < got[..., 0] - 1e-3).any()
        np.testing.assert_allclose(got_bound[..., 1], got[..., 1], rtol=0, atol=0)
    grids, (centre, R, points), want = _field_case(seed=3, K=1)
    got, got_bound = _field_on("cpu", grids, centre, R, points, np.zeros((2, 0, 2)))
    np.testing.assert_array_equal(got_bound, got)
    arr = [wp.zeros(2 * 4 * 2, dtype=t) for t in (wp.vec3, wp.mat33)]
    out = wp.zeros(2 * 5 * 2, dtype=float)
    with pytest.raises(ValueError, match="Expected travel of B \\* 3 \\* 2 floats and bound as out. Got 10, 20"):
        field_reach(*arr, wp.zeros(5, dtype=wp.vec3), out, Fields(grids), poses=4, travel=wp.zeros(10, dtype=float),
                    bound=wp.zeros_like(out))
    with pytest.raises(ValueError, match="travel and bound both or neither"):
        field_reach(*arr, wp.zeros(5, dtype=wp.vec3), out, Fields(grids), poses=4, travel=wp.zeros(12, dtype=float))


def test_field_bounds_of_a_sphere_and_of_a_field_negative_by_its_faces():
    """Fields.arrays.bounds, what a capped field_reach bounds a field by: a cell's diagonal, the deepest
    node, the deepest node of the cells along the faces, and the least distance on the faces by
    their nodes less a diagonal; for the distance to a sphere of radius 0.5 in [-1, 1]^3 (21
    nodes an axis: the centre node 0.5 deep, every outer node outside, the faces' nearest node at
    0.5), and for a field whose faces are negative (the shell is then 0)."""
    from kernels import Fields

    axis = np.linspace(-1, 1, 21)
    r = np.linalg.norm(np.stack(np.meshgrid(axis, axis, axis, indexing="ij"), -1), axis=-1)
    diag = 0.1 * np.sqrt(3)
    inside_out = np.ones((3, 3, 3))
    inside_out[0] = -0.25
    bounds = Fields([(-np.ones(3), np.ones(3), r - 0.5), (-np.ones(3), np.ones(3), inside_out)]).arrays.bounds.numpy()
    np.testing.assert_allclose(bounds[0], [diag, 0.5, 0.0, 0.5 - diag], rtol=1e-6)
    np.testing.assert_allclose(bounds[1], [np.sqrt(3), 0.25, 0.25, 0.0], rtol=1e-6)
    assert bounds[0, 0] >= np.float32(diag) and bounds[0, 3] <= np.float32(0.5 - diag)  # rounded outwards


def test_signed_distance_of_a_sphere():
    """kernels.signed_distance: the distance to the mesh, negative inside, against a sphere's
    |p| - r within its facets' depth."""
    from kernels import LinkMeshes, signed_distance

    s = trimesh.creation.icosphere(subdivisions=3, radius=0.5)
    p = np.random.default_rng(0).uniform(-1, 1, (2000, 3))
    d = signed_distance(LinkMeshes([(s.vertices, s.faces)]), 0, p)
    want = np.linalg.norm(p, axis=1) - 0.5
    assert (want < -0.01).sum() > 100 and (want > 0.01).sum() > 100
    np.testing.assert_allclose(d, want, rtol=0, atol=3e-3)  # the facets lie up to 2.3 mm inside the sphere


def test_box_and_field_reach_on_cuda_equal_cpu():
    if not wp.get_cuda_device_count():
        pytest.skip("no CUDA device")
    for per_motion in (False, True):
        args, want = _reach_case(seed=1, B=8, K=17, L=7, Q=3000, per_motion=per_motion)
        np.testing.assert_allclose(_reach_on("cuda:0", *args), _reach_on("cpu", *args), rtol=0, atol=1e-6)
        grids, args, want = _field_case(seed=1, B=8, K=17, L=7, Q=3000, per_motion=per_motion)
        travel = np.random.default_rng(2).uniform(0, 0.3, (8, 16, 7))
        for got, ref in zip(_field_on("cuda:0", grids, *args, travel), _field_on("cpu", grids, *args, travel)):
            np.testing.assert_allclose(got, ref, rtol=0, atol=1e-6)
        np.testing.assert_allclose(_field_on("cuda:0", grids, *args), _field_on("cpu", grids, *args), rtol=0,
                                   atol=1e-5)


def _item_ranges(lm, poses, pads, steps, *, box_stage=0, device="cpu"):
    """``item_boxes`` of ``poses (B*T*L, 4, 4)`` with both parts' ranges (overlap semantics):
    ``(box_lo, box_hi, counts, in_lo, in_hi, in_counts)`` as numpy arrays."""
    from kernels.occupancy import item_boxes

    n = len(poses)
    ranges = [wp.empty(n, dtype=wp.vec3i if k % 3 < 2 else int, device=device) for k in range(6)]
    wp.launch(item_boxes, dim=n, inputs=[wp.array(np.asarray(poses, np.float32), dtype=wp.mat44, device=device),
                                         wp.array(np.asarray(pads, np.float32), dtype=float, device=device),
                                         lm.lo, lm.hi, lm.closed_ids, lm.box_ids, len(lm), steps, 1, box_stage, 1,
                                         wp.vec3(*GRID.origin), GRID.voxel, *GRID.shape, *ranges], device=device)
    return [r.numpy() for r in ranges]


def test_inside_part_ranges_hold_every_centre_its_margin_leaves(device, rng):
    """The inside part's thread ranges lie within the surface part's, hold every voxel whose
    centre is in the link's box less the inside part's margin (numpy, in the link frame), and
    are smaller in all."""
    half = np.array([0.27, 0.21, 0.33])
    box = trimesh.creation.box(extents=2 * half)
    lm = LinkMeshes([(box.vertices, box.faces)], device=device)
    n = 12
    P = np.stack([random_pose(rng, spread=0.15) for _ in range(n)]).astype(np.float32)
    pads = rng.uniform(0, 0.03, n).astype(np.float32)
    lo0, hi0, n0, lo1, hi1, n1 = _item_ranges(lm, P, pads, 1, device=device)
    assert n1.sum() < n0.sum()
    ijk = np.stack(np.meshgrid(*[np.arange(s) for s in GRID.shape], indexing="ij"), -1).reshape(-1, 3)
    centres = GRID.centers().reshape(-1, 3)
    for k in range(n):
        assert n1[k] == 0 or ((lo1[k] >= lo0[k]).all() and (hi1[k] <= hi0[k]).all())
        margin = max(0.5 * GRID.voxel + float(pads[k]) - 1e-5, 0.0)  # the overlap semantics' reach, less 10 um
        local = (centres - P[k, :3, 3]) @ P[k, :3, :3]
        want = (np.abs(local) <= half - margin).all(1)
        assert want.any()
        inside = ((ijk >= lo1[k]) & (ijk <= hi1[k])).all(1)
        assert inside[want].all() and inside.sum() == n1[k]


def test_chunk_map_brackets_every_threads_item(rng):
    """Each sparse thread's item (the last offset <= its index, numpy's searchsorted) lies
    between its chunk's entry and the next chunk's, zero-count items included."""
    from kernels.occupancy import _CHUNK, _chunk_map

    counts = rng.integers(0, 400, 300)
    counts[rng.choice(300, 60, replace=False)] = 0
    offsets = np.concatenate([[0], np.cumsum(counts)[:-1]]).astype(np.int32)
    total = int(counts.sum())
    chunks = _chunk_map(wp.array(offsets, dtype=int, device="cpu"), len(counts), total).numpy()
    assert len(chunks) == -(-total // int(_CHUNK)) + 1 and chunks[-1] == len(counts) - 1
    tid = np.arange(total)
    item = np.searchsorted(offsets, tid, side="right") - 1
    assert (counts[item] > 0).all() and (offsets[item] <= tid).all() and (tid < offsets[item] + counts[item]).all()
    c = tid // int(_CHUNK)
    assert (chunks[c] <= item).all() and (item <= chunks[c + 1]).all()


def test_a_link_that_does_not_move_is_tested_at_its_first_step_alone(device, rng):
    """A link whose pose (and pad) repeats the previous step's has no voxels to test there
    (item_boxes' counts 0 after the first step), and the sweep still equals the dense layout's,
    which tests every step."""
    links = _robot_like_links(rng)
    B, T, L = 2, 21, len(links)
    poses = np.stack([random_pose(rng, spread=0.3) for _ in range(B * T * L)]).reshape(B, T, L, 4, 4)
    poses[:, :, 0] = poses[:, :1, 0]  # link 0 fixed through each motion
    pad = np.repeat(rng.uniform(0, 0.05, (B, 1)), T, 1).astype(np.float32)
    ranges = _item_ranges(LinkMeshes(links, device=device), poses.reshape(-1, 4, 4), pad.reshape(-1), T, device=device)
    counts, inside = ranges[2].reshape(B, T, L), ranges[5].reshape(B, T, L)
    assert (counts[:, 1:, 0] == 0).all() and (counts[:, 0, 0] > 0).all() and (counts[:, 1:, 1:] > 0).any()
    assert (inside[:, 1:, 0] == 0).all()
    for sem in ("overlap", "center"):
        # a pad that changes along the motion: the fixed link is tested again where it grows
        for kw in ({}, {"pad": pad}, {"pad": rng.uniform(0, 0.05, (B, T)).astype(np.float32)}):
            ref = _run(links, poses, device=device, layout="dense", semantics=sem, **kw)
            assert ref.sum() > 0
            np.testing.assert_array_equal(_run(links, poses, device=device, semantics=sem, **kw), ref,
                                          err_msg=f"{device} {sem} {kw.keys()}")
