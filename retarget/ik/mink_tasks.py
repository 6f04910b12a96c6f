"""A mink task that tracks the poses of many bodies at once.

Equivalent in purpose to one `mink.FrameTask` per body, but computed in one pass: one
`mj_jacBody` per body into a preallocated Jacobian, and the errors of all bodies in a few
vectorised operations. With 14 mapped bodies this is about four times cheaper per IK iteration
than 14 FrameTasks, whose per-task Python overhead dominates the G1's IK.

Error of body k (6 rows, world frame): position p_k - p*_k (m) and orientation log(R_k R*_k^T)
(rad), with the bodies' world Jacobians (translational and rotational) as the task Jacobian, so
the QP step drives each body toward its target pose. Costs are per body: position (per metre)
and orientation (per radian), as FrameTask's.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np


class BodyPosesTask(mink.Task):
    """Pose targets for K bodies (names), MuJoCo "body" frames."""

    def __init__(self, model: mujoco.MjModel, bodies: tuple[str, ...], gain: float = 1.0):
        self.body_ids = np.array([model.body(b).id for b in bodies])
        K = len(bodies)
        super().__init__(cost=np.zeros(6 * K), gain=gain, lm_damping=0.0)
        self.k = 6 * K
        self.target_pos = np.zeros((K, 3))
        self.target_quat = np.tile([1.0, 0.0, 0.0, 0.0], (K, 1))
        self._jac = np.zeros((K, 6, model.nv))
        self._err = np.zeros((K, 6))
        self._dq = np.empty(3)
        self._neg = np.empty(4)
        self._rel = np.empty(4)

    def set_costs(self, position: np.ndarray, orientation: np.ndarray) -> None:
        """position, orientation: (K,) costs per body."""
        c = self.cost.reshape(-1, 6)
        c[:, :3] = position[:, None]
        c[:, 3:] = orientation[:, None]

    def set_targets(self, pos: np.ndarray, quat: np.ndarray) -> None:
        """pos (K, 3) m and quat (K, 4) wxyz, world frame."""
        self.target_pos[:] = pos
        self.target_quat[:] = quat

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        data = configuration.data
        err = self._err
        err[:, :3] = data.xpos[self.body_ids] - self.target_pos
        for k, b in enumerate(self.body_ids):
            # log(R R*^T) = rotation taking the target to the current orientation, world frame.
            mujoco.mju_negQuat(self._neg, self.target_quat[k])
            mujoco.mju_mulQuat(self._rel, data.xquat[b], self._neg)
            mujoco.mju_quat2Vel(self._dq, self._rel, 1.0)
            err[k, 3:] = self._dq
        return err.reshape(-1)

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        model, data = configuration.model, configuration.data
        for k, b in enumerate(self.body_ids):
            mujoco.mj_jacBody(model, data, self._jac[k, :3], self._jac[k, 3:], b)
        return self._jac.reshape(self.k, -1)

    def compute_qp_residual(self, configuration: mink.Configuration):
        return self._weighted_residual(
            self.compute_error(configuration), self.compute_jacobian(configuration)
        )
