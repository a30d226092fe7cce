"""Each link's least signed distance over a motion's poses from query points to its box or mesh.

    box_reach(centre, axes, half, points, out, poses=K, links=L)      # Warp arrays
    field_reach(centre, axes, points, out, Fields(grids), poses=K)    # to the meshes
    field_reach(..., travel=t, bound=lb)                              # and a bound between the poses
    field_reach(..., travel=t, bound=lb, cap=8.0, ceiling=c)          # exact below 8 (and each point's least)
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
distance over the whole motion from below; capped (fields of distances to links inside the
boxes that travel is measured by), it skips the poses whose field provably stays above the cap,
by the 1-Lipschitz motion of a distance, and keeps each point's least over the links exact.
Its own Warp module, with the package's module options.
"""

from __future__ import annotations

import functools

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


@wp.struct
class FieldSet:
    """Every link's distance field (:class:`Fields`' arrays, flat), as the kernels read them."""

    values: wp.array(dtype=float)    # every link's nodes, C order, a link after another
    start: wp.array(dtype=int)       # (L,) link l's first node
    dims: wp.array(dtype=wp.vec3i)   # (L,) its nodes an axis
    lo: wp.array(dtype=wp.vec3)      # (L,) its box's low corner, its frame
    step: wp.array(dtype=wp.vec3)    # (L,) between its nodes
    bounds: wp.array(dtype=wp.vec4)  # (L,) Fields.bounds


@wp.struct
class Motions:
    """B motions' placed links and the points asked of them (:func:`field_reach`'s arguments)."""

    centre: wp.array(dtype=wp.vec3)  # (B * poses * links,) a link's box centre at a pose
    axes: wp.array(dtype=wp.mat33)   # its unit axes, as rows
    points: wp.array(dtype=wp.vec3)  # Q shared, or B * Q (each motion's own)
    count: int                       # Q
    stride: int                      # 0 (shared points) or Q (each motion's own)
    poses: int
    links: int


@wp.func
def _clamped(f: FieldSet, link: int, r: wp.vec3):
    """``r`` (link ``link``'s frame) clamped into its field's box: ``r`` itself inside it."""
    lo, step, dims = f.lo[link], f.step[link], f.dims[link]
    c = wp.vec3(0.0, 0.0, 0.0)
    for a in range(3):
        c[a] = wp.clamp(r[a], lo[a], lo[a] + step[a] * float(dims[a] - 1))
    return c


@wp.func
def _nodes_at(f: FieldSet, link: int, c: wp.vec3):
    """Link ``link``'s field trilinear between its nodes at ``c``, a point of its box."""
    lo, step, dims, start = f.lo[link], f.step[link], f.dims[link], f.start[link]
    w3 = wp.vec3(0.0, 0.0, 0.0)
    i = wp.vec3i(0, 0, 0)
    for a in range(3):
        t = (c[a] - lo[a]) / step[a]
        i[a] = wp.clamp(int(wp.floor(t)), 0, dims[a] - 2)
        w3[a] = t - float(i[a])
    v = float(0.0)
    for corner in range(8):
        di = corner / 4
        dj = (corner / 2) % 2
        dk = corner % 2
        w = wp.where(di == 1, w3[0], 1.0 - w3[0]) * wp.where(dj == 1, w3[1], 1.0 - w3[1])
        w *= wp.where(dk == 1, w3[2], 1.0 - w3[2])
        v += w * f.values[start + ((i[0] + di) * dims[1] + i[1] + dj) * dims[2] + i[2] + dk]
    return v


@wp.func
def _field_at(f: FieldSet, link: int, r: wp.vec3):
    """Link ``link``'s distance field at ``r`` (its frame): trilinear between its nodes within its
    box, the nearest box point's value plus the way there outside it."""
    c = _clamped(f, link, r)
    return _nodes_at(f, link, c) + wp.length(r - c)


@wp.func
def _skippable(lb: float, above: float, bounds: wp.vec4):
    """Whether the field at a pose is above ``above`` (by a margin of 1e-3, relative beyond 1)
    where the distance there is at least ``lb``; ``bounds``: the field's (diagonal, deepest,
    deepest by the faces, shell). The field lies within a diagonal of the distance where its
    nodes are positive, which they are wherever the distance exceeds the deepest node plus a
    diagonal; outside its box the nodes of its outer cells are at least minus the deepest there
    (hence twice that)."""
    spare = 1.0e-3 * (1.0 + wp.abs(lb))
    return lb > bounds[1] + bounds[0] + spare and lb - bounds[0] - 2.0 * bounds[2] >= above + spare


