"""Throughput of a physics backend at several env counts: physics alone, env.step, PPO end to end.

For each env count N, with the paper's defaults (domain randomization, pushes, PT, AdpS):

- physics: ``backend.step`` with fixed targets, in physics steps/s (N x 4 substeps per call);
- env.step: ``TrackingEnv.step`` with Gaussian actions (observations, rewards, PT, resets,
  sampling included), env-steps/s;
- end to end: full PPO iterations (``num_steps_per_env`` x N samples collected with the policy,
  then the update), env-steps/s of the median iteration after a warm-up one;
- on CUDA, device memory in use (whole device, torch + Warp pools), torch's peak allocation
  (``torch.cuda.max_memory_allocated``, since the env count's start) and Warp's pool peak.

Warm-up steps are not timed (Warp compiles its kernels on the first step of a cold cache; the
CUDA graph is captured on the second). Labels say which backend and device produced each figure.

Usage: python benchmarks/backend_speed.py [--backend warp] [--device cuda]
       [--num-envs 1024 4096 8192] [--motions LIB.h5] [--steps 50] [--iterations 3] [--no-train]
"""

from __future__ import annotations

import argparse
import gc
import statistics
import tempfile
import time
from pathlib import Path

import torch

from stubborn.trainer.config import TrainCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.physics import resolve_backend
from stubborn.trainer.rl.runner import StubbornRunner

from env_speed import synthetic_library


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def timed(fn, n: int, device: torch.device) -> float:
    sync(device)
    t0 = time.perf_counter()
    for _ in range(n):
        fn()
    sync(device)
    return time.perf_counter() - t0


def memory(device: torch.device) -> str:
    if device.type != "cuda":
        return ""
    free, total = torch.cuda.mem_get_info(device)
    text = f", device memory in use {(total - free) / 2**30:.1f} of {total / 2**30:.0f} GiB"
    text += f", torch peak {torch.cuda.max_memory_allocated(device) / 2**30:.2f} GiB"
    try:
        import warp as wp

        text += f" (Warp pool peak {wp.get_mempool_used_mem_high(str(device)) / 2**30:.1f} GiB)"
    except (ImportError, RuntimeError, AttributeError):
        pass
    return text


def measure(cfg: TrainCfg, num_envs: int, steps: int, iterations: int, train: bool) -> None:
    cfg.env.num_envs = num_envs
    device = torch.device(cfg.runner.device)
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)
    t0 = time.perf_counter()
    env = TrackingEnv(cfg.env, cfg.motions, device=device, seed=0)
    be = env.backend
    label = f"{type(be).__name__} on {be.device}, {num_envs} envs"
    print(f"{label}: built in {time.perf_counter() - t0:.1f} s", flush=True)

    targets = env.default_joint_pos.expand(num_envs, env.decimation, env.num_actions).contiguous()
    t0 = time.perf_counter()
    for _ in range(3):  # compile (cold cache) and capture the CUDA graph
        be.step(targets)
    sync(device)
    print(
        f"  warm-up (3 steps, kernel compilation on a cold cache) {time.perf_counter() - t0:.1f} s",
        flush=True,
    )
    dt = timed(lambda: be.step(targets), steps, device)
    print(
        f"  physics: {num_envs * env.decimation * steps / dt:,.0f} physics steps/s "
        f"({num_envs * steps / dt:,.0f} env-steps/s of physics){memory(device)}",
        flush=True,
    )

    env.reset(torch.arange(num_envs, device=device))
    gen = torch.Generator(device=device).manual_seed(0)

    def actions():
        return torch.randn(num_envs, env.num_actions, generator=gen, device=device)

    for _ in range(3):
        env.step(actions())
    with torch.inference_mode():
        dt = timed(lambda: env.step(actions()), steps, device)
    print(f"  env.step: {num_envs * steps / dt:,.0f} env-steps/s{memory(device)}", flush=True)

    if train:
        runner = StubbornRunner(env, cfg, run_dir=None)
        rows = []
        for _ in range(iterations):
            runner.learn(1)
            rows.append(runner.iteration_times)
        rows = rows[1:] or rows
        med = {k: statistics.median(r[k] for r in rows) for k in rows[0]}
        samples = num_envs * cfg.runner.num_steps_per_env
        total = med["collect"] + med["update"]
        print(
            f"  end to end (PPO, {samples:,} samples/iteration, median of {len(rows)}): "
            f"{samples / total:,.0f} env-steps/s; collection {med['collect']:.2f} s "
            f"(env.step {med['env']:.2f} s), update {med['update']:.2f} s{memory(device)}",
            flush=True,
        )


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--backend", default="auto", choices=("auto", "cpu", "warp"))
    parser.add_argument("--device", default="cuda" if torch.cuda.is_available() else "cpu")
    parser.add_argument("--num-envs", type=int, nargs="+", default=[1024, 4096, 8192])
    parser.add_argument("--motions", type=Path)
    parser.add_argument("--steps", type=int, default=50, help="timed steps per measurement")
    parser.add_argument(
        "--iterations", type=int, default=3, help="PPO iterations (the first is not timed)"
    )
    parser.add_argument(
        "--threads", type=int, default=0, help="cpu backend threads (0: all usable cores)"
    )
    parser.add_argument("--no-train", action="store_true", help="physics and env.step only")
    args = parser.parse_args()
    print(
        f"backend {resolve_backend(args.backend, args.device)} on {args.device}"
        + (
            f" ({torch.cuda.get_device_name(args.device)})"
            if args.device.startswith("cuda")
            else " (CPU figures)"
        )
    )
    with tempfile.TemporaryDirectory() as tmp:
        motions = args.motions or Path(tmp) / "synthetic.h5"
        if args.motions is None:
            synthetic_library(motions)
        cfg = TrainCfg(motions=str(motions))
        cfg.env.backend = args.backend
        cfg.env.nthread = args.threads
        cfg.runner.device = args.device
        for n in args.num_envs:
            try:
                measure(cfg, n, args.steps, args.iterations, not args.no_train)
                gc.collect()
                if args.device.startswith("cuda"):
                    torch.cuda.empty_cache()
            except (
                torch.cuda.OutOfMemoryError,
                RuntimeError,
            ) as exc:  # Warp reports OOM as RuntimeError
                print(f"  {n} envs: failed: {exc}", flush=True)


if __name__ == "__main__":
    main()
