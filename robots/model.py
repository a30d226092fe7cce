"""A loaded robot: pytorch-kinematics chain, joint limits, link meshes, grid and time step.

    from robots import load_robot, link_poses
    robot = load_robot("sawyer", device="cpu")
    q = robot.interpolate(c0, c1, robot.steps)   # (B, T, dof)
    T = link_poses(robot, q)                     # (B, T, L, 4, 4), metres

Shapes: ``q: (B, T, dof)``; link poses ``(B, T, L, 4, 4)`` with L = ``len(robot.link_names)``
(the links that carry geometry, in ``robot.meshes`` order).
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytorch_kinematics as pk
import torch
import trimesh

from .urdf import MOVABLE, Tree, URDFError, link_geometry, read_tree

__all__ = ["ChainArrays", "GridSpec", "RobotSpec", "Robot", "build_robot", "chain_arrays", "joint_values", "link_poses",
           "steps_for_dt"]


def _parse_positive(name: str, value, kind=float):
    try:
        v = kind(value)
    except (TypeError, ValueError):
        raise ValueError(f"Expected a positive number for {name}. Got {value!r}") from None
    if not v > 0 or (kind is float and not math.isfinite(v)):
        raise ValueError(f"Expected a positive number for {name}. Got {value!r}")
    return v


@dataclass(frozen=True)
class GridSpec:
    """A voxel grid: ``shape`` (X, Y, Z) voxels of width ``voxel`` metres; ``origin`` is the
    world position of the grid's lower corner (metres). Voxel (i, j, k) has its centre at
    ``origin + (i + 0.5, j + 0.5, k + 0.5) * voxel``."""

    shape: tuple[int, int, int]
    voxel: float
    origin: tuple[float, float, float]

    def __post_init__(self):
        if len(self.shape) != 3 or len(self.origin) != 3:
            raise ValueError(f"Expected a 3-d grid shape and origin. Got {self.shape}, {self.origin}")
        object.__setattr__(self, "shape", tuple(_parse_positive("grid shape", s, int)
                                                for s in self.shape))
        object.__setattr__(self, "voxel", _parse_positive("voxel width", self.voxel))
        object.__setattr__(self, "origin", tuple(float(o) for o in self.origin))

    @property
    def extent(self) -> np.ndarray:
        return np.asarray(self.shape, float) * self.voxel


@dataclass(frozen=True)
class RobotSpec:
    """Everything needed to build a robot. ``urdf`` is a path, or a callable returning one
    (presets fetch their model on first use). ``tips`` are the chain ends; the sub-tree from
    ``base`` to every tip is the robot. ``scale`` multiplies kinematics and geometry."""

    name: str
    urdf: str | Callable[[], Path]
    base: str
    tips: tuple[str, ...]
    grid: GridSpec
    dt: float
    package_map: dict[str, str] | Callable[[], dict[str, str]] = field(default_factory=dict)
    scale: float = 1.0
    source: dict = field(default_factory=dict)
    kind: str = "serial"  # "serial" or "cl" (closed loop; its own sampling and interpolation)
    params: dict = field(default_factory=dict)
    space_usage_paper: float | None = None

    def __post_init__(self):
        if not self.tips:
            raise ValueError(f"Expected at least one tip link for {self.name}. Got none")
        _parse_positive("dt", self.dt)
        _parse_positive("scale", self.scale)


def steps_for_dt(dt: float) -> int:
    """Number of poses T on t in [0, 1] at step ``dt`` (both ends included)."""
    return int(round(1.0 / dt)) + 1


@dataclass
class Robot:
    """A robot ready for batched FK. Arrays are numpy float64 unless noted.

    ``lower``/``upper``: (dof,) joint limits (rad or m); ``mimic``: (dof, n_pk) and
    ``mimic_offset`` (n_pk,) map user joints to pk's joints: ``theta = q @ mimic + offset``.
    """

    spec: RobotSpec
    tree: Tree
    chain: pk.Chain
    joint_names: list[str]
    joint_types: list[str]
    lower: np.ndarray
    upper: np.ndarray
    link_names: list[str]
    meshes: list[trimesh.Trimesh]
    closed: list[bool]
    levers: np.ndarray
    mimic: torch.Tensor
    mimic_offset: torch.Tensor
    frame_indices: torch.Tensor
    device: torch.device
    dtype: torch.dtype = torch.float32
    geometry: str = "visual"

    @property
    def name(self) -> str:
        return self.spec.name

    @property
    def dof(self) -> int:
        return len(self.joint_names)

    @property
    def grid(self) -> GridSpec:
        return self.spec.grid

    @property
    def dt(self) -> float:
        return self.spec.dt

    @property
    def steps(self) -> int:
        return steps_for_dt(self.spec.dt)

    def interpolate(self, c0: torch.Tensor, c1: torch.Tensor, steps: int) -> torch.Tensor:
        """Poses along the motion c0 -> c1. ``c0, c1: (B, dof)`` -> ``q: (B, T, dof)``.

        Serial robots move on the straight joint-space line (the paper's Eq. 1); the closed
        loop ``cl`` moves its end effector on a straight line with IK at every step."""
        c0 = torch.as_tensor(c0, dtype=self.dtype, device=self.device)
        c1 = torch.as_tensor(c1, dtype=self.dtype, device=self.device)
        if self.spec.kind == "cl":
            from .planar import cl_interpolate

            return cl_interpolate(self, c0, c1, steps)
        t = torch.linspace(0.0, 1.0, steps, dtype=self.dtype, device=self.device)
        return c0[:, None, :] + t[None, :, None] * (c1 - c0)[:, None, :]  # (B, T, dof)

    def to(self, device=None, dtype: torch.dtype | None = None) -> Robot:
        """Move the FK chain to ``device`` and/or ``dtype`` (in place; returns self)."""
        import copy

        device = self.device if device is None else torch.device(device)
        dtype = dtype or self.dtype
        self.chain = copy.deepcopy(self.chain).to(dtype=dtype, device=device)  # presets share a CPU chain
        self.mimic = self.mimic.to(device, dtype)
        self.mimic_offset = self.mimic_offset.to(device, dtype)
        self.frame_indices = self.frame_indices.to(device)
        self.device, self.dtype = device, dtype
        return self


def link_poses(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """World poses of the geometry links. ``q: (B, T, dof)`` -> ``(B, T, L, 4, 4)``."""
    q = torch.as_tensor(q, dtype=robot.dtype, device=robot.device)
    theta = joint_values(robot, q)  # (B*T, n_pk); checks q's shape
    B, T = q.shape[:2]
    # every frame at once as one tensor, then the links' (no per-frame objects, and no host
    # synchronisation per frame on a GPU, which the dict of Transform3d costs)
    frames = robot.chain.forward_kinematics_tensor(theta)  # (frames, B*T, 4, 4)
    mats = frames[robot.frame_indices].transpose(0, 1)  # (B*T, L, 4, 4), in link_names order
    return mats.reshape(B, T, len(robot.link_names), 4, 4)


def joint_values(robot: Robot, q: torch.Tensor) -> torch.Tensor:
    """The chain's joint values at the user joints ``q: (B, T, dof)``: ``(B*T, n_pk)``, mimic
    joints included (``theta = q @ mimic + offset``); what :func:`link_poses` runs FK on."""
    q = torch.as_tensor(q, dtype=robot.dtype, device=robot.device)
    if q.ndim != 3 or q.shape[-1] != robot.dof:
        raise ValueError(f"Expected q of shape (B, T, {robot.dof}). Got {tuple(q.shape)}")
    B, T, _ = q.shape
    return q.reshape(B * T, robot.dof) @ robot.mimic + robot.mimic_offset


@dataclass(frozen=True)
class ChainArrays:
    """The FK chain as plain arrays, as pytorch-kinematics' batched FK walks it (``kernels.Chain``
    takes them): ``offsets (F, 4, 4)`` float64, each frame's fixed transform from its parent;
    ``joint (F,)`` the chain joint that moves it; ``kind (F,)`` 0 fixed, 1 revolute, 2
    prismatic; ``parent (F,)`` -1 at the root; ``order (F,)`` the frames level by level from
    the root; ``axes (n_pk, 3)`` float64; ``links (L,)`` the geometry links' frames."""

    offsets: np.ndarray
    joint: np.ndarray
    kind: np.ndarray
    parent: np.ndarray
    order: np.ndarray
    axes: np.ndarray
    links: np.ndarray


