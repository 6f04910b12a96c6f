"""Recovery protocols: push recovery and getting up from a fall (paper Q2), and their statistics.

Both tests watch the body position error e_pos of the evaluation (the yaw-aligned, root-relative
mean per-body position error, :func:`stubborn.trainer.env.sampling.keypoint_error`) after an event:

- **Push** (paper Sec. Ablation, Table "PT"): just before policy step k_p + 1 the root's linear
  velocity gets v (cos theta, sin theta, 0) m/s added (world frame, paper: v = 5 m/s). For a
  threshold theta_e (paper: 0.15 m strict, 0.25 m moderate) and the W steps j = 1..W after the push:
  a trial *exceeds* at the first j with e_pos >= theta_e and *recovers* at the first later j with
  e_pos < theta_e ("recovery is considered successful once the tracking error falls below the
  threshold again"). Every trial is exactly one of: recovered (time to recover = j of the re-entry,
  the paper's "recovery steps"), never exceeded (the push did not break tracking: reported apart,
  not as a recovery), or failed (exceeded and not back within the window, or diverged physics).
- **Fallen start**: the robot starts lying on its back, front or side (made by dropping it in
  physics from a randomised pose and letting it settle, :func:`fallen_drop_poses` and
  :func:`stubborn.trainer.physics.drop_and_settle`), the reference plays from the clip's first
  frame; it *gets up* at the first j = 0..W with e_pos < theta_e (default 0.25 m within 10 s).

The paper gives neither the push time nor the window; the defaults scale to the clip (push at
min(1 s, 25% of the clip), window min(4 s = the paper's t_rec, the rest of the clip)) so that
short clips can be scored; a clip leaving a window under ``min_window_s`` (1 s), or shorter than
an explicitly given push time and window, is skipped with its name reported.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import torch

from ..torch_math import quat_from_yaw, quat_mul

MIN_WINDOW_S = 1.0
"""s: the shortest recovery window a clip must leave after its event to take part."""
PUSH_TIME_S, PUSH_TIME_FRACTION, PUSH_WINDOW_S = 1.0, 0.25, 4.0
"""Defaults of the scaled push: at min(1 s, 25% of the clip), window min(4 s, rest of the clip)."""
FALLEN_POSES = ("back", "front", "side")


@dataclass
class PushTest:
    """The push-recovery test (module docstring)."""

    speed: float
    """m/s added to the root's horizontal velocity (paper: 5)."""
    time_s: float | None = None
    """Push time after the clip's first frame, s; None: min(1 s, 25% of the clip)."""
    window_s: float | None = None
    """Recovery window after the push, s; None: min(4 s, the rest of the clip)."""
    thresholds: tuple[float, ...] = (0.15, 0.25)
    """Thresholds on e_pos, m (paper: 0.15 strict, 0.25 moderate)."""
    trials: int = 1
    """Pushes per clip, each in its own random direction."""
    seed: int = 0
    min_window_s: float = MIN_WINDOW_S
    """With the window scaled to the clip: the shortest window a clip must leave, s."""

    def validate(self) -> None:
        if not (math.isfinite(self.speed) and self.speed >= 0):
            raise ValueError(f"push speed must be a non-negative number of m/s, got {self.speed}")
        if self.time_s is not None and not self.time_s >= 0:
            raise ValueError(f"push time must be >= 0 s, got {self.time_s}")
        if self.window_s is not None and not self.window_s > 0:
            raise ValueError(f"push window must be > 0 s, got {self.window_s}")
        _check_thresholds(self.thresholds)
        if self.trials < 1:
            raise ValueError("push: trials must be at least 1")

    def schedule(self, frames: int, dt: float) -> tuple[int, int]:
        """(k_p, W) in policy steps for a clip of ``frames`` frames; W < 0 if it has too few."""
        last = frames - 1  # steps a clip can be played for
        if self.time_s is None:
            k = min(round(PUSH_TIME_S / dt), int(PUSH_TIME_FRACTION * last))
        else:
            k = round(self.time_s / dt)
        rest = last - k
        if self.window_s is None:
            w = min(round(PUSH_WINDOW_S / dt), rest)
            return k, (w if w >= round(self.min_window_s / dt) else -1)
        w = round(self.window_s / dt)
        return k, (w if w <= rest else -1)

    def requirement(self, dt: float) -> str:
        """What a clip needs to take part, for messages."""
        if self.time_s is None and self.window_s is None:
            return f"at least {self.min_window_s / (1 - PUSH_TIME_FRACTION) + dt:.2f} s"
        t = "min(1 s, 25% of the clip)" if self.time_s is None else f"{self.time_s:g} s"
        w = f"at least {self.min_window_s:g} s" if self.window_s is None else f"{self.window_s:g} s"
        return f"a push at {t} and a window of {w} after it (--push-time, --push-window)"


