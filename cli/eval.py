"""`stubborn eval`, `stubborn export`, `stubborn play`: judge a policy, take it to a robot, watch it."""

from __future__ import annotations

import math
import sys
from pathlib import Path

import typer
from rich.table import Table

from ..motionlib.files import atomic_write_text
from .common import (
    BACKEND_HELP,
    NO_VERIFY,
    TERRAIN,
    check_backend,
    console,
    print_table,
    require_library,
    user_errors,
)

_CHECKPOINT = typer.Argument(..., help="Checkpoint written by `stubborn train` (model_N.pt)")
_MOTIONS = typer.Option(
    None, "--motions", help="Motion library (.h5); default the one the policy was trained on"
)


def _tests(
    push, push_time, push_window, thresholds, trials, seed, fallen, fallen_window, fallen_threshold
):
    from ..trainer.eval.recovery import FallenTest, PushTest

    push_test = fallen_test = None
    if push is not None:
        push_test = PushTest(
            push, push_time, push_window, tuple(thresholds or (0.15, 0.25)), trials, seed
        )
        push_test.validate()
    elif push_time is not None or push_window is not None:
        raise ValueError("--push-time and --push-window need --push SPEED")
    if fallen is not None:
        fallen_test = FallenTest(
            fallen, window_s=fallen_window, threshold=fallen_threshold, seed=seed
        )
        fallen_test.validate()
    return push_test, fallen_test


def _check_device(device: str) -> None:
    if device != "cpu" and not device.startswith("cuda"):
        raise ValueError(f"--device must be cpu or cuda, got {device!r}")
    if device.startswith("cuda"):
        import torch

        if not torch.cuda.is_available():
            raise ValueError("--device cuda: no CUDA device is available on this machine")


