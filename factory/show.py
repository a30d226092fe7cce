"""Look at one swept volume: ``factory show`` (a PNG) and ``factory export`` (a mesh).

    factory show datasets/sawyer.zarr --index 7 --out sv.png
    factory export datasets/sawyer.zarr --index 7 --out sv.stl      # or .obj, .npz

The picture holds the swept voxels in 3D as a marching-cubes surface with the robot drawn at
c0 (blue) and c1 (orange), and three axis-aligned slices through the volume's centre. The
export is the marching-cubes surface of the occupancy, in metres in the robot's base frame
(the grid's frame), watertight because the grid is padded by one empty voxel first.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .store import Dataset, open_dataset

__all__ = ["swept_mesh", "export", "show", "EXPORT_FORMATS"]

EXPORT_FORMATS = (".stl", ".obj", ".npz")


def _grid(ds: Dataset) -> tuple[np.ndarray, float, tuple[int, int, int]]:
    r = ds.robot
    return np.asarray(r.origin, float), r.voxel, r.shape


def _sample(ds: Dataset, index: int) -> np.ndarray:
    n = len(ds)
    if not -n <= index < n:
        raise ValueError(f"--index {index}: the store holds samples 0..{n - 1}")
    index %= n
    shard, done = ds.spec.shard_of(index), ds.complete_shards()
    if shard not in done:
        raise ValueError(f"--index {index}: its shard {shard} is not built yet "
                         f"({len(done)} of {ds.spec.num_shards} shards done)")
    return ds.occupancy_grids(index)[0]


def swept_mesh(occ: np.ndarray, origin, voxel: float):
    """Marching-cubes surface of a boolean grid ``(X, Y, Z)`` -> ``trimesh.Trimesh`` in metres.

    Voxel (i, j, k) has its centre at ``origin + (i, j, k) * voxel + voxel / 2``; the surface
    passes half way between on and off centres. An empty grid gives an empty mesh."""
    import trimesh
    from skimage.measure import marching_cubes

    if not occ.any():
        return trimesh.Trimesh()
    padded = np.pad(occ.astype(np.float32), 1)
    verts, faces, _, _ = marching_cubes(padded, level=0.5, spacing=(voxel,) * 3)
    verts += np.asarray(origin, float) + 0.5 * voxel - voxel  # undo the pad of one voxel
    return trimesh.Trimesh(verts, faces[:, ::-1], process=True)  # outward normals


def export(path: str, index: int, out: str) -> str:
    """Write sample ``index``'s swept-volume surface to ``out`` (.stl, .obj or .npz).

    ``.npz`` holds ``vertices``, ``faces``, the ``occupancy`` grid, ``origin`` and ``voxel``."""
    suffix = Path(out).suffix.lower()
    if suffix not in EXPORT_FORMATS:
        raise ValueError(f"--out {out}: expected a file ending in {', '.join(EXPORT_FORMATS)}")
    ds = open_dataset(path)
    occ = _sample(ds, index)
    origin, voxel, _ = _grid(ds)
    mesh = swept_mesh(occ, origin, voxel)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    if suffix == ".npz":
        np.savez_compressed(out, vertices=np.asarray(mesh.vertices, np.float32),
                            faces=np.asarray(mesh.faces, np.int32), occupancy=occ,
                            origin=origin, voxel=voxel)
    else:
        mesh.export(out)
    return out


def _robot_at(ds: Dataset, index: int):
    """Link meshes of the store's robot placed at c0 and c1: two lists of trimeshes."""
    import torch

    from robots import link_poses

    from .pipeline import robot_for

    robot = robot_for(ds.spec, "cpu")
    q = torch.stack([torch.from_numpy(ds.c0[index]), torch.from_numpy(ds.c1[index])])[None]
    P = link_poses(robot, q)[0].double().numpy()  # (2, L, 4, 4)
    out = []
    for t in range(2):
        placed = []
        for mesh, pose in zip(robot.meshes, P[t]):
            m = mesh.copy()
            m.apply_transform(pose)
            placed.append(m)
        out.append(placed)
    return out