@dataclass
class FallenTest:
    """The fallen-start test (module docstring)."""

    trials: int
    """Fallen starts per clip; poses cycle through back, front, side."""
    window_s: float = 10.0
    """The robot must get up (e_pos < threshold) within this many seconds; shortened to the clip."""
    threshold: float = 0.25
    """m, on e_pos."""
    seed: int = 0
    settle_s: float = 2.0
    """Seconds of physics the dropped robot gets to come to rest before the policy takes over."""
    joint_noise: float = 0.5
    """rad: drop poses are the default pose plus U(-a, a) per joint (clipped to the limits)."""
    tilt_noise: float = 0.3
    """rad: roll and pitch U(-a, a) added to the lying orientation; the heading is U[0, 2 pi)."""
    clearance: float = 0.3
    """m: the drop height of the lowest tracked body origin above the floor."""
    min_window_s: float = MIN_WINDOW_S
    """The shortest window (after shortening to the clip) a clip must leave, s."""

    def validate(self) -> None:
        if self.trials < 1:
            raise ValueError("fallen: trials must be at least 1")
        if not self.window_s > 0 or not self.settle_s >= 0:
            raise ValueError("fallen: need window > 0 and settle >= 0 seconds")
        _check_thresholds((self.threshold,))

    def window(self, frames: int, dt: float) -> int:
        """W steps for a clip of ``frames`` frames; -1 if that leaves less than ``min_window_s``."""
        w = min(round(self.window_s / dt), frames - 1)
        return w if w >= round(self.min_window_s / dt) else -1


def _check_thresholds(thresholds) -> None:
    if not thresholds or not all(t > 0 for t in thresholds):
        raise ValueError(
            f"recovery thresholds must be positive distances in metres, got {thresholds}"
        )


