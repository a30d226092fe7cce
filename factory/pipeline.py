"""From sample numbers to bit-packed swept volumes: sampling, FK, certified pads, kernels.

    gen = Generator(spec, device="cuda")
    c0, c1, packed = gen.compute(start=0, count=1000)    # (n, D), (n, D), (n, ceil(V/8))

The one place where robots (torch, pytorch-kinematics) meet kernels (Warp).
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np
import torch
import warp as wp

from kernels import Chain, Grid, LinkMeshes, chain_poses, pack_bits, swept_occupancy
from robots import Robot, UserRobot, chain_arrays, joint_values, link_poses, load_robot, sample_pairs

from .clock import adding_seconds
from .devices import resolve_device
from .spec import GENERATOR, BuildSpec

__all__ = ["Generator", "robot_for", "certified_pad", "kernel_grid", "check_sizes",
           "reach_outside"]


def robot_for(spec: BuildSpec, device: str = "cpu") -> Robot:
    if spec.urdf:
        u = spec.urdf
        if "sha256" in u:
            from robots.urdf import model_digests

            if model_digests(u["path"]) != u["sha256"]:
                raise ValueError(f"{u['path']}: the URDF or its meshes changed since the spec was "
                                 "made: these are not the samples it describes")
        rs = UserRobot(u["path"], u["base"], tuple(u["tip"]), u["shape"], u["voxel"],
                       origin=u.get("origin"), dt=u.get("dt", 5e-3), name=spec.robot)
        return load_robot(rs, device, spec.geometry)
    return load_robot(spec.robot, device, spec.geometry)


def kernel_grid(robot: Robot) -> Grid:
    g = robot.grid
    return Grid(shape=g.shape, voxel=g.voxel, origin=g.origin)


def certified_pad(q: torch.Tensor, levers: torch.Tensor) -> torch.Tensor:
    """Dilation per pose that makes a fixed-step sweep contain the continuous one.

    ``q: (B, T, D)``, ``levers: (D,)`` (m per unit joint motion) -> ``(B, T)`` metres. Between
    steps t and t+1 no point moves farther than ``m_t = sum_j |dq_j| * lever_j``, so every
    point of that segment lies within ``m_t / 2`` of its position at t or t+1; pose t is
    dilated by half the larger bound of its two segments."""
    seg = (q[:, 1:] - q[:, :-1]).abs() @ levers  # (B, T-1)
    zero = torch.zeros_like(seg[:, :1])
    return 0.5 * torch.maximum(torch.cat([seg, zero], 1), torch.cat([zero, seg], 1))


class Generator:
    """Computes samples of one spec on one device. Holds the robot and its Warp meshes."""

    #: links that are their own boxes take the boxes' test (``kernels.LinkMeshes.boxes``);
    #: off for stores, whose volumes are the general test's
    boxes = False

    def __init__(self, spec: BuildSpec, device: str = "cpu", batch: int | None = None):
        if spec.generator != GENERATOR:
            raise ValueError(f"made by generator revision {spec.generator}; this factory computes revision "
                             f"{GENERATOR}, whose voxels can differ: rebuild with --overwrite")
        self.spec = spec
        self.device = resolve_device(device)
        # FK in float64 on every device, rounded to float32 for the kernels: float32 FK differs
        # in its last bits between devices (sin/cos, linspace), and that flipped voxels lying on
        # a cell boundary (17 of 197M on kuka80, H100 against the CPU)
        self.robot = robot_for(spec, "cpu").to(self.device, torch.float64)
        self.grid = kernel_grid(self.robot)
        self.steps = spec.resolve_steps(self.robot.dt)
        self.meshes = LinkMeshes(self.link_geometry(), device=self.device, boxes=self.boxes)
        self.chain = Chain(**dataclasses.asdict(chain_arrays(self.robot)), device=self.device)
        self.levers = torch.as_tensor(self.robot.levers, dtype=torch.float64,
                                      device=self.robot.device)
        per_sample = self.grid.size + self.steps * len(self.meshes) * 64 * 3
        budget = (1 << 29) if self.device != "cpu" else (1 << 26)
        self.batch = batch or max(1, min(4096, budget // per_sample))
        self._rate = None  # samples/s of the last batch (sizes the CPU's next one)
        # seconds ``compute_runs`` spent on each of its steps (on a GPU; ``factory -v build`` prints them)
        self.stages = dict.fromkeys(STAGES, 0.0)
        # whether compute_runs computes the next batch's poses while this one's kernels run
        self.ahead = self.device != "cpu"

    def link_geometry(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """``[(vertices, faces), ...]`` per link, in the link frames: the robot's meshes."""
        return [(m.vertices, m.faces) for m in self.robot.meshes]

    def poses(self, c0, c1) -> tuple[torch.Tensor, torch.Tensor | None]:
        """Link poses ``(B, T, L, 4, 4)`` float32 (and the certified pads) of the motions
        ``c0 -> c1`` (numpy arrays or tensors of joint values)."""
        q = self.robot.interpolate(torch.as_tensor(c0), torch.as_tensor(c1), self.steps)
        P = self.link_poses(q)
        pad = certified_pad(q, self.levers).float().contiguous() if self.spec.certified else None
        return P, pad

    def link_poses(self, q: torch.Tensor) -> torch.Tensor:
        """``robots.link_poses(robot, q).float()`` bit for bit, ``(B, T, L, 4, 4)`` float32: the
        chain's FK in one Warp kernel (``kernels.chain_poses``) on the cosines and sines PyTorch
        computes. Every array is PyTorch's and the kernel runs on PyTorch's current CUDA stream
        (the poses thread's in ``compute_runs``), so its memory is freed and reused in order."""
        B, T, _ = q.shape
        theta = joint_values(self.robot, q).contiguous()
        cos, sin = torch.cos(theta), torch.sin(theta)
        P = torch.empty((B, T, len(self.chain), 4, 4), dtype=torch.float32, device=theta.device)
        world = torch.empty((B * T, self.chain.frames, 4, 4), dtype=torch.float64, device=theta.device)
        stream = wp.stream_from_torch(torch.cuda.current_stream(theta.device)) if theta.is_cuda else None
        chain_poses(self.chain, *(wp.from_torch(x) for x in (theta, cos, sin)),
                    out=wp.from_torch(P.view(B * T, -1, 4, 4), dtype=wp.mat44f),
                    world=wp.from_torch(world, dtype=wp.mat44d), stream=stream)
        return P

    def occupancy(self, c0, c1) -> wp.array:
        """Unpacked ``(B, X, Y, Z)`` uint8 on the device for one batch."""
        P, pad = self.poses(c0, c1)
        if P.is_cuda:
            torch.cuda.synchronize(P.device)  # Warp runs on its own stream
        return swept_occupancy(self.meshes, P, self.grid, self.spec.semantics, pad=pad)

    def compute(self, start: int, count: int, progress=None):
        """Samples ``start .. start+count-1``: ``c0, c1 (n, D) float32``, packed occupancy.

        ``progress(n)`` is called after each batch of ``n`` samples (it may raise to abandon
        the rest). On the CPU a batch is sized to take about ``CPU_BATCH_SECONDS`` (the
        samples do not depend on it), so a progress bar moves and a stop is heard soon."""
        c0, c1 = sample_pairs(self.robot, self.spec.seed, start, count)
        out = np.empty((count, self.grid.packed_size), np.uint8)
        b = 0
        while b < count:
            e = min(count, b + self._next_batch())
            t0 = time.perf_counter()
            occ = self.occupancy(c0[b:e], c1[b:e])
            out[b:e] = pack_bits(occ).numpy()
            self._rate = (e - b) / max(time.perf_counter() - t0, 1e-6)
            if progress is not None:
                progress(e - b)
            b = e
        return c0, c1, out

    def compute_runs(self, runs, progress=None):
        """``compute`` of each ``(start, count >= 1)`` of ``runs`` in turn, each ``(c0, c1, packed)``
        yielded when done. With ``ahead`` (on a GPU) the runs' rows go through the device in
        full batches (:func:`_batches`: one may end a run and start the next, so runs of whole
        shards smaller than a batch keep the batch's rate), and a thread samples and computes the
        poses of the next batch, on a CUDA stream of its own, while this batch's kernels run: the
        device does not wait for the host's FK launches between batches; and a batch's packed
        rows come to the host (:class:`_HostCopies`) while the next batch's kernels run. The
        samples are the same; ``progress(n)`` is called as a batch's rows reach the host."""
        runs = [(int(a), int(n)) for a, n in runs]
        if any(n < 1 for _, n in runs):
            raise ValueError(f"Expected runs of at least one sample. Got {runs}")
        if not self.ahead:
            for start, count in runs:
                yield self.compute(start, count, progress)
            return
        batches = _batches(runs, self.batch)
        if not batches:
            return
        cuda = self.device != "cpu"
        side = torch.cuda.Stream(self.robot.device) if cuda else None
        pairs = {}  # run -> (c0, c1): written by the thread before the main thread asks for them

        def prepare(pieces):
            for r, b, _ in pieces:
                if b == 0:
                    pairs[r] = sample_pairs(self.robot, self.spec.seed, *runs[r])
            c0, c1 = (np.concatenate([pairs[r][j][b:e] for r, b, e in pieces]) for j in (0, 1))
            with torch.cuda.stream(side) if cuda else contextlib.nullcontext():
                P, pad = self.poses(c0, c1)
                ready = torch.cuda.Event() if cuda else None
                if cuda:
                    ready.record(side)
            return P, pad, ready

        outs = {}  # run -> its packed rows, filled batch by batch
        copies = _HostCopies(self.device, (self.batch, self.grid.packed_size))

        def finish(pieces, copy):  # a batch's rows on the host; the runs it completes
            with self._stage("rows to the host"):
                copies.take(copy, [outs[r][b:e] for r, b, e in pieces])
            if progress is not None:
                progress(sum(e - b for _, b, e in pieces))
            return [(*pairs.pop(r), outs.pop(r)) for r, _, e in pieces if e == runs[r][1]]

        with ThreadPoolExecutor(1, thread_name_prefix="poses") as pool, contextlib.closing(copies):
            upcoming, last = pool.submit(prepare, batches[0]), None
            for i, pieces in enumerate(batches):
                with self._stage("the poses"):
                    P, pad, ready = upcoming.result()
                    if i + 1 < len(batches):
                        upcoming = pool.submit(prepare, batches[i + 1])
                    if ready is not None:
                        ready.synchronize()  # this batch's poses only: the next one's FK goes on
                for r, b, _ in pieces:
                    if b == 0:
                        outs[r] = np.empty((runs[r][1], self.grid.packed_size), np.uint8)
                with self._stage("the kernels' launches"):
                    occ = swept_occupancy(self.meshes, P, self.grid, self.spec.semantics, pad=pad)
                    # the copy runs beside the next batch's kernels; it holds the poses until it is done
                    copy = copies.start(pack_bits(occ), keep=(P, pad))
                del P, pad, occ
                done = [] if last is None else finish(*last)
                last = (pieces, copy)
                yield from done
            yield from finish(*last)

    def _stage(self, name: str):
        return adding_seconds(self.stages, name)

    def _next_batch(self) -> int:
        if self.device != "cpu":
            return self.batch
        if self._rate is None:  # a first small batch measures the rate
            return min(self.batch, 4)
        return max(1, min(self.batch, int(self._rate * CPU_BATCH_SECONDS)))


