"""`stubborn eval`, `stubborn export`, `stubborn play`: judge a policy, take it to a robot, watch it."""

from __future__ import annotations

import math
import sys
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from stubborn.cli.common import console, print_table, require_library, user_errors

_CHECKPOINT = typer.Argument(..., help="Checkpoint written by `stubborn train` (model_N.pt)")
_MOTIONS = typer.Option(None, "--motions", help="Motion library (.h5); default the one the policy was trained on")


def _push_test(push, push_time, push_window, push_hold, thresholds, trials, seed):
    from stubborn.trainer.evaluate import PushTest

    if push is None:
        return None
    test = PushTest(push, push_time, push_window, push_hold, tuple(thresholds or (0.15, 0.25)), trials, seed)
    test.validate()
    return test


@user_errors
def evaluate(
    checkpoint: Path = _CHECKPOINT,
    motions: Optional[Path] = _MOTIONS,
    clips: Optional[list[str]] = typer.Option(None, "--clip", help="Evaluate only this clip (repeatable)"),
    num_envs: int = typer.Option(256, "--num-envs", help="Clips simulated in parallel"),
    threads: Optional[int] = typer.Option(None, "--threads", help="Physics threads (default the training run's)"),
    success_height: float = typer.Option(0.25, "--success-height",
                                         help="A clip succeeds while its root height error stays below this (m)"),
    push: Optional[float] = typer.Option(None, "--push", help="Recovery test: push the root by this horizontal "
                                         "velocity (m/s, random direction), e.g. 5.0"),
    push_time: float = typer.Option(1.0, "--push-time", help="When to push, seconds after the clip's first frame"),
    push_window: float = typer.Option(4.0, "--push-window", help="Recovery window after the push (s)"),
    push_hold: float = typer.Option(0.5, "--push-hold", help="The error must stay below the threshold for the "
                                    "window's last this many seconds"),
    thresholds: Optional[list[float]] = typer.Option(None, "--threshold", help="Recovery thresholds on the body "
                                                     "position error, m (repeatable; default 0.15 and 0.25)"),
    trials: int = typer.Option(1, "--trials", help="Pushes per clip, each in its own random direction"),
    seed: int = typer.Option(0, "--seed", help="Seed of the push directions"),
    json_out: Optional[Path] = typer.Option(None, "--json", help="Write the full report as JSON ('-': stdout)"),
    csv_out: Optional[Path] = typer.Option(None, "--csv", help="Write one row per clip as CSV ('-': stdout)"),
) -> None:
    """Score a policy on every clip of a library: MPBPE, MPJPE, MPJVE, Delta-acc, success rate.

    Deterministic policy, nominal physics (no randomization, pushes or noise), every clip from its
    first frame to its last with no termination: a fall is scored, not cut short. With --push, also
    the paper's recovery test.
    """
    from stubborn.trainer.evaluate import evaluate_checkpoint

    require_library(motions)
    if num_envs < 1:
        raise ValueError("--num-envs must be at least 1")
    test = _push_test(push, push_time, push_window, push_hold, thresholds, trials, seed)
    report = evaluate_checkpoint(checkpoint, motions, clips=clips, push=test, num_envs=num_envs, threads=threads,
                                 success_height=success_height)
    to_stdout = "-" in (str(json_out), str(csv_out))
    for path, text in ((json_out, report.to_json), (csv_out, report.to_csv)):
        if path is None:
            continue
        if str(path) == "-":
            sys.stdout.write(text() + ("\n" if path is json_out else ""))
        else:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text())
    if not to_stdout:
        print_report(report)


