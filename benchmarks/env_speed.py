"""Env collection throughput against raw physics on the same models, in the same run.

Random policy (Gaussian actions), every randomization on. "raw" steps the env's own per-env models
from the env's current states with ``mujoco.rollout`` on the same thread count and substeps (no
kinematics pass, no torch work); "env" is ``TrackingEnv.step``. Short raw and env chunks alternate
so that load from other processes on the machine hits both alike; the medians of the rates and of
the per-pair ratio are printed.

Usage: python benchmarks/env_speed.py [--motions LIB.h5] [--num-envs 64 256] [--steps 8] [--repeats 25]
"""

from __future__ import annotations

import argparse
import statistics
import tempfile
import time
from pathlib import Path

import mujoco
import numpy as np
import torch

from stubborn.motionlib.library import LibraryWriter
from stubborn.motionlib.robot import load_robot_config
from stubborn.motionlib.trajectory import RobotTrajectory
from stubborn.trainer.config import EnvCfg
from stubborn.trainer.env import TrackingEnv


def synthetic_library(path: Path, seconds: float = 20.0) -> None:
    """A walking-in-place clip (root moving forward at 0.5 m/s, joints swinging)."""
    robot = load_robot_config()
    fps = 50.0
    t = np.arange(int(seconds * fps)) / fps
    root = np.stack([0.5 * t, 0 * t, 0 * t + robot.default_root_height], 1)
    quat = np.tile([1.0, 0, 0, 0], (len(t), 1))
    joints = robot.default_joint_pos + 0.2 * np.sin(2 * np.pi * t)[:, None]
    with LibraryWriter(path, overwrite=True, fps=fps) as w:
        w.add(RobotTrajectory("synthetic_walk", fps, root, quat, joints))


def measure(num_envs: int, motions: Path, steps: int, threads: int, repeats: int) -> dict:
    env = TrackingEnv(EnvCfg(num_envs=num_envs, nthread=threads), str(motions), seed=0)
    gen = torch.Generator().manual_seed(0)
    act = lambda: torch.randn(num_envs, env.num_actions, generator=gen)  # noqa: E731
    for _ in range(20):  # settle into a mix of standing, falling and fallen robots
        env.step(act())
    be = env.backend
    pool = mujoco.rollout.Rollout(nthread=threads if threads > 1 else 0)
    datas = [mujoco.MjData(be.model) for _ in range(max(threads, 1))]
    S = env.decimation
    rng = np.random.default_rng(0)
    ctrl = np.empty((num_envs, S, env.num_actions))
    out = np.empty((num_envs, S, be.nstate))
    sens = np.empty((num_envs, S, be.model.nsensordata))
    raw, full, ratio = [], [], []
    state = be._state.copy()
    with torch.inference_mode():
        for _ in range(repeats):
            t0 = time.perf_counter()
            for _ in range(steps):
                # the same random policy: target = default + action_scale * N(0, 1), held 4 substeps
                a = rng.standard_normal((num_envs, 1, env.num_actions))
                ctrl[:] = be.robot.default_joint_pos + be.robot.action_scale * a
                pool.rollout(
                    be.models,
                    datas,
                    state,
                    ctrl,
                    skip_checks=True,
                    nstep=S,
                    state=out,
                    sensordata=sens,
                )
                state = np.ascontiguousarray(out[:, -1])
            raw.append(num_envs * steps / (time.perf_counter() - t0))
            t0 = time.perf_counter()
            for _ in range(steps):
                env.step(act())
            full.append(num_envs * steps / (time.perf_counter() - t0))
            ratio.append(full[-1] / raw[-1])
            state = (
                be._state.copy()
            )  # raw physics follows the env's states (standing, falling, fallen)
    return {
        "num_envs": num_envs,
        "raw": statistics.median(raw),
        "env": statistics.median(full),
        "ratio": statistics.median(ratio),
        "substeps": S,
    }


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--motions", type=Path)
    parser.add_argument("--num-envs", type=int, nargs="+", default=[64, 256])
    parser.add_argument("--steps", type=int, default=8, help="steps per timed chunk")
    parser.add_argument("--repeats", type=int, default=25, help="alternating raw/env chunk pairs")
    parser.add_argument("--threads", type=int, default=2)
    args = parser.parse_args()
    torch.set_num_threads(1)  # the env's tensors are small; the physics has its own threads
    with tempfile.TemporaryDirectory() as tmp:
        motions = args.motions
        if motions is None:
            motions = Path(tmp) / "synthetic.h5"
            synthetic_library(motions)
        for n in args.num_envs:
            m = measure(n, motions, args.steps, args.threads, args.repeats)
            print(
                f"{n:5d} envs, {args.threads} threads: raw physics {m['raw']:8,.0f} env-steps/s "
                f"({m['raw'] * m['substeps']:,.0f} substeps/s), env {m['env']:8,.0f} env-steps/s, "
                f"env/raw {100 * m['ratio']:.0f}%"
            )


if __name__ == "__main__":
    main()
