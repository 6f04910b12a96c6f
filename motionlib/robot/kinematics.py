"""Batched forward kinematics of the G1 (all frames at once) from the MuJoCo model's tree."""

from __future__ import annotations

import mujoco
import numpy as np

from .. import quat as Q
from .config import RobotConfig, load_robot_config
from .model import body_names


def _left_matrix(q: np.ndarray) -> np.ndarray:
    """(4, 4) matrix M with a (x) q == a @ M for any quaternion row a (q fixed, wxyz)."""
    return Q.mul(np.eye(4), q)  # row i is e_i (x) q, by linearity in a


def _rotation_form(v: np.ndarray) -> np.ndarray:
    """(..., 4, 12) matrices S with R(q) v == ((q @ S).reshape(-1, 3, 4) * q[:, None]).sum(-1),
    for vectors v (..., 3).

    R(q) v is a quadratic form in q for fixed v; precomputing it turns a batched rotation of a
    constant vector into one matrix product.
    """
    # bilinear part of R(q)v evaluated on every pair of basis quaternions (a, b), symmetrised
    basis = np.eye(4)
    vq = np.concatenate([np.zeros((*v.shape[:-1], 1)), v], axis=-1)[..., None, None, :]
    B = _bilinear_rotate(basis[:, None], basis[None, :], vq)  # (..., a, b, 3)
    S = 0.5 * (B + np.swapaxes(B, -3, -2))
    return np.moveaxis(S, -1, -2).reshape(*v.shape[:-1], 4, 12)  # [a, k * 4 + b]


def _bilinear_rotate(a: np.ndarray, b: np.ndarray, vq: np.ndarray) -> np.ndarray:
    """Vector part of a (x) (0, v) (x) conj(b): bilinear in (a, b), equals R(q)v when a = b = q."""
    return Q.mul(Q.mul(a, vq), Q.conj(b))[..., 1:]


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
            raise ValueError(
                "the first body must be the free-floating root and parents precede children"
            )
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
                raise ValueError(
                    f"body {model.body(b).name}: only one hinge joint per body is supported"
                )
            if np.any(model.jnt_pos[j] != 0):
                raise ValueError(
                    f"joint {model.joint(j).name}: joint offset from body frame unsupported"
                )
            self.joint_col[b - 1] = jnt_index[model.joint(j).name]
            axis[b - 1] = model.jnt_axis[j]
        self.axis = axis
        self.offset_pos = offset_pos.copy()
        self.m_offset = np.stack([_left_matrix(q) for q in offset_quat])  # (B, 4, 4)
        self.m_axis = np.stack(
            [_left_matrix(np.concatenate([[0.0], a])) for a in axis]
        )  # (B, 4, 4)
        self.s_offset = _rotation_form(offset_pos)  # (B, 4, 12)
        self.s_axis = _rotation_form(axis)  # (B, 4, 12)

    @staticmethod
    def _rotate_const(q: np.ndarray, S: np.ndarray) -> np.ndarray:
        # the sum over the 4 components written out: the same additions in the same order as
        # (m * q[:, None]).sum(-1), five times faster than numpy's reduction on a short axis
        m = (q @ S).reshape(-1, 3, 4)
        return (
            m[..., 0] * q[:, None, 0]
            + m[..., 1] * q[:, None, 1]
            + m[..., 2] * q[:, None, 2]
            + m[..., 3] * q[:, None, 3]
        )

    def __call__(
        self,
        root_pos: np.ndarray,
        root_quat: np.ndarray,
        joint_pos: np.ndarray,
        bodies: np.ndarray | None = None,
    ) -> tuple[np.ndarray, np.ndarray]:
        """root_pos (T, 3) m, root_quat (T, 4) wxyz, joint_pos (T, J) rad ->
        body_pos_w (T, B, 3) m and body_quat_w (T, B, 4) wxyz, world frame.

        bodies: indices (this class's, world excluded) of the bodies needed; only they and their
        ancestors are computed (the others are NaN): the legs alone cost a third of the tree."""
        order = None if bodies is None else self.chain(bodies)
        pos, quat, _, _ = self._run(root_pos, root_quat, joint_pos, order=order)
        return pos, quat

    def chain(self, bodies) -> np.ndarray:
        """Sorted indices of `bodies` and all their ancestors, the root excluded."""
        keep = set()
        for b in np.atleast_1d(bodies).tolist():
            while b > 0 and b not in keep:
                keep.add(b)
                b = int(self.parent[b])
        return np.array(sorted(keep), dtype=int)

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

    def _run(
        self,
        root_pos,
        root_quat,
        joint_pos,
        root_lin_vel=None,
        root_ang_vel=None,
        joint_vel=None,
        order=None,
    ):
        T = root_pos.shape[0]
        B = len(self.body_names)
        vel = root_lin_vel is not None
        if order is None:
            order = range(1, B)
            pos = np.empty((T, B, 3))
            quat = np.empty((T, B, 4))
        else:
            pos = np.full((T, B, 3), np.nan)
            quat = np.full((T, B, 4), np.nan)
        pos[:, 0] = root_pos
        quat[:, 0] = Q.normalize(root_quat)
        if vel:
            lin = np.empty((T, B, 3))
            ang = np.empty((T, B, 3))
            lin[:, 0] = root_lin_vel
            ang[:, 0] = root_ang_vel
        half = 0.5 * joint_pos
        cos_h, sin_h = np.cos(half), np.sin(half)
        for b in order:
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
