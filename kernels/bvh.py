"""A triangle bounding-volume hierarchy in the flat, stackless layout the sweep kernels walk.

Nodes are stored in depth-first pre-order: an inner node's first child follows it, and
``skip[i]`` is the node after ``i``'s whole subtree, so a kernel walks a tree with one index
and no stack (``i = i + 1`` to descend, ``i = skip[i]`` to pass a subtree). Leaves hold
``count > 0`` triangles at ``first`` in the reordered triangle list.

The build splits each node's triangles at the median of their centroids along the longest
axis of the centroid box, one tree level at a time (numpy over all nodes of a level), and
orders and boxes the nodes a level at a time too.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

__all__ = ["FlatBvh", "build_bvh"]


@dataclass
class FlatBvh:
    """One mesh's tree. ``lo, hi (N, 3)``: node boxes; ``skip, first, count (N,)``;
    ``order (F,)``: the mesh's face index of each reordered triangle."""

    lo: np.ndarray
    hi: np.ndarray
    skip: np.ndarray
    first: np.ndarray
    count: np.ndarray
    order: np.ndarray

    def __len__(self) -> int:
        return len(self.skip)


def build_bvh(vertices: np.ndarray, faces: np.ndarray, leaf_size: int = 4) -> FlatBvh:
    """Median-split BVH over the triangles ``faces (F, 3)`` of ``vertices (V, 3)`` (float32
    boxes, exactly the min and max of their triangles' float32 corners)."""
    v = np.asarray(vertices, np.float32)
    tri = v[np.asarray(faces, np.int64)]                      # (F, 3 corners, 3)
    tlo, thi = tri.min(1), tri.max(1)
    cen = tri.astype(np.float64).mean(1)
    F = len(tri)
    perm = np.arange(F)
    # nodes in creation order: [start, end) of perm, children (-1 for leaves)
    left, right = [], []
    frontier = np.array([0])
    n_nodes = 1
    s_all, e_all = np.array([0]), np.array([F])
    levels = []  # the nodes of each tree level, root first (children follow their parents' level)
    while len(frontier):
        levels.append(frontier)
        s, e = s_all[frontier], e_all[frontier]
        split = (e - s) > leaf_size
        lch = np.full(len(frontier), -1)
        rch = np.full(len(frontier), -1)
        fs, fe = s[split], e[split]
        if len(fs):
            # every element of the nodes being split, labelled by node, in position order
            sizes = fe - fs
            label = np.repeat(np.arange(len(fs)), sizes)
            bounds = np.cumsum(sizes) - sizes
            pos = np.arange(sizes.sum()) - np.repeat(bounds, sizes) + np.repeat(fs, sizes)
            c = cen[perm[pos]]
            cmin = np.minimum.reduceat(c, bounds, axis=0)
            cmax = np.maximum.reduceat(c, bounds, axis=0)
            axis = np.argmax(cmax - cmin, axis=1)
            key = c[np.arange(len(c)), axis[label]]
            order = np.lexsort((key, label))
            perm[pos] = perm[pos][order]
            mid = fs + sizes // 2
            ids = n_nodes + 2 * np.arange(len(fs))
            lch[split], rch[split] = ids, ids + 1
            new_s = np.stack([fs, mid], 1).reshape(-1)
            new_e = np.stack([mid, fe], 1).reshape(-1)
            s_all = np.concatenate([s_all, new_s])
            e_all = np.concatenate([e_all, new_e])
            n_nodes += 2 * len(fs)
            next_frontier = np.arange(n_nodes - 2 * len(fs), n_nodes)
        else:
            next_frontier = np.array([], int)
        left.append(lch)
        right.append(rch)
        frontier = next_frontier
    left, right = np.concatenate(left), np.concatenate(right)
    # pre-order positions from subtree sizes (which give the skip pointers), a level at a time:
    # sizes bottom up, positions top down
    inner = [nodes[left[nodes] >= 0] for nodes in levels]
    pre = np.empty(n_nodes, np.int64)          # pre-order position of each created node
    size = np.ones(n_nodes, np.int64)
    for i in reversed(inner):
        size[i] = 1 + size[left[i]] + size[right[i]]
    pre[0] = 0
    for i in inner:
        pre[left[i]] = pre[i] + 1
        pre[right[i]] = pre[i] + 1 + size[left[i]]
    leaf = left < 0
    lo = np.empty((n_nodes, 3), np.float32)
    hi = np.empty((n_nodes, 3), np.float32)
    # leaf boxes from their triangles, inner boxes bottom up
    ls = s_all[leaf]
    idx = np.argsort(ls)
    ptlo, pthi = tlo[perm], thi[perm]
    lo_leaf = np.minimum.reduceat(ptlo, ls[idx], axis=0)
    hi_leaf = np.maximum.reduceat(pthi, ls[idx], axis=0)
    leaf_ids = np.nonzero(leaf)[0][idx]
    lo[leaf_ids], hi[leaf_ids] = lo_leaf, hi_leaf
    for i in reversed(inner):
        lo[i] = np.minimum(lo[left[i]], lo[right[i]])
        hi[i] = np.maximum(hi[left[i]], hi[right[i]])
    out_lo = np.empty_like(lo)
    out_hi = np.empty_like(hi)
    out_lo[pre], out_hi[pre] = lo, hi
    skip = np.empty(n_nodes, np.int32)
    skip[pre] = pre + size
    first = np.zeros(n_nodes, np.int32)
    count = np.zeros(n_nodes, np.int32)
    first[pre[leaf]] = s_all[leaf]
    count[pre[leaf]] = (e_all - s_all)[leaf]
    return FlatBvh(out_lo, out_hi, skip, first, count, perm.astype(np.int32))
