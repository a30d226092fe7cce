"""The dataset factory: round trip, determinism, kill-and-resume, verify, CLI errors."""

import copy
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh
from conftest import table_rows

from factory.build import build
from factory.pipeline import STAGES, Generator
from factory.spec import GENERATOR, BuildSpec
from factory.store import StoreError, open_dataset
from factory.verify import verify
from kernels import LinkMeshes, swept_occupancy
from robots import link_poses, sample_pairs

ROBOT = "ur3"


def _spec(**kw):
    base = dict(robot=ROBOT, samples=12, shard_size=4, chunk_size=2, steps=9)
    base.update(kw)
    return BuildSpec(**base)


def _cli(*args, env=None, **kw):
    return subprocess.run([sys.executable, "-m", "factory", *args], capture_output=True,
                          text=True, env={**os.environ, **(env or {})}, **kw)



@pytest.mark.parametrize("name", ["kuka20", "kuka80", "baxter", "sawyer", "ur3", "ur5", "ur10", "mico", "planar",
                                  "pr", "cl"])
def test_generator_poses_are_pytorch_kinematics_bit_for_bit(name, device):
    """The build's FK (one Warp kernel, ``Generator.link_poses``) gives the float32 poses
    ``robots.link_poses`` (pytorch-kinematics) gives on the CPU, every bit, on every preset
    family (prismatic joints: pr; fixed frames between links: baxter; the closed loop's IK
    path: cl). On CUDA the kernel takes CUDA's float64 cosines and sines, which differ from
    the CPU's in their last bit at times: there a float32 value may differ by one unit in the
    last place, and few do (H100: sawyer 37 of 349,056, the other families none); the voxels
    are the CPU's (tests/test_golden.py on CUDA)."""
    gen = Generator(BuildSpec(robot=name, samples=24), device)
    c0, c1 = sample_pairs(gen.robot, 3, 0, 24)
    q = gen.robot.interpolate(torch.as_tensor(c0), torch.as_tensor(c1), gen.steps)
    got = gen.link_poses(q).cpu().numpy()
    want = link_poses(copy.copy(gen.robot).to("cpu"), q.cpu()).float().numpy()  # .to is in place: a copy
    assert got.shape == want.shape == (24, gen.steps, len(gen.robot.link_names), 4, 4)
    if device == "cpu":
        np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))
        return
    ulps = np.abs(got.view(np.int32).astype(np.int64) - want.view(np.int32).astype(np.int64))
    assert ulps.max() <= 1 and (ulps > 0).mean() <= 1e-3, (ulps.max(), (ulps > 0).sum())


def test_chain_kernel_follows_mimic_and_prismatic_joints_bit_for_bit(tmp_path):
    """A user URDF whose second joint mimics a prismatic first one (``theta = q @ mimic +
    offset`` feeds both): the kernel's float32 poses are pytorch-kinematics' every bit."""
    from test_robots import _mini

    from kernels import Chain, chain_poses
    from robots import UserRobot, chain_arrays, joint_values, load_robot

    path = _mini(tmp_path, kind="prismatic", mimic='<mimic joint="j1" multiplier="-2" offset="0.1"/>')
    robot = load_robot(UserRobot(str(path), "base", "b", (8, 8, 8), 0.05)).to("cpu", torch.float64)
    q = torch.linspace(-1, 1, 301, dtype=torch.float64).reshape(1, 301, 1)
    theta = joint_values(robot, q)
    got = chain_poses(Chain(**dataclasses.asdict(chain_arrays(robot))), theta.numpy(), theta.cos().numpy(),
                      theta.sin().numpy()).numpy()
    want = link_poses(robot, q).float().numpy()[0]
    assert sorted(set(chain_arrays(robot).kind.tolist())) == [0, 1, 2]
    np.testing.assert_array_equal(got.view(np.uint32), want.view(np.uint32))


def test_chain_kernel_refuses_bad_chains_and_values():
    from kernels import Chain, chain_poses

    eye = np.eye(4)[None].repeat(2, 0)
    with pytest.raises(ValueError, match="after its parent"):
        Chain(eye, [[0, 0, 1]], joint=[0, 0], kind=[1, 1], parent=[1, -1], order=[0, 1], links=[1])
    with pytest.raises(ValueError, match="joint kinds"):
        Chain(eye, [[0, 0, 1]], joint=[0, 0], kind=[1, 3], parent=[-1, 0], order=[0, 1], links=[1])
    with pytest.raises(ValueError, match="moving frames' joints"):
        Chain(eye, [[0, 0, 1]], joint=[0, 1], kind=[1, 1], parent=[-1, 0], order=[0, 1], links=[1])
    chain = Chain(eye, [[0, 0, 1]], joint=[0, 0], kind=[1, 1], parent=[-1, 0], order=[0, 1], links=[1])
    fixed = Chain(eye * 2, np.zeros((0, 3)), joint=[0, 0], kind=[0, 0], parent=[-1, 0], order=[0, 1], links=[1])
    assert (chain_poses(fixed, *(np.zeros((2, 0)),) * 3).numpy() == np.diag([4, 4, 4, 4])).all()  # no joint read
    with pytest.raises(ValueError, match="float64 of shape"):
        chain_poses(chain, np.zeros((3, 1), np.float32), np.ones((3, 1)), np.zeros((3, 1)))
    theta = np.array([[0.5], [-1.0]])
    P = chain_poses(chain, theta, np.cos(theta), np.sin(theta)).numpy()  # two turns of 0.5 and -1 about z
    np.testing.assert_allclose(P[:, 0, :2, :2], [[[np.cos(1), -np.sin(1)], [np.sin(1), np.cos(1)]],
                                                 [[np.cos(2), np.sin(2)], [-np.sin(2), np.cos(2)]]], atol=1e-6)

def _store_files(root) -> dict:
    """Every file of a store but its completion records (they hold timings) and the lock."""
    return {p.relative_to(root): p.read_bytes() for p in Path(root).rglob("*")
            if p.is_file() and "records" not in p.parts and p.name != ".lock"}


@pytest.fixture(scope="module")
def reference(tmp_path_factory):
    out = str(tmp_path_factory.mktemp("ref") / "ref.zarr")
    return build(_spec(), out, device="cpu", progress=False)


