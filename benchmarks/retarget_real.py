"""Retargeting fidelity and speed on real motion capture: every clip of a LAFAN1 folder.

Retargets each BVH file of `--data` into a motion library exactly as `stubborn retarget` does
(workers, resampling to 50 Hz, HDF5 writes), then scores every clip with the independent
definitions of `stubborn.retarget.post.fidelity` (keypoint error, self-collision on the URDF's own
geometry, floor penetration of any body, penetration into the support boxes, planted-foot slide,
swing drag, jerk, joint speed) and prints one row per clip, the keypoint error on upright and low
(kneeling, sitting, lying) frames, the pairs that collide most, and the speed in source frames/s.

The default folder is `shared/lafan1` next to the repository (or next to a folder above it, as
for a git worktree); LAFAN1 is CC BY-NC-ND: nothing this script prints may be committed.

Variants (`--variants`, default all): every clip is also run as new performances made from it
on the parsed source (tests/fixtures/source_variants.py), motion the retargeter was not tuned
on: mirrored left-right, played backwards (walking backwards, getting down where the actor got
up), sped up 1.5x and 2x, and with capture glitches injected at seeded places (half-turn joint
flips, marker jumps, 1-3 frames each; scored against the clip without them, so the figures say
what the glitches still cost after the source cleaning; `--no-clean` turns the cleaning off to
compare), and as SMPL+H AMASS files on SMPL's skeleton, read back by the AMASS reader (`amass`,
`amass_spin`: real motion through the AMASS path; tests/fixtures/lafan_as_amass.py). One row per
clip and variant, `<clip>` for the original, `<clip>_<variant>` else.

Usage: OMP_NUM_THREADS=1 nice -n 10 python benchmarks/retarget_real.py [--data DIR] [--jobs 2]
       [--clips walk4_subject1 ...] [--solver mink|placo] [--variants original mirror ...]
       [--start S] [--end E] [--seed 0] [--no-clean] [--library OUT.h5] [--ik FIELD=VALUE]
       [--set contact.speed_off=0.4]
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

from stubborn.motionlib.library import LibraryWriter
from stubborn.retarget.batch import ClipJob, retarget_jobs
from stubborn.retarget.io import SourceCleanParams, SourceRange, read_motion
from stubborn.retarget.pipeline import RetargetConfig
from stubborn.retarget.post.fidelity import (
    GeometryScanner,
    fidelity_report,
    keypoints_for,
    worst_self_pairs,
)

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # tests/fixtures: the variants
from tests.fixtures.source_variants import VARIANTS, glitch, variant

COLUMNS = (
    ("keypoint_err_mean_mm", "kp mean", "{:.1f}"),
    ("keypoint_err_p95_mm", "kp p95", "{:.0f}"),
    ("keypoint_lag_s", "lag s", "{:.1f}"),
    ("keypoint_lag_start_s", "lag at s", "{:.1f}"),
    ("self_collision_pct", "self %", "{:.1f}"),
    ("floor_penetration_max_mm", "floor mm", "{:.1f}"),
    ("box_penetration_max_mm", "box mm", "{:.1f}"),
    ("box_penetration_pct", "box %", "{:.1f}"),
    ("foot_slide_mean_cm_s", "slide cm/s", "{:.2f}"),
    ("swing_drag_pct", "drag %", "{:.1f}"),
    ("jerk_mean", "jerk", "{:.0f}"),
    ("joint_speed_over_pct", "v>0.9 %", "{:.1f}"),
    ("joint_speed_over_run", "run", "{:.0f}"),
    ("joint_speed_ratio_max", "v/lim max", "{:.2f}"),
    ("source_repaired_frames", "fixed fr", "{:.0f}"),
)
SEGMENTS = (
    ("low_pct", "low %", "{:.1f}"),
    ("keypoint_err_upright_mean_mm", "upright mean", "{:.1f}"),
    ("keypoint_err_upright_p95_mm", "upright p95", "{:.0f}"),
    ("keypoint_err_low_mean_mm", "low mean", "{:.1f}"),
    ("keypoint_err_low_p95_mm", "low p95", "{:.0f}"),
)
ORIENTATION = (  # whole-body orientation against the human's, deg (world angles, keypoints only)
    ("trunk_up_err_upright_mean_deg", "up trunk", "{:.1f}"),
    ("pelvis_axis_err_upright_mean_deg", "up pelvis", "{:.1f}"),
    ("trunk_up_err_low_mean_deg", "low trunk", "{:.1f}"),
    ("trunk_up_err_low_p95_deg", "low trunk p95", "{:.0f}"),
    ("pelvis_axis_err_low_mean_deg", "low pelvis", "{:.1f}"),
    ("pelvis_axis_err_low_p95_deg", "low pelv p95", "{:.0f}"),
    ("shoulder_axis_err_low_mean_deg", "low shoulder", "{:.1f}"),
)
LIBRARY = (  # what the library's own per-clip report says, for comparison
    ("self_collision_pct", "self %"),
    ("floor_penetration_max_mm", "floor mm"),
    ("keypoint_err_mean_mm", "kp mean"),
)


def default_data() -> Path:
    here = Path(__file__).resolve().parent.parent
    for base in (here, *here.parents):
        if (base.parent / "shared" / "lafan1").is_dir():
            return base.parent / "shared" / "lafan1"
    return here.parent / "shared" / "lafan1"


def table(rows: list[tuple[str, dict]], columns) -> str:
    head = f"{'clip':30s}" + "".join(f"{label:>13s}" for _, label, *_ in columns)
    lines = [head]
    for name, values in rows:
        cells = []
        for key, _, *fmt in columns:
            v = values.get(key, float("nan"))
            cells.append(f"{(fmt[0] if fmt else '{:.2f}').format(v):>13s}")
        lines.append(f"{name:30s}" + "".join(cells))
    return "\n".join(lines)


def with_settings(config, settings: list[str], prefix: str = ""):
    """`config` (a dataclass) with PATH=VALUE settings applied: PATH a field, dotted into nested
    dataclasses (contact.speed_off=0.4, cleanup.replant.iterations=4); numbers and booleans."""
    for item in settings:
        path, sep, text = item.partition("=")
        keys = (prefix + path).split(".")
        parents = [config]
        for key in keys[:-1]:
            parents.append(getattr(parents[-1], key, None))
        leaf = parents[-1]
        if not sep or leaf is None or keys[-1] not in {f.name for f in dataclasses.fields(leaf)}:
            raise SystemExit(
                f"{item!r}: expected PATH=VALUE with a field of {type(config).__name__}"
            )
        old = getattr(leaf, keys[-1])
        value = text.lower() in ("1", "true", "yes") if isinstance(old, bool) else type(old)(text)
        for parent, key in zip(reversed(parents), reversed(keys)):
            value = dataclasses.replace(parent, **{key: value})
        config = value
    return config


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--data", type=Path, default=default_data(), help="folder of LAFAN1 .bvh files"
    )
    parser.add_argument("--jobs", type=int, default=2, help="worker processes")
    parser.add_argument("--clips", nargs="*", help="clip names (default: all)")
    parser.add_argument("--solver", default="mink")
    parser.add_argument(
        "--variants",
        nargs="+",
        default=list(VARIANTS),
        choices=VARIANTS,
        help="which variants of every clip (default all)",
    )
    parser.add_argument("--start", type=float, default=0.0, help="crop every file from (s)")
    parser.add_argument("--end", type=float, default=None, help="crop every file to (s)")
    parser.add_argument("--seed", type=int, default=0, help="where the glitches go")
    parser.add_argument("--no-clean", action="store_true", help="no source cleaning")
    parser.add_argument(
        "--ik",
        action="append",
        default=[],
        metavar="FIELD=VALUE",
        help="an IKParams field for this run, e.g. --ik mesh_weight=0 (repeatable)",
    )
    parser.add_argument(
        "--set",
        dest="settings",
        action="append",
        default=[],
        metavar="PATH=VALUE",
        help="a RetargetConfig field, e.g. --set contact.speed_off=0.4 (repeatable)",
    )
    parser.add_argument(
        "--library", type=Path, help="keep the library written here (default: a temporary one)"
    )
    args = parser.parse_args()
    files = sorted(args.data.glob("*.bvh"))
    if args.clips:
        files = [f for f in files if f.stem in args.clips]
    if not files:
        raise SystemExit(f"{args.data}: no .bvh files (pass --data DIR)")
    with tempfile.TemporaryDirectory() as tmp:
        run(args, files, args.library or Path(tmp) / "lib.h5")


def variant_jobs(args: argparse.Namespace, files: list[Path]) -> tuple[list[ClipJob], dict]:
    """A job per clip and variant, and per job name the source its fidelity is scored against
    (the variant itself; for "glitch" the clip without the glitches)."""
    crop = SourceRange(args.start, args.end)
    jobs, reference = [], {}
    for k, f in enumerate(files):
        human = crop.crop(read_motion(f, f.stem))
        for v in args.variants:
            name = f.stem if v == "original" else f"{f.stem}_{v}"
            if v == "glitch":
                motion, glitches = glitch(human, args.seed + k)  # other places in each clip
                where = ", ".join(f"{g.kind} {g.joint} {g.first}-{g.last}" for g in glitches)
                print(f"{name}: glitches injected (source frames): {where}")
            else:
                motion = variant(human, v)
            jobs.append(ClipJob(f, name, motion=dataclasses.replace(motion, name=name)))
            reference[name] = human if v == "glitch" else motion
    return jobs, reference


def print_glitch_cost(results: list, tol: float = 0.05) -> None:
    """What the glitches cost: the frames (source rate) where the glitched clip's robot joints
    differ from the original clip's by more than `tol` rad (both variants run)."""
    by_name = {r.job.name: r.traj for r in results}
    lines = []
    for name, traj in by_name.items():
        original = by_name.get(name.removesuffix("_glitch"))
        if name.endswith("_glitch") and original is not None:
            off = np.abs(traj.joint_pos - original.joint_pos).max(axis=1) > tol
            lines.append(f"  {name}: {int(off.sum())} frames of {len(off)}")
    if lines:
        print(f"\nglitch cost (frames where a joint is > {tol} rad off the original's):")
        print("\n".join(lines))


