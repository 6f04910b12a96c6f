"""Motion-tracking rewards, paper Appendix Table "Reward terms for motion tracking".

| term                   | formulation                 | weight |
|------------------------|-----------------------------|--------|
| joint position         | exp(-||p_j||^2 / 0.1)       |  1.00  |
| joint velocity         | exp(-||v_j||^2 / 5)         |  0.50  |
| body linear velocity   | exp(-||v_b||^2 / 0.5^2)     |  0.50  |
| body angular velocity  | exp(-||w_b||^2 / 0.5)       |  0.50  |
| relative body position | exp(-||p_rel||^2 / 0.1^2)   |  1.00  |
| action rate            | ||a_t - a_{t-1}||^2         | -0.01  |
| undesired contacts     | sum I(F_c > 1.0)            | -1.00  |

Gaps in the table and the choices made here:

- ``||.||^2`` over many joints: the mean over joints of the squared error (``joint_error="mean"``,
  default), as in the humanoidverse trackers (ASAP, KungfuBot, HoloMotion, the paper's baselines)
  whose five tracking terms the table lists by the same names. Read as a sum over the 29 joints,
  the table's scales would leave those terms dead: at 1 rad/s RMS joint-velocity error (good
  tracking of mocap) exp(-29/5) = 0.003, and at the 0.2 rad RMS joint error of an untrained policy
  exp(-1.16/0.1) ~ 1e-5, so an early policy would get no tracking signal at all (in a 20-minute
  run the joint terms earned almost none of their weight). ``joint_error="sum"`` keeps that
  literal reading.
  The action rate is a sum over joints either way (IsaacLab's ``action_rate_l2``).
- ``||.||^2`` over many bodies: the mean over bodies of the per-body squared error norm, as in
  BeyondMimic, the paper's closest baseline, whose body terms have this form. A sum over B bodies
  would make the scale (0.1^2 for positions) depend on how many bodies are tracked and, with the
  paper's tight scales, would leave almost no gradient at a few centimetres of error per body.
- Frames: relative body positions are p_tilde from :func:`~stubborn.trainer.torch_math.yaw_align`
  for robot and reference, each in its own yaw-aligned root frame (paper Appendix, Algorithm 1:
  r <- Reward({p_tilde, R_tilde})). Body velocities are world velocities rotated into each one's
  own yaw frame (Rz(psi)^T v); the root velocity is not subtracted, so the walking speed is still
  tracked while global position and heading drift are not penalised.
- F_c is the norm of the net contact force on each undesired body, newtons; the env chooses the
  bodies (feet are the desired contacts).
- The table gives no time scaling. IsaacLab's reward manager (used by BeyondMimic with rsl-rl)
  multiplies every weighted term by the step dt (0.02 s); ``scale_by_dt`` keeps that convention by
  default so that returns and PPO hyper-parameters are on the same scale as those peers.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from .torch_math import to_yaw_frame, yaw_align


@dataclass
class RewardCfg:
    """Weights and exp denominators of the paper's reward table: term = w exp(-err / denom)."""

    joint_pos_weight: float = 1.0
    joint_pos_denom: float = 0.1
    joint_vel_weight: float = 0.5
    joint_vel_denom: float = 5.0
    body_lin_vel_weight: float = 0.5
    body_lin_vel_denom: float = 0.5**2
    body_ang_vel_weight: float = 0.5
    body_ang_vel_denom: float = 0.5
    body_pos_rel_weight: float = 1.0
    body_pos_rel_denom: float = 0.1**2
    action_rate_weight: float = -0.01
    undesired_contacts_weight: float = -1.0
    contact_force_threshold: float = 1.0
    """Newtons: a contact counts when the force norm exceeds it (table: I(F_c > 1.0))."""
    joint_error: str = "mean"
    """How ||p_j||^2 and ||v_j||^2 reduce over joints: "mean" or "sum" (module docstring)."""
    scale_by_dt: bool = True
    """Multiply each weighted term by ``dt``, as IsaacLab's reward manager does."""
    dt: float = 0.02
    """Control step, s (50 Hz, paper Method)."""


