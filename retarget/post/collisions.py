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


def deepest_contacts(d: mujoco.MjData, floor_id: int) -> tuple[float, float, int]:
    """After `mj_collision`: the deepest floor penetration (m, >= 0), the deepest overlap of a
    robot-robot contact (m, >= 0) and that contact's index (-1 if none)."""
    n = d.ncon
    if n == 0:
        return 0.0, 0.0, -1
    dist = d.contact.dist[:n]
    on_floor = (d.contact.geom[:n] == floor_id).any(axis=1)
    floor = max(0.0, -float(dist[on_floor].min())) if on_floor.any() else 0.0
    if on_floor.all():
        return floor, 0.0, -1
    i = int(np.argmin(np.where(on_floor, np.inf, dist)))
    return floor, max(0.0, -float(dist[i])), i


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
            floor[t], self_[t], _ = deepest_contacts(d, self.floor_id)
        return CollisionScan(floor, self_)

    def contact_bodies(self, q: np.ndarray, depth: float) -> np.ndarray:
        """(K, 2) body ids of the robot-robot contacts of the pose q (nq,) deeper than `depth` m."""
        m, d = self.model, self.data
        d.qpos[:] = q
        mujoco.mj_kinematics(m, d)
        mujoco.mj_collision(m, d)
        geoms = d.contact.geom[: d.ncon]
        deep = (d.contact.dist[: d.ncon] < -depth) & ~(geoms == self.floor_id).any(axis=1)
        return m.geom_bodyid[geoms[deep]]
