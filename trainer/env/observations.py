"""Observation terms of the tracking task, each defined once (name, function, size, noise, groups).

:class:`ObservationsCfg` is the list: one field per term, in concatenation order. A field's
metadata holds the term's function and size; its value (:class:`ObsTermCfg`) the noise and the
groups ("actor", "critic") that read it. The layout of each group, the concatenation, the actor's
noise vector, checkpoints' compatibility checks and the ONNX metadata are all derived from it
(:func:`observation_terms`, :func:`obs_layout`, :func:`compute_groups`), as in mjlab's
``ObservationGroupCfg`` / ``ObservationTermCfg``.

Terms (J joints, B tracked bodies, C contact bodies; anchor = torso_link, root = pelvis; p~, R~
are poses in the yaw-aligned root frame of the robot or of the reference, paper Appendix):

    command            2J  reference joint positions (rad) and velocities (rad/s)
    anchor_pos         3   R~_a^T (p~_a^ref - p~_a + (0, 0, z_root^ref - z_root)), m: the
                           reference anchor relative to the robot's (BeyondMimic's
                           motion_anchor_pos_b, drift-invariant); reads the world root height
    anchor_ori         6   R~_a^T R~_a^ref, 6D (first two columns): reference anchor orientation
                           relative to the robot's
    base_ang_vel       3   root angular velocity, root frame, rad/s (IMU gyro)
    projected_gravity  3   gravity direction in the root frame (IMU)
    joint_pos          J   joint positions minus the default pose, rad
    joint_vel          J   joint velocities, rad/s
    actions            J   last action
    body_pos           3B  robot body positions p~, m
    body_ori           6B  robot body orientations R~, 6D
    base_lin_vel       3   root linear velocity, root frame, m/s
    contacts           C   1 where the body's floor contact force exceeds the reward's threshold

Default groups. The actor (policy) reads proprioception only (paper Method: "the policy network
uses proprioception only"): what the robot measures (joint encoders, IMU, its own last action)
and the reference, both in yaw-aligned frames; ``anchor_ori`` needs only the robot's tilt (IMU)
and joint angles (forward kinematics). ``anchor_pos`` is the one BeyondMimic actor term that
needs the world root height, i.e. a state estimator: ``env.observations.anchor_pos.actor=true``
restores BeyondMimic's actor layout. The critic (training only) reads everything, noise-free.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import NamedTuple

import torch

from ..torch_math import projected_gravity, quat_conj, quat_mul, quat_rotate_inverse, quat_to_rot6d
from .rewards import TrackingState

GROUPS = ("actor", "critic")


class Dims(NamedTuple):
    joints: int
    bodies: int
    contacts: int


@dataclass
class ObsInputs:
    """Everything the terms read, N envs at one instant (world frame unless said otherwise)."""

    robot: TrackingState
    ref: TrackingState
    root_pos_w: torch.Tensor  # (N, 3) m, robot root
    root_quat_w: torch.Tensor  # (N, 4) wxyz
    root_lin_vel_w: torch.Tensor  # (N, 3) m/s
    root_ang_vel_b: torch.Tensor  # (N, 3) rad/s, root frame
    ref_root_pos_w: torch.Tensor  # (N, 3) m, reference root
    default_joint_pos: torch.Tensor  # (J,) rad
    last_action: torch.Tensor  # (N, J)
    contact_forces: torch.Tensor  # (N, C, 3) N, net floor force per contact body
    contact_threshold: float  # N
    anchor: int  # index of the anchor body among the tracked bodies


# -------------------------------------------------------------------------------- functions
def command(s: ObsInputs) -> torch.Tensor:
    return torch.cat([s.ref.joint_pos, s.ref.joint_vel], dim=1)


def anchor_pos(s: ObsInputs) -> torch.Tensor:
    a = s.anchor
    rel = s.ref.body_pos[:, a] - s.robot.body_pos[:, a]
    height = s.ref_root_pos_w[:, 2] - s.root_pos_w[:, 2]  # the root height stays in the world frame
    rel = rel + torch.stack([torch.zeros_like(height), torch.zeros_like(height), height], dim=1)
    return quat_rotate_inverse(s.robot.body_quat[:, a], rel)


def anchor_ori(s: ObsInputs) -> torch.Tensor:
    a = s.anchor
    return quat_to_rot6d(quat_mul(quat_conj(s.robot.body_quat[:, a]), s.ref.body_quat[:, a]))


def base_ang_vel(s: ObsInputs) -> torch.Tensor:
    return s.root_ang_vel_b


def gravity_b(s: ObsInputs) -> torch.Tensor:
    return projected_gravity(s.root_quat_w)


def joint_pos_rel(s: ObsInputs) -> torch.Tensor:
    return s.robot.joint_pos - s.default_joint_pos


def joint_vel(s: ObsInputs) -> torch.Tensor:
    return s.robot.joint_vel


def last_action(s: ObsInputs) -> torch.Tensor:
    return s.last_action


def body_pos(s: ObsInputs) -> torch.Tensor:
    return s.robot.body_pos.flatten(1)


def body_ori(s: ObsInputs) -> torch.Tensor:
    return quat_to_rot6d(s.robot.body_quat).flatten(1)


def base_lin_vel(s: ObsInputs) -> torch.Tensor:
    return quat_rotate_inverse(s.root_quat_w, s.root_lin_vel_w)


def contacts(s: ObsInputs) -> torch.Tensor:
    return (s.contact_forces.norm(dim=-1) > s.contact_threshold).to(s.root_pos_w.dtype)


# ----------------------------------------------------------------------------------- config
@dataclass
class ObsTermCfg:
    """The configurable part of a term: noise and groups (function and size are fixed)."""

    noise: float = 0.0
    """Half-width a of the additive uniform noise U(-a, a) on the actor's copy, term units."""
    actor: bool = True
    critic: bool = True