def _draw_mesh(ax, mesh, color, alpha, max_faces=20_000):
    from mpl_toolkits.mplot3d.art3d import Poly3DCollection

    faces = mesh.faces
    if len(faces) > max_faces:  # keep drawing fast on dense visual meshes
        faces = faces[np.linspace(0, len(faces) - 1, max_faces).astype(int)]
    tris = mesh.vertices[faces]
    ax.add_collection3d(Poly3DCollection(tris, facecolor=color, edgecolor="none", alpha=alpha))


def show(path: str, index: int, out: str, robot: bool = True) -> str:
    """Render sample ``index`` to a PNG: 3D swept volume with the robot at c0/c1, and slices."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Patch

    if Path(out).suffix.lower() != ".png":
        raise ValueError(f"--out {out}: expected a .png file")
    ds = open_dataset(path)
    occ = _sample(ds, index)
    origin, voxel, shape = _grid(ds)
    extent = np.asarray(shape) * voxel

    fig = plt.figure(figsize=(14, 6.5), constrained_layout=True)
    gs = fig.add_gridspec(2, 3, width_ratios=[2.2, 1, 1])
    ax = fig.add_subplot(gs[:, 0], projection="3d")
    mesh = swept_mesh(occ, origin, voxel)
    if len(mesh.faces):
        _draw_mesh(ax, mesh, "0.55", 0.25)
    handles = [Patch(color="0.55", alpha=0.5, label=f"swept volume ({int(occ.sum())} voxels)")]
    if robot:
        for placed, color, name in zip(_robot_at(ds, index), ("tab:blue", "tab:orange"),
                                       ("c0", "c1")):
            for m in placed:
                _draw_mesh(ax, m, color, 0.8)
            handles.append(Patch(color=color, label=f"robot at {name}"))
    ax.set(xlim=(origin[0], origin[0] + extent[0]), ylim=(origin[1], origin[1] + extent[1]),
           zlim=(origin[2], origin[2] + extent[2]), xlabel="x (m)", ylabel="y (m)", zlabel="z (m)")
    ax.set_box_aspect(np.maximum(extent, extent.max() * 0.05))
    ax.legend(handles=handles, loc="upper left")
    spec = ds.spec
    ax.set_title(f"{spec.robot}  sample {index % len(ds)}  {spec.semantics}  "
                 f"{shape[0]}x{shape[1]}x{shape[2]} @ {voxel} m")

    on = np.argwhere(occ)
    centre = on.mean(0).round().astype(int) if len(on) else np.asarray(shape) // 2
    names = "xyz"
    for axis, pos in enumerate([(0, 1), (0, 2), (1, 1)]):
        a = fig.add_subplot(gs[pos[0], pos[1]])
        sl = np.take(occ, centre[axis], axis=axis)
        u, v = [d for d in range(3) if d != axis]
        a.imshow(sl.T, origin="lower", cmap="Greys", vmin=0, vmax=1, interpolation="nearest",
                 extent=(origin[u], origin[u] + extent[u], origin[v], origin[v] + extent[v]))
        z = origin[axis] + (centre[axis] + 0.5) * voxel
        a.set(title=f"slice {names[axis]} = {z:.3f} m", xlabel=f"{names[u]} (m)",
              ylabel=f"{names[v]} (m)")
    a = fig.add_subplot(gs[1, 2])
    a.axis("off")
    c0, c1 = ds.c0[index], ds.c1[index]
    a.text(0, 1, "c0 = " + np.array2string(c0, precision=2, max_line_width=48) + "\n\nc1 = "
           + np.array2string(c1, precision=2, max_line_width=48), va="top", family="monospace",
           fontsize=8)
    Path(out).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out
