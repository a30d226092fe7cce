"""Swept-volume predictors: the paper's networks (Sec. IV-C) and ours.

All map ``x: (B, 2*dof)`` (normalized c0, c1) to ``(B, V)`` values for the grid in C order.
``build_model(name, dof, grid_shape)`` picks one:

- ``paper``: fully connected [500, 1000, 2000, 4000] -> V, ReLU after every layer including
  the output (so its output is read directly as occupancy, thresholded at tau). For grids of
  80^3 and more (``kuka80``) the paper's decoder: FC [125, 250, 500, 1000], the 1000 reshaped to
  10^3, then three 3x3x3 stride-2 transposed convolutions (16, 16, 1 filters) to 80^3.
- ``fc``: ours, the paper's FC widths ending in logits (no output ReLU), for BCE; its recipe
  (``training.compare.VARIANTS["fc"]``: batch 1024, AdamW 1e-3 with a cosine to zero, bfloat16
  autocast) trains it at many times the paper recipe's samples/s.
- ``kin``: ours, ``fc`` fed also the motion's keypoints by the robot's own FK (the link box
  corners of ``poses`` (default 17) poses along c0 -> c1, :class:`factory.kinematics.Keypoints`, in grid
  coordinates): the network starts from where the links are instead of learning the
  kinematics; the FK runs inside ``forward`` (float32, no gradient). Built with ``spec``, the
  store's build spec (a checkpoint's ``dataset.spec``).
- ``box``: ours, ``kin`` carving the links' box sweep (:class:`factory.kinematics.BoxSweep`:
  the store's own sweep with each link's mesh replaced by :data:`BOX_PER_LINK` boxes that hold
  it, so the sweep holds every voxel of the true volume): ``kin``'s logits where the sweep is
  on, :data:`OUTSIDE` where it is off, so the network learns only which voxels of the boxes'
  sweep the meshes leave empty and misses nothing the boxes hold. The sweep runs inside
  ``forward`` (the store's kernels, the boxes' test); in training, once per store row
  (:class:`SweepCache`).
- ``implicit``: ours, an occupancy function of a point: ``kin``'s inputs encoded once per motion
  into a code, and a small MLP per voxel of the code, the Fourier features of the voxel centre
  (in the keypoints' frame: the training grid's box mapped to [-1, 1]^3; frequencies those the
  training grid samples, :func:`_octaves`) and the centre's reach: each link's least signed
  distance over :data:`IMPLICIT_REACH_POSES` poses (the store's own where it has fewer) to its
  mesh (negative inside; the links' distance fields, :meth:`factory.kinematics.BoxPoses.fields`,
  :meth:`Implicit._reach`) and a lower bound of it between the poses (from how far each link
  moves: the truth lies between), so that each voxel starts from how near the links pass it;
  its logit is the MLP's plus the reach's own rule (on where a link passes within a learned
  threshold), so that it starts from the geometry's answer. Trained on
  :data:`IMPLICIT_QUERIES` voxels of each sample a step, :data:`IMPLICIT_NEAR_SURFACE` of them
  within a voxel of its surface (the trainer draws them, ``--queries``); asked for any
  grid of the same workspace (:meth:`Implicit.at_grid`), so one model trained on kuka20 answers
  at kuka80. Across resolutions only ``center`` stores hold the same function (a voxel centre
  inside the robot); an ``overlap`` voxel's answer depends on its width.
- ``conv``: ours. FC [500, 1000] to a coarse 3D latent of 32 channels at grid/4, then three
  3x3x3 transposed convolutions (x2, x2, x1) with ReLU, cropped to the grid; outputs logits.
  It shares weights across space, which a 4000-wide FC layer cannot.

Models whose outputs are logits say so with ``model.logits = True``; :func:`probabilities`
turns any model's output into [0, 1] occupancy.
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn

from .data import pack_bits_torch, unpack_bits_torch
from .options import MODELS

__all__ = ["PaperFC", "LogitFC", "KinFC", "BoxKin", "SweepCache", "Implicit", "Refined", "refinement",
           "PaperDeconv", "ConvDecoder", "build_model", "probabilities", "MODELS", "KEYPOINT_MODELS", "BOX_PER_LINK",
           "IMPLICIT_QUERIES", "IMPLICIT_NEAR_SURFACE", "IMPLICIT_REACH_POSES"]

KEYPOINT_MODELS = ("kin", "box", "implicit")  # the models fed keypoints of ``poses`` poses (and built from the spec)
OUTSIDE = -1.0e4  # box's logit outside the boxes' sweep: occupancy exactly 0
KIN_POSES = 17  # poses per motion whose keypoints ``kin`` takes (F1 rose ~2 points a doubling up to 33 on ur3)
KIN_LEGACY_POSES = 5  # what a kin checkpoint from before the poses field took
BOX_PER_LINK = 4  # boxes per link in ``box``'s sweep (factory.kinematics.link_boxes)
BOX_LEGACY_PER_LINK = 1  # what a box checkpoint from before the boxes_per_link field took
CACHE_FRACTION = 0.25  # of a GPU's free memory that box's kept sweeps may take (SweepCache)
CACHE_CPU_BYTES = 1 << 30  # and on the CPU
IMPLICIT_QUERIES = 512  # voxels a training step asks implicit for, each sample its own (docs/figures/49)
IMPLICIT_NEAR_SURFACE = 0.5  # of them drawn within a voxel of the sample's surface (the rest uniform)
IMPLICIT_SAMPLES_PER_PERIOD = 4  # voxels of the training grid per period of its finest Fourier feature, per axis
REACH_SCALE = 4.0  # training voxels: implicit's mesh distances enter as d / this, clamped to [-1, 2]
# reach at or above this enters as 2, the clamp's top: kernels.field_reach's cap, on by default (with the same
# answers, measured faster on sawyer's, pr's and kuka20's batched prediction and training step on a 2-core AMD
# EPYC CPU and on an H100)
REACH_CAP = 2.0 * REACH_SCALE
IMPLICIT_REACH_POSES = 65  # poses a motion implicit measures its reach at, at most the store's (keypoints: --poses)
PRIOR_SLOPE = 4.0  # implicit's prior logit per training voxel of reach, at initialisation
PRIOR_THRESHOLDS = {"overlap": 0.7, "center": 0.0}  # its reach (voxels) at logit 0, at initialisation
IMPLICIT_CHUNK = 1 << 26  # activations (batch x voxels x width) a decoder pass may hold in prediction (docs/figures/51)


def _mlp(sizes, final_relu=True):
    layers = []
    for i, (a, b) in enumerate(zip(sizes[:-1], sizes[1:])):
        layers.append(nn.Linear(a, b))
        if final_relu or i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


class PaperFC(nn.Module):
    """Fully connected, ReLU after every layer (the output too, unless the class gives logits)."""

    logits = False

    def __init__(self, in_dim: int, voxels: int, hidden=(500, 1000, 2000, 4000)):
        super().__init__()
        self.net = _mlp([in_dim, *hidden, voxels], final_relu=not self.logits)

    def forward(self, x):
        return self.net(x)


class LogitFC(PaperFC):
    """The paper's FC network ending in logits (no output ReLU)."""

    logits = True


