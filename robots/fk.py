"""Forward kinematics of the geometry links with every fixed joint folded into a constant.

    fk = FoldedFK(robot, points=pts)      # once; pts: (L, P, 3) in each link's frame (optional)
    T = fk(q)                             # q: (N, dof) -> (N, L, 4, 4), as link_poses
    p = fk.points(q)                      # (N, L, P, 3): the points in the world

``link_poses`` runs pytorch-kinematics over every frame of the tree, fixed ones included: a few
hundred small tensor operations per call, each a kernel launch on a GPU. A network that feeds on
keypoints (``factory.kinematics``) calls FK in every forward, so it uses this form instead:
the movable joints alone, composed level by level (one batched matrix product per depth of
the movable-joint tree, seven for a 7-joint arm), with the fixed chain between them and from
the last one to each link (and the link's points) folded into constants in float64 at
construction. Same transforms as ``link_poses`` up to float rounding (tests compare the two on
every preset family). The factory's stores keep ``link_poses``: their voxels are fixed to its
rounding.
"""

from __future__ import annotations

import numpy as np
import torch

from .model import Robot
from .urdf import MOVABLE

__all__ = ["FoldedFK"]


def _skew(a: np.ndarray) -> np.ndarray:
    x, y, z = a
    return np.array([[0.0, -z, y], [z, 0.0, -x], [-y, x, 0.0]])


