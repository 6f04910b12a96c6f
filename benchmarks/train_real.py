"""One policy on segments of real LAFAN1 clips, trained on this machine's CPUs, then scored.

Builds a library of segments of the shared LAFAN1 clips (``stubborn retarget FILE --start S --end E``,
one segment after another into one library with ``--resume``), trains one policy on all of them for
a wall-clock budget (``stubborn train --preset cpu``), then evaluates it the way the paper does:

- per segment, nominal playback (deterministic policy, no randomization): MPBPE, MPJPE, MPJVE, Δacc
  and success (root height error below 0.25 m throughout);
- push recovery: pushes of several speeds (up to the paper's 5 m/s) in random directions, recovered
  when the body position error falls back below 0.15 m / 0.25 m within the window;
- fallen starts: the robot dropped lying on its back, front or side; got up when the error falls
  below 0.25 m within 10 s.

With residual actions (the ``cpu`` preset) the same nominal playback is also scored for the
reference played back through the PD loop alone (the checkpoint with its actor's last layer
zeroed): what the policy adds. Rates come with Wilson 95% intervals. ``--ablation-minutes M``
(or ``--ablation-iterations N``) also trains, from the main run's last checkpoint, the same
number of further iterations with PT and with hard termination (the paper's w/o-PT ablation),
and scores both on the same pushes and fallen starts with the recovery probe's curve over those
iterations. Everything is driven through the ``stubborn`` command line, as a user would run it;
outputs go to ``--out`` (default ``runs/train_real``): the library, the runs, the eval JSON
files, ``table.md`` and ``curves.png``.

The clips are LAFAN1 (CC BY-NC-ND 4.0): nothing this script writes may be committed.

Usage: python benchmarks/train_real.py [--lafan ../shared/lafan1] [--out runs/train_real]
       [--minutes 90] [--iterations 0] [--num-envs 256] [--ablation-minutes 0]
       [--ablation-iterations 0] [--segments walk dance ...] [--init-from CKPT]
       [--skip-build] [--skip-train]
       [--probe-interval 50] [--main-probe-interval 250]
       [--speeds 1 2 3.5 5] [--trials 16] [--fallen 12] [--set section.field=value ...]
"""

from __future__ import annotations

import argparse
import glob
import json
import math
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator

# (label, LAFAN1 file stem, start s, end s): what each segment is, read off the source's hip and
# head heights (the ground routine lies on the floor until ~119 s, crawls and kneels until ~153 s,
# stands up by ~156 s; the obstacle course crouches at ~146 s, on flat ground from 143 s on).
SEGMENTS = [
    ("walk", "walk4_subject1", 10.0, 30.0),
    ("dance", "dance1_subject1", 20.0, 40.0),
    ("floor_to_knees", "ground1_subject4", 117.0, 125.0),
    ("kneel_to_stand", "ground1_subject4", 150.0, 158.0),
    ("crouch", "obstacles1_subject1", 143.0, 151.0),
]
CURVES = [
    ("tracking/keypoint_error", "keypoint error e_kp (m)"),
    ("train/mean_episode_length", "episode length (steps)"),
    # the active rule's terminations: PT draws, or hard ones in a run without PT
    ("termination/pt_per_1000_steps", "terminations / 1000 steps (PT or hard)"),
    ("sampling/entropy", "AdpS entropy"),
    ("recovery/push_recovered_0.25", "probe: pushes recovered (0.25 m)"),
    ("recovery/fallen_got_up", "probe: fallen starts got up"),
]


def stubborn() -> str:
    exe = Path(sys.executable).with_name("stubborn")
    return str(exe) if exe.exists() else "stubborn"


def run(args: list[str], log: Path) -> str:
    """Run a stubborn command; its output goes to `log` (appended) and stdout is returned."""
    print("+ " + " ".join(args), flush=True)
    with log.open("a") as f:
        f.write("+ " + " ".join(args) + "\n")
        proc = subprocess.run(args, stdout=subprocess.PIPE, stderr=f, text=True)
        f.write(proc.stdout[-20000:])
    if proc.returncode not in (0,):
        raise SystemExit(f"command failed ({proc.returncode}); see {log}")
    return proc.stdout


