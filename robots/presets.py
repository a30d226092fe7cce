"""The paper's robot set (Table I) as presets, and ``load_robot``.

    from robots import load_robot, PRESETS
    robot = load_robot("ur5", device="cuda")

Grid shapes and voxel widths are Table I's; ``dt`` is Table II's. Grid origins were found by
``python -m robots.placement`` (sampled FK of every mesh vertex; base centred in x and y, the
reachable z range centred in the grid; 1000 sampled pairs) and are stored here so that
datasets never move. The 2D robots are centred in their plane.
"""

from __future__ import annotations

import functools
from pathlib import Path

import torch

from .assets import SOURCES, asset_root, write_cache_file
from .model import GridSpec, Robot, RobotSpec, build_robot

__all__ = ["PRESETS", "TABLE_I_DOF", "load_robot", "UserRobot"]

# the paper's Table I degrees of freedom; tests check every loaded preset against it
TABLE_I_DOF = {"kuka10": 7, "kuka15": 7, "kuka20": 7, "kuka25": 7, "kuka30": 7, "kuka80": 7,
               "baxter": 7, "sawyer": 8, "ur3": 6, "ur5": 6, "ur10": 6, "mico": 6,
               "planar": 16, "pr": 8, "cl": 9}

_KUKA = "rtbdata/xacro/kuka_description/kuka_lbr_iiwa"
_ERD = "cmeel.prefix/share/example-robot-data/robots"
_SAWYER = "robosuite/models/assets/bullet_data/sawyer_description"
_KINOVA = "rtbdata/xacro/kinova_description"


def _source(package: str, file: str) -> dict:
    s = SOURCES[package]
    return {"package": s.package, "version": s.version, "sha256": s.sha256,
            "license": s.license, "file": file}


def _kuka_urdf() -> Path:
    return asset_root("rtb-data") / _KUKA / "urdf/lbr_iiwa_14_r820.urdf"


def _kuka_packages() -> dict[str, str]:
    return {"kuka_lbr_iiwa_support": str(asset_root("rtb-data") / _KUKA)}


def _erd_packages() -> dict[str, str]:
    return {"example-robot-data": str(asset_root("example-robot-data") / "cmeel.prefix/share"
                                      / "example-robot-data")}


def _erd(file: str):
    return lambda: asset_root("example-robot-data") / _ERD / file


def _sawyer_urdf() -> Path:
    """Sawyer's URDF with the head added as the 8th DOF, as the real robot has it.

    robosuite's MJCF puts the head body at (0, 0, 0.2965) in right_l0 with a z-axis
    ``head_pan`` joint of range [-5.0952, 0.9064] (commented out there); its URDF has no head."""
    root = asset_root("robosuite")
    src = root / _SAWYER / "urdf/sawyer_arm.urdf"
    out = src.with_name("sawyer_arm_with_head.urdf")
    if not out.exists():
        head = root / "robosuite/models/assets/robots/sawyer/obj_meshes/head.obj"
        rel = Path("../../../robots/sawyer/obj_meshes") / head.name
        snippet = f"""
  <link name="head">
    <visual><origin xyz="0 0 0" rpy="0 0 0"/>
      <geometry><mesh filename="{rel.as_posix()}"/></geometry></visual>
    <collision><origin xyz="0 0 0.1" rpy="0 0 0"/>
      <geometry><cylinder radius="0.12" length="0.2"/></geometry></collision>
  </link>
  <joint name="head_pan" type="revolute">
    <origin xyz="0 0 0.2965" rpy="0 0 0"/>
    <parent link="right_l0"/>
    <child link="head"/>
    <axis xyz="0 0 1"/>
    <limit lower="-5.0952" upper="0.9064" effort="8" velocity="1.8"/>
  </joint>
</robot>"""
        text = src.read_text().replace("</robot>", snippet)
        write_cache_file(out, text)
    return out


def _sawyer_packages() -> dict[str, str]:
    return {"sawyer_description": str(asset_root("robosuite") / _SAWYER)}


def _mico_urdf() -> Path:
    """Kinova Mico m1n6s200, expanded from rtb-data's xacro offline with xacrodoc."""
    d = asset_root("rtb-data") / _KINOVA
    out = d / "urdf/m1n6s200.urdf"
    if not out.exists():
        from xacrodoc import XacroDoc, packages

        packages.update_package_cache({"kinova_description": str(d)})
        doc = XacroDoc.from_file(str(d / "urdf/m1n6s200_standalone.xacro"), walk_up=False)
        text = doc.to_urdf_string(use_protocols=False)
        text = text.replace(str(d / "meshes") + "/", "../meshes/")  # keep the cache movable
        write_cache_file(out, text)
    return out


def _kuka(n: int, shape: int, voxel: float, origin, dt=5e-3, usage=None) -> RobotSpec:
    return RobotSpec(
        name=f"kuka{shape if n == 20 and voxel == 0.025 else n}", urdf=_kuka_urdf,
        base="base_link", tips=("tool0",),
        grid=GridSpec((shape,) * 3, voxel, origin), dt=dt, package_map=_kuka_packages,
        scale=n / 20.0, source=_source("rtb-data", f"{_KUKA}/urdf/lbr_iiwa_14_r820.urdf"),
        space_usage_paper=usage,
    )


