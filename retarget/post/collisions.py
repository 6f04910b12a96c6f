"""Per-frame floor and self-collision scan of a robot trajectory with MuJoCo's own collision geoms.

The model from `build_mj_model()` has every robot geom collide with the floor plane and robot-robot
contacts only on its explicit self-collision pairs, so one `mj_collision` per frame gives both.
A contact's `dist` is negative when the geoms overlap (MuJoCo reports no contact beyond margin 0).
"""

from __future__ import annotations

from dataclasses import dataclass

import mujoco
import numpy as np

from ...motionlib.robot import RobotGeometry


@dataclass
class CollisionScan:
    """floor_depth (T,) m: deepest floor penetration of any robot geom (0 if none);
    self_depth (T,) m: deepest overlap of a self-collision pair (0 if none)."""

    floor_depth: np.ndarray
    self_depth: np.ndarray


class CollisionScanner:
    """Scans with `model` (default: robot.model, the capsule model) of the same kinematic tree."""

    def __init__(self, robot: RobotGeometry, model: mujoco.MjModel | None = None):
        self.model = robot.model if model is None else model
        self.data = mujoco.MjData(self.model)
        self.floor_id = self.model.geom(robot.floor_geom).id

    def __call__(self, qpos: np.ndarray) -> CollisionScan:
        m, d = self.model, self.data
        T = len(qpos)
        floor = np.zeros(T)
        self_ = np.zeros(T)
        for t in range(T):
            d.qpos[:] = qpos[t]
            mujoco.mj_kinematics(m, d)
            mujoco.mj_collision(m, d)
            n = d.ncon
            if n == 0:
                continue
            dist = d.contact.dist[:n]
            geoms = d.contact.geom[:n]
            on_floor = (geoms == self.floor_id).any(axis=1)
            if on_floor.any():
                floor[t] = max(0.0, -dist[on_floor].min())
            if (~on_floor).any():
                self_[t] = max(0.0, -dist[~on_floor].min())
        return CollisionScan(floor, self_)
