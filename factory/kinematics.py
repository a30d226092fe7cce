"""Keypoints of a motion by the robot's own forward kinematics, and its link-box sweep, as
network inputs.

    kp = Keypoints(spec, poses=5)                  # spec: the store's BuildSpec
    feats = kp(x)                                  # x: (B, 2*dof) normalized (c0, c1)
    boxes = BoxSweep(spec)
    inside = boxes(x)                              # (B, voxels) bool: holds the store's volume

For each of ``poses`` evenly spaced poses of the motion c0 -> c1 (the same interpolation the
store's volumes were swept along: the joint-space line, or the closed loop's IK path), the
8 corners of every link's bounding box (in its own frame) are placed in the world by FK and
expressed in grid coordinates scaled to [-1, 1] over the grid's extent. FK is
``robots.fk.FoldedFK`` (the movable joints alone, the corners folded into constants): a few
dozen tensor operations per call, so a forward stays cheap on a GPU. ``feats`` is
``(B, poses * links * 8 * 3)`` float32. The inputs ``x`` are the training inputs: each joint
mapped linearly from its limits to [-1, 1] (``training.data``).

:class:`BoxSweep` is the store's own sweep (its poses, grid, semantics and kernels) with every
link's mesh replaced by the mesh's bounding box in the link frame, grown by ``pad``: it holds
every voxel of the store's volume (a box holds its mesh, and a voxel is on when its cell meets
the solid, or when its centre is inside it, where an open mesh's generalized winding number
stays below 1/2 outside its convex hull). Its links take the two boxes' separating-axis test
(no triangles, no winding numbers), in the meshes' sweep kernels: the voxels each pose's
culled box holds are still all tested (``factory bench --box-sweep`` measures both sweeps).
"""

from __future__ import annotations

import itertools

import numpy as np
import torch
import trimesh
import warp as wp

from robots.fk import FoldedFK

from .pipeline import Generator, robot_for
from .spec import BuildSpec

__all__ = ["Keypoints", "BoxSweep"]


def _joint_values(x: torch.Tensor, lo: torch.Tensor, span: torch.Tensor) -> torch.Tensor:
    """``(B, 2, dof)`` joint values of normalized inputs ``x: (B, 2*dof)`` (each joint's [-1, 1]
    mapped back to its limits ``lo .. lo + span``), in ``lo``'s dtype and on its device."""
    dof = lo.shape[0]
    if x.ndim != 2 or x.shape[1] != 2 * dof:
        raise ValueError(f"Expected inputs of shape (B, {2 * dof}). Got {tuple(x.shape)}")
    return lo + (x.to(lo.device, lo.dtype).view(-1, 2, dof) + 1) * 0.5 * span


class Keypoints:
    """Box-corner keypoints of ``poses`` poses per motion (FK in float32 on ``x``'s device)."""

    def __init__(self, spec: BuildSpec | dict, poses: int = 5):
        spec = BuildSpec.from_dict(spec) if isinstance(spec, dict) else spec
        if poses < 2:
            raise ValueError(f"Expected at least 2 poses per motion (its two ends). Got {poses}")
        self.poses = int(poses)
        self._cpu = robot_for(spec, "cpu")
        self._robots = {}
        r = self._cpu
        corners = []
        for m in r.meshes:
            lo, hi = np.asarray(m.bounds, np.float64)
            corners.append([[hi[i] if b else lo[i] for i, b in enumerate(bits)]
                            for bits in itertools.product((0, 1), repeat=3)])
        self._fk = FoldedFK(r, points=np.asarray(corners)).to("cpu", torch.float32)  # (L, 8, 3)
        g = r.grid
        extent = np.asarray(g.shape, np.float64) * g.voxel
        self._centre = torch.tensor(np.asarray(g.origin) + extent / 2, dtype=torch.float32)
        self._half = torch.tensor(extent / 2, dtype=torch.float32)
        self._lo = torch.tensor(r.lower, dtype=torch.float32)
        self._span = torch.tensor(r.upper - r.lower, dtype=torch.float32)
        self.dof = r.dof
        self.features = self.poses * len(r.meshes) * 8 * 3

    def _on(self, device: torch.device):
        if device not in self._robots:
            import copy

            robot = copy.copy(self._cpu).to(device, torch.float32)
            fk = copy.copy(self._fk).to(device, torch.float32)
            consts = [t.to(device) for t in (self._centre, self._half, self._lo, self._span)]
            self._robots[device] = (robot, fk, *consts)
        return self._robots[device]

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        robot, fk, centre, half, lo, span = self._on(x.device)
        with torch.autocast(x.device.type, enabled=False):
            q = _joint_values(x, lo, span)  # (B, 2, dof)
            path = robot.interpolate(q[:, 0], q[:, 1], self.poses)  # (B, K, dof)
            pts = fk.points(path.reshape(-1, self.dof))  # (B * K, L, 8, 3)
            return ((pts - centre) / half).reshape(x.shape[0], -1)


class BoxSweep(Generator):
    """The store's sweep of the links' bounding boxes (grown by ``pad`` metres): ``(B, voxels)``
    bool for normalized inputs ``x`` on this sweep's device. Its links are boxes: they take
    the two boxes' separating-axis test (``kernels.LinkMeshes.boxes``)."""

    boxes = True

    def __init__(self, spec: BuildSpec | dict, device: str = "cpu", pad: float = 1e-4):
        self.pad = float(pad)
        super().__init__(BuildSpec.from_dict(spec) if isinstance(spec, dict) else spec, device)
        r = self.robot
        self._lo = torch.as_tensor(r.lower, dtype=torch.float64, device=r.device)
        self._span = torch.as_tensor(r.upper - r.lower, dtype=torch.float64, device=r.device)

    def link_geometry(self) -> list[tuple[np.ndarray, np.ndarray]]:
        boxes = []
        for m in self.robot.meshes:
            lo, hi = np.asarray(m.bounds, np.float64)
            b = trimesh.creation.box(bounds=np.stack([lo - self.pad, hi + self.pad]))
            boxes.append((b.vertices, b.faces))
        return boxes

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        q = _joint_values(x, self._lo, self._span)
        occ = self.occupancy(q[:, 0], q[:, 1])
        if occ.device.is_cuda:
            wp.synchronize_device(occ.device)
        return wp.to_torch(occ).reshape(x.shape[0], -1).to(x.device).bool()
