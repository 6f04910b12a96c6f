"""Bernoulli-based probabilistic termination (PT), paper Method, Eqs. (1)-(3).

When the root height error or the root orientation error exceeds its threshold, the episode does
not end at once: it ends with probability ``p_term`` at each step spent in that unstable region, so
the number of extra steps survived there is T ~ Geo(p_term), E[T] = 1/p_term = f_ctrl t_rec
(paper Eq. (3): 50 Hz x 4 s = 200 steps) and P(T > k) = (1 - p_term)^k.

The returned ``terminated`` flags are true terminations (rsl-rl ``dones`` that PPO does not
bootstrap through) and never time-outs. The episode cap T_max (1000 steps) and the end of the
reference clip are time-outs (truncations, ``extras["time_outs"]``) and are handled by the env.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

from ..torch_math import projected_gravity, quat_error_angle


@dataclass
class TerminationCfg:
    """Paper Method, "Design of the Termination Probability" (defaults are the paper's values)."""

    p_term: float = 0.005
    """Per-step termination probability while unstable (paper Eq. (2)); 1/p_term = 200 steps."""
    theta_pos: float = 0.25
    """Root height error threshold theta_pos, metres."""
    theta_quat: float = math.pi / 2
    """Root orientation error threshold theta_quat, rad."""
    orientation_error: str = "tilt"
    """How e^q_root of Eq. (1) is read: "tilt" (default), the angle between the robot's and the
    reference's gravity directions, each in its own root frame; "full", the paper's literal
    2 arccos |<q_ref, q>|, which includes heading.

    Deviation (a gap in the paper), and why: everything else the policy sees or is rewarded for is
    yaw-aligned (paper Appendix), so with "full" a robot that tracks perfectly while facing 120
    degrees away from the reference reads e^q ~ 120 degrees > theta_quat and is terminated for a
    drift that no observation, reward or metric shows. The paper does not say whether Eq. (1)'s
    quaternions are world-frame or yaw-aligned; "tilt" keeps what the yaw-aligned frames keep
    (the direction of the vertical in the body) and is what theta_quat = pi/2 is meant to catch:
    a robot lying down or on its back while the reference stands."""
    probabilistic: bool = True
    """False gives hard termination (the paper's "w/o PT" ablation): done as soon as unstable."""
    hard_warmup_iterations: int = 0
    """PPO iterations of hard termination before PT takes over (with ``probabilistic``). Not in the
    paper, which applies PT from the start (0, the default). On a small budget PT from scratch is
    slow: an untrained policy falls within a second and then spends up to the clip's end lying
    down, so most samples are of fallen states (bundled sample walk, 256 envs, 20 CPU minutes: PT
    from the start still falls in eval, hard termination tracks the walk). Warming up with hard
    termination first learns to track, then PT adds the recovery states."""


class TerminationOut(NamedTuple):
    unstable: torch.Tensor
    """(N,) bool, rho_t = I(|e_z| > theta_pos or e_q > theta_quat) (Algorithm 1)."""
    terminated: torch.Tensor
    """(N,) bool, tau_t: a ``done`` (not a time-out)."""
    err_z: torch.Tensor
    """(N,) signed root height error e^p_{root,z} = z_ref - z, metres (paper Eq. (1))."""
    err_quat: torch.Tensor
    """(N,) root orientation error e^q_root in [0, pi], rad (paper Eq. (1), read as
    ``cfg.orientation_error`` says)."""


def termination_at(cfg: TerminationCfg, iteration: int) -> TerminationCfg:
    """The rule in force at a (0-based) PPO iteration: hard during the warm-up, ``cfg`` after."""
    if cfg.probabilistic and iteration < cfg.hard_warmup_iterations:
        return dataclasses.replace(cfg, probabilistic=False)
    return cfg


def root_orientation_error(
    cfg: TerminationCfg, ref_root_quat: torch.Tensor, root_quat: torch.Tensor
) -> torch.Tensor:
    """e^q_root (N,) rad in [0, pi] of root orientations (N, 4) wxyz, world frame.

    "tilt": angle(g_ref, g) = atan2(||g_ref x g||, <g_ref, g>) with g = R^T (0, 0, -1) the gravity
    direction in each one's root frame (atan2: exact near 0 and pi, unlike arccos). "full": paper
    Eq. (1) literally, 2 arccos |<q_ref, q>|.
    """
    if cfg.orientation_error == "full":
        return quat_error_angle(ref_root_quat, root_quat)
    if cfg.orientation_error == "tilt":
        g_ref, g = projected_gravity(ref_root_quat), projected_gravity(root_quat)
        return torch.atan2(torch.linalg.cross(g_ref, g).norm(dim=-1), (g_ref * g).sum(dim=-1))
    raise ValueError(
        f"termination.orientation_error must be 'tilt' or 'full', got {cfg.orientation_error!r}"
    )


def probabilistic_termination(
    cfg: TerminationCfg,
    ref_root_z: torch.Tensor,
    root_z: torch.Tensor,
    ref_root_quat: torch.Tensor,
    root_quat: torch.Tensor,
    generator: torch.Generator | None = None,
) -> TerminationOut:
    """One step of PT for all envs.

    Args:
        cfg: thresholds and p_term.
        ref_root_z, root_z: (N,) reference and robot root heights, metres (world frame).
        ref_root_quat, root_quat: (N, 4) reference and robot root orientations, wxyz (world frame).
        generator: source of the Bernoulli draws, on the tensors' device; seeding it makes a run
            reproducible. In probabilistic mode one uniform is drawn per env every call, whatever
            the state, so the random stream does not depend on how many envs are unstable.

    Returns:
        :class:`TerminationOut` with ``unstable``, ``terminated`` and the two errors.
    """
    # paper Eq. (1): root height error and orientation error (tilt by default, see TerminationCfg).
    err_z = ref_root_z - root_z
    err_quat = root_orientation_error(cfg, ref_root_quat, root_quat)
    # paper Eq. (2) condition / Algorithm 1 rho_k.
    unstable = (err_z.abs() > cfg.theta_pos) | (err_quat > cfg.theta_quat)
    if cfg.probabilistic:
        # paper Eq. (2) / Algorithm 1 tau_k ~ Bernoulli(rho_k p_term).
        draw = torch.rand(unstable.shape, generator=generator, device=unstable.device)
        terminated = unstable & (draw < cfg.p_term)
    else:
        terminated = unstable
    return TerminationOut(unstable, terminated, err_z, err_quat)