def print_report(report) -> None:
    """Per-clip table, overall line(s) and speed of an :class:`EvalReport` on the console."""
    push = report.push
    keys = [f"{t:g}" for t in push.thresholds] if push else []
    caption = ("MPBPE mm, MPJPE 1e-3 rad, MPJVE 1e-3 rad/s, Δacc rad/s², |Δz| = max root height error m"
               + (", dir = push direction °, rec@θ = steps until the body position error stays below θ m"
                  if push else ""))
    table = Table(title=f"{Path(report.checkpoint).name} on {Path(report.library).name}", title_justify="left",
                  caption=caption, caption_justify="left")
    for name in ("clip", "frames", "MPBPE", "MPJPE", "MPJVE", "Δacc", "|Δz|", "success"):
        table.add_column(name, justify="left" if name == "clip" else "right")
    if push:
        table.add_column("dir", justify="right")
        for k in keys:
            table.add_column(f"rec@{k}", justify="right")
    multi = push is not None and push.trials > 1
    for c in report.clips:
        row = [c.clip + (f" #{c.trial}" if multi else ""), str(c.frames), f"{c.mpbpe_mm:.1f}", f"{c.mpjpe_mrad:.1f}",
               f"{c.mpjve_mrad_s:.1f}", f"{c.delta_acc_rad_s2:.2f}", f"{c.max_root_height_error_m:.3f}",
               "[green]yes[/]" if c.success else ("[red]diverged[/]" if c.diverged else "[red]fell[/]")]
        if push:
            row.append(f"{c.push_direction_deg:.0f}")
            for k in keys:
                rec = c.recovery_steps
                row.append("n/a" if rec is None else "[red]no[/]" if rec[k] is None else str(rec[k]))
        table.add_row(*row)
    print_table(table)
    o = report.overall()
    console.print(
        f"overall ({o['clips']} {'trials' if multi else 'clips'}, mean ± std over clips): "
        f"MPBPE {o['mpbpe_mm']:.2f} ± {o['mpbpe_mm_std']:.2f} mm, "
        f"MPJPE {o['mpjpe_mrad']:.2f} ± {o['mpjpe_mrad_std']:.2f} 1e-3 rad, "
        f"MPJVE {o['mpjve_mrad_s']:.2f} ± {o['mpjve_mrad_s_std']:.2f} 1e-3 rad/s, "
        f"Δacc {o['delta_acc_rad_s2']:.2f} ± {o['delta_acc_rad_s2_std']:.2f} rad/s², "
        f"success {100 * o['success_rate']:.1f}% (root height error < {report.success_height_m:g} m)",
        highlight=False, soft_wrap=True)
    if push and not o["push_trials"]:
        console.print(f"recovery: no clip is long enough for the push at {push.time_s:g} s and the {push.window_s:g} s "
                      "window after it (--push-time, --push-window)", highlight=False, soft_wrap=True)
    elif push:
        parts = []
        for k in keys:
            steps = o[f"recovery_steps_{k}"]
            parts.append(f"{k} m: {100 * o[f'recovery_rate_{k}']:.1f}%"
                         + ("" if math.isnan(steps) else f", {steps:.1f} steps"))
        console.print(f"recovery after a {push.speed:g} m/s push at {push.time_s:g} s, window {push.window_s:g} s "
                      f"({o['push_trials']} trials long enough): " + "; ".join(parts), highlight=False,
                      soft_wrap=True)
    s = report.speed()
    console.print(f"{s['scored_frames']} frames in {s['wall_s']:.1f} s: {s['env_steps_per_s']:,.0f} env-steps/s, "
                  f"{s['clips_per_s']:.2f} clips/s", highlight=False, style="dim")


@user_errors
def export(
    checkpoint: Path = _CHECKPOINT,
    out: Optional[Path] = typer.Option(None, "-o", "--output", help="ONNX file to write (default: the "
                                       "checkpoint's name with .onnx)"),
) -> None:
    """Export the policy to ONNX (normalizer folded in) with BeyondMimic/mjlab deployment metadata."""
    from stubborn.trainer.export import export_onnx

    out = out or checkpoint.with_suffix(".onnx")
    metadata = export_onnx(checkpoint, out)
    dims = metadata["observation_dims"].split(",")
    console.print(f"wrote {out}: obs ({sum(map(int, dims))}) -> actions "
                  f"({len(metadata['joint_names'].split(','))}); observation terms "
                  + ", ".join(f"{n}({d})" for n, d in zip(metadata["observation_names"].split(","), dims)),
                  highlight=False, soft_wrap=True)
    console.print("metadata: " + ", ".join(metadata), highlight=False, soft_wrap=True)


@user_errors
def play(
    checkpoint: Path = _CHECKPOINT,
    motions: Optional[Path] = _MOTIONS,
    clip: str = typer.Option(..., "--clip", help="Clip to play"),
    out: Path = typer.Option(..., "-o", "--output", help="Video to write (.mp4 or .gif)"),
    push: Optional[float] = typer.Option(None, "--push", help="Push the root by this horizontal velocity (m/s)"),
    push_time: float = typer.Option(1.0, "--push-time", help="When to push, seconds after the clip's first frame"),
    seed: int = typer.Option(0, "--seed", help="Seed of the push direction"),
    ghost_offset: float = typer.Option(0.0, "--ghost-offset", help="Draw the reference this many metres to the "
                                       "robot's left instead of overlaid"),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    max_seconds: Optional[float] = typer.Option(None, "--max-seconds", help="Render at most this much of the clip"),
) -> None:
    """Render the simulated robot with a translucent reference ghost (headless) and print the clip's metrics.

    The ghost is the reference as the policy tracks it: placed at the robot's pelvis position and
    heading, with its own height, tilt and joints (so the gap you see is what MPBPE measures).
    """
    from stubborn.motionlib.render import render_qpos
    from stubborn.motionlib.robot import load_robot_config
    from stubborn.trainer.evaluate import PushTest, evaluate_checkpoint, ghost_qpos

    require_library(motions)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{out}: output must end in .mp4 or .gif")
    test = None if push is None else PushTest(push, time_s=push_time, seed=seed)
    report = evaluate_checkpoint(checkpoint, motions, clips=[clip], push=test, num_envs=1, record=True)
    robot_q, ref_q = report.trajectories[clip]
    ghost = ghost_qpos(robot_q, ref_q, ghost_offset)
    path = render_qpos(robot_q.double().numpy(), 1.0 / load_robot_config().policy_dt, out,
                       ghost_qpos=ghost.double().numpy(), width=width, height=height, max_seconds=max_seconds)
    print_report(report)
    console.print(f"wrote {path}", highlight=False)
