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
from pathlib import Path

import mujoco
import numpy as np

from stubborn.motionlib import quat as Q
from stubborn.motionlib.robot import RobotConfig, load_robot_config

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

    spec.worldbody.add_light(pos=[0, 0, 4], dir=[0, 0, -1], diffuse=[0.6, 0.6, 0.6], castshadow=False)
    spec.add_texture(
        name="grid", type=mujoco.mjtTexture.mjTEXTURE_2D, builtin=mujoco.mjtBuiltin.mjBUILTIN_CHECKER,
        rgb1=[0.25, 0.3, 0.35], rgb2=[0.35, 0.4, 0.45], width=256, height=256,
    )
    spec.add_material(name="grid", textures=["", "grid"], texrepeat=[4, 4], reflectance=0.0)
    spec.worldbody.add_geom(
        name="floor", type=mujoco.mjtGeom.mjGEOM_PLANE, size=[0, 0, 0.05], material="grid",
        contype=1, conaffinity=1, condim=3, friction=[1.0, 0.005, 0.0001],
    )

    for body in spec.bodies:
        if body.name == "world":
            continue
        n = 0
        for geom in body.geoms:
            if _is_visual(geom):
                continue
            geom.name = f"{body.name}_col{n}"
            n += 1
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
            if not _collision_geoms(spec.body(body)):
                raise ValueError(f"data/g1.toml collision.self_pairs: body {body!r} has no collision geometry")
        for ga in _collision_geoms(spec.body(a)):
            for gb in _collision_geoms(spec.body(b)):
                spec.add_pair(geomname1=ga.name, geomname2=gb.name, condim=3)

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


def _collision_geoms(body: mujoco.MjsBody | None) -> list[mujoco.MjsGeom]:
    if body is None:
        return []
    return [g for g in body.geoms if not _is_visual(g)]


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


def _left_matrix(q: np.ndarray) -> np.ndarray:
    """(4, 4) matrix M with a (x) q == a @ M for any quaternion row a (q fixed, wxyz)."""
    return Q.mul(np.eye(4), q)  # row i is e_i (x) q, by linearity in a


def _rotation_form(v: np.ndarray) -> np.ndarray:
    """(4, 12) matrix S with R(q) v == ((q @ S).reshape(-1, 3, 4) * q[:, None]).sum(-1).

    R(q) v is a quadratic form in q for fixed v; precomputing it turns a batched rotation of a
    constant vector into one matrix product.
    """
    S = np.zeros((3, 4, 4))
    basis = np.eye(4)
    for a in range(4):
        for b in range(4):
            # bilinear part of R(q)v evaluated on basis quaternions, symmetrised
            qa, qb = basis[a], basis[b]
            S[:, a, b] = 0.5 * (_bilinear_rotate(qa, qb, v) + _bilinear_rotate(qb, qa, v))
    return S.transpose(1, 0, 2).reshape(4, 12)