# ------------------------------------------------------------------------------ fallen poses
def fallen_drop_poses(
    n: int,
    default_joint_pos: torch.Tensor,
    joint_limits: torch.Tensor,
    root_xy: torch.Tensor,
    generator: torch.Generator,
    test: FallenTest,
    first: int = 0,
) -> tuple[torch.Tensor, list[str]]:
    """Randomised lying poses to drop the robot from: qpos (n, 7 + J) (root height 0: the drop
    lifts it) and the pose name of each ("back", "front", "side"; trial ``first + i`` takes
    ``FALLEN_POSES[(first + i) % 3]``).

    Lying orientation R = Rz(psi) R_pose R_noise: on the back Ry(-pi/2) (pelvis x axis, the facing
    direction, turned up), on the front Ry(pi/2), on the side Rx(+-pi/2) (side drawn at random);
    R_noise = roll and pitch U(+-tilt_noise). Joints: default + U(+-joint_noise), clipped.
    ``default_joint_pos`` (J,), ``joint_limits`` (J, 2) rad, ``root_xy`` (n, 2) m, world.
    """
    J = default_joint_pos.shape[0]
    u = torch.rand(n, 4 + J, generator=generator, dtype=torch.float64).float()
    names = [FALLEN_POSES[(first + i) % len(FALLEN_POSES)] for i in range(n)]
    half = torch.full((n,), math.pi / 4)
    zero = torch.zeros(n)
    kind = torch.tensor([FALLEN_POSES.index(p) for p in names])
    side_sign = torch.where(u[:, 3] < 0.5, -1.0, 1.0)
    ry = torch.stack([torch.cos(half), zero, torch.sin(half), zero], -1)  # Ry(pi/2)
    rx = torch.stack([torch.cos(half), torch.sin(half) * side_sign, zero, zero], -1)  # Rx(+-pi/2)
    pose = torch.where((kind == 0)[:, None], ry * torch.tensor([1.0, 0, -1, 0]), ry)
    pose = torch.where((kind == 2)[:, None], rx, pose)
    roll, pitch = (2 * u[:, 1] - 1) * test.tilt_noise, (2 * u[:, 2] - 1) * test.tilt_noise
    noise = quat_mul(
        torch.stack([torch.cos(roll / 2), torch.sin(roll / 2), zero, zero], -1),
        torch.stack([torch.cos(pitch / 2), zero, torch.sin(pitch / 2), zero], -1),
    )
    quat = quat_mul(quat_from_yaw(2 * math.pi * u[:, 0]), quat_mul(pose, noise))
    joints = default_joint_pos + (2 * u[:, 4:] - 1) * test.joint_noise
    joints = joints.clamp(joint_limits[:, 0], joint_limits[:, 1])
    qpos = torch.cat([root_xy.float(), zero[:, None], quat, joints], dim=1)
    return qpos, names


# --------------------------------------------------------------------------------- scoring
class RecoveryTracker:
    """First exceedance and first re-entry after it, per trial (n) and threshold (K), in steps
    j after the event; -1 where it has not happened (module docstring)."""

    def __init__(self, n: int, thresholds: tuple[float, ...], device: torch.device | str = "cpu"):
        self.thresholds = torch.tensor(thresholds, device=device)
        self.exceeded_at = torch.full((n, len(thresholds)), -1, dtype=torch.long, device=device)
        self.recovered_at = torch.full_like(self.exceeded_at, -1)
        self.peak = torch.zeros(n, device=device)
        """Largest e_pos seen by :meth:`update`, m."""
        self.low = torch.full((n,), math.inf, device=device)
        """Smallest e_pos seen by :meth:`update`, m."""

    def update(self, e_pos: torch.Tensor, j: torch.Tensor, active: torch.Tensor) -> None:
        """e_pos (n,) m at step j (n,) long after the event, counted where ``active`` (n,) bool."""
        above = e_pos[:, None] >= self.thresholds
        act = active[:, None]
        first = act & above & (self.exceeded_at < 0)
        self.exceeded_at = torch.where(first, j[:, None], self.exceeded_at)
        back = act & ~above & (self.exceeded_at >= 0) & (self.recovered_at < 0)
        self.recovered_at = torch.where(back, j[:, None], self.recovered_at)
        self.peak = torch.where(active, torch.maximum(self.peak, e_pos), self.peak)
        self.low = torch.where(active, torch.minimum(self.low, e_pos), self.low)


def rate(k: int, n: int) -> dict:
    """A success count as a rate with its binomial standard error sqrt(p (1 - p) / n)."""
    if n == 0:
        return {"n": 0, "k": 0, "rate": float("nan"), "se": float("nan")}
    p = k / n
    return {"n": n, "k": k, "rate": p, "se": math.sqrt(p * (1 - p) / n)}


