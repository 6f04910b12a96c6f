"""The recovery probe run during training: a small push-recovery and fallen-start test of the
policy being trained, for TensorBoard (configured by :class:`~.recovery.RecoveryProbeCfg`)."""

from __future__ import annotations

import torch

from ...motionlib.library import MotionLibrary
from ..env.config import EnvCfg
from .recovery import FallenTest, PushTest, RecoveryProbeCfg, fallen_summary, push_summary
from .rollout import Evaluator, Policy


class RecoveryProbe:
    """A small push-recovery and fallen-start test of the policy being trained, for TensorBoard.

    Called with the runner's policy (observations -> deterministic actions, e.g.
    ``runner.alg.get_policy()``), it runs ``cfg.push_trials`` pushes of ``cfg.push_speed`` m/s and
    ``cfg.fallen_trials`` fallen starts on each of ``cfg.clips`` clips (drawn once, seeded, among
    those long enough for both tests, so every call tests the same trials) in its own
    deterministic env, and returns scalars named ``recovery/...``: per threshold the recovered
    and never-exceeded rates and the mean time to recover (s), and the fallen starts' got-up rate
    and mean time to get up. The training env, its random streams and the global torch generator
    are left untouched.
    """

    def __init__(
        self,
        cfg: RecoveryProbeCfg,
        env_cfg: EnvCfg,
        motions: str | MotionLibrary,
        device: str | torch.device = "cpu",
    ):
        self.cfg, self.env_cfg, self.motions, self.device = cfg, env_cfg, motions, device
        self._evaluator: Evaluator | None = None
        self._clip_ids: list[int] = []

    def _tests(self) -> tuple[PushTest, FallenTest]:
        c = self.cfg
        return (
            PushTest(
                c.push_speed,
                thresholds=tuple(c.thresholds),
                trials=c.push_trials,
                seed=c.seed,
                min_window_s=c.min_window_s,
            ),
            FallenTest(
                c.fallen_trials,
                window_s=c.fallen_window_s,
                threshold=max(c.thresholds),
                seed=c.seed,
                min_window_s=c.min_window_s,
            ),
        )

    def _setup(self) -> Evaluator:
        c = self.cfg
        n = max(c.push_trials, c.fallen_trials) * c.clips
        self._evaluator = ev = Evaluator(
            self.env_cfg, self.motions, max(n, 1), threads=c.threads or None, device=self.device
        )
        push, fallen = self._tests()
        dt = ev.env.step_dt
        eligible = [
            i
            for i, clip in enumerate(ev.env.clips)
            if push.schedule(clip.length, dt)[1] >= 0 and fallen.window(clip.length, dt) >= 0
        ]
        if not eligible:
            raise ValueError(
                f"recovery probe: no clip of {ev.env.library_path} is long enough ("
                f"{push.requirement(dt)}); lower recovery_probe.min_window_s or set "
                "recovery_probe.interval=0"
            )
        perm = torch.randperm(len(eligible), generator=torch.Generator().manual_seed(c.seed))
        self._clip_ids = sorted(eligible[i] for i in perm[: c.clips].tolist())
        return ev

    def __call__(self, policy: Policy) -> dict[str, float]:
        c = self.cfg
        ev = self._evaluator or self._setup()
        scalars: dict[str, float] = {}
        push, fallen = self._tests()
        if c.push_trials > 0:
            trials = ev.run_push(policy, push, self._clip_ids)[0]
            summary = push_summary(trials, push.thresholds)
            for key in (f"{t:g}" for t in push.thresholds):
                s = summary[key]
                scalars[f"recovery/push_recovered_{key}"] = s["recovered"]["rate"]
                scalars[f"recovery/push_never_exceeded_{key}"] = s["never_exceeded"]["rate"]
                scalars[f"recovery/push_time_to_recover_s_{key}"] = s["time_to_recover_s"]
        if c.fallen_trials > 0:
            summary = fallen_summary(
                ev.run_fallen(policy, fallen, self._clip_ids)[0], fallen.threshold
            )
            scalars["recovery/fallen_got_up"] = summary["got_up"]["rate"]
            scalars["recovery/fallen_time_to_get_up_s"] = summary["time_to_get_up_s"]
        return scalars