def wilson(k: int, n: int, z: float = 1.96) -> tuple[float, float]:
    """95% Wilson score interval of a binomial rate k/n."""
    if n == 0:
        return (math.nan, math.nan)
    p = k / n
    d = 1 + z * z / n
    c = (p + z * z / (2 * n)) / d
    h = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / d
    return (max(0.0, c - h), min(1.0, c + h))


def rate(r: dict) -> str:
    lo, hi = wilson(r["k"], r["n"])
    return (
        f"{100 * r['k'] / max(r['n'], 1):.0f}% [{100 * lo:.0f}, {100 * hi:.0f}] ({r['k']}/{r['n']})"
    )


def latest_checkpoint(run_dir: Path) -> Path:
    found = sorted(run_dir.glob("model_*.pt"), key=lambda p: int(re.findall(r"\d+", p.stem)[-1]))
    if not found:
        raise SystemExit(f"{run_dir}: no checkpoint")
    return found[-1]


def scalars(run_dir: Path) -> dict[str, list[tuple[int, float]]]:
    out: dict[str, list[tuple[int, float]]] = {}
    for ev in sorted(glob.glob(str(run_dir / "**" / "events.*"), recursive=True)):
        acc = EventAccumulator(ev, size_guidance={"scalars": 0})
        acc.Reload()
        for tag in acc.Tags()["scalars"]:
            out.setdefault(tag, []).extend((s.step, s.value) for s in acc.Scalars(tag))
    return {k: sorted(v) for k, v in out.items()}


def build_library(lafan: Path, lib: Path, log: Path, labels: list[str]) -> None:
    lib.unlink(missing_ok=True)
    for label, stem, start, end in SEGMENTS:
        if label not in labels:
            continue
        src = lafan / f"{stem}.bvh"
        if not src.exists():
            raise SystemExit(f"{src}: missing (the shared LAFAN1 clips are needed)")
        run(
            [stubborn(), "retarget", str(src), "-o", str(lib), "--resume"]
            + ["--start", f"{start:g}", "--end", f"{end:g}"],
            log,
        )
        print(f"  {label}: {stem} {start:g}-{end:g} s")


def evaluate(ckpt: Path, lib: Path, out: Path, args, log: Path) -> dict:
    """Nominal playback once, then one push test per speed and the fallen starts."""
    base = [stubborn(), "eval", str(ckpt), "--motions", str(lib), "--num-envs", str(args.num_envs)]
    report = {"nominal": json.loads(run([*base, "--json"], log))}
    report["push"] = {}
    for speed in args.speeds:
        doc = json.loads(
            run([*base, "--json", "--push", f"{speed:g}", "--trials", str(args.trials)], log)
        )
        report["push"][f"{speed:g}"] = doc["push"]["summary"]
    doc = json.loads(run([*base, "--json", "--fallen", str(args.fallen)], log))
    report["fallen"] = doc["fallen"]["summary"]
    out.write_text(json.dumps(report, indent=1))
    return report


def playback_checkpoint(ckpt: Path, out: Path) -> Path | None:
    """A copy of ``ckpt`` whose actor outputs zero (its last layer zeroed): with residual actions
    that is the reference played back through the PD loop, the baseline the policy has to beat.
    None when the policy's actions are not residuals (a zero action is then the default pose)."""
    import torch

    state = torch.load(ckpt, map_location="cpu", weights_only=False)
    if state["config"]["env"]["action_offset"] != "reference":
        return None
    actor = state["actor_state_dict"]
    last = max(
        int(k.split(".")[1]) for k in actor if k.startswith("mlp.") and k.endswith(".weight")
    )
    for key in (f"mlp.{last}.weight", f"mlp.{last}.bias"):
        actor[key] = torch.zeros_like(actor[key])
    torch.save(state, out)
    return out


def clip_label(name: str) -> str:
    for label, stem, start, end in SEGMENTS:
        if name == f"{stem}_{start:g}-{end:g}s":
            return label
    return name


