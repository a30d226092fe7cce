"""Robot presets against Table I and against an independent URDF library (yourdfpy)."""

import math
from pathlib import Path

import numpy as np
import pytest
import torch
import yourdfpy

from robots import (
    PRESETS,
    TABLE_I_DOF,
    URDFError,
    UserRobot,
    build_robot,
    link_poses,
    load_robot,
    sample_pairs,
)
from robots.urdf import resolve_mesh_path

SERIAL = [n for n in PRESETS if n not in ("cl",) and not n.startswith("kuka") or n == "kuka20"]


@pytest.mark.parametrize("name", list(PRESETS))
def test_dof_matches_table_one(name):
    robot = load_robot(name)
    assert robot.dof == TABLE_I_DOF[name]
    assert len(robot.joint_names) == robot.dof and (robot.upper > robot.lower).all()
    assert len(robot.meshes) == len(robot.link_names) > 0


def _yourdfpy_poses(robot, q):
    """Independent FK: yourdfpy on the preset's own URDF file."""
    path = robot.tree.path
    model = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    cfg = {n: 0.0 for n in model.actuated_joint_names}
    cfg.update(dict(zip(robot.joint_names, q)))
    model.update_cfg(cfg)
    return np.stack([model.get_transform(link, robot.spec.base) for link in robot.link_names])


@pytest.mark.parametrize("name", SERIAL)
def test_fk_matches_yourdfpy(name, rng):
    robot = load_robot(name)
    c0, c1 = sample_pairs(robot, seed=7, start=0, count=4)
    ours = link_poses(robot, torch.from_numpy(np.concatenate([c0, c1]))[:, None]).double()
    for k, q in enumerate(np.concatenate([c0, c1])):
        ref = _yourdfpy_poses(robot, q.astype(float))
        np.testing.assert_allclose(ours[k, 0, :, :3, 3].numpy(), ref[:, :3, 3], atol=1e-5)
        np.testing.assert_allclose(ours[k, 0, :, :3, :3].numpy(), ref[:, :3, :3], atol=1e-5)


@pytest.mark.parametrize("name", [*SERIAL, "cl"])
def test_folded_fk_matches_yourdfpy(name):
    """robots.fk.FoldedFK (the movable joints alone, fixed ones folded into constants) places
    every link as the independent FK does, and its points are those transforms applied."""
    from robots.fk import FoldedFK

    robot = load_robot(name).to("cpu", torch.float64)
    c0, c1 = sample_pairs(robot, seed=11, start=0, count=3)
    q = np.concatenate([c0, c1]).astype(float)
    pts = np.random.default_rng(0).uniform(-0.1, 0.1, (len(robot.link_names), 2, 3))
    fk = FoldedFK(robot, points=pts)
    poses, world = fk(torch.from_numpy(q)).numpy(), fk.points(torch.from_numpy(q)).numpy()
    for k in range(len(q)):
        ref = _yourdfpy_poses(robot, q[k])
        np.testing.assert_allclose(poses[k], ref, atol=1e-6)
        want = np.einsum("lij,lpj->lpi", ref[:, :3, :3], pts) + ref[:, None, :3, 3]
        np.testing.assert_allclose(world[k], want, atol=1e-6)


def test_folded_fk_follows_mimic_and_prismatic_joints(tmp_path):
    from robots.fk import FoldedFK

    path = _mini(tmp_path, kind="prismatic", mimic='<mimic joint="j1" multiplier="-2" offset="0.1"/>')
    robot = load_robot(UserRobot(str(path), "base", "b", (8, 8, 8), 0.05)).to("cpu", torch.float64)
    model = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    for v in (-0.7, 0.0, 0.4):
        model.update_cfg({"j1": v})
        got = FoldedFK(robot)(torch.tensor([[v]], dtype=torch.float64))[0].numpy()
        np.testing.assert_allclose(got, [model.get_transform(n, "base") for n in robot.link_names], atol=1e-9)
    with pytest.raises(ValueError, match="q of shape"):
        FoldedFK(robot)(torch.zeros(2, 3))


