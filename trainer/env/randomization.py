"""Everything random the env does to the physics: the reset state's noise, domain randomization
and pushes (paper Table: domain randomization; BeyondMimic's reset ranges and pushes).

Every draw comes from the env's generator ``gen`` on its ``device``, in a fixed order per call, so
a seeded env replays the same episodes.

Domain randomization, drawn per env at every reset, mapped to MuJoCo
(:class:`~stubborn.trainer.physics.PhysicsParams`, :class:`~stubborn.trainer.env.config.DomainRandCfg`):
    friction U[0.6, 1.0]         floor geom friction[0] (floor has priority: used for every floor
                                 contact); MuJoCo's one coefficient plays the static-friction role
    action delay U[0, 0.02] s    new target applied after round(delay / 5 ms) substeps (0..4)
    Kp/Kd factor U[0.8, 1.2]     actuator gainprm[0] = -biasprm[1] (Kp), -biasprm[2] (Kd); per joint,
                                 Kp and Kd drawn independently
    armature factor U[0.8, 1.2]  dof_armature, per joint
    link mass factor U[0.8, 1.2] body_mass and body_inertia, per body
    base mass U[-5, 5] kg        added to torso_link (inertia scaled by the mass ratio)
    base CoM U[-0.05, 0.05] m    added to torso_link's body_ipos, per axis
then ``mj_setConst`` recomputes the mass-dependent constants. Pushes (BeyondMimic): every
U[1, 3] s a root velocity kick U(+-0.5, +-0.5, +-0.2) m/s, U(+-0.52, +-0.52, +-0.78) rad/s.
"""

from __future__ import annotations

import torch

from ..physics import PhysicsBackend, PhysicsParams
from ..torch_math import quat_mul, quat_rotate_inverse
from .config import DomainRandCfg, PushCfg, ResetCfg
from .reference import Reference


def uniform(n: int, half_widths, gen: torch.Generator, device: torch.device) -> torch.Tensor:
    """(n, len(half_widths)) samples of U(-a, a) per column."""
    a = torch.as_tensor(half_widths, dtype=torch.float32, device=device)
    return (torch.rand(n, len(half_widths), generator=gen, device=device) * 2.0 - 1.0) * a


def in_range(shape, bounds: tuple[float, float], gen: torch.Generator, device) -> torch.Tensor:
    """Samples of U(lo, hi) of the given shape."""
    lo, hi = bounds
    return lo + (hi - lo) * torch.rand(shape, generator=gen, device=device)


def reset_state(
    cfg: ResetCfg, ref: Reference, joint_limits: torch.Tensor, gen: torch.Generator, device
) -> tuple[torch.Tensor, torch.Tensor]:
    """Reference state plus BeyondMimic's pose/velocity/joint noise -> qpos (E, 7 + J), qvel
    (E, 6 + J); joints clipped to ``joint_limits`` (J, 2) rad."""
    E, J = ref.root_pos.shape[0], joint_limits.shape[0]
    pos = ref.root_pos + uniform(E, (cfg.pos_xy, cfg.pos_xy, cfg.pos_z), gen, device)
    rpy = uniform(E, (cfg.roll_pitch, cfg.roll_pitch, cfg.yaw), gen, device)
    quat = quat_mul(quat_from_rpy(rpy), ref.root_quat)  # world-frame perturbation
    lin = ref.root_lin_vel + uniform(
        E, (cfg.lin_vel_xy, cfg.lin_vel_xy, cfg.lin_vel_z), gen, device
    )
    ang = ref.root_ang_vel + uniform(
        E, (cfg.ang_vel_roll_pitch, cfg.ang_vel_roll_pitch, cfg.ang_vel_yaw), gen, device
    )
    joints = ref.tracking.joint_pos + uniform(E, (cfg.joint_pos,) * J, gen, device)
    joints = joints.clamp(joint_limits[:, 0], joint_limits[:, 1])
    qpos = torch.cat([pos, quat, joints], dim=1)
    # MuJoCo's free joint: linear velocity in the world frame, angular in the root frame.
    qvel = torch.cat([lin, quat_rotate_inverse(quat, ang), ref.tracking.joint_vel], dim=1)
    return qpos, qvel


def physics_params(
    cfg: DomainRandCfg, E: int, J: int, L: int, gen: torch.Generator, device
) -> PhysicsParams:
    """paper Table: domain randomization, one draw per env (E envs, J joints, L links)."""
    return PhysicsParams(
        friction=in_range(E, cfg.friction, gen, device),
        kp_scale=in_range((E, J), cfg.kp_kd_scale, gen, device),
        kd_scale=in_range((E, J), cfg.kp_kd_scale, gen, device),
        armature_scale=in_range((E, J), cfg.armature_scale, gen, device),
        link_mass_scale=in_range((E, L), cfg.link_mass_scale, gen, device),
        base_mass_add=in_range(E, cfg.base_mass_add, gen, device),
        base_com_add=in_range((E, 3), cfg.base_com_add, gen, device),
    )


def action_delay(
    cfg: DomainRandCfg, E: int, sim_dt: float, gen: torch.Generator, device
) -> torch.Tensor:
    """(E,) long substeps: a uniform delay in seconds, quantized to whole substeps of ``sim_dt``
    (what the simulator can apply)."""
    return torch.round(in_range(E, cfg.action_delay_s, gen, device) / sim_dt).long()


def push_interval(
    cfg: PushCfg, n: int, step_dt: float, gen: torch.Generator, device
) -> torch.Tensor:
    """(n,) long policy steps until the next push, at least 1."""
    lo, hi = cfg.interval_s
    s = lo + (hi - lo) * torch.rand(n, generator=gen, device=device)
    return torch.round(s / step_dt).long().clamp_min(1)


def push(
    cfg: PushCfg,
    backend: PhysicsBackend,
    timer: torch.Tensor,
    step_dt: float,
    gen: torch.Generator,
    device,
) -> None:
    """BeyondMimic-style kicks: count ``timer`` (N,) long down in place and add a random root
    velocity to the envs whose timer ran out, then draw their next interval."""
    timer -= 1
    ids = (timer <= 0).nonzero().squeeze(-1)
    if len(ids) == 0:
        return
    lin = uniform(len(ids), (cfg.lin_vel_xy, cfg.lin_vel_xy, cfg.lin_vel_z), gen, device)
    ang = uniform(
        len(ids), (cfg.ang_vel_roll_pitch, cfg.ang_vel_roll_pitch, cfg.ang_vel_yaw), gen, device
    )
    backend.push(ids, lin, ang)
    timer[ids] = push_interval(cfg, len(ids), step_dt, gen, device)


def quat_from_rpy(rpy: torch.Tensor) -> torch.Tensor:
    """Rz(yaw) Ry(pitch) Rx(roll) as quaternions (E, 4) wxyz, rpy (E, 3) rad (closed form)."""
    c, s = torch.cos(0.5 * rpy).unbind(-1), torch.sin(0.5 * rpy).unbind(-1)
    (cr, cp, cy), (sr, sp, sy) = c, s
    return torch.stack(
        (
            cy * cp * cr + sy * sp * sr,
            cy * cp * sr - sy * sp * cr,
            cy * sp * cr + sy * cp * sr,
            sy * cp * cr - cy * sp * sr,
        ),
        dim=-1,
    )
