"""Time split of full PPO training iterations at a CPU-sized configuration.

Prints, per iteration, the collection time (env.step + policy inference + storage), the part spent
in env.step, and the PPO update (5 epochs x 4 mini-batches on num_envs x 24 samples).

Usage: python benchmarks/train_iteration.py [--motions LIB.h5] [--num-envs 128] [--iterations 4]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
from pathlib import Path

from stubborn.trainer.config import TrainCfg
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
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        motions = args.motions or Path(tmp) / "synthetic.h5"
        if args.motions is None:
            synthetic_library(motions)
        cfg = TrainCfg(motions=str(motions), run_dir=str(Path(tmp) / "run"))
        cfg.env.num_envs = args.num_envs
        cfg.runner.device = args.device
        env = TrackingEnv(cfg.env, cfg.motions, device=args.device)
        runner = StubbornRunner(env, cfg, run_dir=None)
        rows = []
        for _ in range(args.iterations):
            runner.learn(1)
            rows.append(runner.iteration_times)
        rows = rows[1:]  # the first iteration warms caches and allocators up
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


if __name__ == "__main__":
    main()