def test_batched_equals_loop():
    robot = load_robot("ur5")
    c0, c1 = sample_pairs(robot, seed=3, start=0, count=5)
    q = robot.interpolate(c0, c1, 9)
    batched = link_poses(robot, q)
    for b in range(5):
        single = link_poses(robot, q[b:b + 1])
        torch.testing.assert_close(batched[b:b + 1], single, rtol=0, atol=1e-6)


def test_sample_depends_only_on_seed_and_index():
    robot = load_robot("sawyer")
    a0, a1 = sample_pairs(robot, seed=11, start=0, count=100)
    b0, b1 = sample_pairs(robot, seed=11, start=37, count=5)
    np.testing.assert_array_equal(a0[37:42], b0)
    np.testing.assert_array_equal(a1[37:42], b1)
    assert (a0 >= robot.lower.astype(np.float32)).all() and (a0 <= robot.upper).all()
    c0, _ = sample_pairs(robot, seed=12, start=37, count=5)
    assert not np.array_equal(c0, b0)


def test_sawyer_head_moves_only_with_head_pan():
    robot = load_robot("sawyer")
    head = robot.link_names.index("head")
    k = robot.joint_names.index("head_pan")
    q = torch.tensor(sample_pairs(robot, 5, 0, 1)[0][0])
    base = link_poses(robot, q[None, None])[0, 0]
    q2 = q.clone()
    q2[k] += 0.7
    moved = link_poses(robot, q2[None, None])[0, 0]
    others = [i for i in range(len(robot.link_names)) if i != head]
    torch.testing.assert_close(moved[others], base[others])
    assert (moved[head] - base[head]).abs().max() > 0.1
    for j in range(1, 7):  # arm joints after j0 never move the head
        q3 = q.clone()
        q3[robot.joint_names.index(f"right_j{j}")] += 0.5
        torch.testing.assert_close(link_poses(robot, q3[None, None])[0, 0, head], base[head])


def test_scaled_kuka_reach():
    q = torch.tensor(sample_pairs(load_robot("kuka20"), 2, 0, 3)[0])[:, None]
    ref = link_poses(load_robot("kuka20"), q)[..., :3, 3]
    for n in (10, 15, 25, 30):
        robot = load_robot(f"kuka{n}")
        got = link_poses(robot, q)[..., :3, 3]
        torch.testing.assert_close(got, ref * n / 20, atol=1e-5, rtol=0)
        span = lambda r: np.ptp(np.concatenate([m.vertices for m in r.meshes]), axis=0)  # noqa
        np.testing.assert_allclose(span(robot), span(load_robot("kuka20")) * n / 20, rtol=1e-9)
    assert load_robot("kuka80").grid.voxel == 0.025 and load_robot("kuka80").spec.scale == 1.0


def test_cl_loop_stays_closed():
    from robots.planar import CL_SPOKE

    robot = build_robot(PRESETS["cl"], dtype=torch.float64)
    c0, c1 = sample_pairs(robot, seed=1, start=0, count=16)
    q = robot.interpolate(torch.from_numpy(c0).double(), torch.from_numpy(c1).double(), 101)
    P = link_poses(robot, q)  # (16, 101, L, 4, 4)
    tips = [robot.link_names.index(f"leg{i}_link3") for i in (1, 2, 3)]
    spoke_end = torch.tensor([CL_SPOKE, 0, 0, 1], dtype=torch.float64)
    ends = torch.stack([P[:, :, t] @ spoke_end for t in tips])[..., :3]  # (3, 16, 101, 3)
    residual = (ends - ends[0:1]).norm(dim=-1).max()
    assert residual < 1e-6
    # the end effector moves on a straight line
    centre = ends[0]
    line = centre[:, :1] + torch.linspace(0, 1, 101, dtype=torch.float64)[None, :, None] * (
        centre[:, -1:] - centre[:, :1])
    assert (centre - line).norm(dim=-1).max() < 1e-6


def test_zero_config_meshes_match_urdf_scene():
    robot = load_robot("ur5")
    pkg = robot.spec.package_map() if callable(robot.spec.package_map) else robot.spec.package_map
    model = yourdfpy.URDF.load(
        str(robot.tree.path), build_scene_graph=True, load_meshes=True,
        filename_handler=lambda fname: str(resolve_mesh_path(fname, robot.tree.path, pkg)))
    model.update_cfg({n: 0.0 for n in model.actuated_joint_names})
    scene_bounds = model.scene.bounds
    P = link_poses(robot, torch.zeros(1, 1, robot.dof))[0, 0].double().numpy()
    verts = np.concatenate([m.vertices @ P[i, :3, :3].T + P[i, :3, 3]
                            for i, m in enumerate(robot.meshes)])
    # yourdfpy's scene is rooted at "world"; our base_link sits at its origin
    np.testing.assert_allclose([verts.min(0), verts.max(0)], scene_bounds, atol=1e-6)


