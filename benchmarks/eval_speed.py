"""Throughput of `stubborn eval` against bare ``TrackingEnv.step`` on the same envs, in the same run.

A synthetic library of --clips clips (walking in place, lengths spread over [0.5, 1] x --seconds)
and an untrained policy of the default size (512-256-128, normalizer included) saved as a real
checkpoint; then, per --num-envs: the full evaluation (policy, metrics, batching by length,
restarts of finished clips) and, for reference, the same number of env steps of zero actions on
the eval env configuration (the env restarts finished clips itself) with no policy and no
metrics. Torch runs on one thread in both, as in the evaluator.

Usage: python benchmarks/eval_speed.py [--clips 32] [--seconds 10] [--num-envs 16 64] [--threads 2]
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from stubborn.motionlib.library import LibraryWriter
from stubborn.motionlib.robot import load_robot_config
from stubborn.motionlib.trajectory import RobotTrajectory
from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.eval.rollout import eval_env_cfg
from stubborn.trainer.evaluate import evaluate_checkpoint
from stubborn.trainer.rl.runner import StubbornRunner


def synthetic_library(path: Path, clips: int, seconds: float) -> None:
    robot = load_robot_config()
    fps = 50.0
    with LibraryWriter(path, overwrite=True, fps=fps) as w:
        for c in range(clips):
            t = np.arange(int(seconds * fps * (0.5 + 0.5 * c / max(clips - 1, 1)))) / fps
            root = np.stack([0.3 * t, 0 * t, 0 * t + robot.default_root_height], 1)
            quat = np.tile([1.0, 0, 0, 0], (len(t), 1))
            joints = robot.default_joint_pos + 0.2 * np.sin(2 * np.pi * t + c)[:, None]
            w.add(RobotTrajectory(f"clip{c:03d}", fps, root, quat, joints))


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--clips", type=int, default=32)
    ap.add_argument("--seconds", type=float, default=10.0)
    ap.add_argument("--num-envs", type=int, nargs="+", default=[16, 64])
    ap.add_argument("--threads", type=int, default=2)
    args = ap.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        lib = Path(tmp) / "lib.h5"
        synthetic_library(lib, args.clips, args.seconds)
        cfg = TrainCfg(motions=str(lib))
        cfg.env.num_envs = 2
        ckpt = Path(tmp) / "model_0.pt"
        StubbornRunner(TrackingEnv(cfg.env, str(lib)), cfg, None).save(ckpt)
        print(
            f"{args.clips} clips, {args.seconds / 2:g}-{args.seconds:g} s each, {args.threads} physics threads"
        )
        for n in args.num_envs:
            n = min(n, args.clips)  # as evaluate_checkpoint: no more envs than clips
            report = evaluate_checkpoint(ckpt, lib, num_envs=n, threads=args.threads)
            s = report.speed()
            env = TrackingEnv(eval_env_cfg(cfg.env, n, args.threads), str(lib))
            zero = torch.zeros(n, env.num_actions)
            steps = math.ceil(s["env_steps"] / n)
            threads = torch.get_num_threads()
            torch.set_num_threads(1)
            t0 = time.perf_counter()
            for _ in range(steps):
                env.step(zero)
            bare = steps * n / (time.perf_counter() - t0)
            torch.set_num_threads(threads)
            print(
                f"num_envs {n:4d}: eval {s['env_steps_per_s']:7,.0f} env-steps/s ({s['clips_per_s']:.2f} clips/s, "
                f"{s['scored_frames'] / s['wall_s']:,.0f} scored frames/s, {s['wall_s']:.1f} s); "
                f"bare env.step {bare:7,.0f} env-steps/s"
            )


if __name__ == "__main__":
    main()
