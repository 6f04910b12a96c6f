"""Which bodies the reference itself rests on the floor, per library frame.

The paper's reward table penalises "undesired contacts", sum I(F_c > 1 N), without saying which
bodies are undesired (a gap); BeyondMimic, whose term it is, penalises every body but the feet
and wrists on motions that stay upright. The paper trains on all of LAFAN1, whose ground routines
kneel, crawl and lie down: there the reference's own knees, hands and pelvis are on the floor,
and a penalty of -1 per body and step (x dt) outweighs every tracking term together (5 bodies:
-0.1 per step against at most +0.09). A policy that tracks such a segment is then paid less than
one that falls and ends its episode. So a body's floor contact is undesired only on frames where
the reference keeps that body above the floor: its lowest collision point more than
``EnvCfg.reference_contact_height`` above z = 0 (0 turns the exception off: the literal table).

The lowest points come from the training model's own collision primitives (spheres, capsules,
cylinders, boxes) posed by forward kinematics of the reference's root and joints, once per
library frame when the env is built. Only the floor counts: a hand the reference rests on a
support box (a vault) is still an undesired contact there.
"""

from __future__ import annotations

import mujoco
import numpy as np


def geom_lowest_z(model: mujoco.MjModel, geoms: np.ndarray, z: np.ndarray, rz: np.ndarray):
    """(..., G) m: lowest world z of each geom ``geoms`` (G,) from its centre height z (..., G)
    and the world z row of its rotation rz (..., G, 3) (``geom_xpos[:, 2]``, ``geom_xmat[:, 6:9]``).

    Sphere: z - r; capsule: z - |R_zz| h - r; cylinder: z - |R_zz| h - r sqrt(1 - R_zz^2); box:
    z - sum_i |R_zi| s_i (h the half length, s the half sizes); any other type: z - its
    bounding-sphere radius (conservative: reads as lower than it is).
    """
    size = model.geom_size[geoms]  # (G, 3)
    kind = model.geom_type[geoms]
    axis = np.abs(rz[..., 2])
    radial = np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    drop = np.select(
        [
            kind == mujoco.mjtGeom.mjGEOM_SPHERE,
            kind == mujoco.mjtGeom.mjGEOM_CAPSULE,
            kind == mujoco.mjtGeom.mjGEOM_CYLINDER,
            kind == mujoco.mjtGeom.mjGEOM_BOX,
        ],
        [
            np.broadcast_to(size[:, 0], axis.shape),
            axis * size[:, 1] + size[:, 0],
            axis * size[:, 1] + radial * size[:, 0],
            (np.abs(rz) * size).sum(axis=-1),
        ],
        default=np.broadcast_to(model.geom_rbound[geoms], axis.shape),
    )
    return z - drop


def body_lowest_z(
    model: mujoco.MjModel, qpos: np.ndarray, bodies: list[str], chunk: int = 65536
) -> np.ndarray:
    """(F, C) m: lowest world z of each body's collision geoms at every pose qpos (F, nq)."""
    ids = [model.body(b).id for b in bodies]
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    geoms = [np.flatnonzero(colliding & (model.geom_bodyid == b)) for b in ids]
    if any(len(g) == 0 for g in geoms):
        missing = [b for b, g in zip(bodies, geoms) if len(g) == 0]
        raise ValueError(f"bodies without collision geometry: {', '.join(missing)}")
    flat = np.concatenate(geoms)
    starts = np.cumsum([0] + [len(g) for g in geoms[:-1]])
    data = mujoco.MjData(model)
    out = np.empty((len(qpos), len(ids)))
    for a in range(0, len(qpos), chunk):
        poses = qpos[a : a + chunk]
        z = np.empty((len(poses), len(flat)))
        rz = np.empty((len(poses), len(flat), 3))
        for f, q in enumerate(poses):  # kinematics only: a few microseconds per pose
            data.qpos[:] = q
            mujoco.mj_kinematics(model, data)
            z[f] = data.geom_xpos[flat, 2]
            rz[f] = data.geom_xmat[flat, 6:9]
        out[a : a + len(poses)] = np.minimum.reduceat(
            geom_lowest_z(model, flat, z, rz), starts, axis=1
        )
    return out


def reference_on_ground(
    model: mujoco.MjModel, qpos: np.ndarray, bodies: list[str], height: float
) -> np.ndarray:
    """(F, C) bool: the reference pose qpos (F, nq) has body c's lowest point within ``height`` m
    of the floor (its contact there is the motion's own); all False when ``height`` <= 0."""
    if height <= 0 or not bodies:
        return np.zeros((len(qpos), len(bodies)), dtype=bool)
    return body_lowest_z(model, qpos, bodies) < height
