"""The dataset store: a Zarr v3 group, written whole shard by whole shard.

Layout (N samples, D joints, V voxels, S shards)::

    attrs            spec, robot (joints, limits, grid, model source), split, software
    c0, c1           (N, D) float32           dims (sample, joint)
    occupancy        (N, ceil(V/8)) uint8     dims (sample, byte); bits MSB first, voxels C order
    shard_union      (S, ceil(V/8)) uint8     OR of each shard's grids (space usage)
    records/KKKKKK.json                       completion record of shard K, written atomically

A shard's data is written by exactly one writer (Zarr loses data when two write one shard);
its record is written only after the data has been read back and its checksum matched.
Reading::

    ds = open_dataset("datasets/sawyer.zarr")
    ds.occupancy_grids(slice(0, 8))      # (8, X, Y, Z) bool
"""

from __future__ import annotations

import hashlib
import json
import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import fsspec
import numpy as np
import zarr

from .files import atomic_write_bytes
from .spec import BuildSpec, StoreRobot

__all__ = ["Dataset", "StoreError", "create_store", "open_dataset", "store_kind", "shard_checksum",
           "FORMAT_VERSION"]

FORMAT_VERSION = 1


class StoreError(ValueError):
    """A path that is not a usable dataset store; the message says why."""


def _is_url(path: str) -> bool:
    return "://" in str(path)


def _fs(path: str):
    return fsspec.core.url_to_fs(str(path)) if _is_url(path) else (None, str(path))


def _sha256(*arrays: np.ndarray) -> str:
    h = hashlib.sha256()
    for a in arrays:
        h.update(np.ascontiguousarray(a).tobytes())
    return h.hexdigest()


def shard_checksum(c0: np.ndarray, c1: np.ndarray, occ: np.ndarray) -> str:
    return _sha256(c0, c1, occ)


_EMPTY = 2**64 - 1  # a shard index's offset and size of an inner chunk never written


def _row_layout(arr: zarr.Array) -> tuple[int, int] | None:
    """``(rows a shard, rows an inner chunk)`` of an array laid out as :func:`create_store` lays
    c0, c1 and occupancy: sharded along its rows alone, each inner chunk little-endian bytes
    compressed by zstd, the index (offset and size of each, then its crc32c) at the shard's end.
    :func:`_read_rows` decodes that layout itself; ``None`` for any other (Zarr reads it)."""
    try:  # the metadata as Zarr 3.1-3.4 spell it; any other spelling: Zarr reads the array
        from zarr.codecs import BytesCodec, Crc32cCodec, ShardingCodec, ZstdCodec

        codecs = arr.metadata.codecs
        if len(codecs) != 1 or not isinstance(codecs[0], ShardingCodec) or arr.ndim != 2:
            return None
        sc = codecs[0]
        if (str(getattr(sc.index_location, "value", sc.index_location)) != "end"
                or [type(c) for c in sc.codecs] != [BytesCodec, ZstdCodec]
                or [type(c) for c in sc.index_codecs] != [BytesCodec, Crc32cCodec]
                or sc.chunk_shape[1] != arr.shape[1] or arr.shards[1] != arr.shape[1]
                or arr.shards[0] % sc.chunk_shape[0]
                or str(getattr(sc.codecs[0].endian, "value", "little")) != "little"):
            return None
        return int(arr.shards[0]), int(sc.chunk_shape[0])
    except (ImportError, AttributeError, TypeError, IndexError):
        return None


def _chunk_file(root: str, name: str, arr: zarr.Array, k: int) -> Path:
    """The file of chunk (or shard) ``(k, 0)`` of array ``name`` of a local store."""
    return Path(root) / name / arr.metadata.encode_chunk_key((k, 0))