def table(name: str, report: dict, meta: str) -> str:
    lines = [f"### {name}", "", meta, ""]
    lines += [
        "| segment | frames | MPBPE mm | MPJPE mrad | MPJVE mrad/s | Δacc rad/s² | success |",
        "|---|---|---|---|---|---|---|",
    ]
    for c in report["nominal"]["clips"]:
        lines.append(
            f"| {clip_label(c['clip'])} | {c['frames']} | {c['mpbpe_mm']:.1f} | {c['mpjpe_mrad']:.1f} "
            f"| {c['mpjve_mrad_s']:.0f} | {c['delta_acc_rad_s2']:.2f} | {'yes' if c['success'] else 'no'} |"
        )
    lines += ["", "| push speed | recovered, 0.15 m | recovered, 0.25 m | never exceeded 0.25 m |"]
    lines += ["|---|---|---|---|"]
    for speed, s in report["push"].items():
        lines.append(
            f"| {speed} m/s | {rate(s['0.15']['recovered'])} | {rate(s['0.25']['recovered'])} "
            f"| {rate(s['0.25']['never_exceeded'])} |"
        )
    got_up = report["fallen"]["got_up"]
    lines += ["", f"fallen starts got up (error < 0.25 m within 10 s): {rate(got_up)}", ""]
    return "\n".join(lines)


def playback_table(nominal: dict) -> str:
    lines = ["### baseline: the reference played back (zero residual, the same PD loop)", ""]
    lines += ["| segment | MPBPE mm | MPJPE mrad | success |", "|---|---|---|---|"]
    for c in nominal["clips"]:
        lines.append(
            f"| {clip_label(c['clip'])} | {c['mpbpe_mm']:.1f} | {c['mpjpe_mrad']:.1f} "
            f"| {'yes' if c['success'] else 'no'} |"
        )
    return "\n".join(lines + [""])


def plot(runs: dict[str, Path], png: Path) -> None:
    data = {name: scalars(d) for name, d in runs.items()}
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    for ax, (tag, label) in zip(axes.flat, CURVES):
        for name, s in data.items():
            if tag in s:
                it, v = zip(*s[tag])
                ax.plot(it, v, label=name, marker="." if len(it) < 30 else None)
        ax.set_title(label)
        ax.set_xlabel("iteration")
        ax.grid(alpha=0.3)
    axes.flat[0].legend()
    fig.tight_layout()
    fig.savefig(png, dpi=90)
    print(f"wrote {png}")