@wp.func
def _local(m: Motions, b: int, k: int, link: int, q: int):
    """Point ``q`` of motion ``b`` in link ``link``'s box frame at pose ``k``."""
    i = (b * m.poses + k) * m.links + link
    return m.axes[i] * (m.points[b * m.stride + q] - m.centre[i])


@wp.kernel
def least_field_distance(
    m: Motions,
    f: FieldSet,
    travel: wp.array(dtype=float),
    bounded: int,
    cap: float,
    ceiling: wp.array(dtype=float),
    counted: int,
    out: wp.array(dtype=float),
    bound: wp.array(dtype=float),
    evaluated: wp.array(dtype=int),
):
    # a warp's threads: one link, consecutive points (their distances, hence their skips, agree)
    tid = wp.tid()
    b = tid / (m.links * m.count)
    link = (tid / m.count) % m.links
    q = tid % m.count
    best = float(1.0e30)
    lower = float(1.0e30)
    prev = float(0.0)
    had = int(0)  # whether the pose before this one was looked up
    lb = float(-1.0e30)  # a lower bound of the link's distance from the point at this pose
    inner = f.bounds[link]
    before = float(0.0)
    n = int(0)
    capped = cap < 1.0e30
    limit = cap
    if capped:  # the point's least over its links stays exact: no link is capped below what one reaches
        limit = wp.max(cap, ceiling[b * m.count + q])
    for k in range(m.poses):
        after = float(0.0)
        if bounded != 0 and k + 1 < m.poses:
            after = travel[(b * (m.poses - 1) + k) * m.links + link]
        # capped: a pose whose field is provably above the cap or the least so far, and so is every
        # bound with its neighbours, is not looked up: by the distance at the last pose looked up
        # less the travel since, else by how far the point lies outside the field's box at this pose
        wide = wp.max(before, after)
        above = wp.min(limit, best)
        if capped and _skippable(lb - wide, above, inner):
            had = 0
        else:
            r = _local(m, b, k, link, q)
            c = _clamped(f, link, r)
            out_by = wp.length(r - c)  # how far the point lies outside the field's box
            if capped and out_by > 0.0 and _skippable(out_by + inner[3] - wide, above, inner):
                had = 0
                lb = wp.max(lb, out_by + inner[3])
            else:
                d = _nodes_at(f, link, c) + out_by  # _field_at
                best = wp.min(best, d)
                if bounded != 0 and had != 0:  # the link moves at most travel between the two poses: 1-Lipschitz
                    lower = wp.min(lower, 0.5 * (prev + d - before))
                prev = d
                had = 1
                n += 1
                if capped:
                    lb = wp.max(lb, wp.where(out_by > 0.0, out_by + inner[3], d - inner[0]))
        lb -= after  # no point of the link moves farther than travel from one pose to the next
        before = after
    o = (b * m.count + q) * m.links + link
    out[o] = wp.min(best, limit)
    if bounded != 0:
        bound[o] = wp.min(wp.min(lower, best), limit)
    if counted != 0:
        wp.atomic_add(evaluated, 0, n)


@wp.kernel
def field_ceiling(m: Motions, f: FieldSet, ceiling: wp.array(dtype=float)):
    # per (motion, point): the least field over its links at the first, middle and last poses, at
    # least the least over every pose (what a capped reach keeps exact beside its cap)
    tid = wp.tid()
    b = tid / m.count
    best = float(1.0e30)
    for link in range(m.links):
        for j in range(3):
            best = wp.min(best, _field_at(f, link, _local(m, b, (j * (m.poses - 1)) / 2, link, tid % m.count)))
    ceiling[tid] = best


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
    a link, at least 2 nodes an axis. What :func:`field_reach` samples.

    ``arrays``: them as the kernels read them (:class:`FieldSet`); its ``bounds`` (a ``vec4`` a
    link) hold what a capped :func:`field_reach` bounds a distance field by: a cell's diagonal,
    the deepest node (0 if none is negative), the deepest node of the cells along the box's
    faces, and the least distance on the box's faces by their nodes (less a diagonal; 0 at
    least)."""

    def __init__(self, grids, device: str = "cpu"):
        lo, step, dims, start, flat, bounds, n = [], [], [], [], [], [], 0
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
            bounds.append(_field_bounds(v, float(np.linalg.norm(step[-1]))))
            n += v.size
        self.links, self.device = len(grids), str(wp.get_device(device))
        fs = self.arrays = FieldSet()
        fs.values = wp.array(np.concatenate(flat), dtype=float, device=self.device)
        fs.start = wp.array(np.array(start, np.int32), dtype=int, device=self.device)
        fs.dims = wp.array(np.array(dims, np.int32), dtype=wp.vec3i, device=self.device)
        fs.lo = wp.array(np.array(lo, np.float32), dtype=wp.vec3, device=self.device)
        fs.step = wp.array(np.array(step, np.float32), dtype=wp.vec3, device=self.device)
        fs.bounds = wp.array(np.array(bounds, np.float32), dtype=wp.vec4, device=self.device)


@functools.cache
def _no_counter(device: str) -> wp.array:
    """The unread stand-in for ``evaluated``, one a device: made once, so that a launch inside a CUDA
    graph's capture allocates nothing."""
    return wp.zeros(1, dtype=int, device=device)


