"""Bad input and faults: each case once broke the factory (issue 18); each must fail in one
clear line with nothing lost, or be repaired by the next run."""

import os
import pickle
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import zarr
from conftest import TINY_URDF

from factory.store import open_dataset
from factory.verify import verify


def _cli(*args, cwd=None, env=None, timeout=600):
    return subprocess.run([sys.executable, "-m", "factory", *map(str, args)], capture_output=True,
                          text=True, cwd=cwd, env={**os.environ, **(env or {})}, timeout=timeout)


def _one_line(r) -> str:
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("factory:")]
    assert r.returncode != 0 and len(lines) == 1, r.stderr[-3000:]
    return lines[0]


class _Payload:
    def __reduce__(self):
        return (os.system, (f"touch {_Payload.marker}",))


def test_crafted_checkpoint_runs_no_code(tmp_path):
    from training import CheckpointError
    from training.trainer import load_checkpoint

    _Payload.marker = tmp_path / "pwned"
    bad = tmp_path / "best.pt"
    torch.save({"model_state": {}, "config": {}, "x": _Payload()}, bad)
    with pytest.raises(CheckpointError, match="not a readable checkpoint"):
        load_checkpoint(bad)
    with open(tmp_path / "raw.pt", "wb") as f:  # a bare pickle, not even a zip
        pickle.dump(_Payload(), f)
    with pytest.raises(CheckpointError):
        load_checkpoint(tmp_path / "raw.pt")
    assert not _Payload.marker.exists()


ROBOT_ARGS = ["--robot", "ur3", "--samples", "12", "--shard-size", "4", "--chunk-size", "2", "--steps", "5",
              "--device", "cpu", "--no-progress"]