def chain_arrays(robot: Robot) -> ChainArrays:
    """``robot``'s chain as :class:`ChainArrays` (from pytorch-kinematics' own tensors)."""
    c = robot.chain

    def ints(t):
        return t.detach().cpu().numpy().astype(np.int32)

    return ChainArrays(offsets=c._static_offsets.detach().cpu().double().numpy(), joint=ints(c._joint_indices_clamped),
                       kind=ints(c.joint_type_indices), parent=ints(c._direct_parent_idx),
                       order=np.concatenate([ints(level) for level in c._bfs_levels]),
                       axes=c.axes.detach().cpu().double().numpy(), links=ints(robot.frame_indices))


def _joint_limits(tree: Tree, name: str) -> tuple[float, float, str]:
    j = next(j for j in tree.joints if j.name == name)
    if j.type == "continuous" or j.limit is None or j.limit.lower is None:
        if j.type == "prismatic":
            raise URDFError(f"{tree.path}: prismatic joint {name!r} has no <limit>")
        return -math.pi, math.pi, j.type
    lo, hi = float(j.limit.lower), float(j.limit.upper)
    if not hi > lo:
        raise URDFError(f"{tree.path}: joint {name!r} has lower {lo} >= upper {hi}")
    return lo, hi, j.type


def _levers(tree: Tree, link_names: list[str], meshes: list[trimesh.Trimesh],
            joint_names: list[str], mimic: np.ndarray) -> np.ndarray:
    """Upper bound, per user joint, on the speed of any robot point per unit joint motion.

    For a revolute joint it bounds the distance from the joint origin (on its axis) to every
    point of every link below it: the sum of joint-origin offsets down to the link plus the
    link mesh radius. Prismatic joints move points at speed 1. (dof,) in m/rad or m/m."""
    by_child = {j.child: j for j in tree.joints}
    radius = {n: float(np.linalg.norm(m.vertices, axis=1).max()) for n, m in zip(link_names, meshes)}
    movable = [j.name for j in tree.joints if j.type in MOVABLE]
    lever_pk = np.zeros(len(movable))
    for link in link_names:
        # walk up from the link, accumulating the offsets of the joints crossed
        dist, cur = radius[link], link
        while cur in by_child:
            j = by_child[cur]
            if j.type in MOVABLE:
                k = movable.index(j.name)
                lever_pk[k] = max(lever_pk[k], 1.0 if j.type == "prismatic" else dist)
            dist += float(np.linalg.norm(np.asarray(j.origin)[:3, 3]))
            cur = j.parent
    return np.abs(mimic) @ lever_pk


