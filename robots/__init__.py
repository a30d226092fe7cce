"""Robot models for swept volumes: presets of the paper's Table I and any user URDF.

    from robots import load_robot, link_poses, sample_pairs
    robot = load_robot("ur5")                      # fetches the model once (see robots.assets)
    c0, c1 = sample_pairs(robot, seed=0, start=0, count=4)
    poses = link_poses(robot, robot.interpolate(c0, c1, robot.steps))   # (4, T, L, 4, 4)

This package knows no other project package (kernels, factory, training, evaluation).
"""

from .assets import AssetError, asset_root, cache_dir
from .model import (
    ChainArrays,
    GridSpec,
    Robot,
    RobotSpec,
    build_robot,
    chain_arrays,
    joint_values,
    link_poses,
    steps_for_dt,
)
from .presets import PRESETS, TABLE_I_DOF, UserRobot, load_robot
from .sampling import sample_pairs, uniform
from .urdf import URDFError

__all__ = [
    "AssetError", "ChainArrays", "GridSpec", "PRESETS", "TABLE_I_DOF", "Robot", "RobotSpec", "URDFError", "UserRobot",
    "asset_root", "build_robot", "cache_dir", "chain_arrays", "joint_values", "link_poses", "load_robot",
    "sample_pairs", "steps_for_dt", "uniform",
]
