"""``factory bench``: kernel samples/s per robot and device, a naive reference in the same run,
and the time-step study (what the paper's fixed dt misses against a 16x finer sweep).

    factory bench --robot sawyer --robot kuka80 --device cuda --device cpu
    factory bench --dt-study --device cuda      # every preset
    factory bench --space-usage --robot pr      # Table I's space usage
    factory bench --box-sweep --robot sawyer    # the links' box sweep as a predictor

Kernel time only: poses are computed first; the timed part is the Warp occupancy kernels and
bit packing, synchronised. The naive reference is what a user would write without this
project: per pose and link, transform the trimesh and ``contains`` the voxel centres.
"""

from __future__ import annotations

import hashlib
import logging
import os
import threading
import time
from pathlib import Path

import numpy as np
import torch
import warp as wp

from kernels import pack_bits, swept_occupancy

from .build import default_writers, require_spawnable
from .clock import seconds_text
from .devices import card, resolve_device
from .figures import format_value, markdown_table, write_figures
from .pipeline import Generator, robot_for
from .spec import BuildSpec

log = logging.getLogger(__name__)

__all__ = ["bench", "kernel_rate", "poses_rate", "compute_rate", "write_rate",
           "end_to_end_rate", "processes_rate", "naive_rate", "dt_study", "dt_table",
           "space_usage", "space_usage_rows", "space_usage_table", "revision_diff", "revision_table", "box_sweep",
           "box_sweep_rows", "box_sweep_table"]


def _default_samples(gen: Generator) -> int:
    if gen.device != "cpu":
        return 4096
    return 16 if gen.grid.size < 50_000 else 4


def _pose_batches(gen: Generator, start: int, samples: int) -> list:
    """Poses (and certified pads) of samples ``start ..`` in the generator's batches."""
    from robots import sample_pairs

    c0, c1 = sample_pairs(gen.robot, gen.spec.seed, start, samples)
    return [gen.poses(c0[b:b + gen.batch], c1[b:b + gen.batch])
            for b in range(0, samples, gen.batch)]


def kernel_rate(gen: Generator, samples: int, repeat: int = 2,
                layout: str = "auto") -> tuple[float, np.ndarray]:
    """Samples/s of the occupancy kernels (overlap by default) on precomputed poses.

    Returns (rate, packed result of the last repeat)."""
    batches = _pose_batches(gen, 0, samples)
    dev = gen.device
    occ = swept_occupancy(gen.meshes, batches[0][0][:1], gen.grid, gen.spec.semantics,
                          pad=None if batches[0][1] is None else batches[0][1][:1])
    wp.synchronize_device(dev)  # warm-up: module load and first launch
    best = float("inf")
    for _ in range(repeat):
        if dev != "cpu":
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        outs = []
        for P, pad in batches:
            occ = swept_occupancy(gen.meshes, P, gen.grid, gen.spec.semantics, pad=pad, layout=layout)
            outs.append(pack_bits(occ))
        wp.synchronize_device(dev)
        best = min(best, time.perf_counter() - t0)
    packed = np.concatenate([o.numpy() for o in outs])
    return samples / best, packed


def _proc_worker(name: str, start: int, samples: int, barrier, queue) -> None:
    torch.set_num_threads(1)
    gen = Generator(BuildSpec(robot=name, samples=1), "cpu")
    batches = _pose_batches(gen, start, samples)
    swept_occupancy(gen.meshes, batches[0][0][:1], gen.grid)  # warm-up
    barrier.wait()  # all processes time the same stretch of wall clock
    t0 = time.perf_counter()
    for P, pad in batches:
        pack_bits(swept_occupancy(gen.meshes, P, gen.grid, gen.spec.semantics, pad=pad))
    queue.put(time.perf_counter() - t0)