@dataclass
class TrackingState:
    """The quantities the rewards compare, for the robot or for the reference, N envs.

    joint_pos (N, J) rad, joint_vel (N, J) rad/s; body_pos (N, B, 3) metres and body_quat (N, B, 4)
    in the yaw-aligned root frame; body_lin_vel (N, B, 3) m/s and body_ang_vel (N, B, 3) rad/s,
    world velocities rotated into the yaw-aligned frame.
    """

    joint_pos: torch.Tensor
    joint_vel: torch.Tensor
    body_pos: torch.Tensor
    body_quat: torch.Tensor
    body_lin_vel: torch.Tensor
    body_ang_vel: torch.Tensor

    @classmethod
    def from_world(
        cls,
        root_pos_w: torch.Tensor,
        root_quat_w: torch.Tensor,
        body_pos_w: torch.Tensor,
        body_quat_w: torch.Tensor,
        body_lin_vel_w: torch.Tensor,
        body_ang_vel_w: torch.Tensor,
        joint_pos: torch.Tensor,
        joint_vel: torch.Tensor,
    ) -> TrackingState:
        """Yaw-align world-frame states (root (N, 3)/(N, 4), bodies (N, B, ...)), paper Appendix."""
        p_tilde, q_tilde = yaw_align(root_pos_w, root_quat_w, body_pos_w, body_quat_w)
        return cls(
            joint_pos=joint_pos,
            joint_vel=joint_vel,
            body_pos=p_tilde,
            body_quat=q_tilde,
            body_lin_vel=to_yaw_frame(root_quat_w, body_lin_vel_w),
            body_ang_vel=to_yaw_frame(root_quat_w, body_ang_vel_w),
        )


def _sq_sum(err: torch.Tensor) -> torch.Tensor:
    """Sum of squares over the last axis, (N, J) -> (N,)."""
    return err.square().sum(dim=-1)


def _sq_joint(err: torch.Tensor, reduction: str) -> torch.Tensor:
    """||e||^2 of a joint-space error (N, J) -> (N,), reduced over joints (module docstring)."""
    if reduction == "mean":
        return err.square().mean(dim=-1)
    if reduction == "sum":
        return _sq_sum(err)
    raise ValueError(f"rewards.joint_error must be 'mean' or 'sum', got {reduction!r}")


def _sq_body_mean(err: torch.Tensor) -> torch.Tensor:
    """||e||^2 over bodies (N, B, 3): mean over bodies of the squared norm (module docstring)."""
    return err.square().sum(dim=-1).mean(dim=-1)


def compute_rewards(
    cfg: RewardCfg,
    robot: TrackingState,
    ref: TrackingState,
    action: torch.Tensor,
    prev_action: torch.Tensor,
    undesired_contact_forces: torch.Tensor,
) -> dict[str, torch.Tensor]:
    """Weighted reward terms of the paper's reward table, each (N,), and their sum under "total".

    Args:
        cfg: weights and scales.
        robot, ref: the robot's and the reference's :class:`TrackingState` (same J and B).
        action, prev_action: (N, A) policy actions a_t and a_{t-1}.
        undesired_contact_forces: (N, C, 3) net contact forces on the undesired-contact bodies, N.

    Returns:
        dict with keys joint_pos, joint_vel, body_lin_vel, body_ang_vel, body_pos_rel, action_rate,
        undesired_contacts and total; every term already multiplied by its weight (and by dt when
        ``cfg.scale_by_dt``), so the tracking terms lie in (0, weight (x dt)].
    """
    # paper Table: reward terms (one line per row).
    raw = {
        "joint_pos": torch.exp(-_sq_joint(robot.joint_pos - ref.joint_pos, cfg.joint_error) / cfg.joint_pos_denom),
        "joint_vel": torch.exp(-_sq_joint(robot.joint_vel - ref.joint_vel, cfg.joint_error) / cfg.joint_vel_denom),
        "body_lin_vel": torch.exp(-_sq_body_mean(robot.body_lin_vel - ref.body_lin_vel) / cfg.body_lin_vel_denom),
        "body_ang_vel": torch.exp(-_sq_body_mean(robot.body_ang_vel - ref.body_ang_vel) / cfg.body_ang_vel_denom),
        "body_pos_rel": torch.exp(-_sq_body_mean(robot.body_pos - ref.body_pos) / cfg.body_pos_rel_denom),
        "action_rate": _sq_sum(action - prev_action),
        "undesired_contacts": (
            torch.linalg.vector_norm(undesired_contact_forces, dim=-1) > cfg.contact_force_threshold
        ).sum(dim=-1).to(action.dtype),
    }
    weights = {
        "joint_pos": cfg.joint_pos_weight,
        "joint_vel": cfg.joint_vel_weight,
        "body_lin_vel": cfg.body_lin_vel_weight,
        "body_ang_vel": cfg.body_ang_vel_weight,
        "body_pos_rel": cfg.body_pos_rel_weight,
        "action_rate": cfg.action_rate_weight,
        "undesired_contacts": cfg.undesired_contacts_weight,
    }
    scale = cfg.dt if cfg.scale_by_dt else 1.0
    terms = {name: weights[name] * scale * value for name, value in raw.items()}
    terms["total"] = torch.stack(list(terms.values())).sum(dim=0)
    return terms
