"""A trained run asked what a motion planner asks: the swept volume of a motion, and whether it
hits an obstacle.

    from training import Predictor
    p = Predictor("runs/ur5")                        # its best.pt; a GPU where there is one
    occ = p.occupancy(c0, c1, tau=0.45)              # c0, c1: (B, dof) joint values -> (B, X, Y, Z) bool
    hit = p.collides(c0, c1, obstacles, tau=0.45)    # obstacles: (X, Y, Z) bool in the same grid -> (B,) bool

Joint values are the robot's own (rad, m) within its limits; the run's checkpoint holds them and
the grid (``p.robot``: :class:`factory.spec.StoreRobot`). ``grid=`` asks another grid of the
robot's workspace (``{"shape", "voxel", "origin"}``, ``p.shape``) of a model trained on a
``center`` store, as ``factory evaluate`` scores one: an implicit model is asked for that grid's
voxels, any other answers its own voxels repeated onto a grid r times finer. A voxel is on where the predicted
probability exceeds ``tau``, as the evaluation scores it (``factory evaluate``'s report gives the
best-F1 tau and the conservative one, FN <= 0.1 %). On CUDA each batch size is replayed from a
CUDA graph once captured (:class:`training.evaluate.GraphedPredictor`), where the model allows.
"""

from __future__ import annotations

import numpy as np
import torch

from factory.devices import resolve_device
from factory.spec import StoreRobot

from .data import joint_normalizer
from .evaluate import GraphedPredictor, load_model, on_grid
from .models import probabilities

__all__ = ["Predictor"]

GRAPHS = 4  # batch sizes a Predictor keeps a CUDA graph of (a planner asks a few sizes again and again)


class Predictor:
    """``checkpoint``: a run folder (its best.pt) or a .pt file; ``device``: auto, cpu or
    cuda[:N]; ``graphed``: replay each batch size from a CUDA graph on CUDA (off: op by op);
    ``grid``: the grid to answer on (None: the one it was trained on)."""

    def __init__(self, checkpoint, device: str = "auto", *, graphed: bool = True, grid: dict | None = None):
        self.device = resolve_device(device)
        self.model, ck = load_model(checkpoint, self.device)
        self.robot = StoreRobot.from_attrs(ck["dataset"]["robot"])
        self.shape = self.robot.shape
        if grid is not None:
            self._regrid(ck, grid)
        offset, scale = joint_normalizer(self.robot.lower, self.robot.upper)
        self._offset, self._scale = (torch.as_tensor(a, device=self.device) for a in (offset, scale))
        # float32 limits: a value sampled within them and stored as float32 stays within (rounding is monotone)
        self._lower, self._upper = np.asarray(self.robot.lower, np.float32), np.asarray(self.robot.upper, np.float32)
        self._graphs: dict[int, GraphedPredictor] = {}
        self.graphed = (graphed and torch.device(self.device).type == "cuda"
                        and not getattr(self.model, "not_graphable", None))

    @torch.no_grad()
    def probabilities(self, c0, c1) -> torch.Tensor:
        """Each voxel's probability of being swept, ``(B, X, Y, Z)`` float32 on the device."""
        x = torch.cat([self._inputs(c0, "c0"), self._inputs(c1, "c1")], dim=1)
        if x.shape[0] == 0:
            raise ValueError("Expected at least one motion. Got none")
        graph = self._graph(x.shape[0]) if self.graphed else None
        if graph is None:
            out = probabilities(self.model, self.model(x))
        else:
            out = graph(x).clone()  # the graph's output is overwritten by its next replay
        return out.reshape(len(x), *self.shape)

    def occupancy(self, c0, c1, tau: float = 0.5) -> torch.Tensor:
        """The predicted swept volumes: ``(B, X, Y, Z)`` bool, on where the probability exceeds ``tau``."""
        return self.probabilities(c0, c1) > tau

    def collides(self, c0, c1, obstacles, tau: float = 0.5) -> torch.Tensor:
        """Whether each motion's predicted swept volume meets ``obstacles`` (``(X, Y, Z)`` bool,
        the grid answered on, ``shape``): ``(B,)`` bool."""
        obstacles = torch.as_tensor(obstacles, device=self.device)
        if tuple(obstacles.shape) != self.shape or obstacles.dtype != torch.bool:
            raise ValueError(f"Expected obstacles as a bool grid of shape {self.shape}. "
                             f"Got {obstacles.dtype} {tuple(obstacles.shape)}")
        return (self.occupancy(c0, c1, tau) & obstacles).flatten(1).any(dim=1)

    def _inputs(self, c, name: str) -> torch.Tensor:
        """Joint values ``(B, dof)`` (or one ``(dof,)``) as the network's inputs: each joint's
        limits mapped to [-1, 1], as training fed it (:func:`training.data.joint_normalizer`)."""
        q = np.asarray(c.detach().cpu() if isinstance(c, torch.Tensor) else c, np.float64)
        q = q[None] if q.ndim == 1 else q
        if q.ndim != 2 or q.shape[1] != self.robot.dof:
            raise ValueError(f"Expected {name} of shape (B, {self.robot.dof}) for {self.robot.name}. "
                             f"Got {q.shape}")
        q32 = q.astype(np.float32)
        bad = ~np.isfinite(q) | (q32 < self._lower) | (q32 > self._upper)
        if bad.any():
            b, j = map(int, np.argwhere(bad)[0])
            raise ValueError(f"{name}[{b}]: joint {self.robot.joint_names[j]} = {q[b, j]:g} lies outside its "
                             f"limits [{self._lower[j]:g}, {self._upper[j]:g}] ({int(bad.any(1).sum())} of "
                             f"{len(q)} motions)")
        return (torch.as_tensor(q32, device=self.device) - self._offset) * self._scale

    def _regrid(self, ck: dict, grid: dict) -> None:
        """Answer on ``grid`` (:func:`on_grid`: refused unless the model was trained on voxel
        centres and can answer there)."""
        grid = {"shape": [int(n) for n in grid["shape"]], "voxel": float(grid["voxel"]),
                "origin": [float(o) for o in grid["origin"]]}
        self.model, self.shape = on_grid(self.model, ck, grid), tuple(grid["shape"])

    def _graph(self, batch: int) -> GraphedPredictor | None:
        """The CUDA graph of ``batch`` inputs, captured on first use; None where the model cannot
        be captured (from then on it answers op by op, as ``factory evaluate`` times it)."""
        if batch not in self._graphs:
            if len(self._graphs) >= GRAPHS:
                self._graphs.pop(next(iter(self._graphs)))  # the oldest size goes
            try:
                self._graphs[batch] = GraphedPredictor(self.model, batch, 2 * self.robot.dof, self.device)
            except RuntimeError:
                self.graphed = False
                return None
        return self._graphs[batch]