def test_round_trip_matches_direct_computation(reference):
    ds = open_dataset(reference.path)
    assert ds.is_complete and ds.occupancy.metadata.dimension_names == ("sample", "byte")
    gen = Generator(_spec(), "cpu")
    c0, c1 = sample_pairs(gen.robot, 0, 0, 12)
    np.testing.assert_array_equal(ds.c0[:], c0)
    np.testing.assert_array_equal(ds.c1[:], c1)
    # independent of the factory pipeline: FK + kernel by hand, one sample at a time
    meshes = LinkMeshes([(m.vertices, m.faces) for m in gen.robot.meshes])
    for i in (0, 5, 11):
        q = gen.robot.interpolate(torch.from_numpy(c0[i:i + 1]), torch.from_numpy(c1[i:i + 1]), 9)
        occ = swept_occupancy(meshes, link_poses(gen.robot, q).numpy(), gen.grid).numpy()
        np.testing.assert_array_equal(ds.occupancy_grids(i)[0], occ[0].astype(bool))
    attrs = ds.attrs
    assert attrs["robot"]["dof"] == 6 and attrs["robot"]["source"]["package"] == "example-robot-data"
    assert attrs["split"] == {"train": [0, 11], "eval": [11, 12]}
    assert 0 < ds.space_usage() < 100


@pytest.mark.parametrize("robot", ["ur3", "cl"])
def test_compute_runs_ahead_equals_compute(robot, device):
    """``compute_runs`` with the next batch's poses computed ahead (a thread; on CUDA a stream
    of its own) yields, run by run, what ``compute`` of each run gives: runs of several
    batches, of one, and shorter than one, the device's batches full across them (one holds
    the end of a run and two whole ones); every batch reported to ``progress``; a
    ``progress`` that raises stops it (and the thread) at once."""
    spec = BuildSpec(robot=robot, samples=80, steps=7)
    gen = Generator(spec, device, batch=4)
    gen.ahead = True
    runs = [(0, 10), (10, 4), (14, 3), (30, 9), (50, 1), (60, 1), (70, 2)]
    seen = []
    t0 = time.perf_counter()
    got = list(gen.compute_runs(runs, seen.append))
    took = time.perf_counter() - t0
    assert seen == [4, 4, 4, 4, 4, 4, 4, 2]
    # its steps' seconds (factory -v build): each one taken, together within the call's
    assert list(gen.stages) == list(STAGES) and min(gen.stages.values()) > 0 and sum(gen.stages.values()) <= took
    plain = Generator(spec, device, batch=7)
    plain.ahead = False
    for (start, count), (c0, c1, packed) in zip(runs, got, strict=True):
        e0, e1, expected = plain.compute(start, count)
        np.testing.assert_array_equal(c0, e0)
        np.testing.assert_array_equal(c1, e1)
        np.testing.assert_array_equal(packed, expected)
    assert any(p.any() for _, _, p in got)

    class Stop(Exception):
        pass

    def stop_after_two(n):
        seen.append(n)
        if len(seen) == 2:
            raise Stop

    seen.clear()
    with pytest.raises(Stop):
        list(gen.compute_runs(runs, stop_after_two))
    assert seen == [4, 4]


@pytest.mark.parametrize("damage", ["none", "unrecorded", "checksum", "undecodable"])
def test_verified_rows_reads_whole_and_names_a_bad_shard(reference, tmp_path, damage):
    """``verified_rows`` of any row range equals the rows read shard by shard; a shard in the
    range that is unrecorded, whose bytes decode to other values, or that does not decode is
    refused with one line naming it (shard 1 of 3), and a range that avoids it still reads."""
    import shutil

    path = shutil.copytree(reference.path, tmp_path / "s.zarr")
    ds = open_dataset(str(path))
    want = [np.concatenate([arr[k * 4:(k + 1) * 4] for k in range(3)]) for arr in (ds.c0, ds.c1, ds.occupancy)]
    if damage == "unrecorded":
        (path / "records" / "000001.json").unlink()
    elif damage == "checksum":  # a valid shard of other values: shard 0's c0 bytes in place of shard 1's
        shutil.copy(path / "c0" / "c" / "0" / "0", path / "c0" / "c" / "1" / "0")
    elif damage == "undecodable":
        f = path / "occupancy" / "c" / "1" / "0"
        f.write_bytes(f.read_bytes()[:40])
    ds = open_dataset(str(path))
    for a, b in ((0, 12), (3, 9), (5, 6)):
        if damage == "none":
            for got, full in zip(ds.verified_rows(a, b), want):
                np.testing.assert_array_equal(got, full[a:b])
        else:
            what = "not built" if damage == "unrecorded" else "corrupted"
            with pytest.raises(StoreError, match=f"shard 1 is {what}"):
                ds.verified_rows(a, b)
    for got, full in zip(ds.verified_rows(8, 12), want):
        np.testing.assert_array_equal(got, full[8:12])


def test_rows_decoded_here_equal_zarr_reads(tmp_path):
    """``Dataset.rows`` decodes the shard files itself (c0, c1, occupancy; not the unions): the
    same values as Zarr reads of the same rows, from any row (on a shard's or an inner chunk's start
    or inside one), over an edge shard whose last inner chunk runs past the array's end, and with a
    shard's file gone (the fill value, as Zarr reads it)."""
    from factory.store import _row_layout

    ds = build(_spec(samples=23, shard_size=6, chunk_size=3), str(tmp_path / "e.zarr"), device="cpu",
               progress=False)
    assert [_row_layout(ds.group[n]) for n in ("c0", "c1", "occupancy", "shard_union")] == [(6, 3)] * 3 + [None]

    def same():
        for name in ("c0", "c1", "occupancy"):
            for lo, hi in ((0, 23), (6, 13), (18, 23), (12, 13), (0, 6), (4, 11), (7, 8), (20, 23), (1, 2)):
                got, want = ds.rows(name, lo, hi), ds.group[name][lo:hi]
                assert got.dtype == want.dtype
                np.testing.assert_array_equal(got, want)

    same()
    assert ds.rows("occupancy", 18, 23).any()
    (Path(ds.path) / "occupancy" / "c" / "2" / "0").unlink()
    same()
    assert not ds.rows("occupancy", 12, 18).any()


