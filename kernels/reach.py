"""Each link's least signed distance over a motion's poses from query points to its box or mesh.

    box_reach(centre, axes, half, points, out, poses=K, links=L)      # Warp arrays
    field_reach(centre, axes, points, out, Fields(grids), poses=K)    # to the meshes
    field_reach(..., travel=t, bound=lb)                              # and a bound between the poses
    d = signed_distance(LinkMeshes(links), link, points)              # numpy, the link's frame

For B motions of ``poses`` poses and ``links`` boxes (a pose's box: its centre, its three unit
axes as the rows of a ``mat33``, its half sizes, all flat in (sample, pose, link) order) and
Q points (shared by the motions, or ``per_motion``: Q of each motion's own, B * Q in all),
``out[b, q, l]`` is the least over the poses of the signed distance from point q (of motion
b's) to box l of motion b (negative inside: minus the distance to the nearest face). One thread
per (sample, point, link), looping over the poses: nothing of size B x Q x L x poses is
stored. ``field_reach`` does the same with each link's distance field (:class:`Fields`: values
on a node grid in the frame ``axes * (p - centre)`` puts a point in, trilinear, and outside the
grid the nearest grid point's value plus the way there), such as a mesh's signed distances
from :func:`signed_distance` (negative inside by the generalized winding number, the sweeps'
inside test); given how far each link moves between consecutive poses it also bounds the least
distance over the whole motion from below. Its own Warp module, with the package's module options.
"""

from __future__ import annotations

import numpy as np
import warp as wp

from ._warp import MODULE_OPTIONS, launch
from .occupancy import LinkMeshes, _winding_number

__all__ = ["Fields", "box_reach", "field_reach", "signed_distance"]

wp.set_module_options(MODULE_OPTIONS)


@wp.kernel
def least_box_distance(
    centre: wp.array(dtype=wp.vec3),
    axes: wp.array(dtype=wp.mat33),
    half: wp.array(dtype=wp.vec3),
    points: wp.array(dtype=wp.vec3),
    count: int,
    stride: int,
    poses: int,
    links: int,
    out: wp.array(dtype=float),
):
    tid = wp.tid()
    link = tid % links
    b = tid / (links * count)
    p = points[b * stride + (tid / links) % count]  # stride: 0 (shared points) or count (a motion's own)
    best = float(1.0e30)
    for k in range(poses):
        i = (b * poses + k) * links + link
        r = axes[i] * (p - centre[i])  # the point in the box's axes
        h = half[i]
        d = wp.vec3(wp.abs(r[0]) - h[0], wp.abs(r[1]) - h[1], wp.abs(r[2]) - h[2])
        outside = wp.length(wp.vec3(wp.max(d[0], 0.0), wp.max(d[1], 0.0), wp.max(d[2], 0.0)))
        inside = wp.min(wp.max(d[0], wp.max(d[1], d[2])), 0.0)
        best = wp.min(best, outside + inside)
    out[tid] = best


@wp.func
def _field_at(values: wp.array(dtype=float), start: int, dims: wp.vec3i, lo: wp.vec3, step: wp.vec3, r: wp.vec3):
    """A link's distance field at ``r`` (its frame): trilinear between its nodes within its box,
    the nearest box point's value plus the way there outside it."""
    c = wp.vec3(0.0, 0.0, 0.0)
    f = wp.vec3(0.0, 0.0, 0.0)
    i = wp.vec3i(0, 0, 0)
    for a in range(3):
        hi = lo[a] + step[a] * float(dims[a] - 1)
        c[a] = wp.clamp(r[a], lo[a], hi)
        t = (c[a] - lo[a]) / step[a]
        i[a] = wp.clamp(int(wp.floor(t)), 0, dims[a] - 2)
        f[a] = t - float(i[a])
    v = float(0.0)
    for corner in range(8):
        di = corner / 4
        dj = (corner / 2) % 2
        dk = corner % 2
        w = wp.where(di == 1, f[0], 1.0 - f[0]) * wp.where(dj == 1, f[1], 1.0 - f[1])
        w *= wp.where(dk == 1, f[2], 1.0 - f[2])
        v += w * values[start + ((i[0] + di) * dims[1] + i[1] + dj) * dims[2] + i[2] + dk]
    return v + wp.length(r - c)


