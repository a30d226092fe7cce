"""Keypoints of a motion by the robot's own forward kinematics, and its link-box sweep, as
network inputs.

    kp = Keypoints(spec, poses=5)                  # spec: the store's BuildSpec
    feats = kp(x)                                  # x: (B, 2*dof) normalized (c0, c1)
    boxes = BoxSweep(spec)
    inside = boxes(x)                              # (B, voxels) bool: holds the store's volume
    d = box_reach(*BoxPoses(kp)(x), points)        # (B, Q, links): least box distances
    placed = BoxPoses(kp)
    c, axes, _ = placed(x)
    d = field_reach(c, axes, points, placed.fields(x.device))  # least mesh distances

For each of ``poses`` evenly spaced poses of the motion c0 -> c1 (the same interpolation the
store's volumes were swept along: the joint-space line, or the closed loop's IK path), the
8 corners of every link's bounding box (in its own frame) are placed in the world by FK and
expressed in grid coordinates scaled to [-1, 1] over the grid's extent. FK is
``robots.fk.FoldedFK`` (the movable joints alone, the corners folded into constants): a few
dozen tensor operations per call, so a forward stays cheap on a GPU. ``feats`` is
``(B, poses * links * 8 * 3)`` float32. The inputs ``x`` are the training inputs: each joint
mapped linearly from its limits to [-1, 1] (``training.data``).

:class:`BoxPoses` places each link's boxes (its bounding box, or :func:`link_boxes`' slabs) at
the poses of each motion, in voxels about the grid's centre; :func:`box_reach` (a Warp kernel)
gives each box's least signed distance over the poses from query points; :func:`field_reach`
each link mesh's, from the links' distance fields (:meth:`BoxPoses.fields`: the meshes' signed
distances on a grid in each bounding box's frame): ``implicit``'s input per voxel.

:class:`BoxSweep` is the store's own sweep (its poses, grid, semantics and kernels) with every
link's mesh replaced by ``per_link`` boxes in the link frame (:func:`link_boxes`; one: the
mesh's bounding box), grown by ``pad``: it holds every voxel of the store's volume (the boxes
hold the link's solid, and a voxel is on when its cell meets the solid, or when its centre is
inside it, where an open mesh's generalized winding number stays below 1/2 outside its convex
hull: an open mesh's boxes are cut from its hull). Its links take the two boxes'
separating-axis test (no triangles, no winding numbers), in the meshes' sweep kernels: the
voxels each pose's culled box holds are still all tested (``factory bench --box-sweep``
measures both sweeps).
"""

from __future__ import annotations

import functools
import itertools

import numpy as np
import torch
import trimesh
import warp as wp

from kernels import Fields, LinkMeshes, signed_distance
from kernels import box_reach as _box_reach
from kernels import field_reach as _field_reach
from robots.fk import FoldedFK

from .pipeline import Generator, robot_for
from .spec import BuildSpec

__all__ = ["Keypoints", "BoxPoses", "BoxSweep", "link_boxes", "box_reach", "field_reach", "box_travel"]

FIELD_CELLS = 24  # nodes along a link's longest side in its distance field (BoxPoses.fields)
FIELD_MARGIN = 1.0  # voxels the field's grid extends past the link's bounding box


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
        self.store_poses = spec.resolve_steps(self._cpu.dt)  # the poses per motion the store's sweeps took
        self._robots = {}
        r = self._cpu
        corners = []
        for m in r.meshes:
            lo, hi = np.asarray(m.bounds, np.float64)
            corners.append([[hi[i] if b else lo[i] for i, b in enumerate(bits)]
                            for bits in itertools.product((0, 1), repeat=3)])
        self._fk = FoldedFK(r, points=np.asarray(corners)).to("cpu", torch.float32)  # (L, 8, 3)
        g = self.grid = r.grid  # the grid the keypoints' frame maps to [-1, 1]^3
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
    def __call__(self, x: torch.Tensor, anchored: torch.Tensor | None = None) -> torch.Tensor:
        """``(B, features)``: the keypoints of motions ``x``; from their links' anchor frames at
        the keypoints' poses where given (``anchored``: ``(B * poses, L, 4, 4)``, FoldedFK.anchored's:
        one FK shared, :meth:`every`)."""
        _, fk, centre, half, _, _ = self._on(x.device)
        with torch.autocast(x.device.type, enabled=False):
            pts = fk.points(self.path(x) if anchored is None else None, anchored)  # (B * K, L, 8, 3)
            return ((pts - centre) / half).reshape(x.shape[0], -1)

    def every(self, poses: int) -> int | None:
        """``s`` where the keypoints' poses are every s-th of ``poses`` evenly spaced ones (the same
        interpolation, bit for bit: dyadic fractions of a straight joint-space line), else None
        (the closed loop's poses come from IK, step by step)."""
        if self._cpu.spec.kind == "cl" or (poses - 1) % (self.poses - 1):
            return None
        s = (poses - 1) // (self.poses - 1)
        return s if s & (s - 1) == 0 and (self.poses - 1) & (self.poses - 2) == 0 else None

    def path(self, x: torch.Tensor, poses: int | None = None) -> torch.Tensor:
        """``(B * poses, dof)`` float32: ``poses`` (default: the keypoints') evenly spaced poses of
        each motion, on ``x``'s device."""
        robot, _, _, _, lo, span = self._on(x.device)
        q = _joint_values(x, lo, span)  # (B, 2, dof)
        return robot.interpolate(q[:, 0], q[:, 1], poses or self.poses).reshape(-1, self.dof)  # (B, K, dof) flat


