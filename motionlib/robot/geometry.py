"""Geometry of the G1 derived from `build_mj_model()`: default pose, joint ranges, soles, floor.

Nothing here is hand-tuned: lengths and points come from the model in its default pose, the soles
from the URDF's foot contact spheres.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import mujoco
import numpy as np

from .config import RobotConfig, load_robot_config
from .model import build_mj_model, joint_qpos_indices


@dataclass(frozen=True)
class Sole:
    """A foot's contact spheres in its body frame: centres (S, 3) m and radius (m).

    anchors: name -> (3,) m, the points held still during contact: "flat" (sole centre),
    "toe" (front spheres), "heel" (back spheres), at sphere-centre height; anchor_spheres:
    name -> (k, 3) m, the centres of the spheres each anchor is the mean of.
    """

    body: str
    geoms: tuple[str, ...]
    centres: np.ndarray
    radius: float
    anchors: dict
    anchor_spheres: dict

    @property
    def height(self) -> float:
        """Height (m) of the body origin above the floor with the foot flat on it."""
        return float(self.radius - self.centres[:, 2].min())


@dataclass(frozen=True)
class RobotGeometry:
    """The G1 model and the quantities derived from it.

    default_qpos: (nq,) default pose, root at the configured height, identity orientation.
    joint_qpos: (J,) qpos addresses of the configured joints, in config order.
    joint_range: (J, 2) rad, lower and upper limit of the configured joints, in config order.
    """

    cfg: RobotConfig
    model: mujoco.MjModel
    default_qpos: np.ndarray
    joint_qpos: np.ndarray
    joint_range: np.ndarray
    body_pos: dict  # name -> (3,) m, world, default pose
    body_rot: dict  # name -> (3, 3), world, default pose
    soles: dict  # "left"/"right" -> Sole
    floor_geom: str

    def start_qpos(self, targets) -> np.ndarray:
        """(nq,) the IK's first guess: the default pose placed on the frame-0 root target of
        `targets` (IKTargets)."""
        q0 = self.default_qpos.copy()
        root = targets.bodies.index(self.cfg.root_body)
        q0[:3], q0[3:7] = targets.pos[0, root], targets.quat[0, root]
        return q0

    def point(self, spec: str) -> np.ndarray:
        """(3,) m default-pose world position of a body origin, or of the midpoint of "a+b"."""
        return np.mean([self.body_pos[name] for name in spec.split("+")], axis=0)

    def distance(self, a: str, b: str) -> float:
        """Default-pose distance (m) between two points named as in `point`."""
        return float(np.linalg.norm(self.point(a) - self.point(b)))

    def local_point(self, body: str, at: tuple[str, ...]) -> np.ndarray:
        """(3,) m: mean default-pose origin of bodies `at`, in `body`'s frame (zero if `at` is empty)."""
        if not at:
            return np.zeros(3)
        world = np.mean([self.body_pos[b] for b in at], axis=0)
        return self.body_rot[body].T @ (world - self.body_pos[body])


@functools.lru_cache(maxsize=2)
def robot_geometry(cfg: RobotConfig | None = None) -> RobotGeometry:
    """The geometry of the robot `cfg` (default: the bundled G1), built once per configuration."""
    cfg = cfg or load_robot_config()
    model = build_mj_model(cfg)
    data = mujoco.MjData(model)
    joint_qpos = joint_qpos_indices(model, cfg)
    joint_range = model.jnt_range[[model.joint(n).id for n in cfg.joint_names]].copy()
    qpos = model.qpos0.copy()
    qpos[:3] = [0.0, 0.0, cfg.default_root_height]
    qpos[3:7] = [1.0, 0.0, 0.0, 0.0]
    qpos[joint_qpos] = cfg.default_joint_pos
    data.qpos[:] = qpos
    mujoco.mj_kinematics(model, data)
    names = [model.body(i).name for i in range(model.nbody)]
    body_pos = {n: data.xpos[i].copy() for i, n in enumerate(names)}
    body_rot = {n: data.xmat[i].reshape(3, 3).copy() for i, n in enumerate(names)}
    soles = {}
    for foot, body in zip(("left", "right"), cfg.feet):
        soles[foot] = _sole(model, body)
    floor = next(
        model.geom(g).name
        for g in range(model.ngeom)
        if model.geom_type[g] == mujoco.mjtGeom.mjGEOM_PLANE
    )
    return RobotGeometry(
        cfg, model, qpos, joint_qpos, joint_range, body_pos, body_rot, soles, floor
    )


def _sole(model: mujoco.MjModel, body: str) -> Sole:
    bid = model.body(body).id
    spheres = [
        g
        for g in range(model.ngeom)
        if model.geom_bodyid[g] == bid and model.geom_type[g] == mujoco.mjtGeom.mjGEOM_SPHERE
    ]
    if not spheres:
        raise ValueError(f"foot body {body} has no contact spheres in the model")
    centres = model.geom_pos[spheres].copy()
    radius = float(model.geom_size[spheres, 0].max())
    x = centres[:, 0]
    groups = {
        "flat": centres,
        "toe": centres[x >= x.max() - 1e-6],
        "heel": centres[x <= x.min() + 1e-6],
    }
    anchors = {name: c.mean(axis=0) for name, c in groups.items()}
    return Sole(body, tuple(model.geom(g).name for g in spheres), centres, radius, anchors, groups)