def test_shard_files_written_here_equal_zarr_writes(tmp_path):
    """``write_shard`` encodes the shard files itself (c0, c1, occupancy and the unions): byte for
    byte the files Zarr writes for the same rows: an inner chunk of the fill value left out (one
    of -0.0 is not it, bit for bit), a shard of nothing but it and a union of zeros written as no
    file (one there removed), the array's last shard shorter and its last inner chunk padded;
    then Zarr reads them back."""
    from factory.store import create_store

    spec = _spec(samples=23, shard_size=6, chunk_size=3)
    rng = np.random.default_rng(0)
    c0 = rng.uniform(-1, 1, (23, 3)).astype(np.float32)
    c0[3:6] = -0.0
    occ = rng.integers(0, 256, (23, 5), dtype=np.uint8)
    occ[3:6] = 0   # an inner chunk of zeros
    occ[6:12] = 0  # a whole shard of them
    unions = [np.bitwise_or.reduce(occ[a:a + 6], axis=0) for a in range(0, 23, 6)]
    stores = [create_store(str(tmp_path / f"{w}.zarr"), spec, {}, packed_size=5, dof=3) for w in ("zarr", "here")]
    for ds in stores:  # files there before, as a rewritten shard finds them
        ds.array("occupancy")[6:12] = 1
        ds.array("shard_union")[1] = 1
    zarr_ds, here = stores
    for lo in range(0, 23, 6):
        hi = min(lo + 6, 23)
        for name, rows in (("c0", c0), ("c1", -c0), ("occupancy", occ)):
            zarr_ds.array(name)[lo:hi] = rows[lo:hi]
            here._put_rows(name, lo, rows[lo:hi])
        zarr_ds.array("shard_union")[lo // 6] = unions[lo // 6]
        here._put_union(lo // 6, unions[lo // 6])
    files = _store_files(here.path)
    assert files == _store_files(zarr_ds.path)
    assert Path("occupancy/c/1/0") not in files and Path("shard_union/c/1/0") not in files
    assert Path("occupancy/c/0/0") in files and Path("occupancy/c/3/0") in files
    import zarr

    again = zarr.open_group(here.path, mode="r")
    np.testing.assert_array_equal(again["occupancy"][:], occ)
    np.testing.assert_array_equal(again["c1"][:], -c0)
    np.testing.assert_array_equal(again["shard_union"][:], np.array(unions))
    with pytest.raises(ValueError, match="whole shards"):
        here._put_rows("occupancy", 3, occ[3:9])


def test_deterministic_across_shard_sizes_and_workers(reference, tmp_path):
    other = build(_spec(shard_size=6, chunk_size=3), str(tmp_path / "b.zarr"), device="cpu",
                  workers=2, progress=False)

    for name in ("c0", "c1", "occupancy"):
        np.testing.assert_array_equal(other.group[name][:], reference.group[name][:])


def test_shard_groups_are_consecutive_runs_within_a_batch():
    from factory.build import _shard_groups

    spec = _spec(shard_size=4)  # 12 samples: shards 0, 1, 2 of 4
    assert _shard_groups(spec, [0, 1, 2], batch=8) == [[0, 1], [2]]
    assert _shard_groups(spec, [0, 2], batch=100) == [[0], [2]]  # never across a gap
    assert _shard_groups(spec, [0, 1, 2], batch=1) == [[0], [1], [2]]  # at least one shard


def test_same_command_twice_same_bytes(reference, tmp_path):
    again = build(_spec(), str(tmp_path / "again.zarr"), device="cpu", progress=False)

    assert _store_files(again.path) == _store_files(reference.path)


def test_writer_processes_write_the_same_bytes(reference, tmp_path):
    """Shards written by writer processes (a GPU build's default; the rows reach them through
    shared memory) are the same files, and the same completion checksums, as those written by
    the builder's threads; no shared memory is left behind."""
    from factory.build import default_writers

    assert default_writers("cpu") == 0 and default_writers("cuda:0") == max(0, min(8, (os.cpu_count() or 1) - 2))
    shm = Path("/dev/shm")
    before = set(os.listdir(shm)) if shm.is_dir() else set()
    other = build(_spec(), str(tmp_path / "w.zarr"), device="cpu", writers=2, progress=False)

    assert _store_files(other.path) == _store_files(reference.path)
    if shm.is_dir():
        assert not {n for n in set(os.listdir(shm)) - before if n.startswith("psm_")}
    sums = [{k: r["sha256"] for k, r in ds.records().items()} for ds in (other, reference)]
    assert sums[0] == sums[1] and len(sums[0]) == 3
    with pytest.raises(ValueError, match="--writers >= 0"):
        build(_spec(), str(tmp_path / "x.zarr"), device="cpu", writers=-1, progress=False)


def test_script_from_stdin_writes_with_threads(reference, tmp_path):
    """A build run by a script read from standard input (``python - <<EOF``), whose ``__main__``
    a spawned process cannot run again: writer processes asked for, it writes with threads
    (one warning, the same bytes); CPU worker processes asked for, it refuses in one line,
    creating nothing."""
    script = (f"import sys\nfrom factory import BuildSpec\nfrom factory.build import build\n"
              f"spec = BuildSpec(robot={ROBOT!r}, samples=12, shard_size=4, chunk_size=2, steps=9)\n"
              f"build(spec, sys.argv[1], device='cpu', workers=int(sys.argv[2]), writers=2, progress=False)\n")
    run = lambda out, workers: subprocess.run([sys.executable, "-", str(out), str(workers)], input=script,  # noqa: E731
                                              capture_output=True, text=True, timeout=600, cwd=tmp_path)
    r = run(tmp_path / "s.zarr", 1)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "writing with threads" in r.stderr and "Traceback" not in r.stderr
    assert _store_files(str(tmp_path / "s.zarr")) == _store_files(reference.path)
    r = run(tmp_path / "w.zarr", 2)
    assert r.returncode != 0 and "workers=2 starts processes that run this script again" in r.stderr
    assert not (tmp_path / "w.zarr").exists()


def test_script_from_stdin_spawns_nothing(tmp_path):
    """Other work that spawns processes, run by a script read from standard input: a study's
    jobs and the error distances' processes become this process's work (one warning each), and
    the bench refuses CPU processes in one line before it measures anything; the same lines
    run from ``python -c`` keep their processes."""
    script = ("import logging\nlogging.basicConfig(level=logging.INFO)\nfrom factory.build import spawnable\n"
              "print('asked', spawnable(3, 'the error distances'), spawnable(1, 'one job'))\n"
              "from factory.bench import bench\n"
              f"try:\n    bench([{ROBOT!r}], ['cpu'], 2, naive=0, workers=2)\n"
              "except ValueError as e:\n    print('refused:', e)\n")
    r = subprocess.run([sys.executable, "-"], input=script, capture_output=True, text=True, timeout=600, cwd=tmp_path)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "asked 1 1" in r.stdout and r.stderr.count("the error distances in this process, not 3 processes") == 1
    (refusal,) = [ln for ln in r.stdout.splitlines() if ln.startswith("refused:")]
    assert "workers=2 starts processes that run this script again" in refusal and "samples/s" not in r.stdout + r.stderr
    r = subprocess.run([sys.executable, "-c", script.split("from factory.bench")[0]], capture_output=True, text=True,
                       timeout=600, cwd=tmp_path)
    assert r.returncode == 0 and "asked 3 1" in r.stdout and "in this process" not in r.stderr, r.stderr[-2000:]


def test_verbose_build_says_where_its_time_went(tmp_path):
    """``factory -v build`` logs the build's phases and its waits: each phase once, in order,
    together no longer than the command took, and each wait within the phase that holds it."""
    import re

    t0 = time.perf_counter()
    r = _cli("-v", "build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4", "--chunk-size", "2",
             "--steps", "9", "--device", "cpu", "--writers", "2", "--out", str(tmp_path / "v.zarr"), "--no-progress")
    wall = time.perf_counter() - t0
    assert r.returncode == 0, r.stderr[-2000:]
    line = next(ln for ln in r.stderr.splitlines() if ln.startswith("build of 3 shards: "))
    spans = re.findall(r"(?:: |, )([a-z' (),]+?) ([\d.]+) s", line.split(";")[0])
    assert [p for p, _ in spans] == ["the store and its robot", "writers started and generator set up",
                                     "computing and handing off", "the last writes", "the writers' shutdown"]
    assert sum(float(s) for _, s in spans) <= wall
    waits = dict((w, float(s)) for s, w in re.findall(r"waited ([\d.]+) s for ([a-z ]+)", line))
    assert "computed rows" in waits and sum(waits.values()) <= float(spans[2][1])
    busy = float(re.search(r"; the compute thread busy ([\d.]+) s", line).group(1))
    assert 0 < busy <= float(spans[2][1])


def test_kill_and_resume_equals_uninterrupted(reference, tmp_path):
    out = str(tmp_path / "killed.zarr")
    args = ["build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4",
            "--chunk-size", "2", "--steps", "9", "--device", "cpu", "--out", out, "--no-progress"]
    proc = subprocess.Popen([sys.executable, "-m", "factory", *args], stderr=subprocess.PIPE,
                            stdout=subprocess.PIPE, env={**os.environ, "FACTORY_SLOW_SHARDS": "1.5"})
    records = Path(out) / "records"
    deadline = time.time() + 120
    while time.time() < deadline and not (records.exists() and any(records.glob("*.json"))):
        time.sleep(0.05)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    done = sorted(records.glob("*.json"))
    assert 1 <= len(done) < 3
    first = {p.name: p.read_bytes() for p in done}
    r = _cli(*args)
    assert r.returncode == 0, r.stderr
    ds = open_dataset(out)
    assert ds.is_complete
    for name, data in first.items():  # completed shards are never rewritten
        assert (records / name).read_bytes() == data
    for name in ("c0", "c1", "occupancy"):
        np.testing.assert_array_equal(ds.group[name][:], reference.group[name][:])


def test_verify_catches_flipped_byte_and_resume_rewrites(reference, tmp_path):
    import shutil

    out = tmp_path / "flip.zarr"
    shutil.copytree(reference.path, out)
    assert verify(str(out), recompute=3, device="cpu", quiet=True) == []
    shard = next((out / "occupancy").rglob("c/1/*"))
    data = bytearray(shard.read_bytes())
    data[len(data) // 2] ^= 0xFF
    shard.write_bytes(bytes(data))
    problems = verify(str(out), quiet=True)
    assert len(problems) == 1 and problems[0].startswith("shard 1 ")
    r = _cli("verify", str(out))
    assert r.returncode == 1 and "shard 1" in r.stdout
    ds = build(_spec(), str(out), device="cpu", progress=False)
    assert verify(str(out), quiet=True) == []
    np.testing.assert_array_equal(ds.occupancy[:], reference.occupancy[:])


def test_second_concurrent_build_is_refused(reference, tmp_path):
    import fcntl

    from factory.build import lock_path

    lock = open(lock_path(reference.path), "w")
    fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    try:
        r = _cli("build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4",
                 "--chunk-size", "2", "--steps", "9", "--device", "cpu", "--out", reference.path)
        assert r.returncode == 1 and "another build" in r.stderr
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


@pytest.mark.parametrize("args, match", [
    (["build", "--robot", "r2d2", "--samples", "4"], "unknown robot 'r2d2'; presets: kuka10"),
    (["build", "--robot", "ur3", "--samples", "0"], "--samples >= 1"),
    (["build", "--robot", "ur3", "--samples", "4", "--shard-size", "-3"], "--shard-size"),
    (["build", "--robot", "ur3", "--samples", "4", "--out", "/proc/nope/x.zarr"], "cannot create"),
    (["info", "/tmp"], "not a dataset store"),
    (["build", "--urdf", "x.urdf", "--samples", "4"], "--urdf needs --base"),
])
def test_cli_errors_are_one_line(args, match):
    r = _cli(*args)
    assert r.returncode != 0
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("Warp", " "))]
    assert len(lines) == 1 and match in lines[0], r.stderr


def test_other_spec_refused_without_overwrite(reference, tmp_path):
    r = _cli("build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4", "--chunk-size",
             "2", "--steps", "11", "--device", "cpu", "--out", reference.path)
    assert r.returncode == 1 and "another spec" in r.stderr and "steps" in r.stderr
    assert open_dataset(reference.path).is_complete  # nothing lost


def test_store_of_an_older_generator_is_neither_resumed_nor_recomputed(reference, tmp_path):
    """A store written before the float64-FK change (no ``generator`` in its spec) is revision 1:
    resuming it would mix revisions in one store, recomputing it would report false corruption."""
    import shutil

    import zarr

    old = str(tmp_path / "old.zarr")
    shutil.copytree(reference.path, old)
    g = zarr.open_group(old, mode="r+")
    spec = dict(g.attrs["spec"])
    assert spec.pop("generator") == GENERATOR
    g.attrs["spec"] = spec
    assert open_dataset(old).spec.generator == 1
    r = _cli("build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4", "--chunk-size", "2",
             "--steps", "9", "--device", "cpu", "--out", old)
    assert r.returncode == 1 and "another spec" in r.stderr and f"generator: 1 vs {GENERATOR}" in r.stderr
    with pytest.raises(ValueError, match="generator revision 1"):
        verify(old, recompute=1, device="cpu", quiet=True)
    assert verify(reference.path, recompute=1, device="cpu", quiet=True) == []


def test_certified_contains_finer_sweep():
    n = 6
    coarse = Generator(BuildSpec(robot="planar", samples=n, steps=6, certified=True), "cpu")
    fine = Generator(BuildSpec(robot="planar", samples=n, steps=81), "cpu")
    plain = Generator(BuildSpec(robot="planar", samples=n, steps=6), "cpu")
    _, _, c = coarse.compute(0, n)
    _, _, f = fine.compute(0, n)
    _, _, p = plain.compute(0, n)
    c, f, p = (np.unpackbits(x, axis=1).astype(bool) for x in (c, f, p))
    assert not (f & ~c).any()
    assert (f & ~p).any()  # the plain coarse sweep does miss voxels: the test can fail


def test_records_are_json_with_timing(reference):
    rec = json.loads((Path(reference.path) / "records" / "000000.json").read_text())
    assert rec["start"] == 0 and rec["stop"] == 4 and rec["per_sample_seconds"] > 0


def test_build_on_cuda_equals_cpu(reference, tmp_path):
    from conftest import _devices

    if "cuda:0" not in _devices() or not torch.cuda.is_available():
        pytest.skip("no CUDA device")
    ds = build(_spec(), str(tmp_path / "gpu.zarr"), device="cuda", progress=False)
    a, b = open_dataset(reference.path), open_dataset(ds.path)
    np.testing.assert_array_equal(a.c0[:], b.c0[:])
    np.testing.assert_array_equal(a.occupancy[:], b.occupancy[:])


def test_space_usage_estimate_equals_store_union(reference):
    """With every step, the kernel's one-long-sweep union equals the store's union of samples."""
    from factory.bench import space_usage

    r = space_usage(ROBOT, "cpu", samples=12, steps_per_sample=9)
    assert r["steps_per_sample"] == 9
    assert abs(r["usage_pct"] - open_dataset(reference.path).space_usage()) < 1e-9
    fewer = space_usage(ROBOT, "cpu", samples=12, steps_per_sample=3)
    assert 0 < fewer["usage_pct"] <= r["usage_pct"]


@pytest.mark.parametrize("rows_a_read", [1, 2, 1000])
def test_space_usage_reads_unions_in_blocks(reference, tmp_path, monkeypatch, rows_a_read):
    """Space usage is the grid fraction on in the OR of the recorded shards' samples, whatever
    the number of stored union rows read at once (blocks of one row, of two, all), and only of
    recorded shards (one unrecorded in the middle: a build stopped there)."""
    import shutil

    import factory.store as store
    from kernels import unpack_bits

    monkeypatch.setattr(store, "UNION_READ_BYTES", rows_a_read * reference.occupancy.shape[1])
    monkeypatch.setattr(store, "_SPACE_USAGE", {})  # read the unions again, in these blocks
    ds = open_dataset(reference.path)
    truth = lambda rows: 100 * unpack_bits(np.bitwise_or.reduce(rows, 0)[None], ds.grid_shape).mean()  # noqa: E731
    assert ds.space_usage() == pytest.approx(truth(ds.occupancy[:]), abs=1e-12)
    part = shutil.copytree(reference.path, tmp_path / "part.zarr")
    (part / "records" / "000001.json").unlink()
    occ = ds.occupancy[:]
    assert open_dataset(str(part)).space_usage() == pytest.approx(truth(np.concatenate([occ[:4], occ[8:]])), abs=1e-12)


def test_space_usage_of_a_store_rebuilt_in_place_is_its_own(tmp_path):
    """Space usage answers once a process for one store and its records' checksums: a store
    built again at the same path with other samples (another seed) has its own, the OR of its
    samples, not the first one's."""
    import shutil

    from kernels import unpack_bits

    path = str(tmp_path / "s.zarr")
    got = []
    for seed in (0, 7):
        shutil.rmtree(path, ignore_errors=True)
        ds = build(_spec(seed=seed), path, device="cpu", progress=False)
        truth = 100 * unpack_bits(np.bitwise_or.reduce(ds.occupancy[:], 0)[None], ds.grid_shape).mean()
        assert ds.space_usage() == pytest.approx(truth, abs=1e-12) == open_dataset(path).space_usage()
        got.append(truth)
    assert got[0] != got[1]


def test_space_usage_by_center_semantics_equals_a_center_store(tmp_path):
    """--semantics center: the union of a store built with center semantics, below overlap's;
    as figure rows and a table (factory bench --space-usage --json)."""
    from conftest import table_rows

    from factory.bench import space_usage_rows, space_usage_table

    center = build(_spec(semantics="center"), str(tmp_path / "c.zarr"), device="cpu", progress=False)
    rows = space_usage_rows([ROBOT], "cpu", samples=12, semantics="center", steps_per_sample=9)
    want = open_dataset(center.path).space_usage()
    assert abs(rows[0]["value"] - round(want, 1)) < 1e-9 and rows[0]["unit"] == "%"
    assert rows[0]["value"] < space_usage_rows([ROBOT], "cpu", samples=12, steps_per_sample=9)[0]["value"]
    assert table_rows(space_usage_table(rows))[1][:3] == [ROBOT, "center", f"{want:.1f}"]


def test_swept_mesh_separates_on_and_off_voxels():
    """Marching cubes at 0.5 puts every on-voxel centre inside and every off centre outside."""
    from factory.show import swept_mesh

    i, j, k = np.mgrid[:12, :10, :9]
    occ = (i - 5.5) ** 2 / 16 + (j - 4.2) ** 2 / 9 + (k - 4) ** 2 / 12 < 1.0
    origin, w = np.array([-0.3, 0.2, -1.0]), 0.05
    mesh = swept_mesh(occ, origin, w)
    assert mesh.is_watertight and mesh.volume > 0
    centres = origin + (np.argwhere(np.ones_like(occ)) + 0.5) * w
    inside = mesh.contains(centres)
    np.testing.assert_array_equal(inside, occ.reshape(-1))
    on = np.argwhere(occ)
    np.testing.assert_allclose(mesh.bounds[0], origin + on.min(0) * w, atol=1e-9)
    np.testing.assert_allclose(mesh.bounds[1], origin + (on.max(0) + 1) * w, atol=1e-9)
    assert len(swept_mesh(np.zeros((3, 3, 3), bool), origin, w).faces) == 0


def test_export_and_show_write_files(reference, tmp_path):
    import trimesh

    from factory.show import export, swept_mesh

    ds = open_dataset(reference.path)
    occ = ds.occupancy_grids(4)[0]
    g = ds.attrs["robot"]["grid"]
    want = swept_mesh(occ, g["origin"], g["voxel"])
    got = trimesh.load(export(reference.path, 4, str(tmp_path / "sv.stl")))
    assert len(got.faces) == len(want.faces) > 0
    np.testing.assert_allclose(got.bounds, want.bounds, atol=1e-5)
    z = np.load(export(reference.path, 4, str(tmp_path / "sv.npz")))
    np.testing.assert_array_equal(z["occupancy"], occ)
    assert len(z["faces"]) == len(want.faces)
    r = _cli("show", reference.path, "--index", "-1", "--out", str(tmp_path / "sv.png"))
    assert r.returncode == 0, r.stderr
    import matplotlib.image

    img = matplotlib.image.imread(tmp_path / "sv.png")
    assert img.shape[0] > 400 and img.shape[1] > 800 and img[..., :3].std() > 0.01


@pytest.mark.parametrize("args, match", [
    (["export", "{ref}", "--index", "99", "--out", "x.stl"], "holds samples 0..11"),
    (["export", "{ref}", "--out", "x.ply"], "expected a file ending in"),
    (["show", "{ref}", "--out", "x.jpg"], "expected a .png"),
])
def test_show_export_errors_are_one_line(reference, tmp_path, args, match):
    r = _cli(*[a.format(ref=reference.path) for a in args], cwd=tmp_path)
    assert r.returncode == 1 and r.stderr.count("\n") == 1 and match in r.stderr, r.stderr


def test_torchrun_build_equals_single_process(reference, tmp_path):
    """Two gloo ranks, each owning whole shards, write the same store as one process."""
    out = tmp_path / "ddp.zarr"
    r = subprocess.run([sys.executable, "-m", "torch.distributed.run", "--nproc-per-node", "2",
                        "-m", "factory", "build", "--robot", ROBOT, "--samples", "12",
                        "--shard-size", "4", "--steps", "9", "--device", "cpu", "--out", str(out),
                        "--no-progress"], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-3000:]
    # the CLI's chunk size defaults to 100, capped at the shard size; the reference used 2
    a, b = open_dataset(reference.path), open_dataset(str(out))
    assert b.is_complete
    np.testing.assert_array_equal(a.c0[:], b.c0[:])
    np.testing.assert_array_equal(a.occupancy[:], b.occupancy[:])
    ra, rb = a.records(), b.records()
    assert [ra[k]["sha256"] for k in range(3)] == [rb[k]["sha256"] for k in range(3)]
    assert {rb[k]["rank"] for k in range(3)} == {0, 1}, "both ranks wrote shards"


def test_fsspec_url_store_equals_local(reference):
    """An fsspec URL (here memory://) works like a local path."""
    url = "memory://stores/ref.zarr"
    build(_spec(), url, device="cpu", progress=False)
    a, b = open_dataset(reference.path), open_dataset(url)
    assert b.is_complete and b.records().keys() == a.records().keys()
    np.testing.assert_array_equal(a.occupancy[:], b.occupancy[:])
    assert verify(url) == []


def test_full_disk_leaves_no_shard_marked_complete(reference, tmp_path):
    """Files may not grow past 300 bytes (RLIMIT_FSIZE, as on a full disk): every shard write
    fails, so no completion record is written; a rerun with room completes and matches."""
    import resource

    from factory.build import _open_or_create

    out = tmp_path / "full.zarr"
    _open_or_create(_spec(), str(out), False)  # metadata written while there is room

    def limit():
        resource.setrlimit(resource.RLIMIT_FSIZE, (300, 300))

    r = subprocess.run([sys.executable, "-m", "factory", "build", "--robot", ROBOT, "--samples", "12",
                        "--shard-size", "4", "--chunk-size", "2", "--steps", "9", "--device", "cpu",
                        "--out", str(out), "--no-progress"], capture_output=True, text=True,
                       preexec_fn=limit, timeout=300)
    lines = [ln for ln in r.stderr.splitlines() if ln.strip() and not ln.startswith(("Warp", " "))]
    assert r.returncode == 1 and len(lines) == 1 and "writing shard" in lines[0], r.stderr
    assert not (out / "records").exists() or not list((out / "records").glob("*.json"))
    assert open_dataset(str(out)).complete_shards() == []
    r = _cli("build", "--robot", ROBOT, "--samples", "12", "--shard-size", "4", "--chunk-size", "2",
             "--steps", "9", "--device", "cpu", "--out", str(out), "--no-progress")
    assert r.returncode == 0, r.stderr
    np.testing.assert_array_equal(open_dataset(str(out)).occupancy[:],
                                  open_dataset(reference.path).occupancy[:])


def test_default_chunk_divides_the_shard():
    from factory.spec import default_chunk_size

    assert [default_chunk_size(n) for n in (1000, 250, 7, 101, 96)] == [100, 50, 7, 1, 96]


def test_bench_offers_every_kernel_layout(capsys):
    from factory.cli import _build_parser
    from kernels import LAYOUTS

    for layout in ("auto", *LAYOUTS):
        assert _build_parser().parse_args(["bench", "--layout", layout]).layout == layout
    with pytest.raises(SystemExit):
        _build_parser().parse_args(["bench", "--layout", "nope"])


def test_bench_times_compute_alone_over_at_most_its_cap(monkeypatch):
    """A large --end-to-end run times its compute-alone figure over COMPUTE_ALONE_SAMPLES (here 2 of
    4), the build itself over all of them."""
    import factory.bench as fb

    monkeypatch.setattr(fb, "COMPUTE_ALONE_SAMPLES", 2)
    rows = fb.bench(["kuka10"], ["cpu"], 2, naive=0, end_to_end=4)
    compute = next(r for r in rows if r["figure"].startswith("compute alone"))
    e2e = next(r for r in rows if r["figure"].startswith("end to end"))
    assert (compute["samples"], e2e["samples"]) == (2, 4) and compute["value"] > 0


def test_bench_json_hash_is_the_stores_and_renders_into_the_figures_page(tmp_path):
    """``factory bench --json`` records the sha256 of the packed samples it timed: the same
    bytes as samples 0..k of a store ``factory build`` writes (another code path), and with
    them the card, the commit and the command; the stages' rates (poses, compute without writes, one shard writer),
    the end-to-end, memory and cold-start rows beside it; the figures page renders every row."""
    import hashlib

    from factory.figures import render_docs

    fig = tmp_path / "docs" / "figures" / "bench.json"
    r = subprocess.run([sys.executable, "-m", "factory", "bench", "--robot", "kuka10", "--device", "cpu",
                        "--samples", "3", "--naive", "0", "--end-to-end", "4", "--cold-start", "2",
                        "--json", str(fig)],
                       capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    rec = json.loads(fig.read_text())
    assert rec["command"].startswith("factory bench --robot kuka10") and rec["commit"]
    kernel, poses, compute, writes, e2e, mem, cold, warm = rec["rows"]
    ds = build(BuildSpec(robot="kuka10", samples=4, shard_size=4), str(tmp_path / "k.zarr"),
               device="cpu", progress=False)
    assert kernel["sha256"] == hashlib.sha256(ds.occupancy[:3].tobytes()).hexdigest()[:12]
    assert kernel["card"].startswith("CPU") and kernel["value"] > 0 and kernel["samples"] == 3
    # the pipeline's stages beside it: the poses the kernels take, and one shard writer
    assert poses["figure"] == "poses alone (sampling and FK), kuka10, 3 samples on cpu" and poses["value"] > 0
    assert compute["figure"] == "compute alone (factory build without its writes), kuka10, 4 samples on cpu"
    assert compute["value"] > 0
    assert writes["figure"].startswith("shard writes of one writer, kuka10") and writes["value"] > 0
    assert writes["writers"] == 0 and writes["unit"] == poses["unit"] == "samples/s"  # the CPU's builds: threads
    assert e2e["samples"] == 4 and 0 < e2e["of_kernel"] == pytest.approx(e2e["value"] / kernel["value"])
    assert 50 < e2e["peak_host_mb"] == mem["value"] < 24_000 and mem["unit"] == "MB"  # Warp and torch loaded
    # a new factory build process over an empty kernel cache, then over the one it filled
    assert [cold["figure"], warm["figure"]] == [f"factory build wall time over {c} kernel cache, kuka10, 2 samples "
                                                f"on cpu" for c in ("an empty", "a warm")]
    assert cold["unit"] == warm["unit"] == "s" and cold["value"] > 0 and warm["value"] > 0
    page = render_docs(tmp_path / "docs").read_text()
    figures = [r[0] for r in table_rows(page)]
    for row in rec["rows"]:
        assert row["figure"] in figures
    assert f"`{rec['command']}`" in page and f"`{rec['commit'][:7]}`" in page


def _bar_updates(stderr: str) -> list[tuple[int, int]]:
    """(samples done, elapsed seconds) of every refresh of the build's progress bar."""
    import re

    return [(int(n), 60 * int(m) + int(s)) for n, m, s in
            re.findall(r"\| *(\d+)/\d+ \[(\d+):(\d+)<", stderr.replace("\r", "\n"))]


@pytest.mark.parametrize("workers", ["1", "2"])
def test_cpu_bar_moves_within_seconds_and_ctrl_c_stops_soon(tmp_path, workers):
    """On the CPU the bar moves at least every 5 s (batches sized to ~2 s) though a shard takes
    far longer, with one process or several; a Ctrl-C stops the build within seconds, with
    one line saying how to resume, and the resume completes the store."""
    out = str(tmp_path / "k80.zarr")
    args = [sys.executable, "-m", "factory", "build", "--robot", "kuka80", "--samples", "64",
            "--shard-size", "32", "--device", "cpu", "--workers", workers, "--out", out]
    r = subprocess.run(args, capture_output=True, text=True, timeout=600)
    assert r.returncode == 0, r.stderr[-2000:]
    ups = _bar_updates(r.stderr)
    assert ups[-1][0] == 64 and len({n for n, _ in ups}) >= 4, ups
    gaps = [b[1] - a[1] for a, b in zip(ups, ups[1:])]
    assert ups[-1][1] > 5 and max(gaps) <= 5, ups  # a shard alone takes longer than 5 s
    again = str(tmp_path / "again.zarr")
    p = subprocess.Popen(args[:-1] + [again], stderr=subprocess.PIPE, stdout=subprocess.PIPE, text=True)
    deadline = time.time() + 120
    seen = ""
    while time.time() < deadline and not any(n > 0 for n, _ in _bar_updates(seen)):
        seen += os.read(p.stderr.fileno(), 4096).decode()
    p.send_signal(signal.SIGINT)
    t0 = time.time()
    _, err = p.communicate(timeout=60)
    assert time.time() - t0 < 8 and p.returncode != 0
    assert "resume with" in (seen + err).splitlines()[-1], (seen + err)[-500:]
    r = subprocess.run(args[:-1] + [again], capture_output=True, text=True, timeout=600)
    assert r.returncode == 0 and open_dataset(again).is_complete, r.stderr[-2000:]
    for name in ("c0", "c1", "occupancy"):
        np.testing.assert_array_equal(open_dataset(again).group[name][:], open_dataset(out).group[name][:])


def test_warp_is_quiet_unless_verbose(tmp_path):
    """A CPU build writes no Warp line (banner, module loads, the missing CUDA driver) to the
    terminal; ``factory --verbose`` lets Warp's own messages through."""
    base = ["build", "--robot", "kuka10", "--samples", "2", "--device", "cpu", "--no-progress"]
    quiet = _cli(*base, "--out", str(tmp_path / "a.zarr"))
    assert quiet.returncode == 0 and not [ln for ln in quiet.stderr.splitlines()
                                          if ln.startswith(("Warp", "Module"))], quiet.stderr
    loud = _cli("--verbose", *base, "--out", str(tmp_path / "b.zarr"))
    assert loud.returncode == 0 and "Warp " in loud.stderr, loud.stderr


def test_store_robot_round_trips_the_written_attribute(reference):
    """The typed ``robot`` attribute reads back what the build wrote, key for key and in the
    written order (``to_attrs`` is what stores hold)."""
    from factory.spec import StoreRobot

    written = reference.attrs["robot"]
    r = reference.robot
    assert r.to_attrs() == written and list(r.to_attrs()) == list(written)
    assert StoreRobot.from_attrs(r.to_attrs()) == r
    assert r.shape == reference.grid_shape and r.dof == reference.c0.shape[1]
    assert r.voxels * 1 == int(np.prod(r.shape)) and (r.voxels + 7) // 8 == reference.occupancy.shape[1]
    with pytest.raises(ValueError, match="joint limits"):
        StoreRobot.from_attrs({**written, "lower": written["lower"][:-1]})


def test_revision_diff_of_a_checkout_against_itself():
    """factory bench --revision-diff: another checkout's samples come from its own process; this
    checkout against itself changes no voxel, and its voxels on are those computed here."""
    from factory.bench import revision_diff

    root = Path(__file__).resolve().parents[1]
    (row,) = revision_diff(root, ["planar"], samples=2, jobs=2)
    here = Generator(BuildSpec(robot="planar", samples=2), "cpu").compute(0, 2)[2]
    assert row["voxels_changed"] == 0 == row["samples_changed"] and row["value"] == 0
    assert row["voxels_on"] == int(np.unpackbits(here, axis=1).sum()) > 0


def _normalized(robot, c0, c1):
    """Training's inputs of pairs: each joint mapped from its limits to [-1, 1] (float32)."""
    lo, hi = np.asarray(robot.lower, np.float32), np.asarray(robot.upper, np.float32)
    off, scale = 0.5 * (lo + hi), 2.0 / (hi - lo)
    return torch.from_numpy(np.concatenate([(c0 - off) * scale, (c1 - off) * scale], 1))


@pytest.mark.parametrize("robot", ["ur3", "cl", "sawyer"])
def test_box_sweep_holds_every_voxel_of_the_sweep(robot, device):
    """The links' box sweep holds the meshes' sweep of the same pairs (the serial line and the
    closed loop's IK path; open and closed meshes), voxel for voxel, and leaves some of its own
    voxels empty; with 4 boxes a link it still holds it, inside the one-box sweep, and tighter."""
    from factory.kinematics import BoxSweep

    spec = BuildSpec(robot=robot, samples=6, steps=9)
    gen = Generator(spec, device)
    c0, c1 = sample_pairs(gen.robot, spec.seed, 0, 6)
    truth = torch.from_numpy(swept_occupancy(gen.meshes, gen.poses(c0, c1)[0], gen.grid).numpy()).reshape(6, -1)
    x = _normalized(gen.robot, c0, c1)
    boxes = BoxSweep(spec, device)(x).cpu()
    assert truth.bool().any() and not (truth.bool() & ~boxes).any()
    assert (boxes & ~truth.bool()).sum() > 0
    slabs = BoxSweep(spec, device, per_link=4)
    assert len(slabs.meshes) > len(gen.meshes)
    tight = slabs(x).cpu()
    assert not (truth.bool() & ~tight).any() and not (tight & ~boxes).any()
    assert tight.sum() < boxes.sum()


def test_link_boxes_hold_the_solid(rng):
    """Slabs of a closed mesh's box shrunk to its surface hold every point of its solid and of
    its surface, in less volume than the box; one box is the bounding box."""
    from factory.kinematics import link_boxes

    torus = trimesh.creation.torus(0.2, 0.05, major_sections=32, minor_sections=12)
    torus.apply_transform(trimesh.transformations.rotation_matrix(0.7, [1, 1, 0]))
    lo, hi = torus.bounds
    (blo, bhi), = link_boxes(torus.vertices, torus.faces, 1)
    np.testing.assert_array_equal(blo, lo)
    np.testing.assert_array_equal(bhi, hi)
    pts = rng.uniform(lo, hi, (20000, 3))
    pts = np.concatenate([pts[torus.contains(pts)], torus.sample(5000, seed=1), torus.vertices])
    for k in (2, 4, 7):
        boxes = link_boxes(torus.vertices, torus.faces, k)
        assert len(boxes) <= k
        held = np.zeros(len(pts), bool)
        for b0, b1 in boxes:
            held |= ((pts >= b0 - 1e-9) & (pts <= b1 + 1e-9)).all(1)
        assert held.all(), (k, (~held).sum())
        assert sum(np.prod(b1 - b0) for b0, b1 in boxes) < 0.95 * np.prod(hi - lo)


def test_box_sweep_of_box_links_is_the_store(tiny_store):
    """The tiny arm's links are boxes: their sweep with no growth is its store, voxel for voxel."""
    from factory.kinematics import BoxSweep

    ds = open_dataset(tiny_store)
    c0, c1, packed = ds.verified_rows(0, ds.spec.samples)
    x = _normalized(ds.robot, c0, c1)
    occ = np.unpackbits(packed, axis=1)[:, :int(np.prod(ds.grid_shape))].astype(bool)
    np.testing.assert_array_equal(BoxSweep(ds.spec, pad=0.0)(x).numpy(), occ)
    grown = BoxSweep(ds.spec)(x).numpy()
    assert (grown >= occ).all()
    with pytest.raises(ValueError, match="Expected inputs of shape"):
        BoxSweep(ds.spec)(x[:, :3])


def test_bench_box_sweep_rows(tmp_path):
    """``factory bench --box-sweep``: a figure row per robot, the box sweep missing no voxel of
    the meshes' sweep and adding some."""
    out = tmp_path / "box.json"
    r = _cli("bench", "--box-sweep", "--robot", "ur3", "--samples", "6", "--device", "cpu", "--json", str(out))
    assert r.returncode == 0, r.stderr
    row, = json.loads(out.read_text())["rows"]
    assert row["robot"] == "ur3" and row["fn_voxels"] == 0 and 0 < row["fp_pct_of_true"]
    assert 50 < row["value"] < 100 and row["box_samples_per_s"] > 0 and row["mesh_samples_per_s"] > 0
    assert "| ur3 " in r.stdout
    bad = _cli("bench", "--box-sweep", "--robot", "ur3", "--boxes-per-link", "4", "0", "--device", "cpu",
               "--json", str(tmp_path / "bad.json"))
    assert bad.returncode == 1 and bad.stdout == "" and not (tmp_path / "bad.json").exists()
    assert bad.stderr.strip() == "factory: Expected --boxes-per-link counts >= 1. Got [4, 0]"