def _surface(mesh: trimesh.Trimesh, per_link: int) -> trimesh.Trimesh:
    """What a link's boxes are cut from: its mesh, or for an open mesh cut into several boxes
    its convex hull (an open mesh's inside, winding number >= 1/2, lies in its hull)."""
    closed = mesh.is_watertight and mesh.is_winding_consistent
    return mesh if closed or per_link == 1 else mesh.convex_hull


class BoxPoses:
    """Each link's ``per_link`` boxes (:func:`link_boxes`; one: its bounding box) at ``poses``
    evenly spaced poses of each motion (default: the keypoints'), by ``keypoints`` (a
    :class:`Keypoints`: its robot and FK on ``x``'s device, float32): ``(centre, axes, half)``,
    the boxes' centres ``(B, poses, L * per_link, 3)`` (a link's boxes
    in a row; a link with fewer repeats its last), unit axes as rows ``(..., 3, 3)`` and half
    sizes ``(..., 3)``, in voxels of the store's grid about its box's centre (the frame the
    keypoints scale to [-1, 1])."""

    def __init__(self, keypoints: Keypoints, per_link: int = 1, poses: int | None = None):
        if per_link < 1:
            raise ValueError(f"Expected at least 1 box a link. Got {per_link}")
        if poses is not None and poses < 2:
            raise ValueError(f"Expected at least 2 poses per motion (its two ends). Got {poses}")
        self.keypoints, self.per_link, self.poses = keypoints, int(per_link), int(poses or keypoints.poses)
        meshes = keypoints._cpu.meshes
        centre, half = np.zeros((len(meshes), per_link, 3)), np.zeros((len(meshes), per_link, 3))
        for n, m in enumerate(meshes):
            surface = _surface(m, per_link)
            boxes = link_boxes(surface.vertices, surface.faces, per_link)
            boxes += boxes[-1:] * (per_link - len(boxes))
            centre[n] = [(lo + hi) / 2 for lo, hi in boxes]
            half[n] = [(hi - lo) / 2 for lo, hi in boxes]
        g = keypoints.grid
        self._voxel, self.boxes = float(g.voxel), len(meshes) * per_link
        self._centre = torch.tensor(centre, dtype=torch.float32)  # (L, per_link, 3) in the link frames
        self._half = torch.tensor(half.reshape(-1, 3) / g.voxel, dtype=torch.float32)
        self._on, self._grids, self._fields = {}, None, {}

    @torch.compiler.disable  # made once, in numpy and Warp: not traced
    def fields(self, device) -> Fields:
        """Each link's signed distance to its mesh (``kernels.signed_distance``: negative inside,
        by the sweeps' inside test), in voxels, on a node grid over its bounding box grown by
        :data:`FIELD_MARGIN` voxels, :data:`FIELD_CELLS` nodes along its longest side, in its
        box's frame (what :func:`field_reach` puts a point in): ``kernels.Fields`` on ``device``,
        the grids computed once (on the CPU). One box a link."""
        if self.per_link != 1:
            raise ValueError(f"Expected one box a link for the links' distance fields. Got {self.per_link}")
        if self._grids is None:
            meshes = self.keypoints._cpu.meshes
            lm, grids = LinkMeshes([(m.vertices, m.faces) for m in meshes]), []
            for n in range(len(meshes)):
                h = self._half[n].double().numpy() + FIELD_MARGIN
                dims = np.maximum(np.ceil((FIELD_CELLS - 1) * h / h.max()).astype(int) + 1, 2)
                r = np.stack(np.meshgrid(*[np.linspace(-h[d], h[d], dims[d]) for d in range(3)], indexing="ij"), -1)
                d = signed_distance(lm, n, self._centre[n, 0].double().numpy() + r.reshape(-1, 3) * self._voxel)
                grids.append((-h, h, d.reshape(*dims) / self._voxel))
            self._grids = grids
        if str(device) not in self._fields:
            self._fields[str(device)] = Fields(self._grids, device=str(device))
        return self._fields[str(device)]

    @torch.no_grad()
    def __call__(self, x: torch.Tensor, frames: bool = False):
        """The boxes of motions ``x``; with ``frames``, also the links' anchor frames at the poses
        (``(B * poses, L, 4, 4)``, FoldedFK.anchored's: what :class:`Keypoints` takes)."""
        if x.device not in self._on:
            self._on[x.device] = self._centre.to(x.device), self._half.to(x.device)
        centre, half = self._on[x.device]
        _, fk, origin, _, _, _ = self.keypoints._on(x.device)  # origin: the grid's centre, metres
        with torch.autocast(x.device.type, enabled=False):
            anchored = fk.anchored(self.keypoints.path(x, self.poses))
            T = fk(None, anchored)  # link poses (N, L, 4, 4): one FK
            R = T[..., None, :3, :3]
            world = (R @ centre[..., None]).squeeze(-1) + T[..., None, :3, 3]  # (N, L, per_link, 3)
            shape = (len(x), self.poses, self.boxes)
            boxes = (((world - origin) / self._voxel).reshape(*shape, 3),
                     R.transpose(-1, -2).expand(*R.shape[:2], self.per_link, 3, 3).reshape(*shape, 3, 3),
                     half.expand(*shape, 3))
            return (boxes, anchored) if frames else boxes


