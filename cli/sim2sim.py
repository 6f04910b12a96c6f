"""`stubborn sim2sim`: run an exported ONNX policy in plain MuJoCo from its metadata alone."""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import typer

from .common import console, print_table, user_errors
from .eval import tracking_table


@user_errors
def sim2sim(
    policy: Path = typer.Argument(..., help="ONNX policy written by `stubborn export`"),
    motions: Path = typer.Option(
        ..., "--motions", help="Motion library (.h5) at the policy's rate"
    ),
    clips: list[str] | None = typer.Option(
        None, "--clip", help="Play only this clip (repeatable; default every clip)"
    ),
    out: Path | None = typer.Option(
        None,
        "-o",
        "--output",
        help="Video of the (first) clip with the reference as a ghost (.mp4 or .gif)",
    ),
    success_height: float = typer.Option(
        0.25,
        "--success-height",
        help="A clip succeeds while its root height error stays below this (m)",
    ),
    json_out: bool = typer.Option(
        False, "--json", help="Print the per-clip metrics as JSON on stdout instead of the table"
    ),
    width: int = typer.Option(640, "--width"),
    height: int = typer.Option(480, "--height"),
) -> None:
    """Deployment-style check of an exported policy: plain MuJoCo (`mj_step`), the G1 from the
    model builder, and nothing from the checkpoint: observation layout, joint order, gains,
    default pose, action scale and policy rate come from the ONNX metadata. Reports the metrics of
    `stubborn eval` (MPBPE, MPJPE, MPJVE, Δacc, success) on each clip from its first frame."""
    from ..trainer.eval.sim2sim import Sim2Sim

    if out is not None and out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{out}: output must end in .mp4 or .gif")
    sim = Sim2Sim(policy)
    lib = sim.open_library(motions)
    names = list(clips) if clips else [c.name for c in lib.clips]
    for name in names:
        lib.clip(name)  # a clear error before any simulation
    results, recording = [], None
    for i, name in enumerate(names):
        result, rec = sim.run_clip(lib, name, success_height, record=out is not None and i == 0)
        results.append(result)
        recording = recording or rec
    if json_out:
        rows = [dataclasses.asdict(r) for r in results]
        clean = [
            {
                k: (None if isinstance(v, float) and not math.isfinite(v) else v)
                for k, v in r.items()
            }
            for r in rows
        ]
        typer.echo(
            json.dumps(
                {
                    "policy": str(policy),
                    "library": str(motions),
                    "observation_layout": sim.meta.observation_layout,
                    "clips": clean,
                },
                indent=2,
            )
        )
    else:
        _print(results, policy, motions, sim.meta.observation_layout)
    if recording is not None:
        _render(recording, sim, out, width, height)


def _print(results, policy: Path, motions: Path, layout: str) -> None:
    table = tracking_table(
        f"{policy.name} ({layout} observations) in MuJoCo on {motions.name}", results
    )
    print_table(table)
    n = len(results)
    mean = lambda key: sum(getattr(c, key) for c in results) / n  # noqa: E731
    console.print(
        f"overall ({n} clips): MPBPE {mean('mpbpe_mm'):.2f} mm, "
        f"MPJPE {mean('mpjpe_mrad'):.2f} 1e-3 rad, MPJVE {mean('mpjve_mrad_s'):.2f} 1e-3 rad/s, "
        f"Δacc {mean('delta_acc_rad_s2'):.2f} rad/s², "
        f"success {100 * sum(c.success for c in results) / n:.1f}%",
        highlight=False,
        soft_wrap=True,
    )


def _render(recording, sim, out: Path, width: int, height: int) -> None:
    import torch

    from ..motionlib.render import render_qpos
    from ..trainer.evaluate import ghost_qpos

    robot_q, ref_q = recording
    f32 = lambda x: torch.as_tensor(x, dtype=torch.float32)  # noqa: E731
    ghost = ghost_qpos(f32(robot_q), f32(ref_q)).double().numpy()
    path = render_qpos(
        robot_q,
        1.0 / sim.meta.policy_dt,
        out,
        model=sim.model,
        ghost_qpos=ghost,
        width=width,
        height=height,
    )
    console.print(f"wrote {path}", highlight=False)
