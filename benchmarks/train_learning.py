"""Learning evidence on this machine: train for a wall-clock budget, then plot the curves.

Trains with the default (paper) configuration at a CPU-sized env count, stops after --minutes,
writes a checkpoint, and draws episode length, mean keypoint error and mean reward per iteration
from the run's TensorBoard logs into RUN_DIR/learning_curve.png; prints start and end values.

Usage: python benchmarks/train_learning.py --motions LIB.h5 --run-dir DIR [--minutes 20] [--num-envs 128]
       [--set section.field=value ...] [--plot-only]
"""

from __future__ import annotations

import argparse
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

from stubborn.trainer.config import TrainCfg, apply_overrides
from stubborn.trainer.train import train

CURVES = [
    ("train/mean_episode_length", "episode length (steps)"),
    ("tracking/keypoint_error", "mean keypoint error e_kp (m)"),
    ("train/mean_reward", "mean episode reward"),
    ("reward/total", "reward per step"),
    ("termination/pt_per_1000_steps", "PT terminations per 1000 steps"),
]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--motions", type=Path, required=True)
    parser.add_argument("--run-dir", type=Path, required=True)
    parser.add_argument("--minutes", type=float, default=20.0)
    parser.add_argument("--num-envs", type=int, default=128)
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        help="configuration override, as for `stubborn train --set`",
    )
    parser.add_argument(
        "--plot-only", action="store_true", help="only redraw the curves of RUN_DIR"
    )
    args = parser.parse_args()
    if args.plot_only:
        plot_curves(args.run_dir, f"{args.run_dir.name}")
        return
    cfg = TrainCfg(motions=str(args.motions), run_dir=str(args.run_dir))
    cfg.env.num_envs = args.num_envs
    cfg.runner.max_minutes = args.minutes
    runner = train(apply_overrides(cfg, args.overrides))

    plot_curves(
        args.run_dir,
        f"{args.motions.name}: {args.num_envs} envs, "
        f"{runner.current_learning_iteration} iterations, {args.minutes:g} min on {runner.train_cfg.runner.device}",
    )


def plot_curves(run_dir: Path, title: str) -> None:
    """Draw CURVES from the run's TensorBoard events into run_dir/learning_curve.png."""
    events = EventAccumulator(str(run_dir), size_guidance={"scalars": 0})
    events.Reload()
    fig, axes = plt.subplots(1, len(CURVES), figsize=(4.2 * len(CURVES), 3.4))
    for ax, (tag, label) in zip(axes, CURVES):
        points = events.Scalars(tag) if tag in events.Tags()["scalars"] else []
        if points:
            ax.plot([p.step + 1 for p in points], [p.value for p in points])
            n = max(1, len(points) // 20)
            first = sum(p.value for p in points[:n]) / n
            last = sum(p.value for p in points[-n:]) / n
            print(f"{tag}: first {n} iterations {first:.4f} -> last {n} iterations {last:.4f}")
        ax.set_xlabel("iteration")
        ax.set_title(label, fontsize=10)
        ax.grid(alpha=0.3)
    fig.suptitle(title)
    fig.tight_layout()
    fig.savefig(run_dir / "learning_curve.png", dpi=110)
    print(f"wrote {run_dir / 'learning_curve.png'}")


if __name__ == "__main__":
    main()
