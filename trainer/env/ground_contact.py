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


def geom_lowest_z(model: mujoco.MjModel, data: mujoco.MjData, geoms: np.ndarray) -> np.ndarray:
    """(G,) m: lowest world z of each geom ``geoms`` (G,) at ``data``'s pose (after kinematics).

    Sphere: z - r; capsule: z - |R_zz| h - r; cylinder: z - |R_zz| h - r sqrt(1 - R_zz^2); box:
    z - sum_i |R_zi| s_i (R the geom's world rotation, h its half length); any other type: z - its
    bounding-sphere radius (conservative: reads as lower than it is).
    """
    z = data.geom_xpos[geoms, 2]
    rz = data.geom_xmat[geoms].reshape(-1, 3, 3)[:, 2, :]  # (G, 3): the world z row
    size = model.geom_size[geoms]
    kind = model.geom_type[geoms]
    low = z - model.geom_rbound[geoms]
    sphere = kind == mujoco.mjtGeom.mjGEOM_SPHERE
    capsule = kind == mujoco.mjtGeom.mjGEOM_CAPSULE
    cylinder = kind == mujoco.mjtGeom.mjGEOM_CYLINDER
    box = kind == mujoco.mjtGeom.mjGEOM_BOX
    axis = np.abs(rz[:, 2])
    low[sphere] = z[sphere] - size[sphere, 0]
    low[capsule] = z[capsule] - axis[capsule] * size[capsule, 1] - size[capsule, 0]
    radial = np.sqrt(np.clip(1.0 - axis**2, 0.0, 1.0))
    low[cylinder] = (
        z[cylinder] - axis[cylinder] * size[cylinder, 1] - radial[cylinder] * size[cylinder, 0]
    )
    low[box] = z[box] - (np.abs(rz[box]) * size[box]).sum(axis=1)
    return low


def body_lowest_z(model: mujoco.MjModel, qpos: np.ndarray, bodies: list[str]) -> np.ndarray:
    """(F, C) m: lowest world z of each body's collision geoms at every pose qpos (F, nq)."""
    ids = [model.body(b).id for b in bodies]
    colliding = (model.geom_contype | model.geom_conaffinity) > 0
    geoms = [np.flatnonzero(colliding & (model.geom_bodyid == b)) for b in ids]
    if any(len(g) == 0 for g in geoms):
        missing = [b for b, g in zip(bodies, geoms) if len(g) == 0]
        raise ValueError(f"bodies without collision geometry: {', '.join(missing)}")
    flat = np.concatenate(geoms)
    owner = np.repeat(np.arange(len(ids)), [len(g) for g in geoms])
    data = mujoco.MjData(model)
    out = np.empty((len(qpos), len(ids)))
    low = np.empty(len(ids))
    for f, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        low.fill(np.inf)
        np.minimum.at(low, owner, geom_lowest_z(model, data, flat))
        out[f] = low
    return out


def reference_on_ground(
    model: mujoco.MjModel, qpos: np.ndarray, bodies: list[str], height: float
) -> np.ndarray:
    """(F, C) bool: the reference pose qpos (F, nq) has body c's lowest point within ``height`` m
    of the floor (its contact there is the motion's own); all False when ``height`` <= 0."""
    if height <= 0 or not bodies:
        return np.zeros((len(qpos), len(bodies)), dtype=bool)
    return body_lowest_z(model, qpos, bodies) < height
