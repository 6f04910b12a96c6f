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

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from ..torch_math import to_yaw_frame, yaw_align


@dataclass
class RewardTermCfg:
    """Weight and parameter of one row of the reward table."""

    weight: float
    param: float = 0.0
    """The row's constant: the exp denominator of a tracking term (sigma^2 of exp(-err / sigma^2)),
    the force threshold (N) of the contact term, unused by the action rate."""


def _term(
    func: Callable[[RewardInputs, RewardCfg, float], torch.Tensor],
    weight: float,
    param: float = 0.0,
) -> RewardTermCfg:
    return field(default_factory=lambda: RewardTermCfg(weight, param), metadata={"func": func})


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


class RewardInputs(NamedTuple):
    """What the reward terms read, N envs."""

    robot: TrackingState
    ref: TrackingState
    action: torch.Tensor  # (N, A) a_t
    prev_action: torch.Tensor  # (N, A) a_{t-1}
    undesired_contact_forces: torch.Tensor  # (N, C, 3) N, net floor force on undesired bodies


def _sq_joint(err: torch.Tensor, reduction: str) -> torch.Tensor:
    """||e||^2 of a joint-space error (N, J) -> (N,), reduced over joints (module docstring)."""
    if reduction == "mean":
        return err.square().mean(dim=-1)
    if reduction == "sum":
        return err.square().sum(dim=-1)
    raise ValueError(f"rewards.joint_error must be 'mean' or 'sum', got {reduction!r}")


def _sq_body_mean(err: torch.Tensor) -> torch.Tensor:
    """||e||^2 over bodies (N, B, 3): mean over bodies of the squared norm (module docstring)."""
    return err.square().sum(dim=-1).mean(dim=-1)


def joint_pos_exp(s: RewardInputs, cfg: RewardCfg, denom: float) -> torch.Tensor:
    return torch.exp(-_sq_joint(s.robot.joint_pos - s.ref.joint_pos, cfg.joint_error) / denom)


def joint_vel_exp(s: RewardInputs, cfg: RewardCfg, denom: float) -> torch.Tensor:
    return torch.exp(-_sq_joint(s.robot.joint_vel - s.ref.joint_vel, cfg.joint_error) / denom)


def body_lin_vel_exp(s: RewardInputs, cfg: RewardCfg, denom: float) -> torch.Tensor:
    return torch.exp(-_sq_body_mean(s.robot.body_lin_vel - s.ref.body_lin_vel) / denom)


def body_ang_vel_exp(s: RewardInputs, cfg: RewardCfg, denom: float) -> torch.Tensor:
    return torch.exp(-_sq_body_mean(s.robot.body_ang_vel - s.ref.body_ang_vel) / denom)


def body_pos_exp(s: RewardInputs, cfg: RewardCfg, denom: float) -> torch.Tensor:
    return torch.exp(-_sq_body_mean(s.robot.body_pos - s.ref.body_pos) / denom)


def action_rate_l2(s: RewardInputs, cfg: RewardCfg, _: float) -> torch.Tensor:
    return (s.action - s.prev_action).square().sum(dim=-1)


def contact_count(s: RewardInputs, cfg: RewardCfg, threshold: float) -> torch.Tensor:
    force = torch.linalg.vector_norm(s.undesired_contact_forces, dim=-1)
    return (force > threshold).sum(dim=-1).to(s.action.dtype)


@dataclass
class RewardCfg:
    """The reward table, one field per row (function in the field's metadata, weight and
    constant in its value), in the table's order: term = weight (x dt) f(err; param)."""

    joint_pos: RewardTermCfg = _term(joint_pos_exp, 1.0, 0.1)
    joint_vel: RewardTermCfg = _term(joint_vel_exp, 0.5, 5.0)
    body_lin_vel: RewardTermCfg = _term(body_lin_vel_exp, 0.5, 0.5**2)
    body_ang_vel: RewardTermCfg = _term(body_ang_vel_exp, 0.5, 0.5)
    body_pos_rel: RewardTermCfg = _term(body_pos_exp, 1.0, 0.1**2)
    action_rate: RewardTermCfg = _term(action_rate_l2, -0.01)
    undesired_contacts: RewardTermCfg = _term(contact_count, -1.0, 1.0)
    """param: newtons; a contact counts when the force norm exceeds it (table: I(F_c > 1.0))."""
    joint_error: str = "mean"
    """How ||p_j||^2 and ||v_j||^2 reduce over joints: "mean" or "sum" (module docstring)."""
    scale_by_dt: bool = True
    """Multiply each weighted term by ``dt``, as IsaacLab's reward manager does."""
    dt: float = 0.02
    """Control step, s (50 Hz, paper Method)."""

    @property
    def contact_force_threshold(self) -> float:
        """N: the contact term's threshold (the critic's contact flags use the same)."""
        return self.undesired_contacts.param


def reward_terms(cfg: RewardCfg) -> list[tuple[str, Callable, RewardTermCfg]]:
    """(name, function, weight and constant) of every row, in table order."""
    return [
        (f.name, f.metadata["func"], getattr(cfg, f.name))
        for f in dataclasses.fields(cfg)
        if "func" in f.metadata
    ]


def compute_rewards(cfg: RewardCfg, inputs: RewardInputs) -> dict[str, torch.Tensor]:
    """Weighted reward terms of the paper's reward table, each (N,), and their sum under "total".

    Every term is already multiplied by its weight (and by dt when ``cfg.scale_by_dt``), so the
    tracking terms lie in (0, weight (x dt)].
    """
    scale = cfg.dt if cfg.scale_by_dt else 1.0
    terms = {
        name: (term.weight * scale) * func(inputs, cfg, term.param)
        for name, func, term in reward_terms(cfg)
    }
    terms["total"] = torch.stack(list(terms.values())).sum(dim=0)
    return terms