class KinFC(nn.Module):
    """``fc`` over (x, keypoints(x)): ``keypoints`` maps (B, in_dim) to (B, keypoints.features)."""

    logits = True

    def __init__(self, in_dim: int, voxels: int, keypoints, hidden=(500, 1000, 2000, 4000)):
        super().__init__()
        self.keypoints = keypoints
        self.net = _mlp([in_dim + keypoints.features, *hidden, voxels], final_relu=False)

    def forward(self, x):
        return self.net(torch.cat([x, self.keypoints(x).to(x.dtype)], dim=1))


class BoxKin(KinFC):
    """:class:`KinFC` inside the box sweep ``boxes(spec, device)`` (a :class:`factory.kinematics.BoxSweep`
    made once per device): its logits where the sweep is on, :data:`OUTSIDE` elsewhere.

    ``forward(x, rows)`` with the store rows of ``x`` (the trainer passes them, ``takes_rows``)
    sweeps each row once per device and keeps it, packed (:class:`SweepCache`), so that later
    epochs read the sweep instead of computing it; without ``rows`` every call sweeps."""

    not_graphable = "its box sweep runs Warp kernels that wait on the host: not captured in a CUDA graph"
    takes_rows = True

    def __init__(self, in_dim: int, voxels: int, keypoints, boxes, hidden=(500, 1000, 2000, 4000)):
        super().__init__(in_dim, voxels, keypoints, hidden)
        self._boxes, self._sweeps, self._caches = boxes, {}, {}
        self.voxels = voxels

    def sweep(self, x):
        key = str(x.device)
        if key not in self._sweeps:
            self._sweeps[key] = self._boxes(key)
        return self._sweeps[key](x)

    def forward(self, x, rows=None):
        if rows is None:
            inside = self.sweep(x)
        else:
            key = str(x.device)
            if key not in self._caches:
                self._caches[key] = SweepCache(self.sweep, self.voxels, x.device)
            inside = self._caches[key](x, rows)
        return super().forward(x).masked_fill(~inside, OUTSIDE)