class _HostCopies:
    """Packed batches to the host: on a GPU copied into one of two pinned buffers on a stream of
    its own after the batch's kernels (its own stream: they do not wait for it), so that one
    batch's copy and the host's work on it run while the next batch's kernels do; on the CPU the
    packed rows themselves. ``start`` a batch's copy, ``take`` its rows once the next one's
    kernels are launched; each buffer is taken before it is copied into again."""

    def __init__(self, device: str, shape: tuple[int, int]):
        self.stream = None if device == "cpu" else wp.Stream(device)
        self.buffers = [] if device == "cpu" else [
            wp.empty(shape[0] * shape[1], dtype=wp.uint8, device="cpu", pinned=True) for _ in range(2)]
        self.turn = 0

    def start(self, packed: wp.array, keep=()):
        """The copy of ``packed (n, bytes)``, a device array; ``keep``: what its kernels read,
        held until the copy (after them) is done."""
        if self.stream is None:
            return packed, None, None, keep
        buffer = self.buffers[self.turn]
        self.turn ^= 1
        self.stream.wait_stream(wp.get_stream(packed.device))  # after the kernels that wrote it
        wp.copy(buffer, packed.flatten(), count=packed.size, stream=self.stream)
        return packed, buffer, self.stream.record_event(), keep

    @staticmethod
    def take(copy, outs) -> None:
        """The copied rows into ``outs``: host arrays whose rows, one after another, are ``packed``'s."""
        packed, buffer, event, _ = copy
        if event is None:
            rows = packed.numpy()
        else:
            wp.synchronize_event(event)
            rows = buffer.numpy()[:packed.size].reshape(packed.shape)
        at = 0
        for out in outs:
            out[...] = rows[at:at + len(out)]
            at += len(out)

    def close(self) -> None:
        """Waits for a copy still running (a stopped run), before its buffer goes."""
        if self.stream is not None:
            wp.synchronize_stream(self.stream)