def _read_rows(root: str, name: str, arr: zarr.Array, lo: int, hi: int, *, layout: tuple[int, int]) -> np.ndarray:
    """Rows ``[lo, hi)`` of a local array of :func:`_row_layout`'s ``layout``, every shard file
    read and its inner chunks decoded in a thread of a pool: Zarr's codec pipeline costs ~1 ms an
    inner chunk (a 10M-sample store has 300,000), this ~0.1. Equal to ``arr[lo:hi]``: a shard or
    inner chunk not written reads as the fill value; a shard that does not decode raises (the
    caller reads it with Zarr to name it)."""
    from numcodecs import Zstd

    per, inner = layout
    fill = arr.metadata.fill_value  # zeros: calloc's pages, not written twice (a 10M split is 22 GB)
    shape = (hi - lo, arr.shape[1])
    out = np.zeros(shape, arr.dtype) if fill == 0 else np.full(shape, fill, arr.dtype)
    n, zstd, dtype = per // inner, Zstd(), np.dtype(arr.dtype).newbyteorder("<")

    def shard(k: int) -> None:
        try:
            buf = _chunk_file(root, name, arr, k).read_bytes()
        except FileNotFoundError:
            return
        index = np.frombuffer(buf, "<u8", count=2 * n, offset=len(buf) - 4 - 16 * n).reshape(n, 2)
        for i, (off, size) in enumerate(index.tolist()):
            r0 = k * per + i * inner
            a, r1 = max(r0, lo), min(r0 + inner, hi, arr.shape[0])  # the chunk's rows [a, r1) asked for
            if off == _EMPTY or r1 <= a:
                continue
            rows = np.frombuffer(zstd.decode(buf[off:off + size]), dtype).reshape(inner, -1)
            out[a - lo:r1 - lo] = rows[a - r0:r1 - r0]

    _each(shard, range(lo // per, -(-hi // per)))
    return out


def _write_rows(root: str, name: str, arr: zarr.Array, lo: int, data: np.ndarray, *,
                layout: tuple[int, int]) -> None:
    """Write ``data`` as rows ``[lo, lo + len(data))`` of a local array of :func:`_row_layout`'s
    ``layout``, whole shards (``lo`` a shard's first row; the last may end at the array's end):
    each shard's file as Zarr writes it, byte for byte (the same zstd frames of the inner chunks
    in row order, one of the fill value (zero bits) left out, the index and its crc32c; a shard with
    none: no file), without Zarr's codec pipeline (~1 ms an inner chunk, mostly Python that holds
    the GIL). Each file is written to a temporary beside it and renamed over it, as Zarr does."""
    import google_crc32c
    from numcodecs import Zstd

    per, inner = layout
    if lo % per or len(data) % per and lo + len(data) != arr.shape[0]:
        raise ValueError(f"Expected whole shards of {per} rows of {name}. Got rows [{lo}, {lo + len(data)})")
    zstd_codec = arr.metadata.codecs[0].codecs[1]
    zstd = Zstd(level=zstd_codec.level, checksum=zstd_codec.checksum)
    dtype = np.dtype(arr.dtype).newbyteorder("<")
    data = np.ascontiguousarray(data, dtype)
    for k in range(lo // per, -(-(lo + len(data)) // per)):
        index = np.full((per // inner, 2), _EMPTY, "<u8")
        frames, at = [], 0
        for i in range(per // inner):
            r0 = k * per + i * inner
            block = data[r0 - lo:min(r0 + inner, arr.shape[0]) - lo]
            if not len(block):
                break
            if len(block) < inner:  # the array's last chunk: Zarr pads it with the fill value
                block = np.concatenate([block, np.zeros((inner - len(block), block.shape[1]), block.dtype)])
            if not block.view(np.uint8).any():  # Zarr writes no chunk of the fill value (bit for bit)
                continue
            frame = zstd.encode(block)
            frames.append(frame)
            index[i] = at, len(frame)
            at += len(frame)
        path = _chunk_file(root, name, arr, k)
        if not frames:
            path.unlink(missing_ok=True)
            continue
        raw = index.tobytes()
        _replace_file(path, [*frames, raw, np.array([google_crc32c.value(raw)], "<u4").tobytes()])


def _zero_fill(arr: zarr.Array) -> bool:
    """Whether the array's fill value is all zero bits (as create_store makes them): then a chunk
    Zarr leaves out as the fill value is one of zero bytes."""
    fill = np.asarray(arr.metadata.fill_value, arr.dtype).reshape(1)
    return not fill.view(np.uint8).any()


def _replace_file(path: Path, parts: list) -> None:
    """``parts`` joined into ``path``, through a temporary beside it renamed over it (as Zarr's
    local store writes)."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.{os.getpid()}.partial")
    try:
        with open(tmp, "wb") as f:
            f.writelines(parts)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def _row_chunk_codec(arr: zarr.Array):
    """The zstd codec (numcodecs') of an array laid out as :func:`create_store` lays
    ``shard_union``: 2-D uint8, one row a chunk, no shards, the row's bytes compressed by zstd;
    ``None`` for any other (Zarr writes it)."""
    try:
        from numcodecs import Zstd
        from zarr.codecs import BytesCodec, ZstdCodec

        codecs = arr.metadata.codecs
        if (arr.ndim != 2 or arr.dtype != np.uint8 or tuple(arr.chunks) != (1, arr.shape[1])
                or getattr(arr, "shards", None) or [type(c) for c in codecs] != [BytesCodec, ZstdCodec]):
            return None
        return Zstd(level=codecs[1].level, checksum=codecs[1].checksum)
    except (ImportError, AttributeError, TypeError, IndexError):
        return None


def _each(fn, items) -> list:
    """``[fn(x) for x in items]``, in a thread pool where there is more than one."""
    if len(items) < 2:
        return [fn(x) for x in items]
    with ThreadPoolExecutor(_threads()) as pool:
        return list(pool.map(fn, items))


def _threads() -> int:
    return min(16, os.cpu_count() or 1)


def _vouched(union: np.ndarray, record: dict) -> np.ndarray | None:
    """A shard's stored union if it is the one its completion record vouches for, else None."""
    return union if _sha256(union) == record.get("union_sha256") else None


def _put_atomic(root: str, key: str, data: bytes) -> None:
    fs, base = _fs(root)
    if fs is None:
        atomic_write_bytes(Path(base) / key, data)  # a record is either absent or whole
    else:
        fs.pipe_file(f"{base}/{key}", data)  # single-object puts are atomic on object stores


def _list_records(root: str) -> dict[int, dict]:
    fs, base = _fs(root)
    out = {}
    if fs is None:
        folder = Path(base) / "records"
        names = [p.name for p in folder.glob("*.json")] if folder.exists() else []
        read = lambda n: (folder / n).read_bytes()  # noqa: E731
    else:
        try:
            names = [Path(p).name for p in fs.ls(f"{base}/records", detail=False)]
        except FileNotFoundError:
            names = []
        read = lambda n: fs.cat_file(f"{base}/records/{n}")  # noqa: E731
    for n in names:
        if n.endswith(".json") and n[:-5].isdigit():
            try:
                out[int(n[:-5])] = json.loads(read(n))
            except (json.JSONDecodeError, OSError):
                continue  # unreadable record: the shard counts as not done
    return out


@dataclass
class Dataset:
    """An open store. ``spec`` is the :class:`BuildSpec`; ``attrs`` all attributes."""

    path: str
    group: zarr.Group
    _arrays: dict = field(default_factory=dict, init=False, repr=False, compare=False)

    def array(self, name: str) -> zarr.Array:
        """The group's array ``name``, opened once (each lookup reads its metadata)."""
        if name not in self._arrays:
            self._arrays[name] = self.group[name]
        return self._arrays[name]

    @property
    def attrs(self) -> dict:
        return dict(self.group.attrs)

    @property
    def spec(self) -> BuildSpec:
        return BuildSpec.from_dict(self.attrs["spec"])

    @property
    def robot(self) -> StoreRobot:
        """The robot and grid of the samples (the ``robot`` attribute as a value)."""
        return StoreRobot.from_attrs(self.attrs["robot"])

    @property
    def grid_shape(self) -> tuple[int, int, int]:
        return self.robot.shape

    @property
    def c0(self) -> zarr.Array:
        return self.array("c0")

    @property
    def c1(self) -> zarr.Array:
        return self.array("c1")

    @property
    def occupancy(self) -> zarr.Array:
        return self.array("occupancy")

    def __len__(self) -> int:
        return self.spec.samples

    def rows(self, name: str, lo: int, hi: int) -> np.ndarray:
        """Rows ``[lo, hi)`` of array ``name`` (c0, c1 or occupancy), from any row: decoded here
        shard by shard in threads where the store is local and laid out as :func:`create_store`
        writes it, else by Zarr. The same values either way."""
        arr = self.array(name)
        layout = None if _is_url(self.path) else _row_layout(arr)
        if layout is None:
            return arr[lo:hi]
        return _read_rows(self.path, name, arr, lo, hi, layout=layout)

    def _put_rows(self, name: str, lo: int, rows: np.ndarray) -> None:
        """Rows ``[lo, lo + len(rows))`` of array ``name``, whole shards: encoded here where the
        store is local and laid out as :func:`create_store` writes it, else by Zarr. The same
        files either way."""
        arr = self.array(name)
        layout = None if _is_url(self.path) or not _zero_fill(arr) else _row_layout(arr)
        if layout is None:
            arr[lo:lo + len(rows)] = rows
        else:
            _write_rows(self.path, name, arr, lo, np.asarray(rows, arr.dtype), layout=layout)

    def _put_union(self, k: int, union: np.ndarray) -> None:
        """Row ``k`` of ``shard_union``, one chunk a row: its file written here as Zarr writes it
        (the row's zstd frame; none for a row of zeros) where the store is local and laid out as
        :func:`create_store` lays it, else by Zarr."""
        arr = self.array("shard_union")
        zstd = None if _is_url(self.path) or not _zero_fill(arr) else _row_chunk_codec(arr)
        if zstd is None:
            arr[k] = union
            return
        path = _chunk_file(self.path, "shard_union", arr, k)
        row = np.asarray(union, arr.dtype)
        if not row.any():
            path.unlink(missing_ok=True)
        else:
            _replace_file(path, [zstd.encode(np.ascontiguousarray(row))])

    def records(self) -> dict[int, dict]:
        return _list_records(self.path)

    def complete_shards(self) -> list[int]:
        return sorted(k for k in self.records() if 0 <= k < self.spec.num_shards)

    @property
    def is_complete(self) -> bool:
        return len(self.complete_shards()) == self.spec.num_shards

    def occupancy_grids(self, index) -> np.ndarray:
        """Unpacked grids for ``index`` (an int or slice): ``(n, X, Y, Z)`` bool."""
        from kernels import unpack_bits

        packed = np.atleast_2d(self.occupancy[index])
        return unpack_bits(packed, self.grid_shape)

    def split(self) -> tuple[range, range]:
        """(train, eval) sample ranges (:meth:`BuildSpec.split_ranges`)."""
        return self.spec.split_ranges()

    def write_shard(self, k: int, c0: np.ndarray, c1: np.ndarray, packed: np.ndarray,
                    record: dict) -> dict:
        """Write shard ``k`` whole, read it back, then write its completion record."""
        start, stop = self.spec.shard_range(k)
        if len(c0) != stop - start:
            raise ValueError(f"Expected {stop - start} samples for shard {k}. Got {len(c0)}")
        union = np.bitwise_or.reduce(packed, axis=0)
        try:
            # a damaged shard of an earlier attempt must not be read during this write (a
            # partial write of a sharded array merges with what is there): delete it first
            self._delete_shard(k)
            for name, rows in (("c0", c0), ("c1", c1), ("occupancy", packed)):
                self._put_rows(name, start, rows)
            self._put_union(k, union)
            digest = shard_checksum(c0, c1, packed)
            back = shard_checksum(*(self.rows(name, start, stop) for name in ("c0", "c1", "occupancy")))
        except OSError as exc:  # full disk, lost permissions, a vanished mount
            raise StoreError(f"{self.path}: writing shard {k} failed ({exc.strerror or exc}); it is "
                             "not marked complete, completed shards are kept: make room and rerun "
                             "to resume") from exc
        if back != digest:
            raise OSError(f"shard {k}: data read back does not match what was written")
        record = {"shard": k, "start": start, "stop": stop, "sha256": digest,
                  "union_sha256": _sha256(union), **record}
        _put_atomic(self.path, f"records/{k:06d}.json", json.dumps(record).encode())
        return record

    def verified_rows(self, a: int, b: int, records: dict | None = None):
        """``(c0, c1, packed)`` of rows ``[a, b)``, read as the whole shards that hold them,
        each checked against its completion record (``StoreError`` naming a shard that is
        unrecorded or whose checksum does not match)."""
        records = self.records() if records is None else records
        if b <= a:
            d, n = self.c0.shape[1], self.occupancy.shape[1]
            return np.zeros((0, d), np.float32), np.zeros((0, d), np.float32), np.zeros((0, n), np.uint8)
        k0, k1 = self.spec.shard_of(a), self.spec.shard_of(b - 1)
        lo, hi = self.spec.shard_range(k0)[0], self.spec.shard_range(k1)[1]
        try:  # one read an array (its shards concurrently), then every shard's checksum
            c0, c1, occ = (self.rows(name, lo, hi) for name in ("c0", "c1", "occupancy"))
        except Exception:  # some shard too damaged to decode: read them one by one to name it
            c0 = None
        if c0 is not None:
            def good(k: int) -> bool:
                s0, s1 = (x - lo for x in self.spec.shard_range(k))
                rec = records.get(k)
                return rec is not None and shard_checksum(c0[s0:s1], c1[s0:s1], occ[s0:s1]) == rec.get("sha256")

            shards = range(k0, k1 + 1)  # checked in threads: hashlib lets go of the GIL
            bad = [k for k, ok in zip(shards, _each(good, shards)) if not ok]
            if bad:
                self._bad_shard(bad[0], records.get(bad[0]))
            return c0[a - lo:b - lo], c1[a - lo:b - lo], occ[a - lo:b - lo]
        parts = []
        for k in range(k0, k1 + 1):
            s0, s1 = self.spec.shard_range(k)
            rec = records.get(k)
            try:
                part = (self.c0[s0:s1], self.c1[s0:s1], self.occupancy[s0:s1])
                ok = rec is not None and shard_checksum(*part) == rec.get("sha256")
            except Exception:  # a shard too damaged to decode
                ok = False
            if not ok:
                self._bad_shard(k, rec)
            parts.append(part)
        c0, c1, occ = (np.concatenate([p[i] for p in parts]) for i in range(3))
        return c0[a - lo:b - lo], c1[a - lo:b - lo], occ[a - lo:b - lo]

    def _bad_shard(self, k: int, record: dict | None):
        what = "not built" if record is None else "corrupted (checksum mismatch)"
        raise StoreError(f"{self.path}: shard {k} is {what}; 'factory verify' lists the "
                         "damage and 'factory build' with the same arguments rewrites it")

    def _delete_shard(self, k: int) -> None:
        """Remove shard ``k``'s objects of every array (absent ones are fine)."""
        fs, base = _fs(self.path)
        for name in _ARRAYS:
            arr = self.array(name)
            per = int((getattr(arr, "shards", None) or arr.chunks)[0])
            lo, hi = self.spec.shard_range(k) if name != "shard_union" else (k, k + 1)
            for c in range(lo // per, -(-hi // per)):
                key = f"{name}/{arr.metadata.encode_chunk_key((c, 0))}"
                if fs is None:
                    (Path(base) / key).unlink(missing_ok=True)
                elif fs.exists(f"{base}/{key}"):
                    fs.rm(f"{base}/{key}")

    def _union(self, k: int, record: dict) -> np.ndarray | None:
        """Shard ``k``'s stored union (space usage) if it is the one its record vouches for."""
        try:
            row = self.array("shard_union")[k]
        except Exception:
            return None
        return _vouched(row, record)

    def _unions(self, records: dict):
        """``(k, union)`` of each recorded shard ``k``, ``union`` None where the stored row is
        not the one its record vouches for. Rows are read a block at a time (one read of many
        chunks: a store of 10^4 shards is one read, not 10^4), a block that does not decode
        shard by shard."""
        arr = self.array("shard_union")
        per = max(1, UNION_READ_BYTES // max(1, arr.shape[1]))
        ks = [k for k in sorted(records) if 0 <= k < self.spec.num_shards]
        i = 0
        while i < len(ks):
            lo = ks[i] - ks[i] % per
            part = [k for k in ks[i:i + per] if k < lo + per]
            i += len(part)
            try:
                rows = arr[lo:min(lo + per, arr.shape[0])]
            except Exception:  # shard by shard: _union checks each
                yield from ((k, self._union(k, records[k])) for k in part)
                continue
            for k in part:
                yield k, _vouched(rows[k - lo], records[k])

    def union_ok(self, k: int, record: dict) -> bool:
        return self._union(k, record) is not None

    def shard_ok(self, k: int, record: dict) -> bool:
        start, stop = self.spec.shard_range(k)
        try:
            got = shard_checksum(self.c0[start:stop], self.c1[start:stop],
                                 self.occupancy[start:stop])
        except Exception:
            return False
        return got == record.get("sha256")

    def space_usage(self) -> float:
        """Percent of the grid on in at least one sample of the complete shards (Table I)."""
        records = self.records()
        if not any(0 <= k < self.spec.num_shards for k in records):
            return 0.0
        # the records' checksums vouch for every shard's samples and union: the same store answers
        # once a process (an evaluation of each run of a study reads a 10M store's 10,000 unions)
        key = (str(self.path), tuple(sorted((k, r.get("sha256"), r.get("union_sha256")) for k, r in records.items())))
        if key not in _SPACE_USAGE:
            _SPACE_USAGE[key] = self._space_usage(records)
        return _SPACE_USAGE[key]

    def _space_usage(self, records: dict) -> float:
        from kernels import unpack_bits

        union = np.zeros(self.occupancy.shape[1], np.uint8)
        for k, row in self._unions(records):
            if row is None:  # damaged, or a store from before the union's checksum: from the shard
                a, b = self.spec.shard_range(k)
                row = np.bitwise_or.reduce(self.occupancy[a:b], axis=0)
            union |= row
        return 100.0 * float(unpack_bits(union[None], self.grid_shape).mean())


def _zarr_store(path: str):
    return path if _is_url(path) else zarr.storage.LocalStore(path)


_ARRAYS = ("c0", "c1", "occupancy", "shard_union")
UNION_READ_BYTES = 64 << 20  # the most of ``shard_union`` that space usage reads at once
_SPACE_USAGE: dict = {}  # (store, its records' checksums) -> space usage %
_ATTRS = ("spec", "robot", "split")


def create_store(path: str, spec: BuildSpec, attrs: dict, packed_size: int, dof: int) -> Dataset:
    """Create an empty store for ``spec`` at ``path`` (which must not hold a dataset).

    The group is marked as this factory's (``format``) and as being created before anything
    else is written, and the mark is cleared last: a creation cut short (a crash, a full disk)
    leaves a store that the next build recognises as its own and creates again."""
    group = zarr.create_group(_zarr_store(path), zarr_format=3, overwrite=True,
                              attributes={"format": "swept-factory", "format_version": FORMAT_VERSION,
                                          "creating": True})
    n, s, c = spec.samples, spec.shard_size, spec.chunk_size
    zstd = zarr.codecs.ZstdCodec(level=3)
    for name in ("c0", "c1"):
        group.create_array(name, shape=(n, dof), dtype="float32", chunks=(c, dof),
                           shards=(s, dof), compressors=[zstd], fill_value=0.0,
                           dimension_names=("sample", "joint"))
    group.create_array("occupancy", shape=(n, packed_size), dtype="uint8",
                       chunks=(c, packed_size), shards=(s, packed_size), compressors=[zstd],
                       fill_value=0, dimension_names=("sample", "byte"))
    group.create_array("shard_union", shape=(spec.num_shards, packed_size), dtype="uint8",
                       chunks=(1, packed_size), compressors=[zstd], fill_value=0,
                       dimension_names=("shard", "byte"))
    group.attrs.put({"format": "swept-factory", "format_version": FORMAT_VERSION,
                     "spec": spec.to_dict(), **attrs})
    return Dataset(str(path), group)


def store_exists(path: str) -> bool:
    fs, base = _fs(path)
    if fs is None:
        return (Path(base) / "zarr.json").exists()
    return fs.exists(f"{base}/zarr.json")


def _unfinished(group: zarr.Group) -> bool:
    attrs = group.attrs
    if attrs.get("creating") or any(k not in attrs for k in _ATTRS):
        return True
    return any(name not in group for name in _ARRAYS)


def store_kind(path: str) -> str:
    """``absent`` (nothing there, or an empty folder), ``store`` (a dataset store of this
    factory), ``unfinished`` (one whose creation was cut short) or ``other``."""
    fs, base = _fs(path)
    if fs is None:
        p = Path(base)
        if not p.exists() or (p.is_dir() and not any(p.iterdir())):
            return "absent"
    elif not fs.exists(base) or not fs.ls(base):
        return "absent"
    if not store_exists(path):
        return "other"
    try:
        group = zarr.open_group(_zarr_store(path), mode="r", zarr_format=3)
    except Exception:
        return "other"
    if group.attrs.get("format") != "swept-factory":
        return "other"
    return "unfinished" if _unfinished(group) else "store"


def open_dataset(path: str, mode: str = "r") -> Dataset:
    """Open a store written by ``factory build``; ``StoreError`` if it is not one."""
    if not store_exists(path):
        raise StoreError(f"{path}: not a dataset store (no zarr.json); build one with "
                         "'factory build'")
    try:
        group = zarr.open_group(_zarr_store(path), mode=mode, zarr_format=3)
    except Exception as exc:
        raise StoreError(f"{path}: cannot open as a Zarr v3 group ({exc})") from None
    if group.attrs.get("format") != "swept-factory":
        raise StoreError(f"{path}: a Zarr group, but not a swept-factory dataset")
    if _unfinished(group):
        raise StoreError(f"{path}: a swept-factory store whose creation did not finish; "
                         "rerun 'factory build' with its arguments to create it again")
    return Dataset(str(path), group)
