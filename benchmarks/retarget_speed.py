"""Retargeting speed and quality, end to end, on synthetic LAFAN1-like clips.

Writes `--clips` synthetic BVH files in the LAFAN1 layout (half plain walks, half walks with a fast
upper body, tests/fixtures/synthetic_variants.py), then retargets them into a motion library exactly as
`stubborn retarget` does (read, targets, IK, cleanup, quality, resample + FK in the workers, HDF5
writes in the parent) with 1 and with 2 worker processes. Prints end-to-end source frames/s, the
per-stage time per frame, and the quality figures (mean and worst over clips).

The whole LAFAN1 set is 496,672 frames at 30 fps: the target is >= 1,400 frames/s end to end on
this 2-core machine (under 6 minutes).

Usage: OMP_NUM_THREADS=1 python benchmarks/retarget_speed.py [--clips 8] [--seconds 60] [--jobs 1 2]
       [--solver mink|placo] [--no-self-collision]   (the latter measures what the avoidance costs)
"""

from __future__ import annotations

import argparse
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stubborn.motionlib.library import LibraryWriter
from stubborn.retarget.batch import ClipJob, retarget_jobs
from stubborn.retarget.ik import IKParams
from stubborn.retarget.io.bvh import write_clip
from stubborn.retarget.pipeline import RetargetConfig

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/fixtures: the synthetic clips
from tests.fixtures.synthetic import make_lafan1_walk
from tests.fixtures.synthetic_variants import make_varied_clip

LAFAN1_FRAMES = 496_672
STAGES = ("read", "targets", "ik", "cleanup", "quality", "resample_fk")
QUALITY = (
    ("keypoint_err_mean_mm", "keypoint error mean (mm)"),
    ("keypoint_err_p95_mm", "keypoint error p95 (mm)"),
    ("joint_limit_violations", "joint-limit violations"),
    ("floor_penetration_max_mm", "floor penetration max (mm)"),
    ("foot_slide_mean_cm_s", "planted-foot slide mean (cm/s)"),
    ("held_slide_p95_cm_s", "held sole point slide p95 (cm/s)"),
    ("swing_drag_pct", "swing drag frames (%)"),
    ("foot_float_mean_mm", "foot float in contact mean (mm)"),
    ("foot_float_max_mm", "foot float in contact max (mm)"),
    ("self_collision_pct", "self-collision frames (%)"),
    ("joint_speed_ratio_max", "max joint speed / limit"),
    ("joint_speed_max_rad_s", "max joint speed (rad/s)"),
    ("jerk_mean", "mean jerk (rad/s^3)"),
)


def write_clips(folder: Path, clips: int, seconds: float) -> list[ClipJob]:
    jobs = []
    for i in range(clips):
        clip = (
            make_lafan1_walk(seconds, 30.0, seed=i + 1)
            if i % 2 == 0
            else make_varied_clip(seconds, 30.0, seed=i)
        )
        path = folder / f"{'walk' if i % 2 == 0 else 'varied'}{i}_subject{i % 5 + 1}.bvh"
        write_clip(path, clip)
        jobs.append(ClipJob(path, path.stem))
    return jobs


def run(jobs: list[ClipJob], workers: int, out: Path, config: RetargetConfig):
    """End-to-end run like the CLI: returns (wall s, source frames, results)."""
    t0 = time.perf_counter()
    results, frames = [], 0
    with LibraryWriter(out, fps=50.0, overwrite=True) as writer:
        for res in retarget_jobs(jobs, config, 50.0, workers):
            if res.status != "ok":
                raise RuntimeError(f"{res.job.name}: {res.error}")
            tw = time.perf_counter()
            writer.add_frames(res.traj, res.frames)
            res.times["write"] = time.perf_counter() - tw
            results.append(res)
            frames += res.source_frames
    return time.perf_counter() - t0, frames, results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=8)
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--jobs", type=int, nargs="+", default=[1, 2])
    parser.add_argument("--solver", default="mink")
    parser.add_argument("--no-self-collision", action="store_true")
    args = parser.parse_args()
    config = RetargetConfig(solver=args.solver, ik=IKParams(collision=not args.no_self_collision))
    with tempfile.TemporaryDirectory() as tmp:
        folder = Path(tmp)
        jobs = write_clips(folder, args.clips, args.seconds)
        print(
            f"{len(jobs)} synthetic LAFAN1-layout clips, {args.seconds:g} s each at 30 fps, solver {args.solver}, "
            f"self-collision avoidance {'off' if args.no_self_collision else 'on'}"
        )
        for workers in args.jobs:
            wall, frames, results = run(jobs, workers, folder / "lib.h5", config)
            rate = frames / wall
            print(
                f"\njobs={workers}: {frames:,} source frames in {wall:.1f} s = {rate:,.0f} frames/s end to end "
                f"({rate / workers:,.0f} per worker); all LAFAN1 would take {LAFAN1_FRAMES / rate / 60:.1f} min"
            )
            total = {s: sum(r.times.get(s, 0.0) for r in results) for s in (*STAGES, "write")}
            busy = sum(total.values())
            print(
                "  per-stage time per source frame (ms, summed over workers; write in the parent):"
            )
            for stage, seconds in total.items():
                print(
                    f"    {stage:12s} {1e3 * seconds / frames:7.3f}  ({100 * seconds / busy:4.1f}%)"
                )
        qualities = [r.traj.quality for r in results]
        print("\nquality over clips (mean / worst):")
        for key, label in QUALITY:
            values = np.array([q[key] for q in qualities])
            print(f"  {label:36s} {values.mean():9.3f} / {values.max():9.3f}")


if __name__ == "__main__":
    main()
