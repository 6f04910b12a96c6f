"""The one G1 model builder: MuJoCo (MjSpec) and Pinocchio from example-robot-data's URDF.

Every part of Stubborn that needs the robot (retargeting IK, the motion library's forward
kinematics, the trainer's physics, rendering) gets it from here.

MuJoCo model, as built by :func:`build_mj_spec`:
- free joint on the pelvis; qpos = [root_pos (3) m, root_quat (4) wxyz, joint_pos (29) rad];
- a floor plane at z = 0;
- one position actuator per joint, kp/kd/effort limit from `data/g1.toml`, armature on the joint;
- sim dt 0.005 s, implicitfast integrator;
- sites at the feet soles and hands (`<body>_site`);
- collision: the URDF's mesh collision geoms are turned into capsules fitted by MuJoCo's compiler
  (same links, much cheaper to collide than convex hulls: benchmarks/physics_speed.py prints
  both); the URDF's foot spheres are kept. Every robot geom collides with the floor, so a fallen
  robot touches the ground with any link. Robot-robot
  contacts are off (contype 0), except the explicit pairs listed in `data/g1.toml`
  (`collision.self_pairs`): hands/forearms against torso and thighs, and knee against knee,
  the self-collisions that real human motions produce. The other pairs are
  either adjacent links (excluded anyway) or pairs that never meet within the joint limits, and
  each kept pair costs a narrow-phase test every step.
"""

from __future__ import annotations

import copy
import functools

import mujoco
import numpy as np

from .. import quat as Q
from .config import RobotConfig, load_robot_config

_MESH_PREFIX = "package://example-robot-data/robots/g1_description/meshes/"
COLLISION_GROUP = 3  # collision geoms are hidden from the default render groups (0-2)


def _urdf_for_mujoco(cfg: RobotConfig) -> str:
    text = cfg.urdf_path.read_text()
    meshdir = cfg.urdf_path.parent.parent / "meshes"
    text = text.replace(_MESH_PREFIX, "")
    compiler = (
        f'<mujoco><compiler meshdir="{meshdir}" discardvisual="false" '
        f'fusestatic="false" balanceinertia="true"/></mujoco>'
    )
    head_end = text.index(">", text.index("<robot")) + 1
    return text[:head_end] + compiler + text[head_end:]


def _is_visual(geom: mujoco.MjsGeom) -> bool:
    # MuJoCo's URDF importer gives visual geoms contype = conaffinity = 0 and group 1.
    return geom.contype == 0 and geom.conaffinity == 0