@torch.compiler.disable  # a Warp launch: torch.compile calls it as it is (tracing Warp's views recompiles)
@torch.no_grad()
def box_reach(centre: torch.Tensor, axes: torch.Tensor, half: torch.Tensor, points: torch.Tensor) -> torch.Tensor:
    """``(B, Q, L)`` float32: each box's least signed distance over the poses from each point
    (:func:`kernels.box_reach`), for boxes of B motions of K poses and L links (``centre``,
    ``half``: ``(B, K, L, 3)``, ``axes``: ``(B, K, L, 3, 3)``, unit axes as rows) and ``points``
    ``(Q, 3)`` (shared by the motions) or ``(B, Q, 3)`` (each motion's own), in the same units,
    all on one device (on CUDA, in its current stream)."""
    c, a, p, out, stream = _reach_arrays(centre, axes, points)
    if out.numel():
        h = wp.from_torch(half.detach().float().contiguous().view(-1, 3), dtype=wp.vec3)
        _box_reach(c, a, h, p, wp.from_torch(out.view(-1)), poses=centre.shape[1], links=centre.shape[2],
                   per_motion=points.ndim == 3, stream=stream)
    return out


def _reach_arrays(centre: torch.Tensor, axes: torch.Tensor, points: torch.Tensor):
    """A reach launch's Warp views of ``centre``, ``axes`` and ``points`` (float32, contiguous),
    its ``(B, Q, L)`` output tensor and the CUDA stream (torch's current) or None."""
    B, K, L = centre.shape[:3]
    if points.ndim == 3 and points.shape[0] != B:
        raise ValueError(f"Expected points of shape (Q, 3) or ({B}, Q, 3). Got {tuple(points.shape)}")
    c, a, p = (t.detach().float().contiguous() for t in (centre, axes, points))
    out = torch.empty(B, p.shape[-2], L, dtype=torch.float32, device=c.device)
    stream = wp.stream_from_torch(torch.cuda.current_stream(c.device)) if c.is_cuda else None
    return (wp.from_torch(c.view(-1, 3), dtype=wp.vec3), wp.from_torch(a.view(-1, 3, 3), dtype=wp.mat33),
            wp.from_torch(p.view(-1, 3), dtype=wp.vec3), out, stream)


