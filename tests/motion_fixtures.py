"""Small synthetic robot trajectories for tests (no licensed data)."""

from __future__ import annotations

import numpy as np

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import load_robot_config
from stubborn.motionlib.trajectory import RobotTrajectory


def walk_trajectory(
    name: str = "walk", seconds: float = 2.0, fps: float = 30.0, seed: int = 0
) -> RobotTrajectory:
    """Root moving forward at 0.5 m/s while turning slowly, joints swinging around the default pose."""
    cfg = load_robot_config()
    rng = np.random.default_rng(seed)
    t = np.arange(int(seconds * fps)) / fps
    root_pos = np.stack([0.5 * t, 0.05 * np.sin(2 * t), 0.76 + 0.01 * np.sin(6 * t)], axis=1)
    root_quat = Q.from_yaw(0.2 * t)
    phase = rng.uniform(0, 2 * np.pi, cfg.num_joints)
    joint_pos = cfg.default_joint_pos + 0.2 * np.sin(2 * np.pi * t[:, None] + phase)
    return RobotTrajectory(
        name,
        fps,
        root_pos,
        root_quat,
        joint_pos,
        source_file=f"{name}.synthetic",
        source_format="synthetic",
    )
