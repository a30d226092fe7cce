"""Forward kinematics of a kinematic tree as one Warp kernel: every frame's world transform,
in float64, and the geometry links' rounded to float32.

    chain = Chain(offsets, axes, joint=..., kind=..., parent=..., order=..., links=..., device="cuda")
    P = chain_poses(chain, theta, cos, sin)        # (N, J) float64 each -> (N, L) wp.mat44f

It is pytorch-kinematics' batched FK (``Chain.forward_kinematics_tensor``) operation for
operation: each frame's joint transform from its joint's value (a revolute joint's rotation
from the cosine and sine of its angle, by the same products and sums; a prismatic joint's
translation; identity for a fixed one), then ``offset @ joint``, then ``world[parent] @
local`` down the tree, each 4x4 product summed over k = 0..3 from zero as PyTorch's CPU does,
with no FMA contraction (``MODULE_OPTIONS``). The cosines and sines are the caller's (the
same tensors PyTorch would compute), so on the CPU the float64 transforms are PyTorch's bit
for bit, and the float32 poses with them. One thread per configuration: where PyTorch
launches a few hundred tensor operations over ``(frames, N, 4, 4)`` arrays (tiny batched
matrix products, copies), this reads the joint values once and writes the poses once.

Imports only Warp and numpy: it knows no other project package.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import MODULE_OPTIONS, launch
from .occupancy import _ready

wp.set_module_options(MODULE_OPTIONS)

__all__ = ["Chain", "chain_poses", "FIXED", "REVOLUTE", "PRISMATIC"]

FIXED, REVOLUTE, PRISMATIC = 0, 1, 2  # pytorch-kinematics' joint type indices


@wp.func
def _product(a: wp.mat44d, b: wp.mat44d) -> wp.mat44d:
    """``a @ b``, each entry summed over k in order from zero (PyTorch's CPU batched product)."""
    r = wp.mat44d()
    for i in range(4):
        for j in range(4):
            acc = wp.float64(0.0)
            for k in range(4):
                acc = acc + a[i, k] * b[k, j]
            r[i, j] = acc
    return r


@wp.func
def _joint(kind: int, value: wp.float64, c: wp.float64, s: wp.float64, axis: wp.vec3d) -> wp.mat44d:
    """A moving frame's joint transform (pytorch-kinematics' ``axis_and_angle_to_matrix_44`` and
    ``axis_and_d_to_pris_matrix``, the same expressions in the same order)."""
    one = wp.float64(1.0)
    zero = wp.float64(0.0)
    kx = axis[0]
    ky = axis[1]
    kz = axis[2]
    if kind == 1:
        omc = one - c
        return wp.mat44d(c + kx * kx * omc, kx * ky * omc - kz * s, kx * kz * omc + ky * s, zero,
                         ky * kx * omc + kz * s, c + ky * ky * omc, ky * kz * omc - kx * s, zero,
                         kz * kx * omc - ky * s, kz * ky * omc + kx * s, c + kz * kz * omc, zero,
                         zero, zero, zero, one)
    return wp.mat44d(one, zero, zero, kx * value, zero, one, zero, ky * value, zero, zero, one, kz * value,
                     zero, zero, zero, one)


@wp.kernel
def _chain_fk(theta: wp.array2d(dtype=wp.float64), cos: wp.array2d(dtype=wp.float64),
              sin: wp.array2d(dtype=wp.float64), offsets: wp.array(dtype=wp.mat44d),
              joint: wp.array(dtype=wp.int32), kind: wp.array(dtype=wp.int32), parent: wp.array(dtype=wp.int32),
              order: wp.array(dtype=wp.int32), axes: wp.array(dtype=wp.vec3d), links: wp.array(dtype=wp.int32),
              world: wp.array2d(dtype=wp.mat44d), out: wp.array2d(dtype=wp.mat44f)):
    n = wp.tid()
    for o in range(order.shape[0]):
        f = order[o]
        k = kind[f]
        moved = wp.identity(n=4, dtype=wp.float64)
        if k != 0:  # a fixed frame reads no joint (a chain may have none)
            j = joint[f]
            moved = _joint(k, theta[n, j], cos[n, j], sin[n, j], axes[j])
        local = _product(offsets[f], moved)
        p = parent[f]
        if p >= 0:
            local = _product(world[n, p], local)
        world[n, f] = local
    for i in range(links.shape[0]):
        out[n, i] = wp.mat44f(world[n, links[i]])


def _ints(x, name: str, device) -> wp.array:
    a = np.asarray(x)
    if a.ndim != 1 or not np.issubdtype(a.dtype, np.integer):
        raise ValueError(f"Expected {name} as a 1-D integer array. Got {a.dtype} of shape {a.shape}")
    return wp.array(a.astype(np.int32), dtype=wp.int32, device=device)


class Chain:
    """A kinematic tree on one device, as pytorch-kinematics holds it.

    ``offsets (F, 4, 4)``: each frame's fixed transform from its parent (link offset @ joint
    offset); ``axes (J, 3)``: each joint's axis; ``joint (F,)``: the joint value that moves a
    frame (any for a fixed one); ``kind (F,)``: ``FIXED``, ``REVOLUTE`` or ``PRISMATIC``;
    ``parent (F,)``: its parent frame, -1 at the root; ``order (F,)``: the frames, each after
    its parent; ``links (L,)``: the frames whose poses are wanted, in their order
    (``robots.chain_arrays`` gives them all)."""

    def __init__(self, offsets, axes, *, joint, kind, parent, order, links, device: str = "cpu"):
        offsets = np.asarray(offsets, np.float64)
        axes = np.asarray(axes, np.float64).reshape(-1, 3)
        F = len(offsets)
        if F == 0 or offsets.shape != (F, 4, 4):
            raise ValueError(f"Expected offsets of shape (F, 4, 4). Got {offsets.shape}")
        self.device = str(wp.get_device(device))
        arrays = [_ints(x, n, self.device) for x, n in ((joint, "joint"), (kind, "kind"), (parent, "parent"),
                                                           (order, "order"), (links, "links"))]
        p, o = np.asarray(parent), np.asarray(order)
        if sorted(o.tolist()) != list(range(F)) or any(len(np.asarray(x)) != F for x in (joint, kind, parent)):
            raise ValueError(f"Expected joint, kind, parent of {F} frames and order a permutation of them")
        seen = np.zeros(F, bool)
        for f in o:
            if p[f] >= 0 and not seen[p[f]]:
                raise ValueError(f"Expected every frame after its parent in order. Frame {f} comes before {p[f]}")
            seen[f] = True
        kinds, links_ = np.asarray(kind), np.asarray(links)
        if not np.isin(kinds, (FIXED, REVOLUTE, PRISMATIC)).all():
            raise ValueError(f"Expected joint kinds {FIXED} (fixed), {REVOLUTE} (revolute), {PRISMATIC} (prismatic)")
        if not ((p >= -1) & (p < F)).all() or not ((links_ >= 0) & (links_ < F)).all():
            raise ValueError(f"Expected parents in [-1, {F}) and links in [0, {F})")
        moving = np.asarray(joint)[kinds != FIXED]
        if not ((moving >= 0) & (moving < len(axes))).all():
            raise ValueError(f"Expected the moving frames' joints in [0, {len(axes)})")
        self.joint, self.kind, self.parent, self.order, self.links = arrays
        self.offsets = wp.array(offsets, dtype=wp.mat44d, device=self.device)
        self.axes = wp.array(axes, dtype=wp.vec3d, device=self.device)
        self.frames, self.joints = F, len(axes)

    def __len__(self) -> int:
        return self.links.shape[0]


def _values(x, name: str, chain: Chain) -> wp.array:
    if isinstance(x, np.ndarray) and x.dtype == np.float64:
        x = wp.array(np.ascontiguousarray(x), device=chain.device)
    if getattr(x, "dtype", None) != wp.float64 or x.ndim != 2 or x.shape[1] != chain.joints:
        kind = getattr(x.dtype, "__name__", x.dtype)
        raise ValueError(f"Expected {name} as float64 of shape (N, {chain.joints}). Got {kind} of shape {x.shape}")
    if str(x.device) != chain.device:
        raise ValueError(f"Expected {name} on {chain.device}. Got {x.device}")
    return x


def chain_poses(chain: Chain, theta, cos, sin, *, out: wp.array | None = None, world: wp.array | None = None,
                stream: wp.Stream | None = None) -> wp.array:
    """The poses of ``chain``'s links at ``N`` joint configurations: ``(N, L)`` ``wp.mat44f``.

    ``theta, cos, sin: (N, J)`` float64 on the chain's device (Warp or numpy arrays): the joint
    values and the cosines and sines of their angles. ``out``: where to write the poses, ``(N,
    L)`` mat44f; ``world``: room for every frame's transform, ``(N, F)`` mat44d (both made here
    when not given); ``stream``: where it runs (Warp's current stream when not given)."""
    theta, cos, sin = (_values(x, n, chain) for x, n in ((theta, "theta"), (cos, "cos"), (sin, "sin")))
    N = theta.shape[0]
    if cos.shape != theta.shape or sin.shape != theta.shape:
        raise ValueError(f"Expected theta, cos and sin of one shape. Got {theta.shape}, {cos.shape}, {sin.shape}")
    wanted = (("out", out, (N, len(chain)), wp.mat44f), ("world", world, (N, chain.frames), wp.mat44d))
    for name, a, shape, dtype in wanted:
        if a is not None and (a.shape != shape or a.dtype != dtype or str(a.device) != chain.device):
            raise ValueError(f"Expected {name} of shape {shape} {dtype.__name__} on {chain.device}. Got {a.shape} "
                             f"{a.dtype.__name__} on {a.device}")
    if out is None:
        out = wp.empty((N, len(chain)), dtype=wp.mat44f, device=chain.device)
    if N:
        _ready(chain.device)
        if world is None:
            world = wp.empty((N, chain.frames), dtype=wp.mat44d, device=chain.device)
        launch(_chain_fk, N, inputs=[theta, cos, sin, chain.offsets, chain.joint, chain.kind, chain.parent,
                                     chain.order, chain.axes, chain.links, world, out], device=chain.device,
               stream=stream)
    return out