@dataclass
class RecoveryTrial:
    """One push or fallen-start trial; times in seconds after the event (push or fallen start)."""

    clip: str
    trial: int
    kind: str
    """"push", or the settled fallen pose, read from the pelvis' gravity direction: "back",
    "front", "side" (dropped on a side, the robot may roll onto its back or front), "upright"."""
    event_time_s: float
    """When the event happened after the clip's first frame (0 for a fallen start)."""
    window_s: float
    start_error_m: float
    """e_pos at the event (before the push acts; the settled fallen state)."""
    peak_error_m: float
    """Largest e_pos in the window."""
    min_error_m: float
    """Smallest e_pos in the window."""
    diverged: bool
    """The physics diverged within the window (the trial counts as failed)."""
    exceeded_s: dict[str, float | None]
    """Per threshold (key e.g. "0.15"): first time e_pos >= threshold (0 for a fallen start)."""
    recovered_s: dict[str, float | None]
    """Per threshold: first time e_pos < threshold after exceeding it; None if not in the window."""
    direction_deg: float | None = None
    """Push direction in the world xy plane."""
    start_height_m: float | None = None
    """Pelvis height of the settled fallen state."""
    drop_pose: str | None = None
    """The lying pose the robot was dropped in ("back", "front", "side"), before it settled."""
    tracking: dict = field(default_factory=dict)
    """Pushed rollouts: MPBPE etc. over the whole clip, kept apart from the nominal table."""


def push_summary(trials: list[RecoveryTrial], thresholds: tuple[float, ...]) -> dict:
    """Per threshold: recovered, never exceeded, failed (each over all trials, with binomial s.e.),
    recovered among the trials that exceeded, and the mean time to recover (s and steps)."""
    out: dict = {"trials": len(trials), "diverged": sum(t.diverged for t in trials)}
    for key in (f"{t:g}" for t in thresholds):
        n = len(trials)
        exceeded = [t for t in trials if t.exceeded_s[key] is not None]
        times = [
            t.recovered_s[key]
            for t in exceeded
            if t.recovered_s[key] is not None and not t.diverged
        ]
        out[key] = {
            "recovered": rate(len(times), n),
            "never_exceeded": rate(n - len(exceeded), n),
            "failed": rate(len(exceeded) - len(times), n),
            "recovered_given_exceeded": rate(len(times), len(exceeded)),
            "time_to_recover_s": sum(times) / len(times) if times else float("nan"),
        }
    return out


def fallen_summary(trials: list[RecoveryTrial], threshold: float) -> dict:
    """Got up (over all trials and per pose, binomial s.e.), mean time to get up, and the trials
    whose settled start was already within the threshold (not fallen by the tracking measure)."""
    key = f"{threshold:g}"

    def got_up(ts):
        return [
            t
            for t in ts
            if t.exceeded_s[key] == 0 and t.recovered_s[key] is not None and not t.diverged
        ]

    up = got_up(trials)
    out = {
        "trials": len(trials),
        "got_up": rate(len(up), len(trials)),
        "time_to_get_up_s": sum(t.recovered_s[key] for t in up) / len(up) if up else float("nan"),
        "not_fallen": rate(sum(t.exceeded_s[key] is None for t in trials), len(trials)),
        "diverged": sum(t.diverged for t in trials),
        "by_pose": {},
    }
    for pose in sorted({t.kind for t in trials}):
        ts = [t for t in trials if t.kind == pose]
        out["by_pose"][pose] = rate(len(got_up(ts)), len(ts))
    return out


@dataclass
class RecoveryProbeCfg:
    """The recovery probe run during training (``stubborn.trainer.eval.probe.RecoveryProbe``): the
    paper plots recovery success and recovery steps over training under a 5 m/s push."""

    interval: int = 0
    """Iterations between probes; 0: off (each probe builds its own env over the library)."""
    clips: int = 4
    """Clips tested (drawn once, seeded)."""
    push_speed: float = 5.0
    """m/s (paper)."""
    push_trials: int = 4
    """Pushes per clip (0: no push test)."""
    fallen_trials: int = 3
    """Fallen starts per clip (0: no fallen test)."""
    fallen_window_s: float = 10.0
    thresholds: tuple[float, float] = (0.15, 0.25)
    """m; the fallen test uses the larger."""
    min_window_s: float = MIN_WINDOW_S
    """Clips leaving a shorter recovery window are not probed, s."""
    threads: int = 0
    """Physics threads; 0: the env's."""
    seed: int = 0