def _bilinear_rotate(a: np.ndarray, b: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Vector part of a (x) (0, v) (x) conj(b): bilinear in (a, b), equals R(q)v when a = b = q."""
    vq = np.concatenate([[0.0], v])
    return Q.mul(Q.mul(a, vq), Q.conj(b))[1:]


class BatchedFK:
    """Forward kinematics and body velocities of all frames at once, from the MuJoCo model's tree.

    Equivalent to MuJoCo's `mj_kinematics` / `mj_comVel` (tested against them) but vectorised over
    frames: a loop over the ~40 bodies whose every step is a few matrix products over T frames
    (the constant per-body rotations are precomputed as 4x4 quaternion matrices).
    """

    def __init__(self, model: mujoco.MjModel, cfg: RobotConfig | None = None):
        cfg = cfg or load_robot_config()
        self.body_names = body_names(model)
        B = len(self.body_names)
        self.parent = model.body_parentid[1:].copy() - 1  # -1 = world
        if self.parent[0] != -1 or np.any(self.parent[1:] >= np.arange(1, B)):
            raise ValueError("the first body must be the free-floating root and parents precede children")
        offset_pos = model.body_pos[1:]  # (B, 3) m in the parent frame
        offset_quat = model.body_quat[1:]  # (B, 4) wxyz
        jnt_index = {n: i for i, n in enumerate(cfg.joint_names)}
        self.joint_col = np.full(B, -1)
        axis = np.zeros((B, 3))
        for b in range(1, model.nbody):
            if model.body_jntnum[b] == 0:
                continue
            j = model.body_jntadr[b]
            if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_FREE:
                continue
            if model.body_jntnum[b] != 1 or model.jnt_type[j] != mujoco.mjtJoint.mjJNT_HINGE:
                raise ValueError(f"body {model.body(b).name}: only one hinge joint per body is supported")
            if np.any(model.jnt_pos[j] != 0):
                raise ValueError(f"joint {model.joint(j).name}: joint offset from body frame unsupported")
            self.joint_col[b - 1] = jnt_index[model.joint(j).name]
            axis[b - 1] = model.jnt_axis[j]
        self.axis = axis
        self.offset_pos = offset_pos.copy()
        self.m_offset = np.stack([_left_matrix(q) for q in offset_quat])  # (B, 4, 4)
        self.m_axis = np.stack([_left_matrix(np.concatenate([[0.0], a])) for a in axis])  # (B, 4, 4)
        self.s_offset = np.stack([_rotation_form(v) for v in offset_pos])  # (B, 4, 12)
        self.s_axis = np.stack([_rotation_form(a) for a in axis])  # (B, 4, 12)

    @staticmethod
    def _rotate_const(q: np.ndarray, S: np.ndarray) -> np.ndarray:
        return ((q @ S).reshape(-1, 3, 4) * q[:, None, :]).sum(-1)

    def __call__(
        self, root_pos: np.ndarray, root_quat: np.ndarray, joint_pos: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """root_pos (T, 3) m, root_quat (T, 4) wxyz, joint_pos (T, J) rad ->
        body_pos_w (T, B, 3) m and body_quat_w (T, B, 4) wxyz, world frame."""
        pos, quat, _, _ = self._run(root_pos, root_quat, joint_pos)
        return pos, quat

    def with_velocities(
        self,
        root_pos: np.ndarray,
        root_quat: np.ndarray,
        joint_pos: np.ndarray,
        root_lin_vel: np.ndarray,
        root_ang_vel: np.ndarray,
        joint_vel: np.ndarray,
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """Also propagate velocities down the tree: root_lin_vel (T, 3) m/s and root_ang_vel (T, 3)
        rad/s in the world frame, joint_vel (T, J) rad/s -> additionally body_lin_vel_w (T, B, 3)
        m/s (of each body frame's origin) and body_ang_vel_w (T, B, 3) rad/s, world frame."""
        return self._run(root_pos, root_quat, joint_pos, root_lin_vel, root_ang_vel, joint_vel)

    def _run(self, root_pos, root_quat, joint_pos, root_lin_vel=None, root_ang_vel=None, joint_vel=None):
        T = root_pos.shape[0]
        B = len(self.body_names)
        vel = root_lin_vel is not None
        pos = np.empty((T, B, 3))
        quat = np.empty((T, B, 4))
        pos[:, 0] = root_pos
        quat[:, 0] = Q.normalize(root_quat)
        if vel:
            lin = np.empty((T, B, 3))
            ang = np.empty((T, B, 3))
            lin[:, 0] = root_lin_vel
            ang[:, 0] = root_ang_vel
        half = 0.5 * joint_pos
        cos_h, sin_h = np.cos(half), np.sin(half)
        for b in range(1, B):
            p = self.parent[b]
            qp = quat[:, p]
            pos[:, b] = pos[:, p] + self._rotate_const(qp, self.s_offset[b])
            qb = qp @ self.m_offset[b]
            c = self.joint_col[b]
            if c >= 0:
                # q (x) (cos h, sin h axis) = cos h q + sin h q (x) (0, axis)
                qb = cos_h[:, c, None] * qb + sin_h[:, c, None] * (qb @ self.m_axis[b])
            quat[:, b] = qb
            if vel:
                w = ang[:, p]
                lin[:, b] = lin[:, p] + np.cross(w, pos[:, b] - pos[:, p])
                if c >= 0:
                    w = w + self._rotate_const(qb, self.s_axis[b]) * joint_vel[:, c, None]
                ang[:, b] = w
        if vel:
            return pos, quat, lin, ang
        return pos, quat, None, None
