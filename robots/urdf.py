"""URDF reading: prune a URDF to the moving chain(s), resolve meshes, build link geometry.

yourdfpy parses the file (links, joints, mimic tags, geometry); this module keeps the links on
the paths from ``base_link`` to each tip plus what is rigidly attached to them, writes that
sub-tree back as URDF text for pytorch-kinematics, and turns each kept link's visual (or
collision) elements into one triangle mesh in the link frame (the frame pk reports).
"""

from __future__ import annotations

import copy
import hashlib
import io
import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import trimesh
import yourdfpy
from yourdfpy import urdf as yu

from .assets import file_sha256, write_cache_file

__all__ = ["URDFError", "Tree", "read_tree", "link_geometry", "resolve_mesh_path", "model_digests"]

MOVABLE = ("revolute", "continuous", "prismatic")
SUPPORTED = MOVABLE + ("fixed",)
MESH_SUFFIXES = (".stl", ".dae", ".obj", ".ply", ".glb", ".gltf")


class URDFError(ValueError):
    """A URDF that cannot be used; the message names the file and the element."""


@dataclass
class Tree:
    """The kept part of a URDF: links and joints in parent-before-child order.

    ``joints`` holds every kept joint; ``movable`` the names of the movable ones, in order.
    ``urdf_text`` is the pruned (and scaled) URDF that pytorch-kinematics builds its chain from.
    """

    path: Path
    links: list[yu.Link]
    joints: list[yu.Joint]
    movable: list[str]
    urdf_text: str
    scale: float


def _load(path: Path) -> yourdfpy.URDF:
    if not path.exists():
        raise URDFError(f"{path}: no such URDF file")
    try:  # strict first: yourdfpy silently recovers from broken XML
        from xml.etree import ElementTree

        ElementTree.parse(path)
    except ElementTree.ParseError as exc:
        raise URDFError(f"{path}: malformed URDF ({exc})") from None
    try:
        return yourdfpy.URDF.load(str(path), build_scene_graph=False, load_meshes=False)
    except Exception as exc:  # yourdfpy raises lxml/ValueError/KeyError variously
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise URDFError(f"{path}: malformed URDF ({msg})") from None


MAX_CHAIN = 128  # joints from the base to a tip (the kinematic chain is built and copied recursively)


def _path_to(parent_of: dict, base: str, tip: str, path: Path):
    chain, seen = [], {tip}
    link = tip
    while link != base:
        if link not in parent_of:
            raise URDFError(f"{path}: link {tip!r} is not below base link {base!r}")
        joint = parent_of[link]
        chain.append(joint)
        link = joint.parent
        if link in seen:
            raise URDFError(f"{path}: the joints form a cycle through link {link!r}; a URDF is a tree")
        seen.add(link)
        if len(chain) > MAX_CHAIN:
            raise URDFError(f"{path}: more than {MAX_CHAIN} joints from {base!r} to {tip!r}; chains "
                            "that long are not supported")
    return chain[::-1]


def _check_tree(robot, path: Path) -> None:
    """Every link has at most one parent joint (a URDF is a tree); cycles of single parents
    are caught where the path to a tip is walked (:func:`_path_to`)."""
    parents: dict[str, list[str]] = {}
    for j in robot.joints:
        parents.setdefault(j.child, []).append(j.name)
    twice = {c: js for c, js in parents.items() if len(js) > 1}
    if twice:
        c, js = next(iter(twice.items()))
        raise URDFError(f"{path}: link {c!r} is the child of several joints ({', '.join(js)}); a URDF is a tree")