def build_mj_spec(cfg: RobotConfig | None = None) -> mujoco.MjSpec:
    """Build the G1 MjSpec (see module docstring). Returns a fresh spec the caller may edit."""
    cfg = cfg or load_robot_config()
    spec = mujoco.MjSpec.from_string(_urdf_for_mujoco(cfg))
    spec.modelname = cfg.name
    spec.option.timestep = cfg.sim_dt
    spec.option.integrator = mujoco.mjtIntegrator.mjINT_IMPLICITFAST
    spec.option.cone = mujoco.mjtCone.mjCONE_PYRAMIDAL
    # mjlab's solver settings for the G1: enough for contact-rich tracking at dt 5 ms.
    spec.option.iterations = 10
    spec.option.ls_iterations = 20

    spec.visual.global_.offwidth = 1280
    spec.visual.global_.offheight = 720
    spec.visual.headlight.ambient = [0.4, 0.4, 0.4]
    spec.visual.headlight.diffuse = [0.6, 0.6, 0.6]

    root = spec.body(cfg.root_body)
    root.add_freejoint(name="root")
    root.pos = [0.0, 0.0, cfg.default_root_height]

    spec.worldbody.add_light(
        pos=[0, 0, 4], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6], castshadow=False
    )
    spec.add_texture(
        name="grid",
        type=mujoco.mjtTexture.mjTEXTURE_2D,
        builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.3, 0.35],
        rgb2=[0.35, 0.4, 0.45],
        width=256,
        height=256,
    )
    spec.add_material(name="grid", textures=["", "grid"], texrepeat=[4, 4], reflectance=0.0)
    spec.worldbody.add_geom(
        name="floor",
        type=mujoco.mjtGeom.mjGEOM_PLANE,
        size=[0, 0, 0.05],
        material="grid",
        contype=1,
        conaffinity=1,
        condim=3,
        friction=[1.0, 0.005, 0.0001],
    )

    collision = {}  # body name -> its collision geoms' names
    for body in spec.bodies:
        if body.name == "world":
            continue
        names = collision[body.name] = []
        for geom in body.geoms:
            if _is_visual(geom):
                continue
            geom.name = f"{body.name}_col{len(names)}"
            names.append(geom.name)
            if geom.type == mujoco.mjtGeom.mjGEOM_MESH and cfg.mesh_to == "capsule":
                # Keeping the mesh name makes the compiler fit the capsule to the mesh.
                geom.type = mujoco.mjtGeom.mjGEOM_CAPSULE
            geom.contype = 0
            geom.conaffinity = 1
            geom.condim = 3
            geom.group = COLLISION_GROUP
            geom.rgba = [0.8, 0.2, 0.2, 0.3]

    for a, b in cfg.self_pairs:
        for body in (a, b):
            if not collision.get(body):
                raise ValueError(
                    f"data/g1.toml collision.self_pairs: body {body!r} has no collision geometry"
                )
        for ga in collision[a]:
            for gb in collision[b]:
                spec.add_pair(geomname1=ga, geomname2=gb, condim=3)

    for i, jname in enumerate(cfg.joint_names):
        joint = spec.joint(jname)
        if joint is None:
            raise ValueError(f"{cfg.urdf_path}: joint {jname} from data/g1.toml is not in the URDF")
        joint.armature = float(cfg.armature[i])
        act = spec.add_actuator(name=jname.removesuffix("_joint"), target=jname)
        act.trntype = mujoco.mjtTrn.mjTRN_JOINT
        act.set_to_position(kp=float(cfg.kp[i]), kv=float(cfg.kd[i]))
        act.forcelimited = mujoco.mjtLimited.mjLIMITED_TRUE
        act.forcerange = [-float(cfg.effort_limit[i]), float(cfg.effort_limit[i])]

    for name in cfg.feet:
        # Foot soles: the URDF's contact spheres are at z = -0.03 in the ankle roll frame.
        spec.body(name).add_site(name=f"{name}_site", pos=[0.04, 0.0, -0.03], size=[0.01, 0, 0])
    for name in cfg.hands:
        spec.body(name).add_site(name=f"{name}_site", pos=[0.0, 0.0, 0.0], size=[0.01, 0, 0])
    return spec


@functools.lru_cache(maxsize=2)
def _compiled(cfg: RobotConfig) -> mujoco.MjModel:
    return build_mj_spec(cfg).compile()


def build_mj_model(cfg: RobotConfig | None = None) -> mujoco.MjModel:
    """Compiled G1 MjModel (a private copy: callers may change its parameters)."""
    return copy.deepcopy(_compiled(cfg or load_robot_config()))


def build_pin_model(cfg: RobotConfig | None = None):
    """Pinocchio model of the same URDF with a free-flyer root (nq = 36, nv = 35).

    Pinocchio's configuration is [root_pos (3), root_quat (4) xyzw, joint_pos (29)]: convert with
    :func:`mj_qpos_to_pin_q`.
    """
    import pinocchio as pin

    cfg = cfg or load_robot_config()
    return pin.buildModelFromUrdf(str(cfg.urdf_path), pin.JointModelFreeFlyer())


def mj_qpos_to_pin_q(qpos: np.ndarray) -> np.ndarray:
    """MuJoCo qpos (..., 36) with wxyz root quaternion -> Pinocchio q (..., 36) with xyzw."""
    q = np.array(qpos, dtype=np.float64, copy=True)
    q[..., 3:7] = Q.wxyz_to_xyzw(qpos[..., 3:7])
    return q


def body_names(model: mujoco.MjModel) -> list[str]:
    """All robot bodies (world excluded), in MuJoCo's body order."""
    return [model.body(i).name for i in range(1, model.nbody)]


def joint_qpos_indices(model: mujoco.MjModel, cfg: RobotConfig | None = None) -> np.ndarray:
    """qpos addresses (J,) of the configured joints, in the configuration's joint order."""
    cfg = cfg or load_robot_config()
    return np.array([model.joint(n).qposadr[0] for n in cfg.joint_names])


def chain_hinges(model: mujoco.MjModel, body: int) -> list[int]:
    """Ids of the hinge joints between the root and body id `body`, root first."""
    joints = []
    while body > 0:
        for j in range(model.body_jntadr[body], model.body_jntadr[body] + model.body_jntnum[body]):
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
                joints.append(j)
        body = model.body_parentid[body]
    return joints[::-1]
