"""Streaming swept-volume stores into torch.

    train = StoreStream("datasets/sawyer.zarr", "train", seed=0)   # IterableDataset
    loader = DataLoader(train, batch_size=100, num_workers=2, collate_fn=collate)
    for x, packed, rows in loader:            # x (B, 2*dof) float32, packed (B, nbytes) uint8
        y = unpack_bits_torch(packed.to("cuda"), voxels)          # (B, V) float32 on the GPU

or, when the packed split fits in GPU memory (100k sawyer grids are 220 MB),
``DeviceSplit`` loads it once and serves shuffled batches without leaving the device.

Inputs: each joint is mapped linearly from its limits [lower, upper] to [-1, 1]; the input of
a pair is (norm(c0), norm(c1)). Every preset's joints have finite limits; linear scaling keeps
a prismatic joint's metres and a revolute joint's radians on one scale, and it is invertible.

Order: an epoch's order depends only on (seed, epoch): whole read units (a shard where the
store is sharded, else a chunk: one Zarr call each, which costs more than its bytes) are dealt
to (rank, worker) streams, their order is shuffled, and samples are shuffled within a buffer
of ``buffer_chunks`` units. Every training sample appears exactly once per epoch across all
workers and ranks. Ranks may get a few samples more or fewer; the trainer steps them together
with DDP's ``Join`` (uneven inputs).
"""

from __future__ import annotations

import copy

import numpy as np
import torch
from torch.utils.data import IterableDataset, get_worker_info

from factory.distributed import rank_world
from factory.store import Dataset, StoreError, open_dataset

__all__ = ["StoreStream", "DeviceSplit", "collate", "unpack_bits_torch", "normalizer", "joint_normalizer",
           "open_for_training"]


def open_for_training(path: str) -> Dataset:
    """Open a store for training; one-line errors for a non-store or an unfinished build."""
    ds = open_dataset(path)
    done, total = len(ds.complete_shards()), ds.spec.num_shards
    if done < total:
        raise StoreError(f"{path}: the build is not finished ({done} of {total} shards done); "
                         f"finish it with `factory build` (it resumes) before training")
    return ds


def normalizer(ds: Dataset) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, scale)`` with ``x = (q - offset) * scale`` in [-1, 1] per joint of the store's robot."""
    return joint_normalizer(ds.robot.lower, ds.robot.upper)


def joint_normalizer(lower, upper) -> tuple[np.ndarray, np.ndarray]:
    """``(offset, scale)`` float32 with ``x = (q - offset) * scale`` mapping joint limits
    ``[lower, upper]`` to [-1, 1] (what every network of this package is fed)."""
    lo, hi = np.asarray(lower, np.float32), np.asarray(upper, np.float32)
    return 0.5 * (lo + hi), 2.0 / np.maximum(hi - lo, 1e-9)


def unpack_bits_torch(packed: torch.Tensor, voxels: int, dtype=torch.float32) -> torch.Tensor:
    """``(B, nbytes)`` uint8 (MSB first, as the store writes) -> ``(B, voxels)`` ``dtype``
    (float32 unless told), on the tensor's device."""
    shifts = torch.arange(7, -1, -1, device=packed.device, dtype=torch.uint8)
    bits = (packed.unsqueeze(-1) >> shifts) & 1
    return bits.reshape(packed.shape[0], -1)[:, :voxels].to(dtype)


