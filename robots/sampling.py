"""Seeded, counter-based sampling of configuration pairs.

Sample ``i`` of seed ``s`` depends only on ``(s, i)``: never on batch size, worker count or
device. Uniforms come from a SplitMix64 hash of (seed, sample, stream, draw) on the CPU in
numpy uint64 arithmetic, so every machine gets the same bits::

    c0, c1 = sample_pairs(robot, seed=0, start=1000, count=500)   # (500, dof) float32 each
"""

from __future__ import annotations

import numpy as np

__all__ = ["uniform", "sample_pairs"]

_M1 = np.uint64(0xBF58476D1CE4E5B9)
_M2 = np.uint64(0x94D049BB133111EB)
_GOLDEN = np.uint64(0x9E3779B97F4A7C15)


def _mix(x: np.ndarray) -> np.ndarray:
    x = x ^ (x >> np.uint64(30))
    x = x * _M1
    x = x ^ (x >> np.uint64(27))
    x = x * _M2
    return x ^ (x >> np.uint64(31))


def uniform(seed: int, index: np.ndarray, n: int, stream: int = 0) -> np.ndarray:
    """Uniforms in [0, 1): ``index: (N,)`` sample numbers -> ``(N, n)`` float64.

    53 random bits per value; ``stream`` separates independent uses (e.g. rejection tries)."""
    index = np.asarray(index, dtype=np.uint64)
    with np.errstate(over="ignore"):
        key = _mix(np.uint64(seed) * _GOLDEN + np.uint64(stream) * _M2)
        x = _mix(key ^ (index[:, None] * _GOLDEN))
        x = _mix(x + np.arange(1, n + 1, dtype=np.uint64)[None, :] * _GOLDEN)
    return (x >> np.uint64(11)).astype(np.float64) * (1.0 / (1 << 53))


def sample_pairs(robot, seed: int, start: int, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Configuration pairs for samples ``start .. start+count-1``: two ``(count, dof)`` float32.

    Uniform within the joint limits (the paper's sampling); the closed loop ``cl`` samples
    end-effector poses and solves IK instead."""
    if robot.spec.kind == "cl":
        from .planar import cl_sample

        return cl_sample(robot, seed, start, count)
    index = np.arange(start, start + count)
    u = uniform(seed, index, 2 * robot.dof)
    span = robot.upper - robot.lower
    q = robot.lower + u.reshape(count, 2, robot.dof) * span
    q = q.astype(np.float32)
    return q[:, 0], q[:, 1]