def _term(
    func: Callable[[ObsInputs], torch.Tensor],
    size: Callable[[Dims], int],
    *,
    proprioceptive: bool = True,
    **defaults,
) -> ObsTermCfg:
    return field(
        default_factory=lambda: ObsTermCfg(**defaults),
        metadata={"func": func, "size": size, "proprioceptive": proprioceptive},
    )


@dataclass
class ObservationsCfg:
    """The observation terms in concatenation order (module docstring). Noise magnitudes are
    BeyondMimic's; the reference and the last action are known exactly on the robot (motion file,
    policy output), so, as there, they get none."""

    noise_enabled: bool = True
    """Add the actor terms' noise (training); evaluation switches it off."""
    command: ObsTermCfg = _term(command, lambda d: 2 * d.joints)
    anchor_pos: ObsTermCfg = _term(
        anchor_pos, lambda d: 3, proprioceptive=False, noise=0.25, actor=False
    )
    anchor_ori: ObsTermCfg = _term(anchor_ori, lambda d: 6, noise=0.05)
    base_ang_vel: ObsTermCfg = _term(base_ang_vel, lambda d: 3, noise=0.2)
    projected_gravity: ObsTermCfg = _term(gravity_b, lambda d: 3, noise=0.05)
    joint_pos: ObsTermCfg = _term(joint_pos_rel, lambda d: d.joints, noise=0.01)
    joint_vel: ObsTermCfg = _term(joint_vel, lambda d: d.joints, noise=0.5)
    actions: ObsTermCfg = _term(last_action, lambda d: d.joints)
    body_pos: ObsTermCfg = _term(body_pos, lambda d: 3 * d.bodies, actor=False)
    body_ori: ObsTermCfg = _term(body_ori, lambda d: 6 * d.bodies, actor=False)
    base_lin_vel: ObsTermCfg = _term(base_lin_vel, lambda d: 3, proprioceptive=False, actor=False)
    contacts: ObsTermCfg = _term(contacts, lambda d: d.contacts, proprioceptive=False, actor=False)


# ---------------------------------------------------------------------------------- derived
@dataclass(frozen=True)
class ObsTerm:
    """One resolved term: what it computes, how wide it is, its actor noise and groups."""

    name: str
    func: Callable[[ObsInputs], torch.Tensor]
    size: int
    noise: float
    groups: tuple[str, ...]
    proprioceptive: bool


def observation_terms(cfg: ObservationsCfg, dims: Dims) -> list[ObsTerm]:
    """The terms read by at least one group, in concatenation order."""
    out = []
    for f in dataclasses.fields(cfg):
        if "func" not in f.metadata:
            continue
        term: ObsTermCfg = getattr(cfg, f.name)
        groups = tuple(g for g in GROUPS if getattr(term, g))
        if groups:
            out.append(
                ObsTerm(
                    f.name,
                    f.metadata["func"],
                    int(f.metadata["size"](dims)),
                    float(term.noise),
                    groups,
                    bool(f.metadata["proprioceptive"]),
                )
            )
    return out


def term_functions() -> dict[str, Callable[[ObsInputs], torch.Tensor]]:
    """Term name -> function, for a consumer that has only a layout's names (sim2sim)."""
    return {
        f.name: f.metadata["func"]
        for f in dataclasses.fields(ObservationsCfg)
        if "func" in f.metadata
    }


def obs_layout(cfg: ObservationsCfg, dims: Dims) -> dict[str, list[tuple[str, int]]]:
    """Names and sizes of the terms of each group, in concatenation order."""
    terms = observation_terms(cfg, dims)
    return {g: [(t.name, t.size) for t in terms if g in t.groups] for g in GROUPS}


def layout_kind(cfg: ObservationsCfg, dims: Dims) -> tuple[str, list[str]]:
    """("proprioceptive", []) when the actor reads proprioception only, else ("privileged",
    the actor terms that need a state estimator or external sensing)."""
    extra = [
        t.name for t in observation_terms(cfg, dims) if "actor" in t.groups and not t.proprioceptive
    ]
    return ("privileged" if extra else "proprioceptive"), extra


def noise_scale(
    cfg: ObservationsCfg, dims: Dims, device: torch.device | str = "cpu"
) -> torch.Tensor:
    """(actor obs,) half-widths of the actor's noise, zeros when ``cfg.noise_enabled`` is off."""
    terms = [t for t in observation_terms(cfg, dims) if "actor" in t.groups]
    return torch.cat(
        [torch.full((t.size,), t.noise if cfg.noise_enabled else 0.0) for t in terms]
    ).to(device)


def compute_groups(terms: list[ObsTerm], s: ObsInputs) -> dict[str, torch.Tensor]:
    """Each group's observation (N, sum of its sizes): every term computed once, concatenated."""
    values = {t.name: t.func(s) for t in terms}
    return {g: torch.cat([values[t.name] for t in terms if g in t.groups], dim=1) for g in GROUPS}