@torch.compiler.disable  # as box_reach
@torch.no_grad()
def field_reach(centre: torch.Tensor, axes: torch.Tensor, points: torch.Tensor, fields: Fields,
                travel: torch.Tensor | None = None, cap: float | None = None):
    """:func:`box_reach` to the links' meshes: ``(B, Q, L)`` float32, each link's least signed
    distance over the poses from each point, by its distance field (``fields``: one a link,
    :meth:`BoxPoses.fields`; :func:`kernels.field_reach`). With ``travel`` (:func:`box_travel`,
    ``(B, K - 1, L)``) also a lower bound of that distance over the whole motion, between the
    poses too: ``(reach, bound)``; with ``cap`` as well, both exact below ``cap`` and each point's
    least over the links exact, the poses that cannot matter skipped (``kernels.field_reach``)."""
    c, a, p, out, stream = _reach_arrays(centre, axes, points)
    bound = None if travel is None else torch.empty_like(out)
    if cap is not None and travel is None:
        raise ValueError("Expected travel with cap (the skips follow the travel)")
    if out.numel():
        extra = {} if travel is None else {
            "travel": wp.from_torch(travel.detach().float().contiguous().view(-1)),
            "bound": wp.from_torch(bound.view(-1))}
        if cap is not None:
            ceiling = torch.empty(out.shape[:2], dtype=out.dtype, device=out.device)
            extra.update(cap=cap, ceiling=wp.from_torch(ceiling.view(-1)))
        _field_reach(c, a, p, wp.from_torch(out.view(-1)), fields, poses=centre.shape[1], per_motion=points.ndim == 3,
                     stream=stream, **extra)
    return out if travel is None else (out, bound)


@functools.cache
def _corners(device: torch.device, dtype: torch.dtype) -> torch.Tensor:
    """A box's 8 corners in units of its half extents, one tensor per device: made on the first
    (eager) call, so a CUDA graph captured later copies nothing from the host."""
    return torch.tensor([[i, j, k] for i in (-1, 1) for j in (-1, 1) for k in (-1, 1)], dtype=dtype, device=device)


@torch.no_grad()
def box_travel(centre: torch.Tensor, axes: torch.Tensor, half: torch.Tensor) -> torch.Tensor:
    """``(B, K - 1, L)``: how far each box (:class:`BoxPoses`' ``(centre, axes, half)``) moves from
    each pose to the next: the farthest of its corners (a rigid motion moves a point by an
    affine map of it, whose length is convex, so no point of the box moves farther)."""
    unit = _corners(half.device, half.dtype)
    corners = centre[..., None, :] + torch.einsum("bklcj,bklji->bklci", unit * half[..., None, :], axes)
    return (corners[:, 1:] - corners[:, :-1]).norm(dim=-1).amax(-1)


def _crossings(v: np.ndarray, f: np.ndarray, axis: int, z: float) -> np.ndarray:
    """Where the triangles' edges cross the plane ``x[axis] = z``: ``(n, 3)`` points."""
    a = v[f].reshape(-1, 3)
    b = v[np.roll(f, -1, axis=1)].reshape(-1, 3)
    da, db = a[:, axis] - z, b[:, axis] - z
    m = (da * db) < 0
    t = (da[m] / (da[m] - db[m]))[:, None]
    p = a[m] + t * (b[m] - a[m])
    p[:, axis] = z
    return p


def _slab_bounds(v: np.ndarray, f: np.ndarray, axis: int, slabs: int) -> np.ndarray:
    """``(slabs, 2, 3)``: the bounds of the surface within each of ``slabs`` even slabs of its
    bounding box along ``axis`` (nan where none of it lies). A triangle's part in a slab is a
    polygon whose corners are its vertices in the slab and its edges' crossings of the planes."""
    z = np.linspace(v[:, axis].min(), v[:, axis].max(), slabs + 1)
    cross = [_crossings(v, f, axis, zz) for zz in z]
    out = np.full((slabs, 2, 3), np.nan)
    for m in range(slabs):
        pts = np.concatenate([v[(v[:, axis] >= z[m]) & (v[:, axis] <= z[m + 1])], cross[m], cross[m + 1]])
        if len(pts):
            out[m] = pts.min(0), pts.max(0)
    return out