def build_robot(spec: RobotSpec, device="cpu", geometry: str = "visual",
                dtype: torch.dtype = torch.float32) -> Robot:
    """Build a :class:`Robot` from a spec: parse, prune, make the pk chain and the meshes."""
    if geometry not in ("visual", "collision"):
        raise ValueError(f"Expected geometry 'visual' or 'collision'. Got {geometry!r}")
    urdf_path = Path(spec.urdf() if callable(spec.urdf) else spec.urdf)
    package_map = spec.package_map() if callable(spec.package_map) else spec.package_map
    tree = read_tree(urdf_path, spec.base, spec.tips, spec.scale)
    chain = pk.build_chain_from_urdf(tree.urdf_text).to(dtype=dtype, device=device)
    pk_joints = chain.get_joint_parameter_names()

    # mimic joints follow their leader: they are not user degrees of freedom
    by_name = {j.name: j for j in tree.joints}
    user = [n for n in tree.movable if by_name[n].mimic is None]
    mimic = np.zeros((len(user), len(pk_joints)))
    offset = np.zeros(len(pk_joints))
    for k, n in enumerate(pk_joints):
        m = by_name[n].mimic
        if m is None:
            mimic[user.index(n), k] = 1.0
        else:
            if m.joint not in user:
                raise URDFError(f"{urdf_path}: joint {n!r} mimics {m.joint!r}, "
                                "which is not a movable joint of the chain")
            mimic[user.index(m.joint), k] = 1.0 if m.multiplier is None else m.multiplier
            offset[k] = 0.0 if m.offset is None else m.offset
    limits = [_joint_limits(tree, n) for n in user]

    link_names, meshes, closed = [], [], []
    for link in tree.links:
        mesh, ok = link_geometry(tree, link, geometry, package_map)
        if mesh is None:
            continue  # a link without geometry (a frame)
        if not len(mesh.faces):
            raise URDFError(f"{urdf_path}: link {link.name!r}: its {geometry} geometry has no triangles")
        link_names.append(link.name)
        meshes.append(mesh)
        closed.append(ok)
    if not meshes:
        other = "collision" if geometry == "visual" else "visual"
        has_other = any(link.collisions if other == "collision" else link.visuals for link in tree.links)
        hint = f"; it has {other} geometry: pass --geometry {other}" if has_other else ""
        raise URDFError(f"{urdf_path}: no link of the chain has {geometry} geometry{hint}")
    frame_indices = chain.get_frame_indices(*link_names)
    return Robot(
        spec=spec, tree=tree, chain=chain, joint_names=user,
        joint_types=[t for _, _, t in limits],
        lower=np.array([lo for lo, _, _ in limits]), upper=np.array([hi for _, hi, _ in limits]),
        link_names=link_names, meshes=meshes, closed=closed,
        levers=_levers(tree, link_names, meshes, user, mimic),
        mimic=torch.as_tensor(mimic, dtype=dtype, device=device),
        mimic_offset=torch.as_tensor(offset, dtype=dtype, device=device),
        frame_indices=frame_indices.to(device), device=torch.device(device), dtype=dtype,
        geometry=geometry,
    )
