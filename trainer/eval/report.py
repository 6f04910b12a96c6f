"""The evaluation's results: per-clip metrics (:class:`ClipResult`) and the report with its tables
(:class:`EvalReport`: overall means, push and fallen-start summaries, JSON and CSV); what each
error is: :mod:`.rollout`.

Per clip, means over k = 1 .. T-1:

- MPBPE (mm) = 1000 mean e_pos; MPJPE (1e-3 rad) = 1000 mean e_q; MPJVE (1e-3 rad/s) =
  1000 mean e_qd; Delta-acc (rad/s^2) = mean e_acc.
- success: the pelvis height error |z^ref(k) - z(k)| stays below 0.25 m (PT's theta_pos) at every
  step. A diverged simulation (the backend rolls back non-finite or exploded states) ends a clip's
  scoring at that step and counts as a failure.

Overall: mean and (population) standard deviation over clips, every clip weighted equally, and the
success rate = the fraction of successful clips.
"""

from __future__ import annotations

import csv
import dataclasses
import io
import json
import math
from dataclasses import dataclass, field

import torch

from .recovery import FallenTest, PushTest, RecoveryTrial, fallen_summary, push_summary

SUCCESS_HEIGHT = 0.25
"""m: pelvis height error below which a clip counts as tracked (PT's theta_pos)."""


@dataclass
class ClipResult:
    """One nominal rollout of a clip; units as in the column names."""

    clip: str
    trial: int
    frames: int
    """T, frames of the clip."""
    scored_frames: int
    """Steps scored: T - 1, fewer if the simulation diverged."""
    mpbpe_mm: float
    mpjpe_mrad: float
    mpjve_mrad_s: float
    delta_acc_rad_s2: float
    max_root_height_error_m: float
    success: bool
    diverged: bool

    @classmethod
    def from_sums(
        cls,
        clip: str,
        trial: int,
        frames: int,
        scored: int,
        sums,
        max_dz: float,
        diverged: bool,
        success_height: float,
    ) -> ClipResult:
        """From the per-step sums (4,) of body position error m, joint error rad, joint velocity
        error rad/s and acceleration difference rad/s^2 over `scored` steps: success while the
        root height error stayed below `success_height` m and the physics did not diverge."""
        mean = [float(x) / scored for x in sums] if scored else [float("nan")] * 4
        return cls(
            clip=clip,
            trial=trial,
            frames=frames,
            scored_frames=scored,
            mpbpe_mm=1000 * mean[0],
            mpjpe_mrad=1000 * mean[1],
            mpjve_mrad_s=1000 * mean[2],
            delta_acc_rad_s2=mean[3],
            max_root_height_error_m=max_dz,
            success=bool(max_dz < success_height and not diverged),
            diverged=diverged,
        )


@dataclass
class EvalReport:
    checkpoint: str
    library: str
    clips: list[ClipResult]
    """Nominal rollouts, one per clip: the tracking table."""
    push: PushTest | None
    success_height_m: float
    wall_s: float
    """Seconds of closed-loop simulation (env setup excluded), all tests together."""
    env_steps: int
    """Env steps simulated, padding and finished envs of a batch included."""
    push_trials: list[RecoveryTrial] = field(default_factory=list)
    fallen: FallenTest | None = None
    fallen_trials: list[RecoveryTrial] = field(default_factory=list)
    skipped: dict[str, list[str]] = field(default_factory=dict)
    """Test ("push", "fallen") -> clips too short to take part."""
    trajectories: dict[str, tuple[torch.Tensor, torch.Tensor]] = field(
        default_factory=dict, repr=False
    )
    """With ``record``: clip name -> (robot qpos (T, 7 + J), reference qpos (T, 7 + J)), world
    frame; of the first push trial when there was a push, else of the nominal rollout."""
    terrain: dict[str, list[dict]] = field(default_factory=dict)
    """Clip name -> the terrain boxes its rollouts had in physics (footprint lo, hi (2,) m, top
    m; none on a flat floor), for drawing."""

    METRICS = ("mpbpe_mm", "mpjpe_mrad", "mpjve_mrad_s", "delta_acc_rad_s2")

    def overall(self) -> dict:
        """Mean and std over clips of each nominal metric and the success rate."""
        return _overall(self.clips, self.METRICS)

    def push_summary(self) -> dict | None:
        if self.push is None:
            return None
        out = push_summary(self.push_trials, self.push.thresholds)
        out["tracking"] = _overall([t.tracking for t in self.push_trials], self.METRICS)
        return out

    def fallen_summary(self) -> dict | None:
        return (
            None
            if self.fallen is None
            else fallen_summary(self.fallen_trials, self.fallen.threshold)
        )

    def speed(self) -> dict:
        frames = sum(c.scored_frames for c in self.clips)
        return {
            "wall_s": self.wall_s,
            "env_steps": self.env_steps,
            "scored_frames": frames,
            "env_steps_per_s": self.env_steps / self.wall_s,
            "clips_per_s": len(self.clips) / self.wall_s,
        }

    def to_dict(self) -> dict:
        out = {
            "checkpoint": self.checkpoint,
            "library": self.library,
            "settings": {
                "success_height_m": self.success_height_m,
                "push": dataclasses.asdict(self.push) if self.push else None,
                "fallen": dataclasses.asdict(self.fallen) if self.fallen else None,
            },
            "overall": self.overall(),
            "clips": [dataclasses.asdict(c) for c in self.clips],
            "speed": self.speed(),
        }
        if self.push is not None:
            out["push"] = {
                "summary": self.push_summary(),
                "skipped_clips": self.skipped.get("push", []),
                "trials": [dataclasses.asdict(t) for t in self.push_trials],
            }
        if self.fallen is not None:
            out["fallen"] = {
                "summary": self.fallen_summary(),
                "skipped_clips": self.skipped.get("fallen", []),
                "trials": [dataclasses.asdict(t) for t in self.fallen_trials],
            }
        return out

    def to_json(self) -> str:
        # NaN (a clip with nothing scored) is written as null: strict JSON has no NaN.
        return json.dumps(_nan_to_none(self.to_dict()), indent=2)

    def to_csv(self) -> str:
        """One row per clip of the nominal rollouts (recovery trials: see the JSON report)."""
        fields = [f.name for f in dataclasses.fields(ClipResult)]
        buf = io.StringIO()
        writer = csv.writer(buf, lineterminator="\n")
        writer.writerow(fields)
        for c in self.clips:
            writer.writerow(getattr(c, f) for f in fields)
        return buf.getvalue()


def _overall(rows: list, metrics: tuple[str, ...]) -> dict:
    """Mean and population std over rows (ClipResults or dicts) of each metric, and success rate."""
    get = (lambda r, k: r[k]) if rows and isinstance(rows[0], dict) else getattr
    out: dict = {"clips": len(rows)}
    for key in metrics:
        vals = torch.tensor(
            [get(r, key) for r in rows if get(r, "scored_frames") > 0], dtype=torch.float64
        )
        out[key] = float(vals.mean()) if len(vals) else float("nan")
        out[key + "_std"] = float(vals.std(unbiased=False)) if len(vals) else float("nan")
    out["success_rate"] = sum(bool(get(r, "success")) for r in rows) / max(len(rows), 1)
    return out


def _nan_to_none(x):
    if isinstance(x, float) and not math.isfinite(x):
        return None
    if isinstance(x, dict):
        return {k: _nan_to_none(v) for k, v in x.items()}
    if isinstance(x, list):
        return [_nan_to_none(v) for v in x]
    return x