class FoldedFK:
    """FK of ``robot``'s geometry links over its movable joints only (see the module doc)."""

    def __init__(self, robot: Robot, points=None):
        tree = robot.tree
        by_child = {j.child: j for j in tree.joints}
        pk_names = robot.chain.get_joint_parameter_names()
        movable = [j for j in tree.joints if j.type in MOVABLE]  # parent before child
        slot = {j.name: k + 1 for k, j in enumerate(movable)}  # frame 0: the base (identity)

        def anchor(link: str) -> tuple[int, np.ndarray]:
            """The nearest movable joint above ``link`` and the fixed transform from its frame."""
            fixed = np.eye(4)
            while link in by_child:
                j = by_child[link]
                if j.name in slot:
                    return slot[j.name], fixed
                fixed = np.asarray(j.origin, np.float64) @ fixed
                link = j.parent
            return 0, fixed

        J = len(movable)
        static = np.zeros((J, 4, 4))
        rot_sin, rot_cos, slide = (np.zeros((J, 4, 4)) for _ in range(3))
        parent, depth = np.zeros(J, np.int64), np.zeros(J + 1, np.int64)
        for k, j in enumerate(movable):
            a, fixed = anchor(j.parent)
            parent[k], depth[k + 1] = a, depth[a] + 1
            static[k] = fixed @ np.asarray(j.origin, np.float64)
            axis = np.asarray([1.0, 0.0, 0.0] if j.axis is None else j.axis, np.float64)
            axis = axis / np.linalg.norm(axis)
            if j.type == "prismatic":
                slide[k, :3, 3] = axis
            else:  # Rodrigues: R = I + sin(t) K + (1 - cos(t)) K^2
                K = _skew(axis)
                rot_sin[k, :3, :3], rot_cos[k, :3, :3] = K, K @ K
        # pk joint k of theta = q @ mimic + offset drives movable joint k (same names)
        order = [pk_names.index(j.name) for j in movable]
        anchors = [anchor(name) for name in robot.link_names]
        self.dof, self.links = robot.dof, len(robot.link_names)
        # levels of the movable-joint tree: the joints at depth d, with their parents' slots
        self._levels = [[int(k) for k in np.flatnonzero(depth[1:] == d)]
                        for d in range(1, int(depth.max(initial=0)) + 1)]
        self._parent = [int(p) for p in parent]
        self._link_anchor = np.array([a for a, _ in anchors], np.int64)
        fixed = np.stack([f for _, f in anchors])  # (L, 4, 4)
        if points is None:
            points = np.zeros((self.links, 0, 3))
        points = np.asarray(points, np.float64)
        if points.ndim != 3 or points.shape[0] != self.links or points.shape[2] != 3:
            raise ValueError(f"Expected points of shape ({self.links}, P, 3). Got {points.shape}")
        self._consts64 = dict(
            mimic=robot.mimic.detach().cpu().double().numpy()[:, order],
            offset=robot.mimic_offset.detach().cpu().double().numpy()[order],
            # local_k = static_k @ (I + sin(t) K + (1 - cos(t)) K^2 + t S) as one product of
            # (1, sin t, 1 - cos t, t) with four constant matrices per joint
            basis=np.stack([static, static @ rot_sin, static @ rot_cos, static @ slide], 1).reshape(J, 4, 16),
            link_fixed=fixed,
            # each link's points in its anchor's frame (the fixed chain folded in)
            points=points @ fixed[:, :3, :3].transpose(0, 2, 1) + fixed[:, None, :3, 3],
        )
        self.device, self.dtype = None, None
        self.to(robot.device, robot.dtype)

    def to(self, device=None, dtype: torch.dtype | None = None) -> FoldedFK:
        """Move the constants to ``device`` and/or ``dtype`` (in place; returns self)."""
        device = torch.device(device) if device is not None else self.device
        dtype = dtype or self.dtype
        self.c = {k: torch.as_tensor(v, dtype=dtype, device=device) for k, v in self._consts64.items()}
        self.link_anchor = torch.as_tensor(self._link_anchor, device=device)
        # index tensors of the levels of more than one joint, made here so that a call copies
        # nothing from the host (a CUDA graph can capture it)
        self._level_index = [torch.as_tensor(lv, device=device) if len(lv) > 1 else None for lv in self._levels]
        self.device, self.dtype = device, dtype
        return self

    def frames(self, q: torch.Tensor) -> torch.Tensor:
        """World frames of the base and every movable joint's child: ``(N, J + 1, 4, 4)``."""
        if q.ndim != 2 or q.shape[1] != self.dof:
            raise ValueError(f"Expected q of shape (N, {self.dof}). Got {tuple(q.shape)}")
        c, N = self.c, q.shape[0]
        theta = q.to(self.dtype) @ c["mimic"] + c["offset"]  # (N, J)
        coef = torch.stack([torch.ones_like(theta), torch.sin(theta), 1 - torch.cos(theta), theta], -1)
        local = (coef.unsqueeze(-2) @ c["basis"]).view(N, -1, 4, 4)  # joint frame in its parent's
        F = [torch.eye(4, dtype=self.dtype, device=q.device).expand(N, 4, 4)] + [None] * local.shape[1]
        for level, index in zip(self._levels, self._level_index):  # one product per level
            parents = [self._parent[k] for k in level]
            if len(level) == 1:  # none for a joint on the base
                k, p = level[0], parents[0]
                F[k + 1] = local[:, k] if p == 0 else F[p] @ local[:, k]
            else:
                out = torch.stack([F[p] for p in parents], 1) @ local.index_select(1, index)
                for i, k in enumerate(level):
                    F[k + 1] = out[:, i]
        return torch.stack(F, 1)

    def anchored(self, q: torch.Tensor) -> torch.Tensor:
        """Each geometry link's anchor frame (its nearest movable joint's): ``(N, dof)`` -> ``(N, L, 4, 4)``."""
        return self.frames(q).index_select(1, self.link_anchor)

    def __call__(self, q: torch.Tensor, anchored: torch.Tensor | None = None) -> torch.Tensor:
        """World poses of the geometry links: ``(N, dof)`` -> ``(N, L, 4, 4)``, as link_poses (from
        ``anchored``, :meth:`anchored`'s, where given)."""
        return (self.anchored(q) if anchored is None else anchored) @ self.c["link_fixed"]

    def points(self, q: torch.Tensor | None, anchored: torch.Tensor | None = None) -> torch.Tensor:
        """World positions of the points given at construction: ``(N, dof)`` -> ``(N, L, P, 3)``
        (from ``anchored``, :meth:`anchored`'s, where given)."""
        F = self.anchored(q) if anchored is None else anchored  # (N, L, 4, 4)
        return self.c["points"] @ F[..., :3, :3].transpose(-1, -2) + F[..., None, :3, 3]