@user_errors
def evaluate(
    checkpoint: Path = _CHECKPOINT,
    motions: Path | None = _MOTIONS,
    clips: list[str] | None = typer.Option(
        None, "--clip", help="Evaluate only this clip (repeatable)"
    ),
    num_envs: int = typer.Option(256, "--num-envs", help="Trials simulated in parallel"),
    no_verify: bool = NO_VERIFY,
    terrain: bool | None = TERRAIN,
    threads: int | None = typer.Option(
        None, "--threads", help="Physics threads (default the training run's)"
    ),
    device: str = typer.Option("cpu", "--device", help="cpu or cuda (policy and env tensors)"),
    backend: str = typer.Option("auto", "--backend", help=BACKEND_HELP),
    success_height: float = typer.Option(
        0.25,
        "--success-height",
        help="A clip succeeds while its root height error stays below this (m)",
    ),
    push: float | None = typer.Option(
        None,
        "--push",
        help="Push-recovery test: push the root by this "
        "horizontal velocity (m/s, random direction; the paper uses 5.0)",
    ),
    push_time: float | None = typer.Option(
        None,
        "--push-time",
        help="When to push, s after the clip's first frame (default min(1 s, 25% of the clip))",
    ),
    push_window: float | None = typer.Option(
        None,
        "--push-window",
        help="Recovery window after the push, s (default min(4 s, the rest of the clip))",
    ),
    thresholds: list[float] | None = typer.Option(
        None,
        "--threshold",
        help="Push-recovery thresholds on the "
        "body position error, m (repeatable; default 0.15 and 0.25)",
    ),
    trials: int = typer.Option(
        1, "--trials", help="Pushes per clip, each in its own random direction"
    ),
    fallen: int | None = typer.Option(
        None,
        "--fallen",
        help="Fallen-start test: this many starts per clip lying on the back, front or side",
    ),
    fallen_window: float = typer.Option(
        10.0, "--fallen-window", help="Seconds to get up in (shortened to the clip)"
    ),
    fallen_threshold: float = typer.Option(
        0.25, "--fallen-threshold", help="Got up once the body position error falls below this (m)"
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the push directions and fallen poses"),
    json_stdout: bool = typer.Option(
        False, "--json", help="Print the full report as JSON on stdout (no table)"
    ),
    json_out: Path | None = typer.Option(
        None, "--json-out", help="Write the full report as JSON to this file"
    ),
    csv_out: Path | None = typer.Option(
        None, "--csv", help="Write one row per clip (nominal rollouts) as CSV ('-': stdout)"
    ),
) -> None:
    """Score a policy on every clip of a library: MPBPE, MPJPE, MPJVE, Delta-acc, success rate.

    Deterministic policy, nominal physics (no randomization, pushes or noise), every clip from its
    first frame to its last with no termination: a fall is scored, not cut short. With --push and
    --fallen, also the paper's recovery tests, run apart from the nominal rollouts (binomial
    standard errors given).
    """
    from ..trainer.evaluate import evaluate_checkpoint

    require_library(motions)
    if num_envs < 1:
        raise ValueError("--num-envs must be at least 1")
    _check_device(device)
    check_backend(backend)
    push_test, fallen_test = _tests(
        push,
        push_time,
        push_window,
        thresholds,
        trials,
        seed,
        fallen,
        fallen_window,
        fallen_threshold,
    )
    report = evaluate_checkpoint(
        checkpoint,
        motions,
        clips=clips,
        push=push_test,
        fallen=fallen_test,
        num_envs=num_envs,
        threads=threads,
        device=device,
        backend=backend,
        success_height=success_height,
        verify=not no_verify,
        terrain=terrain,
    )
    if json_out is not None:
        atomic_write_text(json_out, report.to_json())
    if csv_out is not None and str(csv_out) != "-":
        atomic_write_text(csv_out, report.to_csv())
    if json_stdout:
        sys.stdout.write(report.to_json() + "\n")
    elif csv_out is not None and str(csv_out) == "-":
        sys.stdout.write(report.to_csv())
    else:
        print_report(report)


def _rate(r: dict) -> str:
    return (
        "n/a" if not r["n"] else f"{100 * r['rate']:.1f}% ± {100 * r['se']:.1f} ({r['k']}/{r['n']})"
    )


def tracking_table(title: str, clips) -> Table:
    """The per-clip tracking table (eval, sim2sim): one row per :class:`ClipResult`."""
    table = Table(
        title=title,
        title_justify="left",
        caption="MPBPE mm, MPJPE 1e-3 rad, MPJVE 1e-3 rad/s, Δacc rad/s², "
        "|Δz| = max root height error m",
        caption_justify="left",
    )
    for name in ("clip", "frames", "MPBPE", "MPJPE", "MPJVE", "Δacc", "|Δz|", "success"):
        table.add_column(name, justify="left" if name == "clip" else "right")
    for c in clips:
        table.add_row(
            c.clip,
            str(c.frames),
            f"{c.mpbpe_mm:.1f}",
            f"{c.mpjpe_mrad:.1f}",
            f"{c.mpjve_mrad_s:.1f}",
            f"{c.delta_acc_rad_s2:.2f}",
            f"{c.max_root_height_error_m:.3f}",
            "[green]yes[/]"
            if c.success
            else ("[red]diverged[/]" if c.diverged else "[red]fell[/]"),
        )
    return table


def print_report(report) -> None:
    """Per-clip table, overall line, recovery summaries and speed of an :class:`EvalReport`."""
    table = tracking_table(
        f"{Path(report.checkpoint).name} on {Path(report.library).name} (nominal)", report.clips
    )
    print_table(table)

    def out(text: str) -> None:
        console.print(text, highlight=False, soft_wrap=True)

    o = report.overall()
    out(
        f"overall ({o['clips']} clips, mean ± std over clips): "
        f"MPBPE {o['mpbpe_mm']:.2f} ± {o['mpbpe_mm_std']:.2f} mm, "
        f"MPJPE {o['mpjpe_mrad']:.2f} ± {o['mpjpe_mrad_std']:.2f} 1e-3 rad, "
        f"MPJVE {o['mpjve_mrad_s']:.2f} ± {o['mpjve_mrad_s_std']:.2f} 1e-3 rad/s, "
        f"Δacc {o['delta_acc_rad_s2']:.2f} ± {o['delta_acc_rad_s2_std']:.2f} rad/s², "
        f"success {100 * o['success_rate']:.1f}% "
        f"(root height error < {report.success_height_m:g} m)"
    )
    push, s = report.push, report.push_summary()
    if push is not None:
        ts = report.push_trials
        when = sorted({(t.event_time_s, t.window_s) for t in ts})
        sched = ", ".join(f"at {a:.2f} s, window {b:.2f} s" for a, b in when[:3]) + (
            " ..." if len(when) > 3 else ""
        )
        out(
            f"push recovery, {push.speed:g} m/s ({s['trials']} trials: {push.trials} per clip, "
            f"{sched}; "
            f"± binomial s.e.):"
        )
        for key in (f"{t:g}" for t in push.thresholds):
            r = s[key]
            t = r["time_to_recover_s"]
            out(
                f"  {key} m: recovered {_rate(r['recovered'])}, "
                f"never exceeded {_rate(r['never_exceeded'])}, "
                f"failed {_rate(r['failed'])}; recovered of those that exceeded "
                f"{_rate(r['recovered_given_exceeded'])}"
                + ("" if math.isnan(t) else f"; time to recover {t:.2f} s")
            )
        p = s["tracking"]
        out(
            "  pushed rollouts (whole clips, not in the table above): "
            f"MPBPE {p['mpbpe_mm']:.1f} mm, "
            f"MPJPE {p['mpjpe_mrad']:.1f} 1e-3 rad, success {100 * p['success_rate']:.1f}%"
            + (f"; {s['diverged']} diverged" if s["diverged"] else "")
        )
        if report.skipped.get("push"):
            out(
                "  skipped (too short for the push and its window): "
                + ", ".join(report.skipped["push"])
            )
    f = report.fallen_summary()
    if f is not None:
        t = f["time_to_get_up_s"]
        windows = sorted({round(x.window_s, 2) for x in report.fallen_trials})
        out(
            f"fallen starts ({f['trials']} trials: {report.fallen.trials} per clip, window "
            f"{'/'.join(f'{w:g}' for w in windows)} s, "
            f"got up = body position error < {report.fallen.threshold:g} m): "
            f"got up {_rate(f['got_up'])}"
            + ("" if math.isnan(t) else f", time to get up {t:.2f} s")
            + "; by settled pose "
            + ", ".join(f"{k} {_rate(v)}" for k, v in f["by_pose"].items())
            + (
                f"; {f['not_fallen']['k']} started within the threshold"
                if f["not_fallen"]["k"]
                else ""
            )
            + (f"; {f['diverged']} diverged" if f["diverged"] else "")
        )
        if report.skipped.get("fallen"):
            out(
                "  skipped (shorter than the minimum window): "
                + ", ".join(report.skipped["fallen"])
            )
    sp = report.speed()
    console.print(
        f"{sp['env_steps']:,} env steps in {sp['wall_s']:.1f} s: "
        f"{sp['env_steps_per_s']:,.0f} env-steps/s",
        highlight=False,
        style="dim",
    )


@user_errors
def export(
    checkpoint: Path = _CHECKPOINT,
    out: Path | None = typer.Option(
        None,
        "-o",
        "--output",
        help="ONNX file to write (default: the checkpoint's name with .onnx)",
    ),
) -> None:
    """Export the policy to ONNX (normalizer folded in) with BeyondMimic/mjlab deployment metadata."""
    from ..trainer.rl.export import export_onnx

    out = out or checkpoint.with_suffix(".onnx")
    metadata = export_onnx(checkpoint, out)
    dims = metadata["observation_dims"].split(",")
    console.print(
        f"wrote {out}: obs ({sum(map(int, dims))}) -> actions "
        f"({len(metadata['joint_names'].split(','))}); observation terms "
        + ", ".join(f"{n}({d})" for n, d in zip(metadata["observation_names"].split(","), dims)),
        highlight=False,
        soft_wrap=True,
    )
    console.print("metadata: " + ", ".join(metadata), highlight=False, soft_wrap=True)


@user_errors
def play(
    checkpoint: Path = _CHECKPOINT,
    motions: Path | None = _MOTIONS,
    clip: str = typer.Option(..., "--clip", help="Clip to play"),
    out: Path = typer.Option(..., "-o", "--output", help="Video to write (.mp4 or .gif)"),
    push: float | None = typer.Option(
        None, "--push", help="Push the root by this horizontal velocity (m/s)"
    ),
    push_time: float | None = typer.Option(
        None,
        "--push-time",
        help="When to push, s after the clip's first frame (default min(1 s, 25% of the clip))",
    ),
    seed: int = typer.Option(0, "--seed", help="Seed of the push direction"),
    ghost_offset: float = typer.Option(
        0.0,
        "--ghost-offset",
        help="Draw the reference this many metres to the robot's left instead of overlaid",
    ),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
    no_verify: bool = NO_VERIFY,
    terrain: bool | None = TERRAIN,
    max_seconds: float | None = typer.Option(
        None, "--max-seconds", help="Render at most this much of the clip"
    ),
) -> None:
    """Render the simulated robot with a translucent reference ghost (headless) and print the clip's metrics.

    The ghost is the reference as the policy tracks it: placed at the robot's pelvis position and
    heading, with its own height, tilt and joints (so the gap you see is what MPBPE measures).
    """
    from ..motionlib.render import render_qpos
    from ..motionlib.robot import load_robot_config
    from ..trainer.eval.recovery import PushTest
    from ..trainer.evaluate import evaluate_checkpoint, ghost_qpos

    require_library(motions)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{out}: output must end in .mp4 or .gif")
    test = None if push is None else PushTest(push, time_s=push_time, seed=seed)
    report = evaluate_checkpoint(
        checkpoint,
        motions,
        clips=[clip],
        push=test,
        num_envs=1,
        record=True,
        verify=not no_verify,
        terrain=terrain,
    )
    robot_q, ref_q = report.trajectories[clip]
    ghost = ghost_qpos(robot_q, ref_q, ghost_offset)
    path = render_qpos(
        robot_q.double().numpy(),
        1.0 / load_robot_config().policy_dt,
        out,
        ghost_qpos=ghost.double().numpy(),
        width=width,
        height=height,
        max_seconds=max_seconds,
        boxes=report.terrain.get(clip, []),  # the terrain the robot had in physics
    )
    print_report(report)
    console.print(f"wrote {path}", highlight=False)
