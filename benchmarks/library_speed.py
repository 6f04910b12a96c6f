"""Motion library speed: write, open and gather on a library the size of all LAFAN1 at 50 Hz.

Prints: write rate (library frames/s, resample + FK + velocities + HDF5, one core), open time and
resident memory against the raw array size, and the time to gather every field for 4096 random
global frames (numpy and torch CPU). Then the cost of integrity: the HDF5 write and read time of
the frame datasets with and without the per-chunk Fletcher-32 checksum (same data, same chunks;
reads from the page cache, so the figures are the checksum's CPU cost, not the disk's), the open
time with and without the value checks, and `inspect-motion --verify`'s full read.

Usage: OMP_NUM_THREADS=1 python benchmarks/library_speed.py [--frames 830000] [--out /tmp/bench_lib.h5]
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import resource
import time

import h5py
import numpy as np
import torch

from stubborn.motionlib import quat as Q
from stubborn.motionlib.library import LibraryWriter, MotionLibrary, verify_library
from stubborn.motionlib.robot import load_robot_config
from stubborn.motionlib.trajectory import FRAME_FIELDS, RobotTrajectory


def synthetic_clip(name: str, frames: int, rng: np.random.Generator) -> RobotTrajectory:
    cfg = load_robot_config()
    t = np.arange(frames) / 50.0
    root_pos = np.stack([0.8 * t, 0.1 * np.sin(t), 0.76 + 0.02 * np.sin(4 * t)], axis=1)
    root_quat = Q.from_yaw(0.3 * np.sin(0.5 * t))
    joint_pos = cfg.default_joint_pos + 0.3 * np.sin(
        t[:, None] * rng.uniform(1, 4, 29) + rng.uniform(0, 6, 29)
    )
    return RobotTrajectory(name, 50.0, root_pos, root_quat, joint_pos)


def rss_mb() -> float:
    """Current resident memory of this process (MiB)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024
    return float("nan")


def peak_rss_mb() -> float:
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=830_000)
    ap.add_argument("--clips", type=int, default=77)
    ap.add_argument("--out", default="/tmp/bench_lib.h5")
    args = ap.parse_args()
    torch.set_num_threads(1)
    rng = np.random.default_rng(0)
    per_clip = args.frames // args.clips
    clips = [synthetic_clip(f"clip{i:03d}", per_clip, rng) for i in range(args.clips)]
    if os.path.exists(args.out):
        os.remove(args.out)

    t0 = time.perf_counter()
    with LibraryWriter(args.out) as w:
        t1 = time.perf_counter()
        for c in clips:
            w.add(c)
    t2 = time.perf_counter()
    n = per_clip * args.clips
    print(
        f"write: {n:,} frames in {t2 - t1:.1f} s = {n / (t2 - t1):,.0f} frames/s "
        f"(+{t1 - t0:.1f} s model build), file {os.path.getsize(args.out) / 2**20:,.0f} MiB"
    )

    del clips, w
    # Open and gather in a fresh process, as a user or the trainer would.
    ctx = multiprocessing.get_context("spawn")
    proc = ctx.Process(target=read_side, args=(args.out,))
    proc.start()
    proc.join()

    plain = args.out.replace(".h5", "") + ".nochecksum.h5"
    summed = args.out.replace(".h5", "") + ".checksum.h5"
    w_plain = min(rewrite(args.out, plain, checksum=False) for _ in range(2))
    w_sum = min(rewrite(args.out, summed, checksum=True) for _ in range(2))
    print(
        f"HDF5 write of the frame datasets: {w_sum:.2f} s with checksums, {w_plain:.2f} s without "
        f"({100 * (w_sum / w_plain - 1):+.1f}%, best of 2); the writer's whole time was {t2 - t1:.1f} s"
    )
    proc = ctx.Process(target=integrity_side, args=(args.out, plain))
    proc.start()
    proc.join()
    for p in (plain, summed):
        os.remove(p)