@wp.kernel
def least_field_distance(
    centre: wp.array(dtype=wp.vec3),
    axes: wp.array(dtype=wp.mat33),
    points: wp.array(dtype=wp.vec3),
    count: int,
    stride: int,
    poses: int,
    links: int,
    values: wp.array(dtype=float),
    start: wp.array(dtype=int),
    dims: wp.array(dtype=wp.vec3i),
    lo: wp.array(dtype=wp.vec3),
    step: wp.array(dtype=wp.vec3),
    travel: wp.array(dtype=float),
    bounded: int,
    out: wp.array(dtype=float),
    bound: wp.array(dtype=float),
):
    tid = wp.tid()
    link = tid % links
    b = tid / (links * count)
    p = points[b * stride + (tid / links) % count]
    best = float(1.0e30)
    lower = float(1.0e30)
    prev = float(0.0)
    for k in range(poses):
        i = (b * poses + k) * links + link
        d = _field_at(values, start[link], dims[link], lo[link], step[link], axes[i] * (p - centre[i]))
        best = wp.min(best, d)
        if bounded != 0 and k > 0:  # the link moves at most travel between the two poses: 1-Lipschitz
            lower = wp.min(lower, 0.5 * (prev + d - travel[(b * (poses - 1) + k - 1) * links + link]))
        prev = d
    out[tid] = best
    if bounded != 0:
        bound[tid] = wp.min(lower, best)


