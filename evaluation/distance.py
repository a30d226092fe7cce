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


class ErrorDistances:
    """Accumulates error distances over grids; summary in the layout of Table III."""

    def __init__(self, bins: int = 32):
        self.bins = bins
        self.hist = {"fp": np.zeros(bins + 1, np.int64), "fn": np.zeros(bins + 1, np.int64)}
        self.within1 = {"fp": 0, "fn": 0}
        self.within3 = {"fp": 0, "fn": 0}
        self.count = {"fp": 0, "fn": 0}
        self.max = {"fp": 0.0, "fn": 0.0}

    def update(self, pred_on: np.ndarray, truth: np.ndarray) -> None:
        pred_on, truth = np.asarray(pred_on, bool), np.asarray(truth, bool)
        if pred_on.shape != truth.shape or pred_on.ndim != 4:
            raise ValueError(f"Expected pred and truth (B, X, Y, Z) of one shape. Got "
                             f"{pred_on.shape} and {truth.shape}")
        for p, t in zip(pred_on, truth):
            for key, d in zip(("fp", "fn"), error_distances(p, t)):
                if not len(d):
                    continue
                self.count[key] += len(d)
                self.within1[key] += int(np.sum(d <= 1.0 + 1e-9))
                self.within3[key] += int(np.sum(d <= 3.0 + 1e-9))
                self.max[key] = max(self.max[key], float(d.max()))
                self.hist[key] += np.bincount(np.minimum(np.ceil(d - 1e-9), self.bins).astype(int),
                                              minlength=self.bins + 1)

    def summary(self) -> dict:
        out = {}
        for k in ("fp", "fn"):
            n = self.count[k]  # no errors of a kind: its percentages are undefined (None)
            out[k] = {"count": n, "within1_pct": 100.0 * self.within1[k] / n if n else None,
                      "within3_pct": 100.0 * self.within3[k] / n if n else None,
                      "max": self.max[k] if n else None, "hist": self.hist[k].tolist()}
        return out
