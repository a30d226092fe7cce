"""``factory build``: fill a store shard by shard, resumably, on one device or CPU workers.

    from factory.build import build
    build(BuildSpec(robot="sawyer", samples=100_000), "datasets/sawyer.zarr", device="cuda")

One writer per shard. On the GPU the kernels compute one batch of shards while a thread
computes the next batch's poses (FK, on a CUDA stream of its own) and writer processes compress
and write the shards done; on the CPU each worker process owns whole shards (Warp's CPU backend
is one thread). Ctrl-C finishes the shards in flight and says how to resume; a killed build leaves at
most unrecorded shards, which the next run recomputes.

Under ``torchrun --nproc-per-node N -m factory build ...`` each rank owns whole shards (the
shards still to do, dealt round robin) on its own GPU (``cuda:LOCAL_RANK``) or CPU; rank 0
creates the store and holds its lock, and the ranks meet through a gloo process group for a
few control messages only. Samples depend only on (seed, i), so the store equals a
single-process build byte for byte.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib.metadata as md
import logging
import multiprocessing as mp
import os
import platform
import queue
import shutil
import signal
import socket
import sys
import threading
import time
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, ThreadPoolExecutor, wait
from pathlib import Path

from .clock import adding_seconds, seconds_text
from .distributed import broadcast, join, rank_device
from .spec import BuildSpec, StoreRobot
from .store import Dataset, StoreError, create_store, open_dataset, store_kind

__all__ = ["build", "BuildInterrupted", "lock_path", "robot_attrs", "software_versions"]

log = logging.getLogger(__name__)


class BuildInterrupted(RuntimeError):
    pass


def software_versions() -> dict:
    out = {"python": platform.python_version()}
    for pkg in ("swept-factory", "warp-lang", "torch", "pytorch-kinematics", "zarr", "numpy",
                "trimesh"):
        try:
            out[pkg] = md.version(pkg)
        except md.PackageNotFoundError:
            out[pkg] = None
    return out


def robot_attrs(spec: BuildSpec, robot=None) -> dict:
    """The store's ``robot`` attribute; ``robot``: the spec's robot if already loaded."""
    return store_robot(spec, robot).to_attrs()


def store_robot(spec: BuildSpec, robot=None) -> StoreRobot:
    """What a store of ``spec`` says of its robot and grid; ``robot``: the spec's robot if
    already loaded."""
    from .pipeline import robot_for

    r = robot if robot is not None else robot_for(spec, "cpu")
    g = r.grid
    return StoreRobot(
        name=r.name, dof=r.dof, joint_names=tuple(r.joint_names), joint_types=tuple(r.joint_types),
        lower=tuple(r.lower.tolist()), upper=tuple(r.upper.tolist()), links=tuple(r.link_names),
        geometry=spec.geometry, kind=r.spec.kind, shape=tuple(g.shape), voxel=g.voxel,
        origin=tuple(g.origin), dt=r.dt if spec.dt is None and spec.steps is None else spec.dt,
        steps=spec.resolve_steps(r.dt), levers=tuple(r.levers.tolist()), source=r.spec.source,
        space_usage_paper=r.spec.space_usage_paper)


def lock_path(path: str) -> Path:
    """The one-builder lock of the store at ``path``: beside it, so that it outlives the
    store's deletion by ``--overwrite`` and the store's creation."""
    p = Path(path).absolute()
    return p.parent / f".{p.name}.lock"


@contextlib.contextmanager
def _lock(path: str):
    if "://" in path:
        yield  # object stores have no advisory locks; one builder per URL is the user's job
        return
    import fcntl

    lock = open(lock_path(path), "w")
    try:
        fcntl.flock(lock, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except BlockingIOError:
        lock.close()
        raise StoreError(f"{path}: another build is writing this store right now") from None
    try:
        lock.write(f"{os.getpid()} {socket.gethostname()}\n")
        lock.flush()
        yield
    finally:
        fcntl.flock(lock, fcntl.LOCK_UN)
        lock.close()


def _remove(path: str):
    if "://" in path:
        import fsspec

        fs, base = fsspec.core.url_to_fs(path)
        if fs.exists(base):
            fs.rm(base, recursive=True)
    else:
        shutil.rmtree(path, ignore_errors=True)


def _check_writable(path: str):
    if "://" in path:
        return
    p = Path(path)
    parent = p if p.exists() else p.parent
    try:
        parent.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise StoreError(f"{path}: cannot create the output folder ({exc.strerror})") from None
    if not os.access(parent, os.W_OK):
        raise StoreError(f"{path}: not writable")


def _diff(a: dict, b: dict) -> str:
    keys = sorted(k for k in set(a) | set(b) if a.get(k) != b.get(k))
    return ", ".join(f"{k}: {a.get(k)!r} vs {b.get(k)!r}" for k in keys)


def with_model_digests(spec: BuildSpec) -> BuildSpec:
    """A user robot's spec with the sha256 of its URDF and mesh files (the spec then decides
    the content: a resume over edited files is refused)."""
    if not spec.urdf or "sha256" in spec.urdf:
        return spec
    from robots.urdf import model_digests

    return dataclasses.replace(spec, urdf={**spec.urdf, "sha256": model_digests(spec.urdf["path"])})


def _open_or_create(spec: BuildSpec, out: str, overwrite: bool, robot=None) -> Dataset:
    kind = store_kind(out)
    if kind == "store" and not overwrite:
        ds = open_dataset(out, mode="r+")
        old = ds.spec
        if old.urdf and spec.urdf and old.urdf.get("sha256") not in (None, spec.urdf.get("sha256")):
            a, b = old.urdf["sha256"], spec.urdf["sha256"]
            changed = (["the URDF"] if a["urdf"] != b["urdf"] else []) + sorted(
                m for m in set(a["meshes"]) | set(b["meshes"]) if a["meshes"].get(m) != b["meshes"].get(m))
            raise StoreError(f"{out}: {', '.join(changed)} changed since this store was built; resuming "
                             "would mix two robots: use --overwrite to rebuild it or another --out")
        if old.to_dict() != spec.to_dict():
            raise StoreError(f"{out}: holds a store with another spec ({_diff(old.to_dict(), spec.to_dict())}); "
                             "use --overwrite to replace it or another --out")
        return ds
    if kind == "other":
        raise StoreError(f"{out}: exists and is not a swept-factory store; nothing was deleted "
                         "(--overwrite replaces only stores this factory wrote): choose another --out")
    if kind in ("store", "unfinished"):  # ours: replaced when asked to, or never finished
        _remove(out)
    r = store_robot(spec, robot)
    attrs = {"robot": r.to_attrs(), "software": software_versions(),
             "split": {k: [r.start, r.stop] for k, r in zip(("train", "eval"), spec.split_ranges())}}
    return create_store(out, spec, attrs, (r.voxels + 7) // 8, r.dof)


def _warn_if_clipped(spec: BuildSpec, robot) -> None:
    """A user robot whose sweeps leave its grid: say how often, and a grid that holds them."""
    import numpy as np

    from .pipeline import reach_outside

    outside, n, lo, hi = reach_outside(spec, robot)
    if outside:
        w = robot.grid.voxel
        origin = np.floor(lo / w) * w
        shape = np.ceil((hi - origin) / w).astype(int)
        log.warning("warning: %d of the first %d sweeps (%.0f %%) reach outside the grid and are "
                    "clipped; --origin %s --grid %s would hold them", outside, n, 100 * outside / n,
                    " ".join(f"{x:.3f}" for x in origin), " ".join(map(str, shape)))


def _todo(ds: Dataset) -> list[int]:
    records = ds.records()
    return [k for k in range(ds.spec.num_shards) if k not in records
            or not ds.shard_ok(k, records[k])
            or ("union_sha256" in records[k] and not ds.union_ok(k, records[k]))]


# ------------------------------------------------------------------ worker (CPU processes)

_WORKER = {}


def _die_with_parent() -> None:
    """End this process when its parent ends, however it ends (kill -9 included): Linux's
    parent-death signal, and where that is missing a thread watching the parent."""
    parent = os.getppid()
    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        if libc.prctl(1, signal.SIGKILL, 0, 0, 0) == 0:  # PR_SET_PDEATHSIG
            if os.getppid() != parent:  # the parent ended before the call
                os._exit(1)
            return
    except (OSError, AttributeError):
        pass
    import threading

    def watch():
        while os.getppid() == parent:
            time.sleep(1.0)
        os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


class _Abandon(Exception):
    """A shard given up at a stop request: nothing of it is written (a resume computes it)."""


def _worker_init(spec_dict: dict, out: str, device: str, counts, stop):
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    import torch

    torch.set_num_threads(1)
    from .pipeline import Generator

    spec = BuildSpec.from_dict(spec_dict)
    _WORKER.update(gen=Generator(spec, device), ds=open_dataset(out, mode="r+"), counts=counts, stop=stop)


def _worker_progress(n: int) -> None:
    _WORKER["counts"].put(n)  # the parent's bar
    if _WORKER["stop"].is_set():
        raise _Abandon


def _run_shard(k: int) -> dict:
    return _compute_and_write(_WORKER["gen"], _WORKER["ds"], k, _worker_progress)


def _compute_and_write(gen, ds: Dataset, k: int, progress=None) -> dict:
    start, stop = ds.spec.shard_range(k)
    t0 = time.perf_counter()
    c0, c1, packed = gen.compute(start, stop - start, progress)
    seconds = time.perf_counter() - t0
    return ds.write_shard(k, c0, c1, packed, _record(gen, stop - start, seconds))


def _record(gen, n: int, seconds: float) -> dict:
    return {"seconds": seconds, "per_sample_seconds": seconds / n, "device": gen.device,
            "host": socket.gethostname(), "rank": int(os.environ.get("RANK", "0")),
            "finished_at": time.time()}


# ------------------------------------------------------------------ driver


def build(spec: BuildSpec, out: str, *, device: str = "auto", workers: int = 1, writers: int | None = None,
          overwrite: bool = False, progress: bool = True, resume_hint: str = "") -> Dataset:
    """Build (or resume) the store at ``out``. Returns the open :class:`Dataset`.

    ``workers``: CPU processes, each computing whole shards (the bar's first line says when
    more would use idle cores). ``writers``: processes that write a one-device build's shards
    (``None``: :func:`default_writers`; 0: threads of this process)."""
    import kernels

    clock = _Phases()
    rank, world, local = join("gloo")
    if workers == 1:  # one process computes: its kernels compile while torch and the robot load
        kernels.preload(rank_device(device, local, world))
    from .devices import resolve_device
    from .pipeline import check_sizes, robot_for

    device = resolve_device(rank_device(device, local, world))
    spec = with_model_digests(spec)
    if workers < 1:
        raise ValueError(f"Expected --workers >= 1. Got {workers}")
    writers = default_writers(device, world) if writers is None else writers
    if writers < 0:
        raise ValueError(f"Expected --writers >= 0. Got {writers}")
    if not main_importable():
        if device == "cpu":
            require_spawnable(workers)
        if writers:
            log.warning("writing with threads: writer processes would run this script again, and a script read "
                        "from standard input (python -) cannot be; run it from a file for writer processes")
            writers = 0
    with contextlib.ExitStack() as held:
        error, todo = None, None
        if rank == 0:
            try:
                _check_writable(out)
                robot = robot_for(spec, "cpu")
                check_sizes(spec, robot, device)
                held.enter_context(_lock(out))  # before anything is deleted or created
                ds = _open_or_create(spec, out, overwrite, robot)
                todo = _todo(ds)
                if spec.urdf and todo:
                    _warn_if_clipped(spec, robot)
            except Exception as exc:  # every rank fails with rank 0's message
                error = exc
        error, todo = broadcast((error, todo), world)
        if error is not None:
            raise error
        if rank > 0:
            ds = open_dataset(out, mode="r+")
        clock.mark("the store and its robot")
        done = _run_rank(spec, ds, out, device=device, workers=workers, writers=writers,
                         todo=todo[rank::world], progress=progress, rank=rank, world=world, clock=clock)
        if world > 1:
            import torch.distributed as dist

            dist.barrier()
            done = len(ds.complete_shards())
        else:
            done += spec.num_shards - len(todo)
    if done < spec.num_shards:
        raise BuildInterrupted(f"stopped with {done}/{spec.num_shards} shards complete; "
                               f"resume with: {resume_hint or 'the same command'}")
    return ds


def _run_rank(spec, ds, out, *, device, workers, writers, todo, progress, rank, world, clock) -> int:
    """Compute and write ``todo`` shards; returns how many completed."""
    from tqdm import tqdm

    done = 0
    initial = 0 if world > 1 else sum(_size(spec, k) for k in range(spec.num_shards)
                                      if k not in todo)
    total = sum(_size(spec, k) for k in todo) if world > 1 else spec.samples
    desc = (f"{spec.robot} {device}" + (f" x {workers} processes" if device == "cpu" and workers > 1 else "")
            + (f", {writers} writer processes" if writers and not (device == "cpu" and workers > 1) else "")
            + (f" rank {rank}/{world}" if world > 1 else ""))
    bar = tqdm(total=total, initial=initial, unit="sample", disable=not progress or rank > 0,
               file=sys.stderr, smoothing=0.1, desc=desc)
    stop = {"now": False}
    cores = min(os.cpu_count() or 1, len(todo))
    if device == "cpu" and workers < cores and progress and rank == 0:
        bar.write(f"{workers} CPU process{'es' if workers > 1 else ''} of {os.cpu_count()} cores: "
                  f"--workers {cores} computes {cores} shards at once")

    def on_sigint(signum, frame):
        if stop["now"]:
            raise KeyboardInterrupt
        stop["now"] = True
        bar.write("interrupt: stopping after the current batch; shards already computed are "
                  "written (Ctrl-C again to abort)")

    old = signal.signal(signal.SIGINT, on_sigint)
    try:
        if device == "cpu" and workers > 1:
            done += _run_workers(spec, ds, out, device=device, workers=workers, todo=todo, bar=bar, stop=stop)
        else:
            done += _run_local(spec, ds, device, todo, bar, stop, writers=writers, clock=clock)
    finally:
        signal.signal(signal.SIGINT, old)
        bar.close()
    return done


def _size(spec: BuildSpec, k: int) -> int:
    a, b = spec.shard_range(k)
    return b - a


def _shard_groups(spec: BuildSpec, todo: list[int], batch: int) -> list[list[int]]:
    """Runs of consecutive shards of ``todo``, each up to ``batch`` samples (one device
    batch; at least one shard): a GPU computes several small shards at its large-batch rate."""
    groups, n = [], 0
    for k in todo:
        size = _size(spec, k)
        if groups and k == groups[-1][-1] + 1 and n + size <= batch:
            groups[-1].append(k)
            n += size
        else:
            groups.append([k])
            n = size
    return groups


def default_writers(device: str, ranks: int = 1) -> int:
    """Writer processes of a device build: on a GPU the shard writes (compression, the read-back
    check, checksums; ~12 ms of one 2-core AMD EPYC core per 1,000 sawyer samples, ~0.3 s per
    1,000 kuka80 ones) would hold the builder's threads, so they get processes of their own, up
    to 8 and leaving two cores, shared among the ``ranks`` builds of one host; on the CPU (where
    computing dominates) none: threads of the builder write."""
    return 0 if device == "cpu" else max(0, min(8, ((os.cpu_count() or 1) - 2) // max(1, ranks)))


def main_importable() -> bool:
    """Whether a process started by ``spawn`` can run this process's ``__main__`` again, as
    spawn does before it runs anything: not a script read from standard input (``python -``,
    whose ``__file__`` is ``'<stdin>'``); a module (``python -m``), a file, ``python -c`` and an
    interactive session can."""
    main = sys.modules.get("__main__")
    if getattr(getattr(main, "__spec__", None), "name", None):
        return True
    path = getattr(main, "__file__", None)
    return path is None or os.path.isfile(os.path.join(mp.process.ORIGINAL_DIR or os.getcwd(), path))


def require_spawnable(workers: int) -> None:
    """Refuses, in one line and before anything starts, ``workers`` > 1 CPU processes that a
    spawned process could not start (:func:`main_importable`)."""
    if workers > 1 and not main_importable():
        raise ValueError(f"workers={workers} starts processes that run this script again, and a script read "
                         "from standard input (python -) cannot be: run it from a file, or with one worker")


def spawnable(asked: int, what: str) -> int:
    """``asked`` processes where ``spawn`` can start them; one (this process does ``what``
    alone, to the same answers) with a warning where it cannot (:func:`main_importable`)."""
    if asked <= 1 or main_importable():
        return asked
    log.warning("%s in this process, not %d processes: a script read from standard input (python -) cannot be run "
                "again by a spawned process; run it from a file for processes", what, asked)
    return 1


def _writer_init(out: str) -> None:
    _die_with_parent()
    signal.signal(signal.SIGINT, signal.SIG_IGN)  # the parent decides when to stop
    _WORKER.update(ds=open_dataset(out, mode="r+"))


def _write_in_worker(k: int, slot: tuple, record: dict) -> dict:
    """Write shard ``k`` from its rows in the builder's shared memory (``slot``: :meth:`_ShardSlots.put`'s)."""
    from multiprocessing import shared_memory

    import numpy as np

    name, arrays = slot
    shm = _WORKER.get("shm")
    if shm is None or shm.name != name:  # attached once (the builder makes one; it unlinks it)
        shm = _WORKER["shm"] = shared_memory.SharedMemory(name=name)
    c0, c1, packed = (np.ndarray(shape, dtype, shm.buf, offset=at) for at, shape, dtype in arrays)
    try:
        return _WORKER["ds"].write_shard(k, c0, c1, packed, record)
    finally:
        del c0, c1, packed  # no view outlives the write: the slot is the builder's again


class _ShardSlots:
    """Where a shard's rows (c0, c1, packed) go to a writer process: ``count`` slots of one
    shard's bytes in shared memory, made with the first shard (its rows' sizes) and unlinked by
    :meth:`close`. A pickled shard through the pool's pipe moved ~250 MB/s on a 2-core AMD EPYC
    (~9 ms a 1,000-sample sawyer shard); a copy here takes a fraction of a millisecond (the same
    hand-off: ~3M samples/s)."""

    def __init__(self, count: int, rows: int):
        self.count, self.rows, self.free = int(count), int(rows), list(range(count))
        self.shm, self.size = None, 0  # made, and a slot's bytes set, with the first shard

    def put(self, arrays) -> tuple[int, tuple]:
        """A free slot holding ``arrays`` (rows of at most ``rows``): ``(slot, (name, layout))``."""
        from multiprocessing import shared_memory

        import numpy as np

        arrays = [np.ascontiguousarray(a) for a in arrays]
        if self.shm is None:
            self.size = sum(self.rows * a[0].nbytes for a in arrays)
            self.shm = shared_memory.SharedMemory(create=True, size=max(1, self.count * self.size))
        slot, layout = self.free.pop(), []
        at = slot * self.size
        for a in arrays:
            np.ndarray(a.shape, a.dtype, self.shm.buf, offset=at)[...] = a
            layout.append((at, a.shape, a.dtype.str))
            at += a.nbytes
        return slot, (self.shm.name, tuple(layout))

    def release(self, slot: int) -> None:
        self.free.append(slot)

    def close(self) -> None:
        if self.shm is not None:
            self.shm.close()
            self.shm.unlink()
            self.shm = None


def _writer_pool(out: str, writers: int):
    """Where shards are written, and how many may wait there: ``writers`` spawned processes
    (each writes whole shards, so no shard has two writers), two shards each; or 4 threads of
    this process for ``writers=0``, 4 shards in all (host memory stays a few shards)."""
    if writers == 0:
        return ThreadPoolExecutor(max_workers=4), 4
    ctx = mp.get_context("spawn")  # not fork: this process holds CUDA and Zarr's I/O thread
    pool = ProcessPoolExecutor(writers, mp_context=ctx, initializer=_writer_init, initargs=(out,))
    for _ in range(writers):  # each submit to a pool with no idle process starts one: all start now
        pool.submit(os.getpid)
    return pool, 2 * writers


def _run_local(spec, ds, device, todo, bar, stop, *, writers: int, clock) -> int:
    from .pipeline import Generator

    slow = float(os.environ.get("FACTORY_SLOW_SHARDS", "0"))  # seconds; for kill tests only
    done = 0

    def progress(n: int) -> None:
        bar.update(n)
        if stop["now"]:
            raise _Abandon

    # the writers start first: their processes' start-up overlaps the generator's (kernels, meshes)
    pool, waiting = _writer_pool(ds.path, writers)
    slots = _ShardSlots(waiting, spec.shard_size) if writers else None

    def submit(k, rows, rec):  # a future, and the slot it holds (None: threads take the rows themselves)
        if slots is None:
            return pool.submit(ds.write_shard, k, *rows, rec), None
        slot, where = slots.put(rows)
        return pool.submit(_write_in_worker, k, where, rec), slot

    def settle(finished) -> int:
        for f in finished:
            held = pending.pop(f)
            if held is not None:
                slots.release(held)
        return _collect(finished)

    pending = {}  # future -> its slot
    with contextlib.ExitStack() as cleanup, pool:
        if slots is not None:
            cleanup.callback(slots.close)  # after the pool's shutdown: no writer reads it any more
        cleanup.callback(clock.mark, "the writers' shutdown")  # the last callback: runs first
        gen = Generator(spec, device)
        clock.mark("writers started and generator set up")
        # compute on the device in this thread; compress and write in the pool, one shard each
        groups = _shard_groups(spec, todo, gen.batch)
        runs = [(spec.shard_range(g[0])[0], sum(_size(spec, k) for k in g)) for g in groups]
        # computed in a thread of their own, up to two runs ahead: the device does not wait while
        # this thread hands the last run to the writers
        results = _ahead(gen.compute_runs(runs, progress))
        with contextlib.closing(results):
            for group, (start, count) in zip(groups, runs):
                end = start + count
                if stop["now"]:
                    break
                try:
                    with clock.waiting("computed rows"):
                        seconds, (c0, c1, packed) = next(results)
                except _Abandon:
                    break
                clock.busy += seconds
                for k in group:
                    time.sleep(slow)
                    a, b = spec.shard_range(k)
                    rec = _record(gen, b - a, seconds * (b - a) / (end - start))
                    while len(pending) >= waiting:
                        with clock.waiting("a free writer"):
                            done += settle(wait(pending, return_when=FIRST_COMPLETED)[0])
                    part = slice(a - start, b - start)
                    future, slot = submit(k, (c0[part], c1[part], packed[part]), rec)
                    pending[future] = slot
            clock.mark("computing and handing off")
            done += settle(wait(pending)[0])
            clock.mark("the last writes")
    log.debug("build of %d shards: %s", done, clock)
    if any(gen.stages.values()):
        log.debug("the compute thread's steps: %s", seconds_text(gen.stages))
    return done


class _Phases:
    """Where a build's time went, for ``factory build -v``: the seconds between successive
    :meth:`mark` calls, the compute thread's busy seconds, and the seconds the builder spent
    waiting on each thing it waits for."""

    def __init__(self):
        self.t, self.spans, self.waits = time.perf_counter(), {}, {}
        self.busy = 0.0  # seconds the compute thread took for its runs (not counting its waits to hand them over)

    def mark(self, phase: str) -> None:
        now = time.perf_counter()
        self.spans[phase], self.t = now - self.t, now

    def waiting(self, what: str):
        return adding_seconds(self.waits, what)

    def __str__(self) -> str:
        waits = "".join(f"; waited {s:.2f} s for {w}" for w, s in self.waits.items())
        return f"{seconds_text(self.spans)}; the compute thread busy {self.busy:.2f} s{waits}"


def _ahead(items, depth: int = 2):
    """``(seconds, item)`` for each of ``items``, iterated in a thread of its own up to ``depth``
    items ahead of the caller; ``seconds``: how long that thread took for the item. What the
    iteration raises is raised here, after the items before it; closing this generator stops the
    thread once the item it is on is done (and closes ``items`` there)."""
    box = queue.Queue(depth)
    closed = threading.Event()

    def put(entry) -> bool:
        while not closed.is_set():
            try:
                box.put(entry, timeout=0.1)
                return True
            except queue.Full:
                continue
        return False

    def run() -> None:
        try:
            t0 = time.perf_counter()
            for item in items:
                if not put((True, (time.perf_counter() - t0, item))):
                    return
                t0 = time.perf_counter()
            put((False, None))
        except BaseException as e:  # noqa: BLE001 -- handed to the caller, raised there
            put((False, e))
        finally:
            getattr(items, "close", lambda: None)()

    thread = threading.Thread(target=run, name="compute", daemon=True)
    thread.start()
    try:
        while True:
            ok, x = box.get()
            if ok:
                yield x
            elif x is None:
                return
            else:
                raise x
    finally:
        closed.set()
        thread.join()


def _collect(futures) -> int:
    """Shards written among ``futures``; a write error is raised (its shard stays unrecorded),
    an abandoned shard is not counted."""
    n = 0
    for f in futures:
        try:
            f.result()
        except _Abandon:
            continue
        n += 1
    return n


def _drain(counts, bar) -> None:
    import queue

    n = 0
    while True:
        try:
            n += counts.get_nowait()
        except queue.Empty:
            break
    bar.update(n)


def _run_workers(spec, ds, out, *, device, workers, todo, bar, stop) -> int:
    """Shards in ``workers`` processes; their batches move the bar, a stop reaches them
    within one batch."""
    ctx = mp.get_context("spawn")
    counts, halt = ctx.Queue(), ctx.Event()
    done = 0
    with ProcessPoolExecutor(workers, mp_context=ctx, initializer=_worker_init,
                             initargs=(spec.to_dict(), out, device, counts, halt)) as pool:
        queue = list(todo)
        pending = set()
        while queue or pending:
            while queue and len(pending) < 2 * workers and not stop["now"]:
                pending.add(pool.submit(_run_shard, queue.pop(0)))
            if not pending:
                break
            finished, pending = wait(pending, timeout=0.5, return_when=FIRST_COMPLETED)
            if stop["now"]:
                halt.set()
            _drain(counts, bar)
            done += _collect(finished)
        _drain(counts, bar)
    return done