def processes_rate(name: str, samples: int, procs: int) -> float:
    """Kernel samples/s of ``procs`` CPU processes at once, each on its own ``samples``
    (Warp's CPU backend is one thread: CPU parallelism is processes). Start-up and FK are
    outside the timed stretch, as in :func:`kernel_rate`."""
    import multiprocessing as mp

    ctx = mp.get_context("spawn")
    barrier, queue = ctx.Barrier(procs), ctx.Queue()
    ps = [ctx.Process(target=_proc_worker, args=(name, i * samples, samples, barrier, queue))
          for i in range(procs)]
    for p in ps:
        p.start()
    times = [queue.get() for _ in ps]
    for p in ps:
        p.join()
    return procs * samples / max(times)


def naive_rate(gen: Generator, samples: int) -> float:
    """Samples/s of a per-pose trimesh voxelizer (centre semantics, ray tests)."""
    from robots import link_poses, sample_pairs

    robot = gen.robot
    c0, c1 = sample_pairs(robot, gen.spec.seed, 0, samples)
    q = robot.interpolate(torch.from_numpy(c0), torch.from_numpy(c1), gen.steps)
    P = link_poses(robot, q).cpu().numpy().astype(np.float64)
    centres = gen.grid.centers().reshape(-1, 3)
    t0 = time.perf_counter()
    for b in range(samples):
        occ = np.zeros(len(centres), bool)
        for t in range(gen.steps):
            for l, mesh in enumerate(robot.meshes):
                m = mesh.copy()
                m.apply_transform(P[b, t, l])
                lo, hi = m.bounds
                sel = np.nonzero(((centres >= lo) & (centres <= hi)).all(1) & ~occ)[0]
                if len(sel):
                    occ[sel[m.contains(centres[sel])]] = True
    return samples / (time.perf_counter() - t0)


def _rss_mb() -> float | None:
    """This process's resident memory (Linux; None elsewhere)."""
    try:
        with open("/proc/self/statm") as f:
            return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE") / 2**20
    except (OSError, ValueError):
        return None


class _PeakRSS:
    """The highest resident memory of this process while the block runs, sampled every 0.1 s."""

    def __enter__(self):
        self.peak, self._stop = _rss_mb(), threading.Event()
        self._thread = threading.Thread(target=self._sample, daemon=True)
        self._thread.start()
        return self

    def _sample(self):
        while not self._stop.wait(0.1):
            now = _rss_mb()
            if now is not None and self.peak is not None:
                self.peak = max(self.peak, now)

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join()
        return False


def end_to_end_rate(name: str, device: str, samples: int) -> tuple[float, float | None]:
    """Samples/s of ``factory build`` of ``samples`` into a temporary store, from the spec to
    the last shard written: what a user's build pays (its robot setup and BVHs, sampling, FK,
    kernels, packing, writes) but the kernels' compilation and the robot model's first load,
    done once before the clock starts; and the process's peak host memory (MB) meanwhile,
    which should not grow with ``samples``."""
    import tempfile

    from .build import build

    Generator(BuildSpec(robot=name, samples=1), device).compute(0, 1)  # loads and compiles
    with tempfile.TemporaryDirectory() as tmp:
        spec = BuildSpec(robot=name, samples=samples)
        with _PeakRSS() as mem:
            t0 = time.perf_counter()
            build(spec, f"{tmp}/bench.zarr", device=device, progress=False)
            seconds = time.perf_counter() - t0
        return samples / seconds, mem.peak


def poses_rate(gen: Generator, samples: int) -> float:
    """Samples/s of what the kernels wait for: sampling and FK (the poses, and their certified
    pads) in the generator's batches, synchronised; a warm-up batch first."""
    _pose_batches(gen, 0, min(samples, gen.batch))
    if gen.device != "cpu":
        torch.cuda.synchronize(gen.device)
    t0 = time.perf_counter()
    _pose_batches(gen, 0, samples)
    if gen.device != "cpu":
        torch.cuda.synchronize(gen.device)
    return samples / (time.perf_counter() - t0)


#: the compute-alone figure of a larger end-to-end run is timed over this many samples (steady by then: a 10M
#: run's time goes to the build it measures)
COMPUTE_ALONE_SAMPLES = 1_000_000