def pack_bits_torch(bits: torch.Tensor) -> torch.Tensor:
    """``(B, voxels)`` 0/1 (any dtype) -> ``(B, ceil(voxels / 8))`` uint8, MSB first: the store's
    packing (``np.packbits``), on the tensor's device; :func:`unpack_bits_torch` undoes it."""
    nbytes = -(-bits.shape[1] // 8)
    b = torch.nn.functional.pad(bits.to(torch.uint8), (0, 8 * nbytes - bits.shape[1]))
    shifts = torch.arange(7, -1, -1, device=bits.device, dtype=torch.uint8)
    return (b.view(len(b), nbytes, 8) << shifts).sum(-1, dtype=torch.uint8)


def _split_range(ds: Dataset, split: str, limit: int | None = None) -> range:
    """The rows of ``split``; ``limit``: only its first ``limit`` (a training-set size)."""
    train, ev = ds.split()
    if split not in ("train", "eval"):
        raise ValueError(f"Expected split 'train' or 'eval'. Got {split!r}")
    rows = train if split == "train" else ev
    if limit is not None:
        if not 1 <= limit <= len(rows):
            raise ValueError(f"Expected a {split} size in [1, {len(rows)}] (the store's {split} split). "
                             f"Got {limit}")
        rows = range(rows.start, rows.start + limit)
    return rows


class StoreStream(IterableDataset):
    """Samples of one split of a store, read chunk by chunk (the store's read unit).

    Yields ``(x, packed, row)``: ``x (2*dof,)`` float32 normalized (c0, c1), ``packed
    (nbytes,)`` uint8, and the sample's row in the store. Call :meth:`set_epoch` before each
    epoch (as with DistributedSampler)."""

    def __init__(self, path: str, split: str = "train", seed: int = 0, *, shuffle: bool = True,
                 limit: int | None = None, buffer_chunks: int = 8, rank: int | None = None, world: int | None = None):
        ds = open_for_training(path)
        self.path, self.split, self.seed, self.shuffle = path, split, seed, shuffle
        self.buffer_chunks = buffer_chunks
        self.rows = _split_range(ds, split, limit)
        # the read unit: a whole shard is one Zarr call (and read 3x faster than its chunks
        # one call each); chunks where the store is not sharded
        shards = getattr(ds.occupancy, "shards", None)
        self.chunk = int((shards or ds.occupancy.chunks)[0])
        self.voxels = int(np.prod(ds.grid_shape))
        self.nbytes = int(ds.occupancy.shape[1])  # one packed grid
        self.offset, self.scale = normalizer(ds)
        r, w = rank_world()
        self.rank, self.world = (r if rank is None else rank), (w if world is None else world)
        # the epoch in shared memory: persistent DataLoader workers (device_batches) keep their
        # copy of the stream across epochs and read it from there
        self._epoch = torch.zeros(1, dtype=torch.int64).share_memory_()
        self.batch = None  # see batched()
        self._ds = None
        self._loaders = {}

    def __getstate__(self):  # what a worker gets: no loaders (nor their worker processes)
        return {**self.__dict__, "_loaders": {}}

    @property
    def epoch(self) -> int:
        return int(self._epoch[0])

    def set_epoch(self, epoch: int) -> None:
        self._epoch[0] = epoch

    def chunks(self) -> list[tuple[int, int]]:
        """Row ranges ``[a, b)`` of the split, one per read unit it touches."""
        lo, hi = self.rows.start, self.rows.stop
        out = []
        for c in range(lo // self.chunk, -(-hi // self.chunk)):
            a, b = max(lo, c * self.chunk), min(hi, (c + 1) * self.chunk)
            if a < b:
                out.append((a, b))
        return out

    def rank_chunks(self, epoch: int) -> list[tuple[int, int]]:
        """This rank's chunks for ``epoch``: every ``world``-th chunk of a shuffled order."""
        chunks = self.chunks()
        order = np.arange(len(chunks))
        if self.shuffle:
            order = np.random.default_rng([self.seed, epoch]).permutation(len(chunks))
        return [chunks[i] for i in order[self.rank::self.world]]

    def __len__(self) -> int:
        return sum(b - a for a, b in self.rank_chunks(self.epoch))

    def _groups(self):
        """This worker's samples as shuffled arrays, one buffer of chunks at a time."""
        info = get_worker_info()
        wid, nw = (info.id, info.num_workers) if info else (0, 1)
        if self._ds is None:
            self._ds = open_dataset(self.path)
            self._records = self._ds.records()
        mine = self.rank_chunks(self.epoch)[wid::nw]
        rng = np.random.default_rng([self.seed, self.epoch, self.rank, wid])
        # units per shuffle buffer, at most ~64 MB of packed grids (an 80^3 shard is 64 MB)
        step = max(1, min(self.buffer_chunks, (64 << 20) // (self.chunk * self.nbytes)))
        for g in range(0, len(mine), step):
            group = mine[g:g + step]
            # every read unit checked against its shard's checksum as it is read
            parts = [self._ds.verified_rows(a, b, self._records) for a, b in group]
            occ = np.concatenate([p[2] for p in parts])
            rows = np.concatenate([np.arange(a, b) for a, b in group])
            c0, c1 = (np.concatenate([p[i] for p in parts]) for i in (0, 1))
            x = np.concatenate([(c0 - self.offset) * self.scale, (c1 - self.offset) * self.scale], 1)
            if self.shuffle:
                order = rng.permutation(len(x))
                x, occ, rows = x[order], occ[order], rows[order]
            yield x, occ, rows

    def __iter__(self):
        if self.batch is None:
            for x, occ, rows in self._groups():
                for i in range(len(x)):
                    yield torch.from_numpy(x[i]), torch.from_numpy(occ[i]), int(rows[i])
            return
        # whole batches of consecutive samples (what a DataLoader would collate), without a
        # Python object per sample; the rest of a buffer opens the next batch
        B, rest = self.batch, None
        for group in self._groups():
            if rest is not None:
                group = tuple(np.concatenate([r, g]) for r, g in zip(rest, group))
            full = len(group[0]) // B * B
            for i in range(0, full, B):
                yield tuple(torch.from_numpy(a[i:i + B]) for a in group)
            rest = tuple(a[full:] for a in group)
        if rest is not None and len(rest[0]):
            yield tuple(torch.from_numpy(a) for a in rest)

    def batched(self, batch: int) -> StoreStream:
        """The same stream yielding ``(x, packed, rows)`` batches of ``batch`` samples: the
        batches a ``DataLoader(stream, batch_size=batch)`` makes, much faster."""
        other = copy.copy(self)  # shares the epoch
        other.batch = batch
        other._loaders = {}
        return other

    def device_batches(self, device, batch: int, workers: int = 0, group_bytes: int | None = None):
        """``(x, y, rows)`` batches of this epoch through a DataLoader with ``workers``
        processes: ``x (B, 2*dof)`` and ``y (B, V)`` float32 unpacked on ``device``.

        Workers hand over groups of whole batches (about ``group_bytes`` packed; default 4 MB
        on CUDA, and on the CPU, where the unpacking is the cost, one batch): a hand-over costs
        the main process about the same whatever its size, and one per batch of 100 held eight
        workers near the paper network's step rate (``factory bench --train`` measures
        both). Each worker's batches are those of :meth:`batched`; only the interleaving of
        workers is coarser."""
        from torch.utils.data import DataLoader

        cuda = torch.device(device).type == "cuda"
        if group_bytes is None:
            group_bytes = (4 << 20) if cuda and workers else 0
        per = batch * max(1, group_bytes // (self.nbytes * batch))
        key = (per, workers, cuda)
        if key not in self._loaders:  # workers persist across epochs: no start-up per epoch
            self._loaders[key] = DataLoader(self.batched(per), batch_size=None, num_workers=workers,
                                            pin_memory=cuda, persistent_workers=workers > 0)
        for xg, packed, rows in self._loaders[key]:
            xg = xg.to(device, non_blocking=True)
            yg = unpack_bits_torch(packed.to(device, non_blocking=True), self.voxels)
            for b in range(0, len(xg), batch):
                yield xg[b:b + batch], yg[b:b + batch], rows[b:b + batch]


def collate(items):
    x, occ, rows = zip(*items)
    return torch.stack(x), torch.stack(occ), torch.as_tensor(rows)


class DeviceSplit:
    """A whole split loaded once onto ``device`` (packed), served as shuffled batches.

    ``for x, y, rows in split.batches(100, epoch)``: ``x (B, 2*dof)``, ``y (B, V)`` float32
    unpacked on the device, and the store rows (on the CPU). Order depends only on (seed, epoch,
    rank); ranks get disjoint slices."""

    def __init__(self, path: str, split: str, device, seed: int = 0, *, rank: int | None = None,
                 world: int | None = None, limit: int | None = None):
        ds = open_for_training(path)
        rows = _split_range(ds, split, limit)
        self.voxels = int(np.prod(ds.grid_shape))
        offset, scale = normalizer(ds)
        c0, c1, packed = ds.verified_rows(rows.start, rows.stop)  # every shard's checksum
        x = np.concatenate([(c0 - offset) * scale, (c1 - offset) * scale], 1)
        self.x = torch.from_numpy(x).to(device)
        self.packed = torch.from_numpy(packed).to(device)
        self.start = rows.start
        self.seed = seed
        # unpacked float32 targets per gather, rounded down to whole batches: on CUDA a block
        # of batches pays the launches of one (its rate: factory bench --train); on the CPU
        # one batch at a time measured 2x faster (a 64 MB block leaves the cache)
        self.block_bytes = (64 << 20) if self.x.device.type == "cuda" else 0
        r, w = rank_world()
        self.rank, self.world = (r if rank is None else rank), (w if world is None else world)

    def __len__(self) -> int:
        return len(range(self.rank, len(self.x), self.world))

    def batches(self, batch: int, epoch: int | None = None):
        n = len(self.x)
        if epoch is None:
            order = torch.arange(n)
        else:
            g = torch.Generator().manual_seed(int(self.seed) * 1_000_003 + int(epoch))
            order = torch.randperm(n, generator=g)
        rows_all = order[self.rank::self.world]
        mine = rows_all.to(self.x.device)
        # gather and unpack several batches at once (a handful of launches per block, not per
        # batch); blocks hold whole batches, so the batches are those of a per-batch loop
        per = max(1, self.block_bytes // (4 * self.voxels) // batch) * batch
        for s in range(0, len(mine), per):
            blk = mine[s:s + per]
            xs, ys = self.x[blk], unpack_bits_torch(self.packed[blk], self.voxels)
            rows = rows_all[s:s + per] + self.start  # on the host: reading them costs no wait on the device
            for b in range(0, len(blk), batch):
                yield xs[b:b + batch], ys[b:b + batch], rows[b:b + batch]

    @staticmethod
    def fits(path: str, device, fraction: float = 0.4, samples: int | None = None) -> bool:
        """Whether the packed store (or ``samples`` of it) takes under ``fraction`` of the
        device's free memory (0.4: a 10M-sample sawyer store, 22 GB, trains from an 80 GB
        card's memory, and the rest keeps 60 % for the model, its batches and the eval split)."""
        ds = open_dataset(path)
        need = ds.occupancy.nbytes + 2 * ds.c0.nbytes
        if samples is not None:
            need = need * min(samples, len(ds)) // len(ds)
        dev = torch.device(device)
        if dev.type == "cuda":
            free, _ = torch.cuda.mem_get_info(dev)
            return need < fraction * free
        return need < (1 << 30)