@pytest.fixture(scope="module")
def _template(tmp_path_factory):
    out = tmp_path_factory.mktemp("template") / "s.zarr"
    r = _cli("build", *ROBOT_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    return out


@pytest.fixture
def store(tmp_path, _template):
    """A complete 12-sample ur3 store (3 shards) of the CLI's, this test's own copy."""
    import shutil

    return Path(shutil.copytree(_template, tmp_path / "s.zarr"))


def _main(capsys, *args) -> tuple[int, str]:
    """``factory ARGS`` in this process (for refusals that happen before any work)."""
    from factory.cli import main

    rc = main([str(a) for a in args])
    lines = [ln for ln in capsys.readouterr().err.splitlines() if ln.startswith("factory:")]
    assert rc != 0 and len(lines) == 1, lines
    return rc, lines[0]


def _files(root: Path) -> dict:
    return {p.relative_to(root): p.read_bytes() for p in sorted(root.rglob("*")) if p.is_file()}


def test_overwrite_replaces_only_a_store_of_ours(tmp_path, store):
    keep = tmp_path / "work"
    keep.mkdir()
    (keep / "notes.txt").write_text("precious")
    line = _one_line(_cli("build", *ROBOT_ARGS, "--out", keep, "--overwrite"))
    assert "not a swept-factory store" in line and "nothing was deleted" in line
    assert (keep / "notes.txt").read_text() == "precious"
    r = _cli("build", *ROBOT_ARGS, "--out", ".", "--overwrite", cwd=keep)
    assert "not a swept-factory store" in _one_line(r) and (keep / "notes.txt").exists()
    # a store of ours is replaced
    r = _cli("build", *ROBOT_ARGS[:-3], "--seed", "1", "--device", "cpu", "--no-progress", "--out", store,
             "--overwrite")
    assert r.returncode == 0, r.stderr[-2000:]
    assert open_dataset(str(store)).spec.seed == 1


def test_lock_is_beside_the_store_and_taken_before_deleting(tmp_path, store):
    import fcntl

    from factory.build import lock_path

    lock = lock_path(str(store))
    assert lock.parent == store.parent and not (store / ".lock").exists()
    before = _files(store)
    with open(lock, "w") as f:  # another builder holds the store
        fcntl.flock(f, fcntl.LOCK_EX)
        line = _one_line(_cli("build", *ROBOT_ARGS, "--seed", "2", "--out", store, "--overwrite"))
    assert "another build is writing" in line
    assert _files(store) == before  # nothing deleted or recreated


def test_unfinished_creation_is_resumed(tmp_path):
    out = tmp_path / "u.zarr"
    zarr.create_group(zarr.storage.LocalStore(str(out)), zarr_format=3,
                      attributes={"format": "swept-factory"})  # a crash right after the group
    for cmd in (("info", out), ("verify", out)):
        line = _one_line(_cli(*cmd))
        assert "creation did not finish" in line, line
    r = _cli("build", *ROBOT_ARGS, "--out", out)
    assert r.returncode == 0, r.stderr[-2000:]
    assert open_dataset(str(out)).is_complete and verify(str(out), quiet=True) == []


def _shard_file(store: Path, name: str, k: int) -> Path:
    return store / name / "c" / str(k) / "0"


@pytest.mark.parametrize("damage", ["truncate", "flip_index"])
def test_damaged_shard_is_rewritten_by_the_rebuild(tmp_path, store, damage):
    ref = _files(store)
    f = _shard_file(store, "occupancy", 1)
    data = bytearray(f.read_bytes())
    if damage == "truncate":
        data = data[:len(data) // 2]
    else:  # the shard index sits at the end of a Zarr shard
        data[-20] ^= 0xFF
    f.write_bytes(bytes(data))
    assert any(p.startswith("shard 1 ") for p in verify(str(store), quiet=True))
    r = _cli("build", *ROBOT_ARGS, "--out", store)
    assert r.returncode == 0, r.stderr[-2000:]
    assert verify(str(store), recompute=2, device="cpu", quiet=True) == []
    now = _files(store)
    assert {k: v for k, v in now.items() if "records" not in str(k)} == \
        {k: v for k, v in ref.items() if "records" not in str(k)}


def test_damaged_union_is_found_and_rewritten(tmp_path, store):
    space = open_dataset(str(store)).space_usage()
    f = store / "shard_union" / "c" / "2" / "0"
    data = bytearray(f.read_bytes())
    data[len(data) // 2] ^= 0x5A
    f.write_bytes(bytes(data))
    assert open_dataset(str(store)).space_usage() == space  # recomputed from the shard
    problems = verify(str(store), quiet=True)
    assert len(problems) == 1 and "union" in problems[0] and problems[0].startswith("shard 2 ")
    r = _cli("build", *ROBOT_ARGS, "--out", store)
    assert r.returncode == 0, r.stderr[-2000:]
    assert verify(str(store), quiet=True) == []


def test_training_refuses_a_corrupt_shard(tmp_path, store):
    f = _shard_file(store, "c0", 0)
    data = bytearray(f.read_bytes())
    data[-20] ^= 0xFF
    f.write_bytes(bytes(data))
    for mode in ("yes", "no"):
        r = _cli("train", store, "--device", "cpu", "--epochs", "1", "--hidden", "8", "8", "--in-memory", mode,
                 "--out", tmp_path / f"run-{mode}", "--no-progress")
        line = _one_line(r)
        assert "shard 0" in line and "corrupted" in line, line


def test_verify_on_a_partial_store_says_what_is_built(tmp_path, store):
    (store / "records" / "000002.json").unlink()
    r = _cli("verify", store)
    assert r.returncode == 1
    assert "2 of 3 shards recorded and OK, 1 not yet built" in r.stdout, r.stdout
    assert "shard 2" not in r.stdout.replace("not yet built", "")


def _children(pid: int) -> set[int]:
    try:
        return {int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()}
    except OSError:
        return set()


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().split(")")[-1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").exists(), reason="needs Linux /proc")
def test_workers_die_with_a_killed_parent(tmp_path):
    p = subprocess.Popen([sys.executable, "-m", "factory", "build", "--robot", "ur3", "--samples", "400",
                          "--shard-size", "4", "--steps", "41", "--device", "cpu", "--workers", "2",
                          "--no-progress", "--out", str(tmp_path / "w.zarr")],
                         stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    deadline, workers = time.time() + 120, set()
    while time.time() < deadline and not (tmp_path / "w.zarr" / "records").exists():
        workers |= _children(p.pid)
        time.sleep(0.2)
    workers |= _children(p.pid)
    assert p.poll() is None and len(workers) >= 2, "the build ended before its workers were seen"
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    deadline = time.time() + 20
    while time.time() < deadline and any(_alive(w) for w in workers):
        time.sleep(0.2)
    assert not any(_alive(w) for w in workers)


def _chain_urdf(n: int, extra: str = "") -> str:
    links = "".join(f'<link name="l{i}"><visual><geometry><box size="0.02 0.02 0.02"/></geometry></visual></link>'
                    for i in range(n + 1))
    joints = "".join(f'<joint name="j{i}" type="revolute"><parent link="l{i}"/><child link="l{i + 1}"/>'
                     '<origin xyz="0.001 0 0"/><axis xyz="0 0 1"/><limit lower="-1" upper="1" effort="1" '
                     'velocity="1"/></joint>' for i in range(n))
    return f'<robot name="c">{links}{joints}{extra}</robot>'


URDF_ARGS = ["--grid", "4", "4", "4", "--voxel", "0.1", "--samples", "2", "--steps", "3", "--device", "cpu",
             "--no-progress"]


@pytest.mark.parametrize("case, match", [
    ("two_parents", "child of several joints"),
    ("loop", "cycle"),
    ("long", "more than 128 joints"),
])
def test_urdf_graphs_cyclic_or_too_deep(tmp_path, capsys, case, match):
    tip = "l4"
    if case == "two_parents":
        text = _chain_urdf(4, '<joint name="jc" type="fixed"><parent link="l3"/><child link="l1"/></joint>')
    elif case == "loop":  # a cycle of two links below nothing: no link has two parents
        text = _chain_urdf(2, '<link name="a"/><link name="b"/>'
                              '<joint name="ja" type="fixed"><parent link="b"/><child link="a"/></joint>'
                              '<joint name="jb" type="fixed"><parent link="a"/><child link="b"/></joint>')
        tip = "a"
    else:
        text, tip = _chain_urdf(1000), "l1000"
    (tmp_path / "r.urdf").write_text(text)
    t0 = time.time()
    _, line = _main(capsys, "build", "--urdf", tmp_path / "r.urdf", "--base", "l0", "--tip", tip, *URDF_ARGS,
                    "--out", tmp_path / "r.zarr")
    assert match in line and time.time() - t0 < 60
    assert not (tmp_path / "r.zarr").exists()


@pytest.mark.parametrize("content", [b"", b"garbage \x00\x01 not a mesh"])
def test_empty_or_garbage_mesh_names_its_link(tmp_path, capsys, monkeypatch, content):
    monkeypatch.setenv("FACTORY_ASSET_CACHE", str(tmp_path / "cache"))
    (tmp_path / "bad.stl").write_bytes(content)
    text = TINY_URDF.replace('<geometry><box size="0.24 0.05 0.05"/></geometry>',
                             '<geometry><mesh filename="bad.stl"/></geometry>')
    (tmp_path / "r.urdf").write_text(text)
    _, line = _main(capsys, "build", "--urdf", tmp_path / "r.urdf", "--base", "base", "--tip", "l2", *URDF_ARGS,
                    "--out", tmp_path / "r.zarr")
    assert "'l2'" in line and "bad.stl" in line, line


def test_resume_over_an_edited_urdf_or_mesh_is_refused(tmp_path):
    import trimesh

    trimesh.creation.box(extents=(0.24, 0.05, 0.05)).export(tmp_path / "m.stl")
    text = TINY_URDF.replace('<geometry><box size="0.24 0.05 0.05"/></geometry>',
                             '<geometry><mesh filename="m.stl"/></geometry>')
    (tmp_path / "r.urdf").write_text(text)
    args = ["build", "--urdf", tmp_path / "r.urdf", "--base", "base", "--tip", "l2", "--grid", "12", "12", "8",
            "--voxel", "0.06", "--origin", "-0.36", "-0.36", "-0.24", "--samples", "8", "--shard-size", "4",
            "--steps", "3", "--device", "cpu", "--no-progress", "--out", tmp_path / "r.zarr"]
    env = {"FACTORY_ASSET_CACHE": str(tmp_path / "cache")}
    assert _cli(*args, env=env).returncode == 0
    (tmp_path / "r.zarr" / "records" / "000001.json").unlink()  # a build to resume
    spec = open_dataset(str(tmp_path / "r.zarr")).spec
    assert set(spec.urdf["sha256"]["meshes"]) == {"m.stl"}
    trimesh.creation.box(extents=(0.24, 0.08, 0.05)).export(tmp_path / "m.stl")  # another mesh, same path
    line = _one_line(_cli(*args, env=env))
    assert "m.stl changed since this store was built" in line
    assert "recomputed" not in verify(str(tmp_path / "r.zarr"), quiet=True)
    (tmp_path / "r.urdf").write_text(text.replace("0.3 0.06 0.06", "0.3 0.07 0.06"))
    assert "the URDF" in _one_line(_cli(*args, env=env))
    # the processed-mesh cache is keyed by content: an overwrite sees the new mesh
    assert _cli(*args, "--overwrite", env=env).returncode == 0
    from factory.pipeline import robot_for
    from robots.model import build_robot  # noqa: F401  (the cache is what the build read)

    os.environ["FACTORY_ASSET_CACHE"] = env["FACTORY_ASSET_CACHE"]
    try:
        r = robot_for(open_dataset(str(tmp_path / "r.zarr")).spec)
    finally:
        del os.environ["FACTORY_ASSET_CACHE"]
    ext = r.meshes[r.link_names.index("l2")].extents
    np.testing.assert_allclose(sorted(ext), sorted([0.24, 0.08, 0.05]), atol=1e-6)


@pytest.mark.parametrize("args, match", [
    (["--samples", "1000000000000"], "shards; at most"),
    (["--samples", "10", "--dt", "1e-9"], "poses per sample"),
])
def test_sizes_checked_before_anything_is_written(tmp_path, capsys, args, match):
    _, line = _main(capsys, "build", "--robot", "ur3", *args, "--device", "cpu", "--out", tmp_path / "x.zarr")
    assert match in line and not (tmp_path / "x.zarr").exists()


def test_grid_too_large_for_memory(tmp_path, capsys):
    (tmp_path / "t.urdf").write_text(TINY_URDF)
    _, line = _main(capsys, "build", "--urdf", tmp_path / "t.urdf", "--base", "base", "--tip", "l2", "--grid",
                    "5000", "5000", "5000", "--voxel", "0.001", "--samples", "2", "--device", "cpu",
                    "--out", tmp_path / "x.zarr")
    assert "one sample needs" in line and "GiB free" in line and not (tmp_path / "x.zarr").exists()


def test_preset_grid_options_refused(tmp_path, capsys):
    for opt in (["--grid", "4", "4", "4"], ["--voxel", "0.2"], ["--origin", "0", "0", "0"], ["--tip", "x"]):
        _, line = _main(capsys, "build", "--robot", "ur3", "--samples", "2", *opt, "--out", tmp_path / "x.zarr")
        assert "apply to --urdf only" in line and opt[0] in line
    assert not (tmp_path / "x.zarr").exists()


def test_clipped_user_robot_warns_with_a_grid_that_holds_it(tmp_path):
    (tmp_path / "t.urdf").write_text(TINY_URDF)
    base = ["build", "--urdf", tmp_path / "t.urdf", "--base", "base", "--tip", "l2", "--voxel", "0.06",
            "--samples", "12", "--shard-size", "6", "--steps", "5", "--device", "cpu", "--no-progress"]
    r = _cli(*base, "--grid", "6", "6", "4", "--origin", "-0.18", "-0.18", "-0.12", "--out", tmp_path / "a.zarr")
    assert r.returncode == 0, r.stderr[-2000:]
    warn = [ln for ln in r.stderr.splitlines() if ln.startswith("warning:")]
    assert len(warn) == 1 and "12 of the first 12 sweeps (100 %)" in warn[0]
    words = warn[0].split()
    origin = words[words.index("--origin") + 1:words.index("--origin") + 4]
    grid = words[words.index("--grid") + 1:words.index("--grid") + 4]
    r = _cli(*base, "--grid", *grid, "--origin", *origin, "--out", tmp_path / "b.zarr")
    assert r.returncode == 0 and not any(ln.startswith("warning:") for ln in r.stderr.splitlines()), r.stderr


def test_collision_only_urdf_suggests_the_collision_geometry(tmp_path, capsys):
    (tmp_path / "c.urdf").write_text(TINY_URDF.replace("visual>", "collision>"))
    _, line = _main(capsys, "build", "--urdf", tmp_path / "c.urdf", "--base", "base", "--tip", "l2", *URDF_ARGS,
                    "--out", tmp_path / "c.zarr")
    assert "no link of the chain has visual geometry" in line and "--geometry collision" in line


def test_ahead_hands_on_items_in_order_raises_where_they_stop_and_closes_its_source():
    """The build's compute thread (factory.build._ahead): the items in order with the seconds
    each took; an exception after the items before it; closed early, the thread ends and the
    source generator is closed, within the item it was on."""
    import threading

    from factory.build import _ahead

    def slow(n, fail=False):
        for k in range(n):
            time.sleep(0.02)
            yield k
        if fail:
            raise ValueError("stopped")

    got = list(_ahead(slow(5)))
    assert [x for _, x in got] == list(range(5)) and all(s >= 0.015 for s, _ in got)
    seen = []
    with pytest.raises(ValueError, match="stopped"):
        for _, x in _ahead(slow(3, fail=True)):
            seen.append(x)
    assert seen == [0, 1, 2]
    closed = threading.Event()

    def endless():
        try:
            k = 0
            while True:
                yield k
                k += 1
        finally:
            closed.set()

    source = endless()  # held here: only an explicit close runs its finally now
    it = _ahead(source)
    assert next(it)[1] == 0 and next(it)[1] == 1
    it.close()
    assert closed.is_set() and not any(t.name == "compute" for t in threading.enumerate())
