"""Time split of full PPO training iterations at a CPU-sized configuration.

Prints, per iteration, the collection time (env.step + policy inference + storage), the part spent
in env.step, and the PPO update (5 epochs x 4 mini-batches on num_envs x 24 samples); then where
the time goes, by stage: physics (the CPU backend's stepping rollout), kinematics (its one-step
body-pose pass, after steps and resets), rewards and PT, observations, resets (AdpS sampling, reset
states, domain randomization), the rest of env.step, policy inference (the runner's ``act``) and
the PPO update. Each stage is timed by wrapping the method that does it (totals per iteration,
medians over the iterations after the first).

Usage: python benchmarks/train_iteration.py [--motions LIB.h5] [--num-envs 128] [--iterations 4]
       [--set section.field=value ...]  (e.g. --set algorithm.use_mixed_precision=true)
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from collections import defaultdict
from pathlib import Path

from stubborn.trainer.config import TrainCfg, apply_overrides
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.rl.runner import StubbornRunner

from env_speed import synthetic_library


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--motions", type=Path)
    parser.add_argument("--num-envs", type=int, default=128)
    parser.add_argument("--iterations", type=int, default=4)
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        motions = args.motions or Path(tmp) / "synthetic.h5"
        if args.motions is None:
            synthetic_library(motions)
        cfg = TrainCfg(motions=str(motions), run_dir=str(Path(tmp) / "run"))
        cfg = apply_overrides(cfg, args.overrides)
        cfg.env.num_envs = args.num_envs
        cfg.runner.device = args.device
        env = TrackingEnv(cfg.env, cfg.motions, device=args.device)
        runner = StubbornRunner(env, cfg, run_dir=None)
        spent: dict[str, float] = defaultdict(float)
        be = env.backend
        timed(be, "_refresh_kinematics", "kinematics", spent)
        timed(be, "step", "physics", spent)  # includes its kinematics pass: subtracted below
        timed(env, "evaluate", "rewards + PT", spent)
        timed(env, "compute_observations", "observations", spent)
        timed(env, "reset", "resets", spent)
        timed(runner.alg, "act", "policy inference", spent)
        rows, stages = [], []
        for _ in range(args.iterations):
            spent.clear()
            runner.learn(1)
            rows.append(runner.iteration_times)
            stages.append(dict(spent))
        rows, stages = rows[1:], stages[1:]  # the first iteration warms caches and allocators up
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        samples = args.num_envs * cfg.runner.num_steps_per_env
        total = med["collect"] + med["update"]
        print(
            f"{args.num_envs} envs x {cfg.runner.num_steps_per_env} steps = {samples} samples/iteration "
            f"(median of {len(rows)} iterations, device {args.device}):"
        )
        print(
            f"  collection {med['collect']:.2f} s ({samples / med['collect']:,.0f} env-steps/s), of which "
            f"env.step {med['env']:.2f} s and policy/storage {med['collect'] - med['env']:.2f} s"
        )
        print(
            f"  PPO update {med['update']:.2f} s;  iteration {total:.2f} s = {samples / total:,.0f} env-steps/s "
            f"end to end; collection {100 * med['collect'] / total:.0f}%"
        )
        for st in stages:
            st["physics"] -= st.get("kinematics_in_step", 0.0)
        by_stage = {k: statistics.median(st.get(k, 0.0) for st in stages) for k in stages[0]}
        by_stage["env.step, the rest"] = med["env"] - sum(
            by_stage.get(k, 0.0)
            for k in ("physics", "kinematics", "rewards + PT", "observations", "resets")
        )
        by_stage["PPO update"] = med["update"]
        print("  per stage, s per iteration:")
        for key in (
            "physics",
            "kinematics",
            "rewards + PT",
            "observations",
            "resets",
            "env.step, the rest",
            "policy inference",
            "PPO update",
        ):
            print(
                f"    {key:20s} {by_stage.get(key, 0.0):6.3f}  ({100 * by_stage.get(key, 0.0) / total:4.1f}%)"
            )


def timed(obj, name: str, label: str, spent: dict[str, float]) -> None:
    """Wrap ``obj.name`` so that its wall time adds to ``spent[label]``, and to
    ``spent["kinematics_in_step"]`` for a kinematics pass made inside a physics step (which the
    physics figure then leaves out)."""
    inner = getattr(obj, name)

    def wrapper(*a, **kw):
        t0 = time.perf_counter()
        if label == "physics":
            _STATE["in_step"] = True
        try:
            return inner(*a, **kw)
        finally:
            dt = time.perf_counter() - t0
            spent[label] += dt
            if label == "physics":
                _STATE["in_step"] = False
            elif label == "kinematics" and _STATE["in_step"]:
                spent["kinematics_in_step"] += dt

    setattr(obj, name, wrapper)


_STATE = {"in_step": False}


if __name__ == "__main__":
    main()