def box_reach(centre: wp.array, axes: wp.array, half: wp.array, points: wp.array, out: wp.array, *,
              poses: int, links: int, per_motion: bool = False, stream=None) -> wp.array:
    """Fill ``out`` (B * Q * links floats, (sample, point, link) order) from boxes of B motions
    (``centre``, ``axes``, ``half``: B * poses * links each) and ``points``: Q shared by the
    motions, or with ``per_motion`` B * Q (each motion's Q in a row); on ``stream`` (CUDA: the
    caller's, so that its other work on that stream orders with it). Returns ``out``."""
    n = centre.shape[0]
    if n % (poses * links) or axes.shape[0] != n or half.shape[0] != n:
        raise ValueError(f"Expected B * {poses} * {links} boxes in centre, axes and half. Got "
                         f"{centre.shape[0]}, {axes.shape[0]}, {half.shape[0]}")
    count, stride, dim = _points_per_motion(n // (poses * links), points, out, links, per_motion)
    if dim:
        launch(least_box_distance, dim=dim, inputs=[centre, axes, half, points, count, stride, poses, links],
                  outputs=[out], device=centre.device, stream=stream)
    return out


def _points_per_motion(motions: int, points: wp.array, out: wp.array, links: int, per_motion: bool):
    """``(count, stride, threads)`` of a reach launch: the points a motion asks for, the stride
    between motions' points (0: shared) and the (motion, point, link) threads, which ``out`` holds."""
    count = points.shape[0]
    if per_motion:
        if count and (not motions or count % motions):
            raise ValueError(f"Expected points of {motions} motions, the same count each. Got {count} points")
        count = count // motions if motions else 0
    dim = motions * count * links
    if out.shape[0] != dim:
        raise ValueError(f"Expected out of {dim} floats. Got {out.shape[0]}")
    return count, count if per_motion else 0, dim


@wp.kernel
def signed_distances(mesh: wp.uint64, points: wp.array(dtype=wp.vec3), out: wp.array(dtype=float)):
    tid = wp.tid()
    p = points[tid]
    q = wp.mesh_query_point_no_sign(mesh, p, 1.0e6)
    d = float(1.0e6)
    if q.result:
        d = wp.length(p - wp.mesh_eval_position(mesh, q.face, q.u, q.v))
    if _winding_number(mesh, p, 2.0) > 0.5:  # inside, as the sweeps decide it
        d = -d
    out[tid] = d


def signed_distance(meshes: LinkMeshes, link: int, points) -> np.ndarray:
    """``(N,)`` float32: the signed distance from ``points`` ``(N, 3)`` (the link's frame) to
    link ``link`` of ``meshes``: to its surface, negative inside (the generalized winding number
    above 1/2, the sweeps' inside test), on the meshes' device."""
    p = wp.array(np.ascontiguousarray(points, np.float32).reshape(-1, 3), dtype=wp.vec3, device=meshes.device)
    out = wp.empty(p.shape[0], dtype=float, device=meshes.device)
    if p.shape[0]:
        launch(signed_distances, dim=p.shape[0], inputs=[meshes.meshes[link].id, p], outputs=[out],
                  device=meshes.device)
    return out.numpy()


class Fields:
    """Links' distance fields on a device: link l's values on a node grid ``dims[l]`` from
    ``lo[l]`` to ``hi[l]`` (its frame; C order), from ``grids``: ``(lo (3,), hi (3,), values (D, H, W))``
    a link, at least 2 nodes an axis. What :func:`field_reach` samples."""

    def __init__(self, grids, device: str = "cpu"):
        lo, step, dims, start, flat, n = [], [], [], [], [], 0
        for a, b, v in grids:
            v = np.asarray(v, np.float32)
            if v.ndim != 3 or min(v.shape) < 2:
                raise ValueError(f"Expected a field of at least 2 nodes an axis. Got shape {v.shape}")
            a, b = np.asarray(a, np.float64), np.asarray(b, np.float64)
            lo.append(a)
            step.append((b - a) / (np.asarray(v.shape) - 1))
            dims.append(v.shape)
            start.append(n)
            flat.append(v.reshape(-1))
            n += v.size
        self.links, self.device = len(grids), str(wp.get_device(device))
        self.values = wp.array(np.concatenate(flat), dtype=float, device=self.device)
        self.start = wp.array(np.array(start, np.int32), dtype=int, device=self.device)
        self.dims = wp.array(np.array(dims, np.int32), dtype=wp.vec3i, device=self.device)
        self.lo = wp.array(np.array(lo, np.float32), dtype=wp.vec3, device=self.device)
        self.step = wp.array(np.array(step, np.float32), dtype=wp.vec3, device=self.device)


def field_reach(centre: wp.array, axes: wp.array, points: wp.array, out: wp.array, fields: Fields, *,
                poses: int, per_motion: bool = False, travel: wp.array | None = None, bound: wp.array | None = None,
                stream=None) -> wp.array:
    """:func:`box_reach` with each link's distance field (``fields``, one a link, in the frame
    ``axes[i] * (p - centre[i])`` puts a point in) instead of its box's distance: ``out[b, q, l]``
    the least over the poses of link l's field at point q (of motion b's). With ``travel``
    (B * (poses - 1) * links floats: how far any point of link l moves from pose k to k + 1) it
    fills ``bound`` (as ``out``) with a lower bound of that least distance over the whole motion:
    between two poses whose distances are a and b the link's distance is 1-Lipschitz in its
    travel t, so at least ``min(a, b, (a + b - t) / 2)`` (exact for straight travel; an arc
    travels a little more than its chord)."""
    links = fields.links
    n = centre.shape[0]
    if n % (poses * links) or axes.shape[0] != n:
        raise ValueError(f"Expected B * {poses} * {links} poses in centre and axes. Got {centre.shape[0]}, "
                         f"{axes.shape[0]}")
    count, stride, dim = _points_per_motion(n // (poses * links), points, out, links, per_motion)
    bounded = travel is not None
    if bounded != (bound is not None):
        raise ValueError("Expected travel and bound both or neither")
    if bounded and (travel.shape[0] != n // poses * (poses - 1) or bound.shape[0] != out.shape[0]):
        raise ValueError(f"Expected travel of B * {poses - 1} * {links} floats and bound as out. Got "
                         f"{travel.shape[0]}, {bound.shape[0]}")
    if dim:
        f = fields
        spare = out if not bounded else None  # an unread stand-in for the arrays a plain launch lacks
        launch(least_field_distance, dim=dim,
                  inputs=[centre, axes, points, count, stride, poses, links, f.values, f.start, f.dims, f.lo, f.step,
                          travel if bounded else spare, int(bounded)],
                  outputs=[out, bound if bounded else spare], device=centre.device, stream=stream)
    return out