def read_tree(path: str | os.PathLike, base_link: str, tip_links: tuple[str, ...],
              scale: float = 1.0) -> Tree:
    """Read ``path`` and keep the sub-tree spanned by ``base_link`` -> each of ``tip_links``.

    Links rigidly attached (fixed joints) below a kept moving link are kept too (grippers,
    flanges). Joint origins and prismatic limits are multiplied by ``scale`` (metres).
    """
    path = Path(path)
    model = _load(path)
    robot = model.robot
    links = {link.name: link for link in robot.links}
    for name in (base_link, *tip_links):
        if name not in links:
            raise URDFError(f"{path}: unknown link {name!r}; links: {', '.join(links)}")
    _check_tree(robot, path)
    parent_of = {j.child: j for j in robot.joints}
    kids: dict[str, list[yu.Joint]] = {}
    for j in robot.joints:
        kids.setdefault(j.parent, []).append(j)

    kept_joints: list[yu.Joint] = []
    for tip in tip_links:
        for j in _path_to(parent_of, base_link, tip, path):
            if j not in kept_joints:
                kept_joints.append(j)
    # rigid attachments below any kept link except the base (the base's fixed children are
    # usually the rest of a larger robot: torso, other arm, pedestal)
    frontier = [j.child for j in kept_joints]
    visited = set(frontier) | {base_link}
    while frontier:
        link = frontier.pop()
        for j in kids.get(link, []):
            if j.type == "fixed" and j not in kept_joints and j.child not in visited:
                kept_joints.append(j)
                visited.add(j.child)
                frontier.append(j.child)
    for j in kept_joints:
        if j.type not in SUPPORTED:
            raise URDFError(f"{path}: joint {j.name!r} has unsupported type {j.type!r} "
                            f"(supported: {', '.join(SUPPORTED)})")
    kept_joints = _topological(kept_joints, base_link)
    movable = [j.name for j in kept_joints if j.type in MOVABLE]
    if not movable:
        raise URDFError(f"{path}: the chain {base_link!r} -> {', '.join(tip_links)} "
                        "has no movable joint")
    kept_links = [links[base_link]] + [links[j.child] for j in kept_joints]
    joints = [_scaled_joint(j, scale) for j in kept_joints]
    sub = yu.Robot(name=robot.name or "robot", links=[_bare_link(link) for link in kept_links],
                   joints=joints)
    text = yourdfpy.URDF(sub, build_scene_graph=False, load_meshes=False).write_xml_string()
    if isinstance(text, bytes):
        text = text.decode()
    text = re.sub(r"^<\?xml[^>]*\?>\s*", "", text)  # pk's parser refuses str with a declaration
    return Tree(path, kept_links, joints, movable, text, scale)


def _topological(joints: list[yu.Joint], base: str) -> list[yu.Joint]:
    """Parent-before-child order that keeps the given order where it already is one (paths
    from the base come tip by tip, so joints stay grouped by chain)."""
    order, done, pending = [], {base}, list(joints)
    while pending:
        j = next((j for j in pending if j.parent in done), None)
        if j is None:
            raise URDFError(f"joints {', '.join(j.name for j in pending[:3])} do not hang from {base!r}")
        order.append(j)
        done.add(j.child)
        pending.remove(j)
    return order


def _scaled_joint(joint: yu.Joint, scale: float) -> yu.Joint:
    j = copy.deepcopy(joint)
    if j.origin is None:
        j.origin = np.eye(4)
    j.origin = np.array(j.origin, dtype=float)
    j.origin[:3, 3] *= scale
    if j.type == "prismatic" and j.limit is not None:
        j.limit.lower = None if j.limit.lower is None else j.limit.lower * scale
        j.limit.upper = None if j.limit.upper is None else j.limit.upper * scale
    j.dynamics = None
    j.safety_controller = None
    j.calibration = None
    return j


def _bare_link(link: yu.Link) -> yu.Link:
    # pk only needs frames; geometry is built here, so it is dropped from the text it reads
    return yu.Link(name=link.name)


_PACKAGE = re.compile(r"^package://([^/]+)/(.*)$")


def resolve_mesh_path(filename: str, urdf_path: Path, package_map: dict[str, str]) -> Path:
    """Map a URDF mesh reference (``package://``, ``file://``, relative, absolute) to a file."""
    m = _PACKAGE.match(filename)
    if m:
        pkg, rest = m.groups()
        if pkg in package_map:
            return Path(package_map[pkg]) / rest
        for parent in urdf_path.resolve().parents:  # ROS layout: <pkg>/urdf/x.urdf
            if parent.name == pkg:
                return parent / rest
            if (parent / pkg).is_dir():
                return parent / pkg / rest
        return urdf_path.parent / pkg / rest
    if filename.startswith("file://"):
        return Path(filename[len("file://"):])
    p = Path(filename)
    return p if p.is_absolute() else urdf_path.parent / p


def model_digests(path: str | os.PathLike, package_map: dict[str, str] | None = None) -> dict:
    """sha256 of a URDF file and of every mesh file it names (visual and collision, as
    resolved here; ``None`` for one that is missing): what a user robot's content depends on."""
    path = Path(path)
    model = _load(path)
    meshes = {}
    for link in model.robot.links:
        for el in (link.visuals or []) + (link.collisions or []):
            if el.geometry is not None and el.geometry.mesh is not None:
                f = resolve_mesh_path(el.geometry.mesh.filename, path, package_map or {})
                meshes[el.geometry.mesh.filename] = file_sha256(f) if f.is_file() else None
    return {"urdf": file_sha256(path), "meshes": dict(sorted(meshes.items()))}


_MESH_CACHE_VERSION = 1  # of a user file's processed mesh: bump when the processing below changes