def compute_rate(gen: Generator, samples: int) -> float:
    """Samples/s of the build's compute alone: ``compute_runs`` (sampling, FK, kernels,
    packing, the copies to the host; with the next poses computed ahead where the generator
    does) over runs of one batch, nothing written; one run first, untimed."""
    runs = [(a, min(gen.batch, samples - a)) for a in range(0, samples, gen.batch)]
    for _ in gen.compute_runs(runs[:1]):
        pass
    gen.stages = dict.fromkeys(gen.stages, 0.0)  # the timed runs' alone
    t0 = time.perf_counter()
    for _ in gen.compute_runs(runs):
        pass
    return samples / (time.perf_counter() - t0)


def write_rate(name: str, packed: np.ndarray, shards: int = 4) -> tuple[float, int]:
    """Samples/s of one shard writer (``Dataset.write_shard``: compression, the read-back
    check, checksums, the completion record) into a temporary store of ``name``'s default
    spec, its shards holding the rows of ``packed`` over and over (computed samples: their
    compression is the store's); one shard written first, untimed. Returns (rate, samples timed)."""
    import tempfile

    from robots import sample_pairs

    from .build import _open_or_create

    spec = BuildSpec(robot=name, samples=(shards + 1) * BuildSpec(robot=name, samples=1).shard_size)
    with tempfile.TemporaryDirectory() as tmp:
        ds = _open_or_create(spec, f"{tmp}/write.zarr", overwrite=False)
        size = spec.shard_size
        rows = np.resize(packed, (size, packed.shape[1]))
        c0, c1 = sample_pairs(robot_for(spec), spec.seed, 0, size)
        ds.write_shard(0, c0, c1, rows, {})
        t0 = time.perf_counter()
        for k in range(1, shards + 1):
            ds.write_shard(k, c0, c1, rows, {})
        return shards * size / (time.perf_counter() - t0), shards * size