def _least_runs(bounds: np.ndarray, count: int) -> tuple[float, list[tuple[np.ndarray, np.ndarray]]]:
    """The least total volume of at most ``count`` runs of consecutive slabs covering them all
    (each run: the union of its slabs' ``bounds``), and the runs' boxes (empty runs left out):
    the fewest runs within 0.1 % of that volume (a box's slabs are the box: one run)."""
    n = len(bounds)

    def box(i, j):
        b = bounds[i:j]
        if np.isnan(b[:, 0, 0]).all():
            return None
        return np.nanmin(b[:, 0], 0), np.nanmax(b[:, 1], 0)

    vol = np.zeros((n + 1, n + 1))
    for i in range(n):
        for j in range(i + 1, n + 1):
            r = box(i, j)
            vol[i, j] = 0.0 if r is None else float(np.prod(r[1] - r[0]))
    cost = np.full((count + 1, n + 1), np.inf)
    cut = np.zeros((count + 1, n + 1), int)
    cost[0, 0] = 0.0
    for k in range(1, count + 1):
        for j in range(1, n + 1):
            c = cost[k - 1, :j] + vol[:j, j]
            cut[k, j] = int(np.argmin(c))
            cost[k, j] = c[cut[k, j]]
    k = int(np.flatnonzero(cost[1:, n] <= cost[1:, n].min() * 1.001)[0]) + 1
    runs, j = [], n
    for kk in range(k, 0, -1):
        runs.append((cut[kk, j], j))
        j = cut[kk, j]
    return float(cost[k, n]), [r for r in (box(i, j) for i, j in runs[::-1]) if r is not None]


def link_boxes(vertices, faces, count: int, candidates: int = 16) -> list[tuple[np.ndarray, np.ndarray]]:
    """At most ``count`` boxes ``(lo, hi)`` in the link frame whose union holds a closed
    surface's solid: its bounding box cut into slabs along one axis, at ``count - 1`` of
    ``candidates - 1`` even cut planes, each slab shrunk to the bounds of the surface within it
    (the least total volume over the three axes). Exact: a point of the solid in a slab leaves
    the solid along either other axis at a surface point in the slab, and across the slab's
    plane the solid's section is bounded by surface points in that plane; a slab no surface
    meets holds none of the solid. ``count`` 1: the bounding box."""
    v = np.asarray(vertices, np.float64)
    f = np.asarray(faces, np.int64)
    if count <= 1:
        return [(v.min(0), v.max(0))]
    return min((_least_runs(_slab_bounds(v, f, axis, candidates), count) for axis in range(3)),
               key=lambda r: r[0])[1]


class BoxSweep(Generator):
    """The store's sweep of ``per_link`` boxes a link (grown by ``pad`` metres): ``(B, voxels)``
    bool for normalized inputs ``x`` on this sweep's device. Its links are boxes: they take
    the two boxes' separating-axis test (``kernels.LinkMeshes.boxes``)."""

    boxes = True

    def __init__(self, spec: BuildSpec | dict, device: str = "cpu", pad: float = 1e-4, per_link: int = 1):
        self.pad, self.per_link = float(pad), int(per_link)
        if self.per_link < 1:
            raise ValueError(f"Expected at least one box per link. Got {per_link}")
        super().__init__(BuildSpec.from_dict(spec) if isinstance(spec, dict) else spec, device)
        r = self.robot
        self._lo = torch.as_tensor(r.lower, dtype=torch.float64, device=r.device)
        self._span = torch.as_tensor(r.upper - r.lower, dtype=torch.float64, device=r.device)

    def link_geometry(self) -> list[tuple[np.ndarray, np.ndarray]]:
        boxes, self._owner = [], []
        for n, m in enumerate(self.robot.meshes):
            surface = _surface(m, self.per_link)
            for lo, hi in link_boxes(surface.vertices, surface.faces, self.per_link):
                b = trimesh.creation.box(bounds=np.stack([lo - self.pad, hi + self.pad]))
                boxes.append((b.vertices, b.faces))
                self._owner.append(n)
        return boxes

    def poses(self, c0, c1):
        P, pad = super().poses(c0, c1)
        return P[:, :, self._owner].contiguous(), pad

    @torch.no_grad()
    def __call__(self, x: torch.Tensor) -> torch.Tensor:
        q = _joint_values(x, self._lo, self._span)
        occ = self.occupancy(q[:, 0], q[:, 1])
        if occ.device.is_cuda:
            wp.synchronize_device(occ.device)
        return wp.to_torch(occ).reshape(x.shape[0], -1).to(x.device).bool()
