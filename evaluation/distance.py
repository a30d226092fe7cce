"""Error distance (Table III): how far false positives and negatives lie from the true surface.

The true surface is the set of on voxels of the true grid with an off 6-neighbour (outside the
grid counts as off). The error distance of a voxel is the Euclidean distance, in voxels,
from its centre to the nearest surface voxel's centre (``scipy.ndimage.distance_transform_edt``
of the surface's complement): a false positive touching the volume is 1 away, a false
negative on the surface is 0 away. Each grid is cropped to the box around its surface and
errors first (exact: the nearest surface voxel of any voxel in that box lies inside it), which
keeps 80^3 grids fast.

    d = ErrorDistances()
    d.update(pred_on, truth)            # (B, X, Y, Z) bool each
    d.summary()                         # % within 1 and 3 voxels, max, for FP and FN
"""

from __future__ import annotations

import numpy as np
from scipy import ndimage

__all__ = ["surface", "error_distances", "ErrorDistances"]

_SIX = ndimage.generate_binary_structure(3, 1)


def surface(truth: np.ndarray) -> np.ndarray:
    """On voxels with an off 6-neighbour (outside the grid is off). ``(X, Y, Z)`` bool."""
    t = np.asarray(truth, bool)
    inner = ndimage.binary_erosion(np.pad(t, 1), structure=_SIX)[1:-1, 1:-1, 1:-1]
    return t & ~inner


def error_distances(pred_on: np.ndarray, truth: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Distances (voxels) of the false positives and false negatives of one grid to the true
    surface: two 1-D float arrays. With no true volume, FP distances are ``inf``."""
    p, t = np.asarray(pred_on, bool), np.asarray(truth, bool)
    fp, fn = p & ~t, t & ~p
    if not fp.any() and not fn.any():
        return np.zeros(0), np.zeros(0)
    s = surface(t)
    if not s.any():
        return np.full(int(fp.sum()), np.inf), np.zeros(0)
    keep = s | fp | fn
    idx = np.argwhere(keep)
    lo, hi = idx.min(0), idx.max(0) + 1
    box = tuple(slice(a, b) for a, b in zip(lo, hi))
    d = ndimage.distance_transform_edt(~s[box])
    return d[fp[box]], d[fn[box]]


def _batch_stats(pred_on: np.ndarray, truth: np.ndarray, bins: int) -> dict:
    """Error-distance statistics of a batch of grids (runs in worker processes too)."""
    out = {k: {"count": 0, "within1": 0, "within3": 0, "max": 0.0,
               "hist": np.zeros(bins + 1, np.int64)} for k in ("fp", "fn")}
    for p, t in zip(pred_on, truth):
        for key, d in zip(("fp", "fn"), error_distances(p, t)):
            if not len(d):
                continue
            o = out[key]
            o["count"] += len(d)
            o["within1"] += int(np.sum(d <= 1.0 + 1e-9))
            o["within3"] += int(np.sum(d <= 3.0 + 1e-9))
            o["max"] = max(o["max"], float(d.max()))
            o["hist"] += np.bincount(np.minimum(np.ceil(d - 1e-9), bins).astype(int),
                                     minlength=bins + 1)
    return out


class ErrorDistances:
    """Accumulates error distances over grids; summary in the layout of Table III.

    ``workers > 1`` computes batches in that many processes while the caller goes on (the
    distance transforms dominate at 80^3: about 70 ms per grid on one core)."""

    def __init__(self, bins: int = 32, workers: int = 1):
        self.bins = bins
        self.stats = {k: {"count": 0, "within1": 0, "within3": 0, "max": 0.0,
                          "hist": np.zeros(bins + 1, np.int64)} for k in ("fp", "fn")}
        self._pool = None
        self._pending = []
        if workers > 1:
            import multiprocessing as mp
            from concurrent.futures import ProcessPoolExecutor

            self._pool = ProcessPoolExecutor(workers, mp_context=mp.get_context("spawn"))

    def update(self, pred_on: np.ndarray, truth: np.ndarray) -> None:
        pred_on, truth = np.asarray(pred_on, bool), np.asarray(truth, bool)
        if pred_on.shape != truth.shape or pred_on.ndim != 4:
            raise ValueError(f"Expected pred and truth (B, X, Y, Z) of one shape. Got "
                             f"{pred_on.shape} and {truth.shape}")
        if self._pool is None:
            self._merge(_batch_stats(pred_on, truth, self.bins))
        else:
            self._pending.append(self._pool.submit(_batch_stats, pred_on, truth, self.bins))

    def _merge(self, part: dict) -> None:
        for k, o in part.items():
            s = self.stats[k]
            for f in ("count", "within1", "within3", "hist"):
                s[f] = s[f] + o[f]
            s["max"] = max(s["max"], o["max"])

    def summary(self) -> dict:
        for f in self._pending:
            self._merge(f.result())
        self._pending = []
        if self._pool is not None:
            self._pool.shutdown()
            self._pool = None
        out = {}
        for k, s in self.stats.items():
            n = s["count"]  # no errors of a kind: its percentages are undefined (None)
            out[k] = {"count": n, "within1_pct": 100.0 * s["within1"] / n if n else None,
                      "within3_pct": 100.0 * s["within3"] / n if n else None,
                      "max": s["max"] if n else None, "hist": s["hist"].tolist()}
        return out
