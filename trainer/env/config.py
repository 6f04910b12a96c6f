"""Configuration of the tracking env (:class:`EnvCfg`) and of its reset noise, pushes and domain
randomization; the terms' own sections (termination, sampling, rewards, observations) sit next
to the terms. Defaults are the paper's values (and BeyondMimic's where the paper follows it
without giving numbers).
"""

from __future__ import annotations

from dataclasses import dataclass, field

from .observations import ObservationsCfg
from .rewards import RewardCfg
from .sampling import AdaptiveSamplingCfg
from .termination import TerminationCfg
from .terrain import TerrainCfg

ACTION_OFFSETS = ("default", "reference")


@dataclass
class ResetCfg:
    """Perturbation of the reference state an episode starts from (BeyondMimic's ranges, +-a)."""

    pos_xy: float = 0.05
    """m."""
    pos_z: float = 0.01
    """m."""
    roll_pitch: float = 0.1
    """rad."""
    yaw: float = 0.2
    """rad."""
    lin_vel_xy: float = 0.5
    """m/s, world frame."""
    lin_vel_z: float = 0.2
    ang_vel_roll_pitch: float = 0.52
    """rad/s, world frame."""
    ang_vel_yaw: float = 0.78
    joint_pos: float = 0.1
    """rad, then clipped to the joint limits."""


@dataclass
class PushCfg:
    """Random root-velocity kicks during training (BeyondMimic's push_by_setting_velocity)."""

    enabled: bool = True
    interval_s: tuple[float, float] = (1.0, 3.0)
    """Time between pushes, drawn per env, s."""
    lin_vel_xy: float = 0.5
    """Added root linear velocity U(-a, a), m/s, world frame."""
    lin_vel_z: float = 0.2
    ang_vel_roll_pitch: float = 0.52
    """Added root angular velocity U(-a, a), rad/s, world frame."""
    ang_vel_yaw: float = 0.78


@dataclass
class DomainRandCfg:
    """paper Table: domain randomization; drawn per env at every reset (U = uniform).

    Friction: MuJoCo's contact model has one coefficient mu, which bounds the friction cone (a
    contact sticks while |F_t| <= mu F_n, the role of the paper's static friction) and is also the
    coefficient of a sliding contact. We draw mu from the paper's static range and apply it to every
    floor contact (the floor has geom priority, so its mu is used as is). The paper's dynamic range
    [0.4, 0.8] has no counterpart: MuJoCo cannot make sliding weaker than sticking.
    """

    enabled: bool = True
    friction: tuple[float, float] = (0.6, 1.0)
    """Floor friction coefficient (the paper's static friction range)."""
    action_delay_s: tuple[float, float] = (0.0, 0.02)
    """Delay before a new target reaches the motors, s; rounded to whole substeps of sim_dt."""
    kp_kd_scale: tuple[float, float] = (0.8, 1.2)
    """Factor on each joint's Kp and, drawn independently, on its Kd."""
    armature_scale: tuple[float, float] = (0.8, 1.2)
    """Factor on each joint's armature."""
    link_mass_scale: tuple[float, float] = (0.8, 1.2)
    """Factor on each link's mass and inertia, drawn per link."""
    base_mass_add: tuple[float, float] = (-5.0, 5.0)
    """kg added to the base body."""
    base_com_add: tuple[float, float] = (-0.05, 0.05)
    """m added to each coordinate of the base body's centre of mass (body frame)."""
    base_body: str = "torso_link"
    """The "base" of the table. The G1 pelvis weighs 3.8 kg and cannot lose 5 kg; the torso
    (6.8 kg, the anchor body, the body BeyondMimic's base_com event randomizes) can."""


@dataclass
class EnvCfg:
    verify_library: bool = True
    """Check the library's values when it is opened (joint limits, unit quaternions, velocities
    against positions; ``--no-verify`` skips it: about 2 s per 800k frames)."""
    num_envs: int = 4096
    """BeyondMimic's count; CPU runs use a few hundred (``--num-envs``)."""
    episode_length: int = 1000
    """T_max, control steps (paper: 1000 = 20 s at 50 Hz)."""
    backend: str = "auto"
    """Physics: "cpu" (MuJoCo, CPU threads), "warp" (MuJoCo Warp on the run's device), or "auto"
    (warp on a CUDA device, cpu otherwise)."""
    nthread: int = 0
    """Physics threads of the CPU backend; 0 = the cores this process may use."""
    nconmax: int = 48
    """MuJoCo Warp: contacts allocated per env (pooled over envs)."""
    njmax: int = 320
    """MuJoCo Warp: constraint rows allocated per env (4 per pyramidal contact + joint limits);
    an env that needs more (or more contacts than ``nconmax``) counts as diverged and is reset."""
    action_offset: str = "default"
    """What an action is relative to: "default", target = default pose + action_scale * a
    (BeyondMimic's action model, the paper's); or "reference", target = the reference's joint
    positions at the step's target frame + action_scale * a, a residual around the motion
    (RobotDancing, cited by the paper; the ``cpu`` preset): a zero action then already plays the
    motion back through the PD loop, so a policy starts near the reference instead of near a
    standing pose. Exported policies record it (metadata ``action_offset``)."""
    reference_contact_height: float = 0.05
    """m: a body's floor contact is not an undesired contact (reward table) on frames where the
    reference's own lowest point of that body is within this of the floor (kneeling, crawling,
    lying: the motion's contacts). A gap the paper leaves (which bodies are undesired), filled
    in :mod:`.ground_contact`; 0 penalises every contact but the feet's, on every frame."""
    perturbation_warmup_iterations: int = 0
    """PPO iterations at the start of a run without pushes, reset noise and domain randomization
    (each as configured after). Not in the paper, which perturbs from the start (0, the default).
    On a CPU budget the nominal task is learned first: the reference played back with zero
    residual survives 49 steps unperturbed and 40 perturbed, and 226 iterations on the
    benchmarks/train_real.py segments reached keypoint error 0.098 m unperturbed vs 0.129 m
    perturbed. Envs first reset during the warm-up keep the model's nominal parameters until
    their first reset after it."""
    max_qvel: float = 1000.0
    """|qvel| (rad/s or m/s) above which an env's physics counts as exploded and is reset."""
    termination: TerminationCfg = field(default_factory=TerminationCfg)
    sampling: AdaptiveSamplingCfg = field(default_factory=AdaptiveSamplingCfg)
    rewards: RewardCfg = field(default_factory=RewardCfg)
    observations: ObservationsCfg = field(default_factory=ObservationsCfg)
    reset: ResetCfg = field(default_factory=ResetCfg)
    push: PushCfg = field(default_factory=PushCfg)
    domain_rand: DomainRandCfg = field(default_factory=DomainRandCfg)
    terrain: TerrainCfg = field(default_factory=TerrainCfg)
