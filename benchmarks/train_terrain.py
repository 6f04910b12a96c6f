"""Terrain in training, measured: one policy trained with a clip's support boxes in the physics
and one on the flat floor, for the same CPU minutes, both judged with the boxes in place.

The segment is seconds ``--start``..``--end`` of a LAFAN1 obstacle clip (default 161-169 s of
obstacles1_subject1: the actor steps onto a 0.15 m box and off it again, seven foot contacts in
8 s; only 25 of its 401 frames are flat ground). Both runs use the ``cpu`` preset, run at the same
time (one physics and one torch thread each, so they share the machine's load alike) and start
episodes on every frame (the flat run with ``env.sampling.flat_ground_only=false``: otherwise it
could start on 25 frames only). Then each is evaluated with ``stubborn eval --terrain`` on the
segment (nominal playback: MPBPE, MPJPE, success) and, from the recorded rollout, the
**feet-on-box-top error**: on the frames where a reference foot stands on a box (its sole within
``--on-box`` m of the top, its ankle over the footprint), |z_robot_foot - z_ref_foot| (m,
ankle-roll body origins, world frame), mean and max, the same on those frames before the robot
first goes down (pelvis more than 0.25 m off the reference height, the success rule: "upright
s" says how long that is), and how many of those frames the robot's foot is itself over the box
footprint. A frame of each rollout, where the reference stands on the
box, is rendered to PNG (robot opaque, reference ghost, the box).

LAFAN1 is CC BY-NC-ND: nothing this script writes may be committed.

Usage: python benchmarks/train_terrain.py [--lafan ../shared/lafan1] [--work /tmp/stubborn_terrain]
       [--clip obstacles1_subject1] [--start 161] [--end 169] [--minutes 45] [--num-envs 256]
       [--skip-train]
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from stubborn.motionlib.library import MotionLibrary
from stubborn.motionlib.render import render_qpos
from stubborn.motionlib.robot import build_mj_model
from stubborn.trainer.evaluate import evaluate_checkpoint, ghost_qpos

FEET = ("left_ankle_roll_link", "right_ankle_roll_link")
RUNS = {
    "terrain": [],
    "flat floor": [
        "--set",
        "env.terrain.enabled=false",
        "--set",
        "env.sampling.flat_ground_only=false",
    ],
}


def stubborn() -> list[str]:
    return [sys.executable, "-m", "stubborn.cli.main"]


def latest_checkpoint(run_dir: Path) -> Path:
    ckpts = sorted(run_dir.glob("model_*.pt"), key=lambda p: int(p.stem.split("_")[1]))
    if not ckpts:
        raise SystemExit(f"{run_dir}: no checkpoint")
    return ckpts[-1]


def foot_positions(qpos: np.ndarray) -> np.ndarray:
    """(T, 2, 3) m, world: the ankle-roll body origins of qpos (T, nq)."""
    import mujoco  # after stubborn: its __init__ picks MuJoCo's headless GL backend

    model = build_mj_model()
    data = mujoco.MjData(model)
    ids = [model.body(f).id for f in FEET]
    out = np.empty((len(qpos), 2, 3))
    for t, q in enumerate(qpos):
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        out[t] = data.xpos[ids]
    return out


def on_box_frames(feet: np.ndarray, boxes: list[dict], ankle_height: float, tol: float):
    """(T, 2) bool: the foot's ankle is over a box footprint and its sole within tol of the top;
    (T, 2) the top under it (NaN elsewhere)."""
    T = len(feet)
    on, top = np.zeros((T, 2), bool), np.full((T, 2), np.nan)
    for b in boxes:
        lo, hi = np.asarray(b["lo"]), np.asarray(b["hi"])
        over = ((feet[..., :2] >= lo) & (feet[..., :2] <= hi)).all(-1)
        hit = over & (np.abs(feet[..., 2] - ankle_height - b["top"]) < tol)
        on |= hit
        top[hit] = b["top"]
    return on, top


def feet_on_box(robot_q: np.ndarray, ref_q: np.ndarray, boxes: list[dict], tol: float) -> dict:
    """The feet-on-box-top figures of a rollout, robot and reference qpos (T, nq) (docstring)."""
    ref_f, rob_f = foot_positions(ref_q), foot_positions(robot_q)
    # the ankle origin's height when the sole is on the floor: the reference's lowest ankle height
    ankle = float(np.percentile(ref_f[..., 2], 2))
    on, _ = on_box_frames(ref_f, boxes, ankle, tol)
    gap = np.abs(rob_f[..., 2] - ref_f[..., 2])  # (T, 2) m
    err = gap[on]
    # the same on the frames before the robot is down (pelvis within the success rule's 0.25 m)
    upright = np.minimum.accumulate(np.abs(robot_q[:, 2] - ref_q[:, 2]) < 0.25)
    up = on & upright[:, None]
    robot_over = np.zeros_like(on)
    for b in boxes:
        lo, hi = np.asarray(b["lo"]), np.asarray(b["hi"])
        robot_over |= ((rob_f[..., :2] >= lo) & (rob_f[..., :2] <= hi)).all(-1)
    return {
        "foot_frames_on_box": int(on.sum()),
        "feet_on_box_err_mean_mm": float(1000 * err.mean()) if err.size else float("nan"),
        "feet_on_box_err_max_mm": float(1000 * err.max()) if err.size else float("nan"),
        "robot_foot_over_box_pct": float(100 * robot_over[on].mean()) if err.size else float("nan"),
        "upright_s": float(upright.sum() / 50.0),
        "foot_frames_on_box_upright": int(up.sum()),
        "feet_on_box_err_upright_mm": float(1000 * gap[up].mean()) if up.any() else float("nan"),
        "first_on_box_frame": int(np.flatnonzero(on.any(1))[0]) if on.any() else -1,
    }


def render_frame(robot_q, ref_q, boxes, frame: int, png: Path, fps: float) -> None:
    import imageio.v3 as iio

    ghost = ghost_qpos(torch.as_tensor(robot_q).float(), torch.as_tensor(ref_q).float())
    gif = png.with_suffix(".gif")
    render_qpos(
        robot_q[frame : frame + 1],
        fps,
        gif,
        ghost_qpos=ghost[frame : frame + 1].double().numpy(),
        boxes=boxes,
        width=480,
        height=360,
    )
    iio.imwrite(png, iio.imread(gif, index=0))
    gif.unlink()


def main() -> None:
    here = Path(__file__).resolve().parents[1]
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--lafan", type=Path, default=here.parent / "shared" / "lafan1")
    ap.add_argument("--work", type=Path, default=Path("/tmp/stubborn_terrain"))
    ap.add_argument("--clip", default="obstacles1_subject1")
    ap.add_argument("--start", type=float, default=161.0)
    ap.add_argument("--end", type=float, default=169.0)
    ap.add_argument("--minutes", type=float, default=45.0)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--on-box", type=float, default=0.05, help="m: a sole this close to a top")
    ap.add_argument("--skip-train", action="store_true", help="reuse the runs in --work")
    args = ap.parse_args()
    work = args.work
    work.mkdir(parents=True, exist_ok=True)
    lib = work / "lib.h5"
    runs = {name: work / f"run_{name.replace(' ', '_')}" for name in RUNS}
    if not args.skip_train:
        src = args.lafan / f"{args.clip}.bvh"
        subprocess.run(
            [*stubborn(), "retarget", str(src), "-o", str(lib), "--overwrite", "--jobs", "1"]
            + ["--start", f"{args.start:g}", "--end", f"{args.end:g}"],
            check=True,
        )
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        procs, t0 = [], time.time()
        for name, extra in RUNS.items():
            cmd = [*stubborn(), "train", "--motions", str(lib), "--preset", "cpu"]
            cmd += ["--num-envs", str(args.num_envs), "--max-minutes", f"{args.minutes:g}"]
            cmd += ["--run-dir", str(runs[name]), "--set", "env.nthread=1", *extra]
            with open(work / f"train_{name.replace(' ', '_')}.log", "w") as log:
                procs.append(subprocess.Popen(cmd, stdout=log, stderr=subprocess.STDOUT, env=env))
        for p in procs:
            if p.wait() != 0:
                raise SystemExit(f"a training run failed: see {work}/train_*.log")
        print(f"trained both for {(time.time() - t0) / 60:.1f} min", flush=True)

    clip = MotionLibrary.open(lib, fields=()).clips[0]
    boxes = clip.support
    results = {}
    for name, run in runs.items():
        ckpt = latest_checkpoint(run)
        report = evaluate_checkpoint(ckpt, lib, num_envs=1, record=True, terrain=True)
        (res,) = report.clips
        robot_q, ref_q = (x.double().numpy() for x in report.trajectories[clip.name])
        placed = report.terrain[clip.name]
        row = {
            "checkpoint": str(ckpt),
            "iterations": int(ckpt.stem.split("_")[1]),
            "mpbpe_mm": res.mpbpe_mm,
            "mpjpe_mrad": res.mpjpe_mrad,
            "success": bool(res.success),
            **feet_on_box(robot_q, ref_q, placed, args.on_box),
        }
        results[name] = row
        frame = max(row["first_on_box_frame"], 0) + 10
        render_frame(robot_q, ref_q, placed, frame, work / f"frame_{run.name}.png", 50.0)
    (work / "results.json").write_text(json.dumps(results, indent=2))
    boxes_txt = ", ".join(f"top {b['top']:.2f} m" for b in boxes)
    print(f"\n{clip.name} ({args.start:g}-{args.end:g} s, boxes: {boxes_txt}); eval with the boxes")
    print(
        "| policy | iterations | MPBPE mm | MPJPE mrad | success | upright s | feet-on-box err "
        "mean / max mm | same, while upright | robot foot over the box % |"
    )
    print("|---|---|---|---|---|---|---|---|---|")
    for name, r in results.items():
        print(
            f"| {name} | {r['iterations']} | {r['mpbpe_mm']:.1f} | {r['mpjpe_mrad']:.1f} | "
            f"{'yes' if r['success'] else 'no'} | {r['upright_s']:.1f} | "
            f"{r['feet_on_box_err_mean_mm']:.0f} / {r['feet_on_box_err_max_mm']:.0f} "
            f"({r['foot_frames_on_box']} foot-frames) | {r['feet_on_box_err_upright_mm']:.0f} "
            f"({r['foot_frames_on_box_upright']}) | {r['robot_foot_over_box_pct']:.0f} |"
        )
    print(f"frames: {work}/frame_run_*.png; load average {os.getloadavg()[0]:.1f}")


if __name__ == "__main__":
    main()