MINI = """<robot name="mini">
  <link name="base"><visual><geometry><box size="0.1 0.1 0.1"/></geometry></visual></link>
  <link name="a"><visual><geometry>{geom}</geometry></visual></link>
  <link name="b"><visual><geometry><cylinder radius="0.03" length="0.2"/></geometry></visual></link>
  <joint name="j1" type="{kind}"><parent link="base"/><child link="a"/>
    <origin xyz="0 0 0.1"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" velocity="1"/></joint>
  <joint name="j2" type="revolute"><parent link="a"/><child link="b"/><origin xyz="0.2 0 0"/>
    <axis xyz="0 1 0"/><limit lower="-1" upper="1" effort="1" velocity="1"/>{mimic}</joint>
</robot>"""


def _mini(tmp_path, kind="revolute", geom='<box size="0.2 0.05 0.05"/>', mimic=""):
    p = tmp_path / "mini.urdf"
    p.write_text(MINI.format(kind=kind, geom=geom, mimic=mimic))
    return p


def test_user_urdf_and_mimic(tmp_path):
    path = _mini(tmp_path, mimic='<mimic joint="j1" multiplier="-2" offset="0.1"/>')
    robot = load_robot(UserRobot(str(path), "base", "b", (8, 8, 8), 0.05))
    assert robot.dof == 1 and robot.joint_names == ["j1"]
    q = torch.tensor([[[0.3]]])
    ours = link_poses(robot, q)[0, 0].double().numpy()
    model = yourdfpy.URDF.load(str(path), build_scene_graph=True, load_meshes=False)
    model.update_cfg({"j1": 0.3})  # yourdfpy applies the mimic itself
    np.testing.assert_allclose(ours[2], model.get_transform("b", "base"), atol=1e-6)


def test_relative_mesh_paths_resolve(tmp_path):
    import trimesh

    (tmp_path / "meshes").mkdir()
    trimesh.creation.box(extents=(0.2, 0.1, 0.1)).export(tmp_path / "meshes" / "a.stl")
    path = _mini(tmp_path, geom='<mesh filename="meshes/a.stl"/>')
    robot = load_robot(UserRobot(str(path), "base", "b", (8, 8, 8), 0.05))
    assert len(robot.meshes[1].faces) == 12 and robot.closed[1]
    assert resolve_mesh_path("package://mini/meshes/a.stl", Path(tmp_path / "mini" / "urdf" / "x.urdf"),
                             {"mini": str(tmp_path)}) == tmp_path / "meshes" / "a.stl"


@pytest.mark.parametrize("case, match", [
    ("malformed", "malformed URDF"),
    ("missing_mesh", "mesh file .* not found"),
    ("unknown_link", "unknown link 'nope'"),
    ("fixed_only", "no movable joint"),
    ("floating", "unsupported type 'floating'"),
])
def test_bad_urdfs(tmp_path, case, match):
    tip = "b"
    if case == "malformed":
        p = tmp_path / "bad.urdf"
        p.write_text("<robot name='x'><link name='a'></robot>")
    elif case == "missing_mesh":
        p = _mini(tmp_path, geom='<mesh filename="meshes/none.stl"/>')
    elif case == "unknown_link":
        p, tip = _mini(tmp_path), "nope"
    elif case == "fixed_only":
        p, tip = _mini(tmp_path, kind="fixed"), "a"
    else:
        p, tip = _mini(tmp_path, kind="floating"), "a"
    with pytest.raises(URDFError, match=match) as err:
        load_robot(UserRobot(str(p), "base", tip, (8, 8, 8), 0.05))
    assert str(p) in str(err.value)