def _mesh_cache_file(path: Path) -> Path | None:
    """Where the processed mesh of ``path`` is kept. A file of a fetched model (inside the
    asset cache, whose wheels are pinned by sha256) is keyed by its place there, so the
    processed cache alone serves (a machine without the raw meshes); any other file by its
    content, so an edited or replaced file is processed again. None: a file not there."""
    from .assets import cache_dir

    root = cache_dir()
    try:
        key = str(path.resolve().relative_to(root.resolve()))
    except ValueError:
        if not path.is_file():
            return None
        key = f"file:{file_sha256(path)} v{_MESH_CACHE_VERSION}"
    return root / "meshes" / f"{hashlib.sha1(key.encode()).hexdigest()[:20]}.npz"


def _load_mesh_file(path: Path, urdf_path: Path, element: str) -> trimesh.Trimesh:
    cached = _mesh_cache_file(path)
    if cached is not None and cached.exists():
        with np.load(cached) as z:
            return trimesh.Trimesh(z["vertices"], z["faces"], process=False)
    if not path.exists():
        from .assets import cache_dir

        cache, where = cache_dir(), path.resolve()
        real = cache.resolve()
        hint = ""
        if real in where.parents:  # a fetched model missing a file
            top = cache / where.relative_to(real).parts[0]
            hint = f" (a damaged asset cache: delete {top} and it is fetched again)"
        raise URDFError(f"{urdf_path}: {element}: mesh file {path} not found{hint}")
    if path.suffix.lower() not in MESH_SUFFIXES:
        raise URDFError(f"{urdf_path}: {element}: unsupported mesh format {path.suffix!r}")
    try:
        loaded = trimesh.load(str(path), force="mesh", process=False)
        vertices, faces = np.asarray(loaded.vertices, np.float64), np.asarray(loaded.faces, np.int64)
    except Exception as exc:
        msg = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
        raise URDFError(f"{urdf_path}: {element}: cannot read mesh {path} ({msg})") from None
    if vertices.ndim != 2 or faces.ndim != 2 or not len(faces) or not np.isfinite(vertices).all() \
            or faces.min() < 0 or faces.max() >= len(vertices):
        raise URDFError(f"{urdf_path}: {element}: mesh {path} holds no usable triangles "
                        f"({len(vertices)} vertices, {len(faces)} faces)")
    mesh = trimesh.Trimesh(vertices, faces, process=True)
    if not len(mesh.faces):
        raise URDFError(f"{urdf_path}: {element}: mesh {path} holds no triangles of non-zero area")
    buf = io.BytesIO()
    np.savez(buf, vertices=mesh.vertices.astype(np.float64), faces=mesh.faces.astype(np.int32))
    write_cache_file(cached, buf.getvalue())
    return mesh


def _geometry_mesh(geom: yu.Geometry, urdf_path: Path, package_map, element: str):
    if geom.mesh is not None:
        path = resolve_mesh_path(geom.mesh.filename, urdf_path, package_map)
        mesh = _load_mesh_file(path, urdf_path, element).copy()
        if geom.mesh.scale is not None:
            mesh.apply_scale(np.broadcast_to(np.asarray(geom.mesh.scale, float), 3))
        return mesh
    if geom.box is not None:
        return trimesh.creation.box(extents=np.asarray(geom.box.size, float))
    if geom.cylinder is not None:
        return trimesh.creation.cylinder(radius=geom.cylinder.radius,
                                         height=geom.cylinder.length, sections=32)
    if geom.sphere is not None:
        return trimesh.creation.icosphere(subdivisions=3, radius=geom.sphere.radius)
    raise URDFError(f"{urdf_path}: {element}: geometry has no mesh, box, cylinder or sphere")


def link_geometry(tree: Tree, link: yu.Link, geometry: str,
                  package_map: dict[str, str]) -> tuple[trimesh.Trimesh | None, bool]:
    """One triangle mesh of ``link``'s visual or collision elements, in the link frame (m).

    Returns ``(mesh, single_closed_body)``; ``mesh`` is None for a link without geometry.
    ``single_closed_body`` is True only for one watertight connected body (a description of
    the model; the occupancy kernels test insides by winding numbers on every mesh).
    Geometry is scaled by ``tree.scale``.
    """
    elements = link.visuals if geometry == "visual" else link.collisions
    pieces = []
    for k, el in enumerate(elements or []):
        if el.geometry is None:
            continue
        tag = f"link {link.name!r} {geometry}[{k}]"
        mesh = _geometry_mesh(el.geometry, tree.path, package_map, tag)
        if el.origin is not None:
            mesh.apply_transform(np.asarray(el.origin, float))
        pieces.append(mesh)
    if not pieces:
        return None, False
    mesh = trimesh.util.concatenate(pieces) if len(pieces) > 1 else pieces[0]
    if tree.scale != 1.0:
        mesh.apply_scale(tree.scale)
    closed = len(pieces) == 1 and mesh.is_watertight and mesh.body_count == 1
    return mesh, bool(closed)
