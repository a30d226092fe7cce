"""Each link's least signed distance over a motion's poses from query points to its box.

    box_reach(centre, axes, half, points, out, poses=K, links=L)   # Warp arrays

For B motions of ``poses`` poses and ``links`` boxes (a pose's box: its centre, its three unit
axes as the rows of a ``mat33``, its half sizes, all flat in (sample, pose, link) order) and
Q points (shared by the motions, or ``per_motion``: Q of each motion's own, B * Q in all),
``out[b, q, l]`` is the least over the poses of the signed distance from point q (of motion
b's) to box l of motion b (negative inside: minus the distance to the nearest face). One thread
per (sample, point, link), looping over the poses: nothing of size B x Q x L x poses is
stored. Its own Warp module, with the package's module options.
"""

from __future__ import annotations

import warp as wp

from ._warp import MODULE_OPTIONS

__all__ = ["box_reach"]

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
    motions, count = n // (poses * links), points.shape[0]
    if per_motion:
        if count and (not motions or count % motions):
            raise ValueError(f"Expected points of {motions} motions, the same count each. Got {count} points")
        count = count // motions if motions else 0
    dim = motions * count * links
    if out.shape[0] != dim:
        raise ValueError(f"Expected out of {dim} floats. Got {out.shape[0]}")
    if dim:
        stride = count if per_motion else 0
        wp.launch(least_box_distance, dim=dim, inputs=[centre, axes, half, points, count, stride, poses, links],
                  outputs=[out], device=centre.device, stream=stream)
    return out