def test_missing_mesh_in_the_asset_cache_says_how_to_refetch(tmp_path, monkeypatch):
    """A model in the asset cache that lost a mesh file: the error names the package folder to delete."""
    monkeypatch.setenv("FACTORY_ASSET_CACHE", str(tmp_path / "cache"))
    pkg = tmp_path / "cache" / "mini-1.0"
    pkg.mkdir(parents=True)
    p = _mini(pkg, geom='<mesh filename="meshes/none.stl"/>')
    with pytest.raises(URDFError, match=f"not found .*delete {pkg}") as err:
        load_robot(UserRobot(str(p), "base", "b", (8, 8, 8), 0.05))
    assert str(p) in str(err.value)
    outside = _mini(tmp_path, geom='<mesh filename="meshes/none.stl"/>')
    with pytest.raises(URDFError, match="none.stl not found$"):
        load_robot(UserRobot(str(outside), "base", "b", (8, 8, 8), 0.05))


def test_unknown_preset_lists_presets():
    with pytest.raises(ValueError, match="presets: kuka10, kuka15"):
        load_robot("r2d2")


def test_certified_levers_bound_motion():
    """No mesh vertex moves faster than sum |dq_j| * lever_j (the certified bound)."""
    robot = load_robot("ur5")
    c0, c1 = sample_pairs(robot, seed=4, start=0, count=8)
    q = robot.interpolate(c0, c1, 65)
    P = link_poses(robot, q).double()
    bound = (q[:, 1:] - q[:, :-1]).abs().double() @ torch.as_tensor(robot.levers)
    for i, m in enumerate(robot.meshes):
        v = torch.as_tensor(m.vertices[:: max(1, len(m.vertices) // 200)])
        x = P[:, :, i, :3, :3] @ v.T + P[:, :, i, :3, 3:]
        step = (x[:, 1:] - x[:, :-1]).norm(dim=2).max(-1).values
        assert (step <= bound + 1e-6).all()
    assert math.isfinite(robot.levers.sum())


_FETCH = """
import sys
import time
from pathlib import Path
from robots import assets
assets.SOURCES["fake-models"] = assets.WheelSource("fake-models", "1.0", sys.argv[1], "MIT", ("fake/models/",))
Path(sys.argv[3] + ".ready").touch()
while not Path(sys.argv[3]).exists():  # start together
    time.sleep(0.005)
root = assets.asset_root("fake-models")
ok = sum((root / "fake" / "models" / f"m{i}.urdf").read_text() == f"model {i}" for i in range(int(sys.argv[2])))
print(ok)
"""


def test_concurrent_asset_fetches_all_see_every_file(tmp_path):
    """Processes that fetch one package into an empty cache at the same time (a study's builds,
    DataLoader workers) each get the whole extraction: one extracts, the others wait for it."""
    import hashlib
    import os
    import subprocess
    import sys
    import time
    import zipfile

    n = 3000
    wheels = tmp_path / "wheels"
    wheels.mkdir()
    whl = wheels / "fake_models-1.0-py3-none-any.whl"
    with zipfile.ZipFile(whl, "w") as zf:
        for i in range(n):
            zf.writestr(f"fake/models/m{i}.urdf", f"model {i}")
        zf.writestr("fake/README.txt", "not a model file")
    sha = hashlib.sha256(whl.read_bytes()).hexdigest()
    env = {**os.environ, "FACTORY_WHEEL_DIR": str(wheels), "FACTORY_ASSET_CACHE": str(tmp_path / "cache"),
           "PYTHONPATH": str(Path(__file__).parents[1])}
    go = tmp_path / "go"
    procs = [subprocess.Popen([sys.executable, "-c", _FETCH, sha, str(n), f"{go}{k}"], env=env,
                              stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True) for k in range(4)]
    deadline = time.monotonic() + 120
    while not all(Path(f"{go}{k}.ready").exists() for k in range(4)) and time.monotonic() < deadline:
        time.sleep(0.01)
    for k in range(4):
        Path(f"{go}{k}").touch()
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0] * 4, [e[-300:] for _, e in outs]
    assert [int(o.split()[-1]) for o, _ in outs] == [n] * 4
    cache = tmp_path / "cache"
    assert sorted(p.name for p in cache.iterdir() if p.is_dir()) == ["fake-models-1.0"]  # no staging left
    assert not (cache / "fake-models-1.0" / "fake" / "README.txt").exists()
