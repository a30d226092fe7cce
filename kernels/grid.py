"""The voxel grid as a small value: shape (X, Y, Z), voxel width (m), origin (lower corner, m),
in the order of ``robots.GridSpec`` and of the stores' ``grid`` attribute.

    g = Grid(shape=(26, 26, 26), voxel=0.1, origin=(-1.3, -1.3, -1.0))
    g.centers()                       # (X, Y, Z, 3) voxel centres, metres
    g.points_to_indices(points)       # (N, 3) int64, the voxel holding each point

Voxel (i, j, k) spans ``origin + [i, i+1] * voxel`` (and likewise in y, z); its centre is
``origin + (i + 0.5) * voxel``. Flat voxel index is C order: ``(i * Y + j) * Z + k``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

__all__ = ["Grid"]


@dataclass(frozen=True)
class Grid:
    shape: tuple[int, int, int]
    voxel: float
    origin: tuple[float, float, float]

    def __post_init__(self):
        shape = tuple(self.shape)
        if len(shape) != 3 or not all(isinstance(s, (int, np.integer)) for s in shape):
            raise ValueError(f"Expected grid shape as 3 integers. Got {self.shape!r}")
        if not all(s > 0 for s in shape):
            raise ValueError(f"Expected a grid shape of positive sizes. Got {shape}")
        if not (isinstance(self.voxel, (int, float)) and math.isfinite(self.voxel)
                and self.voxel > 0):
            raise ValueError(f"Expected a positive voxel width in metres. Got {self.voxel!r}")
        origin = tuple(float(o) for o in self.origin)
        if len(origin) != 3 or not all(math.isfinite(o) for o in origin):
            raise ValueError(f"Expected a finite 3-d grid origin. Got {self.origin!r}")
        object.__setattr__(self, "shape", tuple(int(s) for s in shape))
        object.__setattr__(self, "origin", origin)
        object.__setattr__(self, "voxel", float(self.voxel))

    @property
    def size(self) -> int:
        return self.shape[0] * self.shape[1] * self.shape[2]

    @property
    def packed_size(self) -> int:
        """Bytes per bit-packed occupancy grid."""
        return (self.size + 7) // 8

    def centers(self) -> np.ndarray:
        """Voxel centres, ``(X, Y, Z, 3)`` float64, metres."""
        axes = [self.origin[d] + (np.arange(self.shape[d]) + 0.5) * self.voxel for d in range(3)]
        return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)

    def points_to_indices(self, points: np.ndarray) -> np.ndarray:
        """``points: (N, 3)`` metres -> ``(N, 3)`` int64 voxel indices (may lie outside)."""
        p = np.asarray(points, dtype=np.float64)
        return np.floor((p - np.asarray(self.origin)) / self.voxel).astype(np.int64)

    def indices_to_points(self, indices: np.ndarray) -> np.ndarray:
        """``indices: (N, 3)`` -> voxel centres ``(N, 3)`` metres."""
        i = np.asarray(indices, dtype=np.float64)
        return np.asarray(self.origin) + (i + 0.5) * self.voxel
