"""The question a motion planner asks of a swept volume: does the motion hit an obstacle?

Each evaluation pair is tested against the same ``count`` seeded obstacle sets in the grid:
half boxes (sides of ``box_voxels`` voxels, uniform in the grid), half point clusters
(``cluster_points`` points, normal around a uniform centre with ``cluster_sigma`` voxels of
spread, each point marking its voxel). The truth: the true swept volume meets the set; the
prediction at tau: some voxel of the set is predicted above tau. A missed collision is a true
hit predicted free (what makes a planner unsafe); a false alarm is a free motion predicted to
hit (what makes it conservative).

    cc = CollisionCounts((26, 26, 26), count=64, seed=0)
    cc.update(prob, truth)            # (B, V) floats and bool/0-1, numpy or torch
    cc.rates(0.5)                     # {'missed_pct': ..., 'false_alarm_pct': ..., ...}
"""

from __future__ import annotations

import math

import numpy as np

__all__ = ["make_obstacles", "CollisionCounts"]


def make_obstacles(shape, count: int = 64, seed: int = 0, box_voxels: tuple[int, int] = (1, 4),
                   cluster_points: int = 8, cluster_sigma: float = 1.5) -> list[np.ndarray]:
    """``count`` obstacle sets as flat voxel indices (C order) of a grid of ``shape``: the
    first half boxes, the rest point clusters (see the module docstring)."""
    if count < 1 or min(shape) < 1:
        raise ValueError(f"Expected count >= 1 and a grid shape of positive sizes. Got {count}, {shape}")
    lo, hi = box_voxels
    if not 1 <= lo <= hi:
        raise ValueError(f"Expected box sides 1 <= lo <= hi voxels. Got {box_voxels}")
    shape = np.asarray(shape, np.int64)
    rng = np.random.default_rng(seed)
    sets = []
    for k in range(count):
        if k < (count + 1) // 2:  # a box
            side = np.minimum(rng.integers(lo, hi + 1, size=3), shape)
            corner = rng.integers(0, shape - side + 1)
            axes = [np.arange(c, c + s) for c, s in zip(corner, side)]
            ijk = np.stack(np.meshgrid(*axes, indexing="ij"), -1).reshape(-1, 3)
        else:  # a point cluster
            centre = rng.uniform(0, shape)
            ijk = np.floor(rng.normal(centre, cluster_sigma, size=(cluster_points, 3))).astype(np.int64)
            ijk = np.clip(ijk, 0, shape - 1)
        sets.append(np.unique(np.ravel_multi_index(ijk.T, tuple(shape))))
    return sets


class CollisionCounts:
    """Per evaluation pair and obstacle set: whether the truth hits it, and the highest
    predicted probability over its voxels (the prediction hits at tau when that exceeds tau),
    so the rates at any tau are exact."""

    def __init__(self, shape, count: int = 64, seed: int = 0, **sizes):
        self.shape, self.count, self.seed = tuple(shape), count, seed
        self.sets = make_obstacles(shape, count, seed, **sizes)
        self.voxels = math.prod(self.shape)
        self._hit, self._peak = [], []
        self._on_device = {}  # the sets' indices as tensors, per device (copied once)

    def update(self, prob, truth) -> None:
        """``prob (B, V)`` floats, ``truth (B, V)`` bool/0-1, numpy or torch (same device)."""
        if tuple(prob.shape) != tuple(truth.shape) or prob.shape[-1] != self.voxels:
            raise ValueError(f"Expected prob and truth of shape (B, {self.voxels}). Got "
                             f"{tuple(prob.shape)} and {tuple(truth.shape)}")
        if hasattr(prob, "amax"):  # torch: reduced on the tensors' device, one copy back a batch
            import torch

            sets = self._on_device.get(prob.device)
            if sets is None:
                sets = self._on_device[prob.device] = [torch.as_tensor(i, device=prob.device) for i in self.sets]
            peak = torch.stack([prob[:, i].amax(1) for i in sets], 1).float().cpu().numpy()
            hit = torch.stack([truth[:, i].bool().any(1) for i in sets], 1).cpu().numpy()
        else:
            prob, truth = np.asarray(prob), np.asarray(truth)
            peak = np.stack([prob[:, i].max(1) for i in self.sets], 1)
            hit = np.stack([truth[:, i].astype(bool).any(1) for i in self.sets], 1)
        self._hit.append(hit)
        self._peak.append(peak.astype(np.float64))

    @property
    def hits(self) -> np.ndarray:
        """``(N, count)`` bool: the true swept volume meets the set."""
        return np.concatenate(self._hit) if self._hit else np.zeros((0, self.count), bool)

    @property
    def peaks(self) -> np.ndarray:
        """``(N, count)`` highest predicted probability over the set's voxels."""
        return np.concatenate(self._peak) if self._peak else np.zeros((0, self.count))

    def rates(self, tau: float) -> dict:
        """Missed collisions (% of true hits) and false alarms (% of free motions) at ``tau``."""
        hit, said = self.hits, self.peaks > tau
        n_hit, n_free = int(hit.sum()), int((~hit).sum())
        missed, alarms = int((hit & ~said).sum()), int((~hit & said).sum())
        return {"tau": float(tau), "queries": int(hit.size), "collisions": n_hit,
                "missed": missed, "false_alarms": alarms,
                "missed_pct": 100.0 * missed / n_hit if n_hit else math.nan,
                "false_alarm_pct": 100.0 * alarms / n_free if n_free else math.nan}