def _field_bounds(v: np.ndarray, diag: float) -> tuple[float, float, float, float]:
    """A field's ``(diagonal, deepest, deepest by the faces, shell)`` (:class:`Fields`' ``bounds``),
    rounded outwards to float32."""
    rim = np.zeros(v.shape, bool)
    for axis in range(3):
        idx = [slice(None)] * 3
        idx[axis] = [0, 1, -2, -1]
        rim[tuple(idx)] = True
    faces = np.concatenate([np.moveaxis(v, axis, 0)[[0, -1]].ravel() for axis in range(3)])
    return (_float32_up(diag), _float32_up(max(0.0, -float(v.min()))), _float32_up(max(0.0, -float(v[rim].min()))),
            max(0.0, _float32_down(float(np.abs(faces).min()) - _float32_up(diag))))


def _float32_up(x: float) -> float:
    """The least float32 at or above ``x``."""
    f = np.float32(x)
    return float(f if f >= x else np.nextafter(f, np.float32(np.inf)))


def _float32_down(x: float) -> float:
    """The greatest float32 at or below ``x``."""
    f = np.float32(x)
    return float(f if f <= x else np.nextafter(f, np.float32(-np.inf)))


def field_reach(centre: wp.array, axes: wp.array, points: wp.array, out: wp.array, fields: Fields, *,
                poses: int, per_motion: bool = False, travel: wp.array | None = None, bound: wp.array | None = None,
                cap: float | None = None, ceiling: wp.array | None = None, evaluated: wp.array | None = None,
                stream=None) -> wp.array:
    """:func:`box_reach` with each link's distance field (``fields``, one a link, in the frame
    ``axes[i] * (p - centre[i])`` puts a point in) instead of its box's distance: ``out[b, q, l]``
    the least over the poses of link l's field at point q (of motion b's). With ``travel``
    (B * (poses - 1) * links floats: how far any point of link l moves from pose k to k + 1) it
    fills ``bound`` (as ``out``) with a lower bound of that least distance over the whole motion:
    between two poses whose distances are a and b the link's distance is 1-Lipschitz in its
    travel t, so at least ``min(a, b, (a + b - t) / 2)`` (exact for straight travel; an arc
    travels a little more than its chord).

    ``cap`` (with ``travel``, for fields of distances to links that lie within the boxes
    ``travel`` is measured by, as :meth:`factory.kinematics.BoxPoses.fields`) and ``ceiling`` (B *
    Q floats, filled with each point's least field over the links at the first, middle and last
    poses): ``out`` and ``bound`` are ``min(value, max(cap, ceiling))``, the same floats as without
    a cap below it, and each point's least over the links is exact; a pose is not looked up where
    its field, and its bounds with the neighbouring poses, are provably above that or above the
    least so far (from the distance at the last pose looked up less the travel since, or from how
    far the point lies outside the field's box). ``evaluated`` (one int) counts the lookups of
    ``out``."""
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
    if (cap is None) != (ceiling is None):
        raise ValueError("Expected cap and ceiling both or neither")
    if cap is not None:
        if not bounded:
            raise ValueError("Expected travel and bound with a cap (the skips follow the travel)")
        if not cap > 0:
            raise ValueError(f"Expected a cap above 0. Got {cap}")
        if ceiling.shape[0] != dim // max(links, 1):
            raise ValueError(f"Expected a ceiling of {dim // max(links, 1)} floats. Got {ceiling.shape[0]}")
    if dim:
        m = Motions()
        m.centre, m.axes, m.points = centre, axes, points
        m.count, m.stride, m.poses, m.links = count, stride, poses, links
        if cap is not None:
            launch(field_ceiling, dim=dim // links, inputs=[m, fields.arrays], outputs=[ceiling], device=centre.device,
                      stream=stream)
        spare = out if not bounded else None  # an unread stand-in for the arrays a plain launch lacks
        launch(least_field_distance, dim=dim,
                  inputs=[m, fields.arrays, travel if bounded else spare, int(bounded),
                          float(cap) if cap is not None else 1.0e30, ceiling if cap is not None else out,
                          int(evaluated is not None)],
                  outputs=[out, bound if bounded else spare,
                           evaluated if evaluated is not None else _no_counter(str(centre.device))],
                  device=centre.device, stream=stream)
    return out