def rewrite(src: str, dst: str, checksum: bool) -> float:
    """Copy the frame datasets of `src` into a new file, same chunks, with or without the checksum
    filter; returns the seconds spent in HDF5 writes."""
    spent = 0.0
    with h5py.File(src, "r") as a, h5py.File(dst, "w") as b:
        for k, v in a.attrs.items():
            b.attrs[k] = v
        for group in ("frames", "clips"):
            g = b.create_group(group)
            for name, ds in a[group].items():
                if group == "clips":
                    g.create_dataset(
                        name,
                        data=ds[...],
                        maxshape=(None,),
                        chunks=ds.chunks,
                        fletcher32=checksum and ds.dtype.kind != "O",
                    )
                    continue
                out = g.create_dataset(
                    name,
                    shape=ds.shape,
                    maxshape=(None, *ds.shape[1:]),
                    dtype=ds.dtype,
                    chunks=ds.chunks,
                    fletcher32=checksum,
                )
                block = ds.chunks[0] * max(1, 65536 // ds.chunks[0])
                for lo in range(0, ds.shape[0], block):
                    data = ds[lo : lo + block]
                    t0 = time.perf_counter()
                    out[lo : lo + len(data)] = data
                    spent += time.perf_counter() - t0
        t0 = time.perf_counter()
        b.flush()
        spent += time.perf_counter() - t0
    return spent


def timed_open(path: str, **kw) -> float:
    t0 = time.perf_counter()
    lib = MotionLibrary.open(path, **kw)
    dt = time.perf_counter() - t0
    del lib
    return dt


def integrity_side(path: str, plain: str) -> None:
    torch.set_num_threads(1)
    for p in (path, plain):  # warm the page cache for both, so both reads measure the CPU
        timed_open(p, fields=FRAME_FIELDS[:1], verify=False)
        with open(p, "rb") as f:
            while f.read(1 << 24):
                pass
    # Alternating repeats, best of 3: the machine may be shared.
    runs = [
        (timed_open(path, verify=False), timed_open(plain, verify=False), timed_open(path))
        for _ in range(3)
    ]
    t_sum, t_plain, t_checked = (min(r[i] for r in runs) for i in range(3))
    print(
        f"open, all fields, no value checks: {t_sum:.2f} s with checksums, {t_plain:.2f} s without "
        f"({100 * (t_sum / t_plain - 1):+.1f}%) (best of 3)"
    )
    print(
        f"open, all fields, with value checks (the default): {t_checked:.2f} s "
        f"(value checks {t_checked - t_sum:+.2f} s); --no-verify saves that"
    )
    t0 = time.perf_counter()
    report = verify_library(path)
    print(
        f"inspect-motion --verify (every chunk, then the checked open): {time.perf_counter() - t0:.2f} s, "
        f"{'OK' if report.ok else 'DAMAGED'}"
    )


def time_gather(lib: MotionLibrary, idx, reps: int = 200) -> float:
    for _ in range(5):
        lib.gather(idx)
    t0 = time.perf_counter()
    for _ in range(reps):
        lib.gather(idx)
    return (time.perf_counter() - t0) / reps * 1e6


def read_side(path: str) -> None:
    torch.set_num_threads(1)
    base = rss_mb()
    t0 = time.perf_counter()
    lib = MotionLibrary.open(path)
    t1 = time.perf_counter()
    raw = lib.packed.nbytes / 2**20
    print(
        f"open (all fields, numpy, fresh process): {t1 - t0:.2f} s, raw arrays {raw:,.0f} MiB, "
        f"RSS grew by {rss_mb() - base:,.0f} MiB (peak RSS {peak_rss_mb():,.0f} MiB, "
        f"{base:,.0f} MiB before opening)"
    )
    rng = np.random.default_rng(1)
    idx = rng.integers(0, lib.num_frames, 4096)
    out = lib.gather(idx)
    print(
        f"gather all fields, all 39 bodies, 4096 frames, numpy: {time_gather(lib, idx):,.0f} us "
        f"({sum(v.nbytes for v in out.values()) / 2**20:.1f} MiB)"
    )
    del lib
    lib_t = MotionLibrary.open(path, device="cpu")
    print(
        f"gather all fields, all 39 bodies, 4096 frames, torch cpu: {time_gather(lib_t, torch.as_tensor(idx)):,.0f} us"
    )
    del lib_t
    cfg = load_robot_config()
    t0 = time.perf_counter()
    lib_s = MotionLibrary.open(path, device="cpu", bodies=list(cfg.tracked_bodies))
    t1 = time.perf_counter()
    out = lib_s.gather(torch.as_tensor(idx))
    print(
        f"open, 14 tracked bodies (trainer layout): {t1 - t0:.2f} s, {lib_s.packed.nbytes / 2**20:,.0f} MiB; "
        f"gather all fields 4096 frames, torch cpu: {time_gather(lib_s, torch.as_tensor(idx)):,.0f} us "
        f"({sum(v.nbytes for v in out.values()) / 2**20:.1f} MiB)"
    )


if __name__ == "__main__":
    main()