def run(args: argparse.Namespace, files: list[Path], library: Path) -> None:
    config = RetargetConfig(solver=args.solver, source=SourceCleanParams(repair=not args.no_clean))
    config = with_settings(with_settings(config, args.ik, "ik."), args.settings)
    jobs, reference = variant_jobs(args, files)
    results = []
    t0 = time.perf_counter()
    with LibraryWriter(library, fps=50.0, overwrite=True) as writer:
        for res in retarget_jobs(jobs, config, 50.0, args.jobs):
            if res.status != "ok":
                raise SystemExit(f"{res.job.name}: {res.error}")
            writer.add_frames(res.traj, res.frames)
            results.append(res)
    wall = time.perf_counter() - t0
    frames = sum(r.source_frames for r in results)
    print(
        f"{len(results)} clips, {frames:,} source frames from {args.data}, solver {args.solver}, "
        f"{args.jobs} worker(s): {wall:.1f} s = {frames / wall:,.0f} source frames/s end to end; "
        f"source cleaning {'off' if args.no_clean else 'on'}"
    )

    rows, seg_rows, lib_rows, notes = [], [], [], []
    scanners = {}  # per source format: the keypoints differ (LAFAN1, AMASS variants)
    for res in results:
        human = reference[res.job.name]
        kp = keypoints_for(human.source_format)
        scanner = scanners.setdefault(human.source_format, GeometryScanner(kp))
        report = fidelity_report(human, res.traj, scanner, kp)
        speed = res.source_frames / sum(v for k, v in res.times.items())
        repaired = res.traj.quality["source_repaired_frames"]
        rows.append((res.job.name, {**report, "source_repaired_frames": repaired, "speed": speed}))
        seg_rows.append((res.job.name, report))
        lib_rows.append((res.job.name, res.traj.quality))
        scan = scanner(scanner.qpos(res.traj))
        pairs = worst_self_pairs(scan, scanner.model, 0.005)
        notes.append(f"  {res.job.name}: " + ", ".join(f"{a}/{b} {n}" for a, b, n in pairs))
    print(
        "\nper clip (independent definitions, stubborn.retarget.post.fidelity; 30 fps after 50 Hz):"
    )
    print(table(rows, (*COLUMNS, ("speed", "frames/s", "{:,.0f}"))))
    print("\nper segment (keypoint error, mm; low: hip midpoint below 0.75 leg length):")
    print(table(seg_rows, SEGMENTS))
    print(
        "\nwhole-body orientation (deg, world angle to the human's trunk hip->shoulder direction,"
        " pelvis and shoulder axes; upright and low frames):"
    )
    print(table(seg_rows, ORIENTATION))
    print("\nthe library's own per-clip report:")
    print(table(lib_rows, LIBRARY))
    print("\nself-collision pairs > 5 mm (frames at the source rate):")
    print("\n".join(notes))
    print_glitch_cost(results)
    means = {k: np.mean([r[k] for _, r in rows]) for k, *_ in COLUMNS}
    print(
        "\nmean over clips: "
        + ", ".join(f"{label} {fmt.format(means[k])}" for k, label, fmt in COLUMNS)
    )


if __name__ == "__main__":
    main()