def cold_start_seconds(name: str, device: str, samples: int) -> tuple[float, float]:
    """Wall seconds of ``factory build --robot name --samples samples --device device`` run as a
    user runs it, a new process: over empty kernel caches (a fresh machine's first build, which
    compiles every kernel it launches) and then over the caches that run filled.
    Both clocks cover the whole command: imports, robot, compilation or cache load, writes."""
    import subprocess
    import sys
    import tempfile

    root = str(Path(__file__).resolve().parents[1])  # this checkout's factory, from any folder
    with tempfile.TemporaryDirectory() as tmp:
        # Warp's kernel cache and the CUDA driver's (its PTX compiled for the card) both empty
        env = dict(os.environ, WARP_CACHE_PATH=os.path.join(tmp, "warp"), CUDA_CACHE_PATH=os.path.join(tmp, "nv"),
                   PYTHONPATH=os.pathsep.join(filter(None, [root, os.environ.get("PYTHONPATH")])))
        env.pop("FACTORY_VERBOSE", None)
        seconds = []
        for k in range(2):
            cmd = [sys.executable, "-m", "factory", "build", "--robot", name, "--samples", str(samples),
                   "--device", device, "--out", os.path.join(tmp, f"s{k}.zarr"), "--no-progress"]
            t0 = time.perf_counter()
            subprocess.run(cmd, env=env, cwd=tmp, check=True, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
            seconds.append(time.perf_counter() - t0)
    return seconds[0], seconds[1]


def _row(name: str, device: str, n: int, rate: float, what: str = "kernel rate", **extra) -> dict:
    return {"figure": f"{what}, {name}, {n:,} samples on {device}", "value": rate,
            "unit": "samples/s", "robot": name, "device": device, "samples": n,
            "card": card(device.split(" ")[0]),  # labels: "cpu x 2 processes", "cuda:0 (dense)"
            **extra}


def bench(robots=None, devices=None, samples=None, *, naive: int = 2, out: str | None = None,
          workers: int = 1, layout: str = "auto", end_to_end: int = 0, cold_start: int = 0,
          json_path: str | None = None) -> list[dict]:
    """Kernel rate per robot and device (with the sha256 of the packed result, and whether
    the first samples agree with the first device's), optionally CPU processes at once, the
    naive reference, ``end_to_end`` samples through ``factory build`` and the wall time of a
    new ``factory build`` process of ``cold_start`` samples over an empty and a warm kernel
    cache. Prints a table; ``out`` appends it, ``json_path`` writes the rows
    (:mod:`factory.figures`)."""
    robots = robots or ["sawyer"]
    if devices is None:
        wp.init()
        devices = ["cpu"] + (["cuda:0"] if wp.get_cuda_device_count() else [])
    if any(str(d).split(":")[0] == "cpu" for d in devices):
        require_spawnable(workers)
    rows = []
    for name in robots:
        ref = written = None
        for dev in devices:
            gen = Generator(BuildSpec(robot=name, samples=1), dev)
            n = samples or _default_samples(gen)
            rate, packed = kernel_rate(gen, n, layout=layout)
            if ref is None:
                ref, agree = (gen.device, packed[:8]), "-"
            else:  # the samples both devices computed (the first 8 at most)
                k = min(len(ref[1]), len(packed))
                agree = "yes" if np.array_equal(ref[1][:k], packed[:k]) else "NO"
            label = gen.device if layout == "auto" else f"{gen.device} ({layout})"
            sha = hashlib.sha256(packed.tobytes()).hexdigest()[:12]
            rows.append(_row(name, label, n, rate, sha256=sha, agrees=agree))
            log.info("%-8s %-7s %6d samples  %12.1f samples/s  sha256 %s  agrees with %s: %s",
                     name, gen.device, n, rate, sha, ref[0], agree)
            if gen.device == "cpu" and workers > 1:
                rows.append(_row(name, f"cpu x {workers} processes", workers * n,
                                 processes_rate(name, n, workers)))
            if end_to_end:  # the pipeline's rate, and its stages' beside the kernels'
                fk = poses_rate(gen, n)
                rows.append(_row(name, gen.device, n, fk, "poses alone (sampling and FK)"))
                alone = min(end_to_end, COMPUTE_ALONE_SAMPLES)
                rows.append(_row(name, gen.device, alone, compute_rate(gen, alone),
                                 "compute alone (factory build without its writes)",
                                 stages={k: round(v, 3) for k, v in gen.stages.items()}))
                log.debug("compute alone, its steps: %s", seconds_text(gen.stages))
                written = written or write_rate(name, packed)  # the host's: the same for every device
                (one, timed), writers = written, default_writers(gen.device)
                rows.append(_row(name, "cpu", timed, one, "shard writes of one writer", writers=writers))
                log.info("%-8s %-7s poses alone %12.1f samples/s; shard writes %.1f samples/s a writer, %d writers "
                         "in a build on %s", name, gen.device, fk, one, max(1, writers), gen.device)
                e2e, peak = end_to_end_rate(name, gen.device, end_to_end)
                rows.append(_row(name, gen.device, end_to_end, e2e, "end to end (factory build)",
                                 of_kernel=e2e / rate, peak_host_mb=peak))
                if peak is not None:  # its own figure: it should not grow with the store's size
                    rows.append({**_row(name, gen.device, end_to_end, peak, "peak host memory of factory build"),
                                 "unit": "MB"})
                log.info("%-8s %-7s end to end %12.1f samples/s = %.0f %% of the kernel rate, peak host "
                         "memory %s MB", name, gen.device, e2e, 100 * e2e / rate, f"{peak:,.0f}" if peak else "-")
            if cold_start:
                for cache, sec in zip(("an empty", "a warm"), cold_start_seconds(name, gen.device, cold_start)):
                    rows.append({**_row(name, gen.device, cold_start, sec,
                                        f"factory build wall time over {cache} kernel cache"), "unit": "s"})
                    log.info("%-8s %-7s factory build of %d samples over %s kernel cache: %.1f s",
                             name, gen.device, cold_start, cache, sec)
        if naive:
            gen = Generator(BuildSpec(robot=name, samples=1, semantics="center"), "cpu")
            rows.append(_row(name, "cpu", naive, naive_rate(gen, naive), "naive reference (trimesh)"))
    text = _table(rows)
    print(text)
    if out:
        with open(out, "a") as f:
            f.write(text + "\n")
    if json_path:
        write_figures(json_path, rows)
    return rows


def _table(rows: list[dict]) -> str:
    body = [[r["robot"], r["figure"].split(",")[0]
             + (f" ({100 * r['of_kernel']:.0f} % of the kernel rate)" if "of_kernel" in r else ""),
             r["device"], r["samples"], f"{format_value(r['value'])} {r['unit']}", r.get("sha256", "-"),
             r.get("agrees", "-"), r["card"]] for r in rows]
    return markdown_table(body, ["robot", "measure", "device", "samples", "value", "sha256 (packed)",
                                 "first 8 agree", "card"], "lllrrlll")


def dt_study(name: str, device: str, samples: int = 256, factor: int = 16) -> dict:
    """Voxels the fixed dt misses against a ``factor`` x finer sweep, and whether the
    certified sweep contains the fine one. Percentages of the fine swept volume."""
    coarse = Generator(BuildSpec(robot=name, samples=samples), device)
    T = coarse.steps
    fine = Generator(BuildSpec(robot=name, samples=samples, steps=factor * (T - 1) + 1), device)
    cert = Generator(BuildSpec(robot=name, samples=samples, certified=True), device)
    _, _, a = coarse.compute(0, samples)
    _, _, f = fine.compute(0, samples)
    _, _, c = cert.compute(0, samples)
    bits = lambda x: np.unpackbits(x, axis=1).astype(bool)  # noqa: E731
    a, f, c = bits(a), bits(f), bits(c)
    missed = (f & ~a).sum()
    return {"robot": name, "steps": T, "fine_steps": factor * (T - 1) + 1, "samples": samples,
            "fine_voxels": int(f.sum()), "missed_voxels": int(missed),
            "missed_pct": 100.0 * missed / max(1, f.sum()),
            "samples_with_miss_pct": 100.0 * float((f & ~a).any(1).mean()),
            "certified_contains_fine": bool(not (f & ~c).any()),
            "certified_extra_pct": 100.0 * (c & ~f).sum() / max(1, f.sum())}


def space_usage(name: str, device: str, samples: int = 100_000, steps_per_sample: int = 16,
                chunk: int = 2000, *, progress: bool = False, semantics: str = "overlap") -> dict:
    """Table I's space usage: the fraction of the grid that the union of ``samples`` swept
    volumes covers (voxels on by ``semantics``). The union over samples is the union over all
    their poses, so the poses of a chunk of samples go to the kernel as one long sweep;
    ``steps_per_sample`` evenly spaced steps of each sample (endpoints included) stand for its
    whole path. ``curve`` shows convergence: usage after 1/16, 1/8, ... 1 of the samples."""
    from tqdm import tqdm

    from robots import link_poses, sample_pairs

    gen = Generator(BuildSpec(robot=name, samples=1, semantics=semantics), device)
    robot, S = gen.robot, min(steps_per_sample, gen.steps)
    idx = torch.as_tensor(np.linspace(0, gen.steps - 1, S).round().astype(np.int64))
    union = None
    marks = {max(1, samples >> k) for k in range(5)}
    chunk = max(1, min(chunk, samples >> 4))
    curve = {}
    t0 = time.perf_counter()
    bar = tqdm(total=samples, unit="samples", disable=not progress, desc=f"{name} usage")
    for b in range(0, samples, chunk):
        n = min(chunk, samples - b)
        c0, c1 = sample_pairs(robot, gen.spec.seed, b, n)
        q = robot.interpolate(torch.from_numpy(c0), torch.from_numpy(c1), gen.steps)
        q = q[:, idx.to(q.device)]
        P = link_poses(robot, q).float().reshape(1, n * S, len(gen.meshes), 4, 4).contiguous()
        if P.is_cuda:
            torch.cuda.synchronize(P.device)
        occ = swept_occupancy(gen.meshes, P, gen.grid, semantics).numpy()[0].astype(bool)
        union = occ if union is None else union | occ
        bar.update(n)
        for m in sorted(marks):
            if b < m <= b + n:
                curve[m] = 100.0 * float(union.mean())
    bar.close()
    return {"robot": name, "samples": samples, "steps_per_sample": S, "semantics": semantics,
            "usage_pct": 100.0 * float(union.mean()), "paper_pct": robot.spec.space_usage_paper,
            "curve": curve, "seconds": time.perf_counter() - t0}


def dt_table(names, device: str = "auto", samples: int = 256) -> str:
    """:func:`dt_study` for each preset in ``names``, as a Markdown table."""
    rows = []
    for name in names:
        r = dt_study(name, device, samples)
        rows.append([name, r["steps"], r["fine_steps"], r["samples"], f"{r['missed_pct']:.3f}",
                     f"{r['samples_with_miss_pct']:.1f}", r["certified_contains_fine"],
                     f"{r['certified_extra_pct']:.1f}"])
    return markdown_table(rows, ["robot", "steps", "fine steps", "samples", "missed % of fine volume",
                                 "samples with a miss %", "certified contains fine", "certified extra %"],
                          "lrrrrrlr")


def space_usage_rows(names, device: str = "auto", samples: int = 256, semantics: str = "overlap",
                     steps_per_sample: int = 16) -> list[dict]:
    """:func:`space_usage` for each preset in ``names``, as figure rows (``--json``)."""
    from .devices import card

    device = resolve_device(device)
    rows = []
    for name in names:
        r = space_usage(name, device, samples, steps_per_sample, semantics=semantics)
        rows.append({"figure": f"space usage (Table I), {name}, union of {samples:,} samples, {semantics} "
                               f"semantics (Table I: {r['paper_pct']} %)", "value": round(r["usage_pct"], 1),
                     "unit": "%", "card": card(device), "robot": name, "semantics": semantics,
                     "paper": r["paper_pct"], "curve": r["curve"], "seconds": r["seconds"]})
    return rows


def space_usage_table(rows: list[dict]) -> str:
    """:func:`space_usage_rows` as a Markdown table."""
    body = []
    for r in rows:
        curve = ", ".join(f"{v:.1f}" for _, v in sorted(r["curve"].items())[:-1])
        body.append([r["robot"], r["semantics"], f"{r['value']:.1f}", r["paper"], curve, f"{r['seconds']:.0f}"])
    return markdown_table(body, ["robot", "semantics", "space usage %", "paper %",
                                 "at 1/16, 1/8, 1/4, 1/2 of the samples", "s"], "llrrlr")


def box_sweep(name: str, device: str, samples: int = 256, per_link=(1,)) -> list[dict]:
    """The links' box sweep (:class:`~factory.kinematics.BoxSweep`, with each of ``per_link``
    boxes per link) as a predictor of the meshes' sweep of the first ``samples`` samples of seed
    0: F1, false positives (% of the true volume), false negatives (voxels; 0 by construction),
    and both sweeps' samples/s on ``device`` (sampling, poses, kernels and bit packing, after a
    warm-up of 4 samples). One dict per box count."""
    from .kinematics import BoxSweep

    spec = BuildSpec(robot=name, samples=samples)

    def run(gen):
        gen.compute(0, 4)
        t0 = time.perf_counter()
        packed = gen.compute(0, samples)[2]
        return samples / (time.perf_counter() - t0), np.unpackbits(packed, axis=1).astype(bool)

    mesh_rate, truth = run(Generator(spec, device))
    rows = []
    for k in per_link:
        rate, box = run(BoxSweep(spec, device, per_link=k))
        tp, fp, fn = int((box & truth).sum()), int((box & ~truth).sum()), int((~box & truth).sum())
        rows.append({"robot": name, "samples": samples, "boxes_per_link": int(k),
                     "f1_pct": 200.0 * tp / max(1, 2 * tp + fp + fn), "fp_pct_of_true": 100.0 * fp / max(1, tp + fn),
                     "fn_voxels": fn, "box_samples_per_s": rate, "mesh_samples_per_s": mesh_rate})
    return rows


def box_sweep_rows(names, device: str = "auto", samples: int = 256, per_link=(1,)) -> list[dict]:
    """:func:`box_sweep` for each preset in ``names``, as figure rows (``--json``)."""
    device = resolve_device(device)
    rows = []
    for name in names:
        for r in box_sweep(name, device, samples, per_link):
            k = r["boxes_per_link"]
            rows.append({"figure": f"links' box sweep ({k} box{'es' if k > 1 else ''} a link) as a predictor, "
                                   f"{name}, {samples:,} samples: best F1",
                         "value": round(r["f1_pct"], 2), "unit": "%", "card": card(device), **r})
    return rows


def box_sweep_table(rows: list[dict]) -> str:
    """:func:`box_sweep_rows` as a Markdown table."""
    body = [[r["robot"], r["boxes_per_link"], f"{r['samples']:,}", f"{r['f1_pct']:.2f}",
             f"{r['fp_pct_of_true']:.1f}", r["fn_voxels"], f"{r['box_samples_per_s']:,.0f}",
             f"{r['mesh_samples_per_s']:,.0f}", f"{r['box_samples_per_s'] / r['mesh_samples_per_s']:.1f}"]
            for r in rows]
    return markdown_table(body, ["robot", "boxes a link", "samples", "F1 %", "FP % of true volume", "FN voxels",
                                 "box samples/s", "mesh samples/s", "ratio"], "lrrrrrrrr")


_CHILD = """
import sys, numpy as np, torch, warp as wp
torch.set_num_threads(1)
wp.config.quiet = True
from factory.pipeline import Generator
from factory.spec import BuildSpec
robot, n, out = sys.argv[1], int(sys.argv[2]), sys.argv[3]
np.save(out, Generator(BuildSpec(robot=robot, samples=n), "cpu").compute(0, n)[2])
"""


def _checkout_compute(root: Path, robot: str, n: int, out: str) -> np.ndarray:
    """Samples ``0..n-1`` of ``robot`` (seed 0, its Table II dt) packed, computed on the CPU by
    the checkout at ``root`` in its own process."""
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": str(root)}
    subprocess.run([sys.executable, "-c", _CHILD, robot, str(n), out], cwd=root, env=env, check=True,
                   stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    return np.load(out)


def revision_diff(old, names, samples: int = 256, jobs: int | None = None) -> list[dict]:
    """Voxels per sample that differ between this checkout's generator and the one of the
    checkout at ``old``, per preset at its Table I grid (kuka80: a quarter of ``samples``)."""
    import tempfile
    from concurrent.futures import ThreadPoolExecutor

    here, old = Path(__file__).resolve().parents[1], Path(old).resolve()
    n = {r: samples if r != "kuka80" else max(1, samples // 4) for r in names}
    rows = []
    with tempfile.TemporaryDirectory() as tmp, ThreadPoolExecutor(jobs or os.cpu_count()) as pool:
        futs = {(r, k): pool.submit(_checkout_compute, root, r, n[r], f"{tmp}/{r}-{k}.npy")
                for r in names for k, root in (("new", here), ("old", old))}
        for r in names:
            new, before = (np.unpackbits(futs[r, k].result(), axis=1) for k in ("new", "old"))
            diff = new != before
            rows.append({**_row(r, "cpu", n[r], float(diff.sum() / n[r]), "voxels changed per sample "
                                "against the older checkout"), "unit": "voxels",
                         "voxels_on": int(new.sum()), "voxels_changed": int(diff.sum()),
                         "samples_changed": int(diff.any(1).sum())})
    return rows


def revision_table(rows: list[dict]) -> str:
    body = [[r["robot"], r["samples"], f"{r['voxels_on']:,}", f"{r['voxels_changed']:,}", f"{r['value']:.3f}",
             r["samples_changed"]] for r in rows]
    return markdown_table(body, ["robot", "samples", "voxels on (new)", "voxels changed", "per sample",
                                 "samples changed"], "lrrrrr")

