"""The training model: the robot of :func:`~stubborn.motionlib.robot.build_mj_spec` as both
MuJoCo backends simulate it (collision geometry only, floor contact sensors).

The training model has no visual geoms, meshes or textures: the URDF's collision meshes are
replaced by the capsules MuJoCo's compiler fits to them (what :func:`build_mj_spec` asks for),
written out as plain capsules. That shrinks a model copy from tens of MB (the meshes) to tens of
KB with bit-identical dynamics, so thousands of per-env copies fit in memory.

Terrain (the support boxes a clip's actor stood on, ``clips/support``) is a pool of ``terrain_box_<i>``
box geoms on the world body with the floor's contact properties, parked far below the floor where
they touch nothing; a backend moves them into place per env when an episode starts on a clip
(:meth:`~stubborn.trainer.physics.backend.PhysicsBackend.set_boxes`). A model without terrain has
no pool at all and is the model it was before terrain existed.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ...motionlib.robot import RobotConfig, build_mj_model, build_mj_spec
from ...motionlib.robot.collision import add_parked_boxes

BOX_PREFIX = "terrain_box_"


def build_training_spec(robot: RobotConfig) -> mujoco.MjSpec:
    """The model of :func:`build_mj_spec` without anything that only rendering needs.

    Visual geoms, meshes, textures and materials are removed; each collision geom that the compiler
    fitted to a mesh becomes the same primitive with the fitted size and frame written out. The
    floor gets priority 1 so that its friction alone decides every floor contact (MuJoCo otherwise
    takes the max over the two geoms), which is what friction randomization changes.
    """
    full = build_mj_model(robot)
    spec = build_mj_spec(robot)
    spec.geom("floor").material = ""
    spec.geom("floor").priority = 1
    for mat in list(spec.materials):
        # MjSpec.delete fails on a material that still names textures (mujoco 4.0.1).
        mat.textures = [""] * 10
        spec.delete(mat)
    for tex in list(spec.textures):
        spec.delete(tex)
    for geom in [g for g in spec.geoms if g.contype == 0 and g.conaffinity == 0]:
        spec.delete(geom)
    for geom in spec.geoms:
        if geom.meshname:
            i = full.geom(geom.name).id
            geom.meshname = ""
            geom.type = mujoco.mjtGeom(full.geom_type[i])
            geom.size = full.geom_size[i].copy()
            geom.pos = full.geom_pos[i].copy()
            geom.quat = full.geom_quat[i].copy()
    for mesh in list(spec.meshes):
        spec.delete(mesh)
    return spec


def collision_bodies(model: mujoco.MjModel) -> tuple[str, ...]:
    """Robot bodies that own a collision geom (all of them touch the floor), in body order."""
    ids = np.unique(model.geom_bodyid[(model.geom_contype | model.geom_conaffinity) > 0])
    return tuple(model.body(int(b)).name for b in ids if b != 0)


def add_box_pool(spec: mujoco.MjSpec, n: int) -> None:
    """``n`` parked ``terrain_box_<i>`` box geoms on the world body that touch the robot as the
    floor does (same contact bits, friction, solver parameters and priority)."""
    floor = spec.geom("floor")
    props = ("contype", "conaffinity", "condim", "priority", "friction", "solref", "solimp")
    add_parked_boxes(spec, n, BOX_PREFIX, **{k: getattr(floor, k) for k in props})


def box_geoms(model: mujoco.MjModel) -> np.ndarray:
    """Geom ids (P,) of the terrain pool of :func:`add_box_pool`, in order."""
    names = [model.geom(g).name for g in range(model.ngeom)]
    return np.array([g for g, s in enumerate(names) if s.startswith(BOX_PREFIX)], dtype=int)


def unprune_world(model: mujoco.MjModel) -> None:
    """Let MuJoCo's midphase see world geoms that move after compiling (the terrain pool).

    The compiler builds each body's bounding-volume tree from its geoms' compiled positions, and
    the midphase skips geom pairs outside it; a pool box moved later would never collide. The
    world's tree (its plane already makes the root unbounded) gets unbounded nodes, so every
    world geom reaches the per-geom bounding tests, which read the updated ``geom_aabb`` /
    ``geom_rbound``; every other body keeps its tree.
    """
    adr, num = model.body_bvhadr[0], model.body_bvhnum[0]
    if adr >= 0:
        model.bvh_aabb[adr : adr + num, :3] = 0.0
        model.bvh_aabb[adr : adr + num, 3:] = 1e10


def add_contact_sensors(
    spec: mujoco.MjSpec, bodies: tuple[str, ...], terrain: bool = False
) -> None:
    """One MuJoCo ``contact`` sensor per body: net ground contact force (3,) N, world frame.

    The ground is the floor geom, or with ``terrain`` every world geom (floor and terrain boxes).
    """
    for body in bodies:
        # data = force (bit 1 of "found force torque ..."), reduce = netforce (3), num = 1.
        spec.add_sensor(
            type=mujoco.mjtSensor.mjSENS_CONTACT,
            objtype=mujoco.mjtObj.mjOBJ_BODY,
            objname=body,
            reftype=mujoco.mjtObj.mjOBJ_BODY if terrain else mujoco.mjtObj.mjOBJ_GEOM,
            refname="world" if terrain else "floor",
            intprm=[2, 3, 1],
        )
