"""Push-recovery and fallen-start figures of several checkpoints as markdown tables (paper Q2).

For each checkpoint: the nominal MPBPE, then per push speed the share of trials recovered (the
error exceeded the threshold and fell below it again within the window), the share that never
exceeded it and the mean time to recover, and for the fallen starts the share that got up; rates
as percent +- binomial standard error (k/n); one table per threshold. Same seed for every
checkpoint: the same push directions and fallen poses.

Usage: python benchmarks/recovery_table.py NAME=CKPT [NAME=CKPT ...] --motions LIB.h5
       [--speeds 0.5 1.0 1.5] [--trials 128] [--fallen 60] [--thresholds 0.15 0.25] [--seed 1]
       [--push-time S] [--push-window S] [--json-out F]
"""

from __future__ import annotations

import argparse
import json
import math
import time

from stubborn.trainer.eval.recovery import FallenTest, PushTest
from stubborn.trainer.evaluate import evaluate_checkpoint


def pct(r: dict) -> str:
    return (
        "n/a" if not r["n"] else f"{100 * r['rate']:.1f} ± {100 * r['se']:.1f} ({r['k']}/{r['n']})"
    )


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("checkpoints", nargs="+", help="NAME=PATH")
    ap.add_argument("--motions", required=True)
    ap.add_argument("--speeds", type=float, nargs="+", default=[0.5, 1.0, 1.5])
    ap.add_argument("--trials", type=int, default=128, help="pushes per clip and speed")
    ap.add_argument("--fallen", type=int, default=60, help="fallen starts per clip")
    ap.add_argument(
        "--thresholds", type=float, nargs="+", default=[0.15, 0.25], help="m; one table each"
    )
    ap.add_argument("--push-time", type=float, default=None, help="s (default: scaled to the clip)")
    ap.add_argument(
        "--push-window", type=float, default=None, help="s (default: scaled to the clip)"
    )
    ap.add_argument("--seed", type=int, default=1)
    ap.add_argument("--threads", type=int, default=None)
    ap.add_argument("--json-out", default=None)
    args = ap.parse_args()
    keys = [f"{t:g}" for t in args.thresholds]
    rows: dict[str, list[list[str]]] = {k: [] for k in keys}
    raw = {}
    for item in args.checkpoints:
        name, path = item.split("=", 1)
        t0 = time.perf_counter()
        fallen = FallenTest(args.fallen, seed=args.seed) if args.fallen else None
        report = evaluate_checkpoint(path, args.motions, fallen=fallen, threads=args.threads)
        nominal = report.overall()
        raw[name] = {
            "checkpoint": path,
            "nominal": nominal,
            "fallen": report.fallen_summary(),
            "push": {},
        }
        cells = {k: [name, f"{nominal['mpbpe_mm']:.1f}"] for k in keys}
        for v in args.speeds:
            push = PushTest(
                v, args.push_time, args.push_window, tuple(args.thresholds), args.trials, args.seed
            )
            s = evaluate_checkpoint(
                path, args.motions, push=push, threads=args.threads
            ).push_summary()
            raw[name]["push"][f"{v:g}"] = s
            for k in keys:
                t = s[k]["time_to_recover_s"]
                cells[k].append(
                    f"{pct(s[k]['recovered'])}; never {pct(s[k]['never_exceeded'])}"
                    + ("" if math.isnan(t) else f"; {t:.2f} s")
                )
        if fallen is not None:
            f = report.fallen_summary()
            t = f["time_to_get_up_s"]
            window = max(x.window_s for x in report.fallen_trials)
            cell = (
                pct(f["got_up"])
                + ("" if math.isnan(t) else f", {t:.2f} s")
                + f" (window {window:.2f} s)"
            )
            for k in keys:
                cells[k].append(cell)
        for k in keys:
            rows[k].append(cells[k])
        print(f"{name}: {time.perf_counter() - t0:.0f} s", flush=True)
    for k in keys:
        head = ["policy", "nominal MPBPE mm"]
        head += [
            f"{v:g} m/s push: recovered; never exceeded; time to recover ({k} m)"
            for v in args.speeds
        ]
        head += ["fallen: got up (< 0.25 m), time to get up"] if args.fallen else []
        print("\n| " + " | ".join(head) + " |")
        print("|" + "---|" * len(head))
        for cells in rows[k]:
            print("| " + " | ".join(cells) + " |")
    if args.json_out:
        with open(args.json_out, "w") as f:
            json.dump(raw, f, indent=2, default=str)


if __name__ == "__main__":
    main()