def main() -> None:
    ap = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    ap.add_argument("--lafan", type=Path, default=Path(__file__).parents[1] / "../shared/lafan1")
    ap.add_argument("--out", type=Path, default=Path("runs/train_real"))
    ap.add_argument("--minutes", type=float, default=90.0)
    ap.add_argument("--num-envs", type=int, default=256)
    ap.add_argument("--preset", default="cpu")
    ap.add_argument(
        "--iterations", type=int, default=0, help="main run: stop here too (0: minutes only)"
    )
    ap.add_argument("--ablation-minutes", type=float, default=0.0)
    ap.add_argument(
        "--ablation-iterations",
        type=int,
        default=0,
        help="iterations per ablation arm instead of --ablation-minutes (0: by minutes)",
    )
    ap.add_argument(
        "--probe-interval", type=int, default=50, help="recovery probe, iterations (ablation)"
    )
    ap.add_argument(
        "--main-probe-interval", type=int, default=250, help="recovery probe, iterations (main run)"
    )
    ap.add_argument("--speeds", type=float, nargs="+", default=[1.0, 2.0, 3.5, 5.0])
    ap.add_argument("--trials", type=int, default=16, help="pushes per segment and speed")
    ap.add_argument("--fallen", type=int, default=12, help="fallen starts per segment")
    ap.add_argument(
        "--segments",
        nargs="+",
        choices=[s[0] for s in SEGMENTS],
        default=[s[0] for s in SEGMENTS],
        help="the segments the policy trains on (default all)",
    )
    ap.add_argument(
        "--init-from",
        type=Path,
        help="main run: start from this checkpoint's networks (e.g. a run on --segments walk)",
    )
    ap.add_argument("--skip-build", action="store_true")
    ap.add_argument("--skip-train", action="store_true")
    ap.add_argument("--set", dest="overrides", action="append", default=[])
    args = ap.parse_args()
    out = args.out
    out.mkdir(parents=True, exist_ok=True)
    log, lib = out / "commands.log", out / "segments.h5"
    if not args.skip_build:
        build_library(args.lafan.resolve(), lib, log, args.segments)
    sets = [x for o in args.overrides for x in ("--set", o)]
    probe = ["--set", f"recovery_probe.interval={args.probe_interval}"]
    main_probe = ["--set", f"recovery_probe.interval={args.main_probe_interval}"]
    main_run = out / "run"
    t0 = time.time()
    if not args.skip_train:
        run(
            [stubborn(), "train", "--motions", str(lib), "--preset", args.preset]
            + ["--num-envs", str(args.num_envs), "--max-minutes", f"{args.minutes:g}"]
            + (["--max-iterations", str(args.iterations)] if args.iterations > 0 else [])
            + (["--init-from", str(args.init_from)] if args.init_from else [])
            + ["--run-dir", str(main_run), *main_probe, *sets],
            log,
        )
    minutes = (time.time() - t0) / 60
    ckpt = latest_checkpoint(main_run)
    iters = int(re.findall(r"\d+", ckpt.stem)[-1])
    load = os.getloadavg()
    meta = (
        f"`{ckpt}`: preset {args.preset}, {args.num_envs} envs, {iters} iterations in "
        f"{minutes:.0f} min on {os.cpu_count()} cores (load average {load[0]:.1f} / {load[2]:.1f})"
        + (f", networks from `{args.init_from}`" if args.init_from else "")
    )
    doc = [
        table(
            "one policy, "
            + ("all segments" if len(args.segments) == len(SEGMENTS) else ", ".join(args.segments)),
            evaluate(ckpt, lib, out / "eval_main.json", args, log),
            meta,
        )
    ]
    zero = playback_checkpoint(ckpt, out / "playback.pt")
    if zero is not None:
        base = [
            stubborn(),
            "eval",
            str(zero),
            "--motions",
            str(lib),
            "--num-envs",
            str(args.num_envs),
        ]
        nominal = json.loads(run([*base, "--json"], log))
        (out / "eval_playback.json").write_text(json.dumps(nominal, indent=1))
        doc.append(playback_table(nominal))
    runs = {"main": main_run}
    if args.ablation_minutes > 0 or args.ablation_iterations > 0:
        # Equal iterations for both arms: the PT arm runs for the time budget (or the iterations),
        # the hard arm for as many iterations as the PT arm completed.
        pt_run, hard_run = out / "ablation_pt", out / "ablation_hard"
        common = ["--num-envs", str(args.num_envs), *probe, *sets]
        run(
            [stubborn(), "train", "--resume", str(ckpt), "--run-dir", str(pt_run)]
            + [
                "--set",
                "env.termination.hard_warmup_iterations=0",
                "--set",
                "env.termination.probabilistic=true",
            ]
            + (
                ["--max-iterations", str(iters + args.ablation_iterations)]
                if args.ablation_iterations > 0
                else ["--max-minutes", f"{args.ablation_minutes:g}"]
            )
            + common,
            log,
        )
        pt_ckpt = latest_checkpoint(pt_run)
        pt_iters = int(re.findall(r"\d+", pt_ckpt.stem)[-1])
        run(
            [stubborn(), "train", "--resume", str(ckpt), "--run-dir", str(hard_run), "--no-pt"]
            + ["--max-iterations", str(pt_iters), *common],
            log,
        )
        hard_ckpt = latest_checkpoint(hard_run)
        for name, c in (("with PT", pt_ckpt), ("hard termination", hard_ckpt)):
            rep = evaluate(c, lib, out / f"eval_{name.split()[0]}.json", args, log)
            doc.append(table(f"ablation from iteration {iters}: {name}", rep, f"`{c}`"))
        runs.update({"PT": pt_run, "hard": hard_run})
    text = "\n\n".join(doc)
    (out / "table.md").write_text(text + "\n")
    print(text)
    plot(runs, out / "curves.png")


if __name__ == "__main__":
    main()