def _batches(runs, batch: int) -> list[list[tuple[int, int, int]]]:
    """The rows of ``runs`` (``(start, count)``), in order, in batches of ``batch`` rows (the last
    one shorter): each batch a list of pieces ``(run, b, e)``, rows ``b .. e-1`` of that run."""
    out, cur, room = [], [], batch
    for r, (_, n) in enumerate(runs):
        b = 0
        while b < n:
            e = min(n, b + room)
            cur.append((r, b, e))
            room -= e - b
            b = e
            if room == 0:
                out.append(cur)
                cur, room = [], batch
    return out + [cur] if cur else out


# ``Generator.stages``: waiting for a batch's poses (sampled and FK'd ahead in a thread), launching its
# kernels, packing and copy, and waiting for that copy and taking its rows
STAGES = ("the poses", "the kernels' launches", "rows to the host")
CPU_BATCH_SECONDS = 2.0  # target time of one CPU batch (progress and stops between batches)
MAX_STEPS = 100_000     # poses per sample
MAX_SHARDS = 1_000_000  # completion records per store


def _free_memory(device: str) -> int:
    if device.startswith("cuda"):
        return int(torch.cuda.mem_get_info(torch.device(device))[0])
    return int(os.sysconf("SC_AVPHYS_PAGES") * os.sysconf("SC_PAGE_SIZE"))


