"""Grid placement from sampled forward kinematics of every mesh vertex.

    python -m robots.placement [--samples 2000] [--robot ur5 ...]

For each preset it poses every link's hull vertices (the extreme points of its mesh, so the
bounds equal those of all vertices) at sampled configurations and prints the world bounds,
the origin that centres the base horizontally and the reachable height vertically, and the
origin stored in the preset. A grid too small for the robot's reach is reported as such.
"""

from __future__ import annotations

import argparse

import numpy as np
import torch

from .model import link_poses
from .presets import PRESETS, load_robot
from .sampling import sample_pairs

__all__ = ["reach_bounds", "placement"]


def reach_bounds(robot, samples: int = 2000, seed: int = 12345) -> np.ndarray:
    """``(2, 3)`` world min/max (m) of all mesh vertices over sampled configurations."""
    c0, c1 = sample_pairs(robot, seed, 0, samples)
    q = torch.from_numpy(np.concatenate([c0, c1]))[:, None]  # (2S, 1, dof)
    P = link_poses(robot, q)[:, 0].double()  # (2S, L, 4, 4)
    lo, hi = np.full(3, np.inf), np.full(3, -np.inf)
    for i, mesh in enumerate(robot.meshes):
        v = torch.as_tensor(np.asarray(mesh.convex_hull.vertices))
        x = P[:, i, :3, :3] @ v.T + P[:, i, :3, 3:]  # (2S, 3, V)
        lo = np.minimum(lo, x.amin(dim=(0, 2)).numpy())
        hi = np.maximum(hi, x.amax(dim=(0, 2)).numpy())
    return np.stack([lo, hi])


def placement(robot, bounds: np.ndarray) -> tuple[float, float, float]:
    """Origin with the base (world x = y = 0) centred and the z range centred."""
    ext = robot.grid.extent
    z = 0.5 * (bounds[0, 2] + bounds[1, 2]) - 0.5 * ext[2]
    return (round(-0.5 * float(ext[0]), 3), round(-0.5 * float(ext[1]), 3), round(float(z), 2))


def main():
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--samples", type=int, default=2000)
    p.add_argument("--robot", action="append")
    a = p.parse_args()
    print("| robot | reach x | reach y | reach z | grid extent | origin found | origin stored |")
    print("|---|---|---|---|---|---|---|")
    for name in a.robot or list(PRESETS):
        robot = load_robot(name)
        b = reach_bounds(robot, a.samples)
        found = placement(robot, b)
        rng = [f"{b[0, d]:.2f}..{b[1, d]:.2f}" for d in range(3)]
        ext = "x".join(f"{e:.2f}" for e in robot.grid.extent)
        print(f"| {name} | {rng[0]} | {rng[1]} | {rng[2]} | {ext} | {found} | {robot.grid.origin} |")


if __name__ == "__main__":
    main()
