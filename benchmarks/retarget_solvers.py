"""mink vs placo: IK speed and retargeting quality on the same synthetic LAFAN1-like clips.

Both backends get the same targets, weights, posture task, joint and velocity limits and the same
cleanup; mink also has self-collision avoidance and the floor constraint on the soles, which placo
lacks here (retarget/ik/placo_backend.py). Runs in one process, one core; the backend's construction (URDF
loading) is excluded from the per-frame figures.

Usage: OMP_NUM_THREADS=1 python benchmarks/retarget_solvers.py [--clips 4] [--seconds 30]
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np

from stubborn.retarget.io.bvh import to_human_motion
from stubborn.retarget.pipeline import RetargetConfig, Retargeter

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/fixtures: the synthetic clips
from tests.fixtures.synthetic import make_lafan1_walk
from tests.fixtures.synthetic_variants import make_varied_clip

FIGURES = (
    "keypoint_err_mean_mm",
    "keypoint_err_p95_mm",
    "joint_limit_violations",
    "floor_penetration_max_mm",
    "foot_slide_mean_cm_s",
    "foot_float_max_mm",
    "self_collision_pct",
    "joint_speed_ratio_max",
    "jerk_mean",
)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--clips", type=int, default=4)
    parser.add_argument("--seconds", type=float, default=30.0)
    args = parser.parse_args()
    humans = [
        to_human_motion(
            make_lafan1_walk(args.seconds, 30.0, seed=i + 1)
            if i % 2 == 0
            else make_varied_clip(args.seconds, 30.0, seed=i),
            name=f"clip{i}",
        )
        for i in range(args.clips)
    ]
    frames = sum(h.num_frames for h in humans)
    rows = {}
    for solver in ("mink", "placo"):
        retargeter = Retargeter(RetargetConfig(solver=solver))
        retargeter.retarget(
            humans[0]
        )  # builds the backend (placo loads the URDF) outside the timing
        times, quality = {}, []
        for human in humans:
            traj, t = retargeter.retarget(human)
            quality.append(traj.quality)
            for k, v in t.items():
                times[k] = times.get(k, 0.0) + v
        rows[solver] = (times, quality)
    print(
        f"{args.clips} clips, {frames:,} frames at 30 fps (walks and walks with a fast upper body)\n"
    )
    print(f"{'':34s} {'mink':>12s} {'placo':>12s}")
    for stage in ("ik", "targets", "cleanup", "quality"):
        print(
            f"{stage + ' (ms/frame)':34s} "
            + " ".join(f"{1e3 * rows[s][0][stage] / frames:12.3f}" for s in rows)
        )
    total = {s: sum(rows[s][0].values()) for s in rows}
    print(
        f"{'frames/s (one core, no I/O)':34s} "
        + " ".join(f"{frames / total[s]:12,.0f}" for s in rows)
    )
    for key in FIGURES:
        cells = []
        for s in rows:
            values = np.array([q[key] for q in rows[s][1]])
            cells.append(f"{values.mean():6.2f}/{values.max():<5.2f}")
        print(f"{key + ' (mean/max)':34s} " + " ".join(f"{c:>12s}" for c in cells))


if __name__ == "__main__":
    main()