def check_sizes(spec: BuildSpec, robot: Robot, device: str) -> None:
    """Refuse a build whose one sample, or one shard, cannot fit this machine's free memory,
    or whose step or shard count is absurd, before anything is allocated or written."""
    steps = spec.resolve_steps(robot.dt)
    if steps > MAX_STEPS:
        raise ValueError(f"{steps:,} poses per sample (--dt/--steps); at most {MAX_STEPS:,}")
    if spec.num_shards > MAX_SHARDS:
        raise ValueError(f"{spec.num_shards:,} shards; at most {MAX_SHARDS:,}: pass a larger --shard-size")
    g = robot.grid
    voxels = int(np.prod(g.shape))
    packed = (voxels + 7) // 8
    links = len(robot.meshes)
    # one sample on the device: its grid, its poses (float64 FK, float32 copies) and the
    # sparse launch's per-item arrays; one shard on the host: its packed grids
    sample = voxels + packed + steps * links * (16 * 12 + 64 * 3)
    shard = spec.shard_size * (packed + 8 * robot.dof)
    free = _free_memory(device)
    for what, need, where in (("one sample", sample, device), ("one shard", shard, "cpu")):
        have = free if where == device else _free_memory("cpu")
        if need > have:
            raise ValueError(f"{what} needs {need / 2**30:.1f} GiB ({g.shape[0]}x{g.shape[1]}x{g.shape[2]} "
                             f"voxels, {steps:,} poses of {links} links, {spec.shard_size:,} samples a shard); "
                             f"{where} has {have / 2**30:.1f} GiB free")


def reach_outside(spec: BuildSpec, robot: Robot, count: int = 64):
    """How many of the first ``count`` sweeps reach outside the grid (where the grid clips
    them), and the box their links span: ``(outside, count, lo, hi)`` (metres). Exact at the
    steps: a link's extreme points are vertices of its convex hull."""
    robot = robot.to("cpu", torch.float64)
    hulls = [torch.as_tensor(m.convex_hull.vertices, dtype=torch.float64) for m in robot.meshes]
    g = kernel_grid(robot)
    glo = np.asarray(g.origin)
    ghi = glo + np.asarray(g.shape) * g.voxel
    count, steps = min(count, spec.samples), spec.resolve_steps(robot.dt)
    c0, c1 = sample_pairs(robot, spec.seed, 0, count)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    outside = 0
    for b in range(0, count, 8):
        q = robot.interpolate(torch.from_numpy(c0[b:b + 8]), torch.from_numpy(c1[b:b + 8]), steps)
        P = link_poses(robot, q)                                              # (B, T, L, 4, 4)
        pts = torch.cat([P[:, :, k, :3, :3] @ hulls[k].T + P[:, :, k, :3, 3:] for k in range(len(hulls))], 3)
        smin, smax = pts.amin((1, 3)).numpy(), pts.amax((1, 3)).numpy()     # (B, 3)
        outside += int(((smin < glo) | (smax > ghi)).any(1).sum())
        lo, hi = np.minimum(lo, smin.min(0)), np.maximum(hi, smax.max(0))
    return outside, count, lo, hi