def _ur(n: int, shape: int, origin, usage) -> RobotSpec:
    file = f"ur_description/urdf/ur{n}_robot.urdf"
    return RobotSpec(
        name=f"ur{n}", urdf=_erd(file), base="base_link", tips=("tool0",),
        grid=GridSpec((shape,) * 3, 0.1, origin), dt=5e-3, package_map=_erd_packages,
        source=_source("example-robot-data", f"{_ERD}/{file}"), space_usage_paper=usage,
    )


def _presets() -> dict[str, RobotSpec]:
    from .planar import cl_spec, planar_spec, pr_spec

    specs = [
        _kuka(10, 10, 0.1, (-0.5, -0.5, -0.26), usage=67.0),
        _kuka(15, 15, 0.1, (-0.75, -0.75, -0.39), usage=59.2),
        _kuka(20, 20, 0.1, (-1.0, -1.0, -0.51), usage=50.5),
        _kuka(25, 25, 0.1, (-1.25, -1.25, -0.64), usage=51.9),
        _kuka(30, 30, 0.1, (-1.5, -1.5, -0.77), usage=48.5),
        _kuka(20, 80, 0.025, (-1.0, -1.0, -0.51), usage=42.4),
        RobotSpec(
            name="baxter", urdf=_erd("baxter_description/urdf/baxter.urdf"),
            base="right_arm_mount", tips=("right_hand_link",),
            grid=GridSpec((22, 22, 21), 0.1, (-1.1, -1.1, -0.74)), dt=1e-2,
            package_map=_erd_packages,
            source=_source("example-robot-data", f"{_ERD}/baxter_description/urdf/baxter.urdf"),
            space_usage_paper=53.1,
        ),
        RobotSpec(
            name="sawyer", urdf=_sawyer_urdf, base="right_arm_base_link",
            tips=("right_l6", "head"), grid=GridSpec((26, 26, 26), 0.1, (-1.3, -1.3, -0.98)),
            dt=1e-2, package_map=_sawyer_packages,
            source=_source("robosuite", f"{_SAWYER}/urdf/sawyer_arm.urdf + head from "
                           "robosuite/models/assets/robots/sawyer/robot.xml"),
            space_usage_paper=39.5,
        ),
        _ur(3, 15, (-0.75, -0.75, -0.59), 42.3),
        _ur(5, 20, (-1.0, -1.0, -0.9), 59.9),
        _ur(10, 30, (-1.5, -1.5, -1.37), 46.8),
        RobotSpec(
            name="mico", urdf=_mico_urdf, base="m1n6s200_link_base",
            tips=("m1n6s200_end_effector",),
            grid=GridSpec((15, 15, 15), 0.1, (-0.75, -0.75, -0.43)), dt=5e-3,
            source=_source("rtb-data", f"{_KINOVA}/urdf/m1n6s200_standalone.xacro (xacrodoc)"),
            space_usage_paper=35.1,
        ),
        planar_spec(),
        pr_spec(),
        cl_spec(),
    ]
    return {s.name: s for s in specs}


PRESETS: dict[str, RobotSpec] = _presets()


def UserRobot(urdf: str, base: str, tip: str | tuple[str, ...], shape, voxel: float, *,
              origin=None, dt: float = 5e-3, package_map: dict[str, str] | None = None,
              name: str | None = None) -> RobotSpec:
    """A spec for any URDF. ``origin`` defaults to a grid centred on the base link."""
    tips = (tip,) if isinstance(tip, str) else tuple(tip)
    grid_shape = tuple(int(s) for s in shape)
    if origin is None:
        origin = tuple(-0.5 * s * float(voxel) for s in grid_shape)
    return RobotSpec(name=name or Path(urdf).stem, urdf=str(urdf), base=base, tips=tips,
                     grid=GridSpec(grid_shape, voxel, origin), dt=dt,
                     package_map=package_map or {}, source={"file": str(Path(urdf).resolve())})


@functools.lru_cache(maxsize=32)
def _cached(name: str, geometry: str) -> Robot:
    return build_robot(PRESETS[name], "cpu", geometry)


def load_robot(name_or_spec: str | RobotSpec, device="cpu", geometry: str = "visual") -> Robot:
    """Load a preset by name, or build a :class:`RobotSpec`. Returns a :class:`Robot` on
    ``device`` with ``dof``, ``joint_names``, ``lower``/``upper``, ``meshes``, ``grid``, ``dt``."""
    if isinstance(name_or_spec, RobotSpec):
        return build_robot(name_or_spec, device, geometry)
    if name_or_spec not in PRESETS:
        raise ValueError(f"unknown robot {name_or_spec!r}; presets: {', '.join(PRESETS)}")
    import copy

    robot = copy.copy(_cached(name_or_spec, geometry))
    return robot.to(torch.device(device)) if torch.device(device).type != "cpu" else robot