class SweepCache:
    """Each store row's ``sweep`` ((B, voxels) bool of inputs ``x``) computed once, kept packed
    (a bit a voxel) on ``device``, in at most ``budget`` bytes (default: :data:`CACHE_FRACTION`
    of the GPU's free memory when first used, :data:`CACHE_CPU_BYTES` on the CPU); rows past
    the budget are swept at every call. ``cache(x, rows)`` equals ``sweep(x)``."""

    def __init__(self, sweep, voxels: int, device, budget: int | None = None):
        self.sweep, self.voxels, self.device = sweep, int(voxels), torch.device(device)
        self.row_bytes = -(-self.voxels // 8)
        if budget is None:
            if self.device.type == "cuda":
                budget = int(CACHE_FRACTION * torch.cuda.mem_get_info(self.device)[0])
            else:
                budget = CACHE_CPU_BYTES
        self.max_rows = int(budget) // self.row_bytes
        self.packed = torch.zeros((0, self.row_bytes), dtype=torch.uint8, device=self.device)
        self.known = np.zeros(0, dtype=bool)  # on the host: which rows are kept, asked without waiting

    def __len__(self) -> int:
        """Rows kept."""
        return int(self.known.sum())

    def _grow(self, rows: int) -> None:
        n = min(self.max_rows, max(rows, 2 * len(self.known)))
        packed = torch.zeros((n, self.row_bytes), dtype=torch.uint8, device=self.device)
        packed[:len(self.known)] = self.packed
        self.packed, self.known = packed, np.concatenate([self.known, np.zeros(n - len(self.known), bool)])

    def __call__(self, x: torch.Tensor, rows) -> torch.Tensor:
        """The sweep of ``x``, whose store rows are ``rows`` (best on the CPU: no wait on the device)."""
        rows = torch.as_tensor(rows).cpu().numpy().astype(np.int64)
        top = int(rows.max()) + 1 if len(rows) else 0
        if top > self.max_rows:
            return self.sweep(x)
        if top > len(self.known):
            self._grow(top)
        index = torch.from_numpy(rows).to(self.device)
        new = ~self.known[rows]
        if new.any():
            fresh = torch.from_numpy(new).to(self.device)
            self.packed[index[fresh]] = pack_bits_torch(self.sweep(x[fresh]))
            self.known[rows[new]] = True
        return unpack_bits_torch(self.packed[index], self.voxels, torch.bool)


class Implicit(nn.Module):
    """Occupancy of voxel centres given a motion: ``encoder([x, keypoints(x)])`` is the motion's
    code (once per sample); each centre's Fourier features, its reach (each link's least signed
    distance to its mesh over ``boxes.poses`` poses, placed by ``boxes``, a
    :class:`factory.kinematics.BoxPoses`, in training voxels, and a lower bound of it between
    the poses from how far each link moves, both as ``d /`` :data:`REACH_SCALE` clamped to
    [-1, 2]) and the code meet in one layer of ``width`` units, then ``depth`` more
    layers and one logit, added to the geometry's own answer ``slope * (threshold - least
    reach)``: on where some link's mesh passes within ``threshold`` voxels of the centre (both
    learned, from :data:`PRIOR_SLOPE` and :data:`PRIOR_THRESHOLDS` of the store's
    ``semantics``; an overlap voxel's threshold is in its own widths). The decoder's last layer
    starts at zero: an untrained model answers that rule. The keypoints' grid (the store's) is
    the grid it is trained on; its box, mapped to [-1, 1]^3 as the keypoints are, is the frame
    of every grid :meth:`at_grid` asks for. ``forward(x, queries)`` predicts the voxels
    ``queries`` (flat indices) of the current grid, all of them without."""

    logits = True

    def __init__(self, in_dim: int, keypoints, boxes, hidden=(500, 1000), *, width=128, depth=2,
                 semantics: str = "overlap"):
        super().__init__()
        self.keypoints, self.boxes, self.semantics = keypoints, boxes, semantics
        self.slope = nn.Parameter(torch.tensor(PRIOR_SLOPE))
        self.threshold = nn.Parameter(torch.tensor(PRIOR_THRESHOLDS[semantics]))
        self.encoder = _mlp([in_dim + keypoints.features, *hidden, width], final_relu=False)
        shape, voxel, origin = _grid_fields(keypoints.grid)
        self.register_buffer("octaves", _octaves(shape), persistent=False)
        self.point_in = nn.Linear(3 * (1 + 2 * self.octaves.shape[1]), width)
        self.links = boxes.boxes
        #: reach above this enters as its clamp (2): kernels.field_reach skips the poses that cannot come
        #: under it and keeps each voxel's least over the links exact (the prior's): the same answers;
        #: None computes every distance
        self.reach_cap = REACH_CAP
        self.reach_in = nn.Linear(2 * self.links, width)  # each link's reach and its bound between the poses
        layers = [nn.ReLU()]
        for _ in range(depth):
            layers += [nn.Linear(width, width), nn.ReLU()]
        self.decoder = nn.Sequential(*layers, nn.Linear(width, 1))
        nn.init.zeros_(self.decoder[-1].weight)
        nn.init.zeros_(self.decoder[-1].bias)
        extent = np.asarray(shape, np.float64) * voxel
        self._centre, self._half, self._voxel = np.asarray(origin, np.float64) + extent / 2, extent / 2, voxel
        # [-1, 1]^3 to training voxels about the box's centre (the frame of ``boxes``)
        self.register_buffer("to_voxels", torch.tensor(self._half / voxel, dtype=torch.float32), persistent=False)
        self.register_buffer("points", torch.zeros(0, 3), persistent=False)
        self.at_grid(keypoints.grid)

    def at_grid(self, grid) -> Implicit:
        """Answer for ``grid`` (a dict or object with shape, voxel, origin) from now on: its voxel
        centres in the training grid's frame, C order (as the stores flatten a grid)."""
        shape, voxel, origin = _grid_fields(grid)
        axes = [origin[d] + (np.arange(shape[d]) + 0.5) * voxel for d in range(3)]
        centres = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)
        u = (centres - self._centre) / self._half
        self.points = torch.tensor(u, dtype=torch.float32, device=self.points.device)
        self.grid_shape, self.voxels = shape, math.prod(shape)
        # an overlap voxel is on where a link meets its cell: the threshold is in its own widths
        self.width_ratio = voxel / self._voxel if self.semantics == "overlap" else 1.0
        return self

    @property
    def field_lookups(self) -> int:
        """Distance-field lookups one motion's prediction over the current grid asks at most:
        each voxel's reach to each link at each of its poses (the cap skips some)."""
        return self.voxels * self.links * self.boxes.poses

    def _features(self, u: torch.Tensor) -> torch.Tensor:
        a = u[..., None] * self.octaves  # (..., 3, octaves)
        return torch.cat([u, a.sin().flatten(-2), a.cos().flatten(-2)], dim=-1)

    def _reach(self, boxes, u: torch.Tensor, travel: torch.Tensor):
        """``(reach, bound)``, each ``(B, Q, L)``: each link's least signed distance (training
        voxels) over the motion's poses from the points ``u`` (``(Q, 3)`` or each motion's
        ``(B, Q, 3)``, the [-1, 1]^3 frame) to its mesh, placed by ``boxes``
        (:class:`factory.kinematics.BoxPoses` of the motions), by the links' distance fields, and
        a lower bound of it between the poses too, from how far the links move (``travel``,
        :func:`factory.kinematics.box_travel`): the truth lies between
        (:func:`factory.kinematics.field_reach`, a Warp kernel, float32). With ``reach_cap`` both
        are exact below it and at least it above (the inputs clamp there), each voxel's least over
        the links exact."""
        from factory.kinematics import field_reach

        cap = self.reach_cap
        points, fields = u.float() * self.to_voxels, self.boxes.fields(u.device)
        if cap is None or u.ndim == 2:  # shared points: the grid's, in its order
            return field_reach(boxes[0], boxes[1], points, fields, travel, cap=cap)
        # each motion's own points in grid order (a 64^3 lattice over the box), so that the kernel's
        # warps (one link, consecutive points) skip alike; the answers go back to the points' order
        cell = ((u.detach().float() + 1) * 32).floor().clamp(0, 63).long()
        order = ((cell[..., 0] * 64 + cell[..., 1]) * 64 + cell[..., 2]).argsort(dim=1)
        near = points.gather(1, order[..., None].expand(-1, -1, 3))
        back = order[..., None].expand(-1, -1, boxes[0].shape[2])
        return tuple(torch.empty_like(r).scatter_(1, back, r) for r in field_reach(boxes[0], boxes[1], near, fields,
                                                                                    travel, cap=cap))

    def _kinematics(self, x):
        """``(keypoints, boxes)`` of motions ``x``: one FK for both where the keypoints' poses are
        among the boxes' (every s-th), else one each."""
        every = self.keypoints.every(self.boxes.poses)
        if every is None:
            return self.keypoints(x), self.boxes(x)
        boxes, anchored = self.boxes(x, frames=True)
        anchored = anchored.unflatten(0, (len(x), self.boxes.poses))[:, ::every].flatten(0, 1)
        return self.keypoints(x, anchored.contiguous()), boxes

    def forward(self, x, queries=None):
        from factory.kinematics import box_travel

        kp, boxes = self._kinematics(x)
        code = self.encoder(torch.cat([x, kp.to(x.dtype)], dim=1))  # (B, width)
        travel = box_travel(*boxes)
        points = self.points if queries is None else self.points[queries]  # (Q, 3), or (B, Q, 3): a sample's own
        # chunks bound prediction's memory; in training autograd keeps every chunk's activations anyway
        whole = torch.is_grad_enabled() or points.ndim == 3
        step = len(points) if whole else max(1, IMPLICIT_CHUNK // (len(x) * code.shape[1]))
        out = []
        for p in (points,) if whole else points.split(step):
            d, bound = self._reach(boxes, p, travel)
            at = self.point_in(self._features(p))
            reach = (torch.cat([d, bound], dim=-1) / REACH_SCALE).clamp(-1, 2).to(code.dtype)
            h = code[:, None, :] + (at if at.ndim == 3 else at[None]) + self.reach_in(reach)
            prior = self.slope * (self.threshold * self.width_ratio - d.amin(-1))
            out.append(self.decoder(h).squeeze(-1).float() + prior)
        return torch.cat(out, dim=1)


class Refined(nn.Module):
    """A grid-locked ``model``'s answers on a grid ``factor`` times finer over the same box: each
    voxel takes the answer of the training voxel that holds it (nearest), the baseline an
    :class:`Implicit` model's own answers on that grid are measured against."""

    def __init__(self, model: nn.Module, grid_shape, factor: int):
        super().__init__()
        self.model, self.grid_shape, self.factor = model, tuple(int(s) for s in grid_shape), int(factor)
        self.logits = getattr(model, "logits", False)
        self.not_graphable = getattr(model, "not_graphable", None)
        self.voxels = math.prod(self.grid_shape) * self.factor ** 3

    def forward(self, x):
        v = self.model(x).reshape(len(x), *self.grid_shape)
        for axis in (1, 2, 3):
            v = v.repeat_interleave(self.factor, dim=axis)
        return v.reshape(len(x), -1)


def refinement(trained, grid) -> int | None:
    """``r`` where ``grid`` is ``trained`` (both dicts or objects with shape, voxel, origin) with
    each voxel cut into r^3, over the same box; else None."""
    (s0, v0, o0), (s1, v1, o1) = _grid_fields(trained), _grid_fields(grid)
    r = round(v0 / v1)
    same = r >= 1 and math.isclose(v0, r * v1, rel_tol=1e-9) and all(b == r * a for a, b in zip(s0, s1))
    return r if same and all(math.isclose(a, b, abs_tol=1e-9 * v0) for a, b in zip(o0, o1)) else None


def _octaves(shape) -> torch.Tensor:
    """``(3, K)``: the frequencies of :class:`Implicit`'s Fourier features per axis over [-1, 1]:
    pi, 2 pi, 4 pi, ..., each axis only those with at least :data:`IMPLICIT_SAMPLES_PER_PERIOD`
    training voxels a period (0 above: a constant feature). A finer one is not pinned between
    the training centres, so it would answer noise on a finer grid."""
    k = torch.arange(1 + max(0, int(math.log2(max(shape) / IMPLICIT_SAMPLES_PER_PERIOD))))
    keep = (2.0 ** k)[None, :] * IMPLICIT_SAMPLES_PER_PERIOD <= torch.tensor(shape, dtype=torch.float32)[:, None]
    keep[:, 0] = True
    return (2.0 ** k * math.pi)[None, :] * keep


def _grid_fields(grid) -> tuple[tuple[int, int, int], float, tuple[float, float, float]]:
    get = grid.get if isinstance(grid, dict) else lambda k: getattr(grid, k)
    return tuple(int(s) for s in get("shape")), float(get("voxel")), tuple(float(o) for o in get("origin"))


class PaperDeconv(nn.Module):
    """The paper's kuka80 decoder; the output is cropped to the grid if it is not 80^3."""

    logits = False

    def __init__(self, in_dim: int, grid_shape, hidden=(125, 250, 500), filters=16):
        super().__init__()
        self.grid_shape = tuple(grid_shape)
        self.fc = _mlp([in_dim, *hidden, 1000], final_relu=True)
        k = dict(kernel_size=3, stride=2, padding=1, output_padding=1)
        self.deconv = nn.Sequential(
            nn.ConvTranspose3d(1, filters, **k), nn.ReLU(),
            nn.ConvTranspose3d(filters, filters, **k), nn.ReLU(),
            nn.ConvTranspose3d(filters, 1, **k), nn.ReLU())

    def forward(self, x):
        v = self.deconv(self.fc(x).view(-1, 1, 10, 10, 10))[:, 0]
        X, Y, Z = self.grid_shape
        return v[:, :X, :Y, :Z].reshape(x.shape[0], -1)


class ConvDecoder(nn.Module):
    logits = True

    def __init__(self, in_dim: int, grid_shape, channels=32, hidden=(500, 1000)):
        super().__init__()
        self.grid_shape = tuple(int(s) for s in grid_shape)
        self.coarse = tuple(max(1, math.ceil(s / 4)) for s in self.grid_shape)
        self.channels = channels
        n = channels * math.prod(self.coarse)
        self.fc = _mlp([in_dim, *hidden, n], final_relu=True)
        c = channels
        up = dict(kernel_size=4, stride=2, padding=1)
        self.deconv = nn.Sequential(
            nn.ConvTranspose3d(c, c, **up), nn.ReLU(),
            nn.ConvTranspose3d(c, c // 2, **up), nn.ReLU(),
            nn.Conv3d(c // 2, 1, kernel_size=3, padding=1))

    def forward(self, x):
        v = self.fc(x).view(-1, self.channels, *self.coarse)
        v = self.deconv(v)[:, 0]
        X, Y, Z = self.grid_shape
        return v[:, :X, :Y, :Z].reshape(x.shape[0], -1)


def build_model(name: str, dof: int, grid_shape, hidden=None, spec=None, *, poses: int | None = None,
                boxes_per_link: int | None = None) -> nn.Module:
    """``hidden`` overrides the fully connected widths (tests use small ones); ``spec`` (the
    store's build spec, a ``BuildSpec`` or its dict) is what ``kin`` computes keypoints of, at
    ``poses`` poses per motion (default :data:`KIN_POSES`), and what ``box`` sweeps, with
    ``boxes_per_link`` boxes per link (default :data:`BOX_PER_LINK`)."""
    grid_shape = tuple(int(s) for s in grid_shape)
    voxels = math.prod(grid_shape)
    kw = {} if hidden is None else {"hidden": tuple(hidden)}
    if name == "paper":
        if min(grid_shape) >= 80:
            return PaperDeconv(2 * dof, grid_shape, **kw)
        return PaperFC(2 * dof, voxels, **kw)
    if name == "fc":
        return LogitFC(2 * dof, voxels, **kw)
    if name in KEYPOINT_MODELS:
        if spec is None:
            raise ValueError(f"The {name} model needs the store's build spec (its robot's FK)")
        from factory.kinematics import BoxPoses, BoxSweep, Keypoints

        kp = Keypoints(spec, poses or KIN_POSES)
        if name == "kin":
            return KinFC(2 * dof, voxels, kp, **kw)
        if name == "implicit":
            semantics = (spec.get("semantics") if isinstance(spec, dict) else spec.semantics) or "overlap"
            boxes = BoxPoses(kp, poses=min(IMPLICIT_REACH_POSES, kp.store_poses))  # the store's own poses if fewer
            return Implicit(2 * dof, kp, boxes, semantics=semantics, **kw)
        per_link = boxes_per_link or BOX_PER_LINK
        return BoxKin(2 * dof, voxels, kp, lambda device: BoxSweep(spec, device, per_link=per_link), **kw)
    if name == "conv":
        return ConvDecoder(2 * dof, grid_shape, **kw)
    raise ValueError(f"Expected --model one of {', '.join(MODELS)}. Got {name!r}")


def probabilities(model: nn.Module, out: torch.Tensor) -> torch.Tensor:
    """Occupancy in [0, 1] from a model's raw output (sigmoid of logits, else clamped)."""
    inner = getattr(model, "module", model)  # DDP wraps the model
    return torch.sigmoid(out) if getattr(inner, "logits", False) else out.clamp(0.0, 1.0)
