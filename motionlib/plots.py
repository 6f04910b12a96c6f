"""Plots of a clip: joint trajectories and the root path (matplotlib, headless)."""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .files import atomic_write
from .library.reader import MotionLibrary


def plot_clip(lib: MotionLibrary, clip: str, out: str | os.PathLike) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = {
        k: np.asarray(v.cpu() if hasattr(v, "cpu") else v) for k, v in lib.clip_fields(clip).items()
    }
    t = np.arange(f["joint_pos"].shape[0]) / lib.fps
    groups = {
        "left leg": slice(0, 6),
        "right leg": slice(6, 12),
        "waist": slice(12, 15),
        "left arm": slice(15, 22),
        "right arm": slice(22, 29),
    }
    fig, axes = plt.subplots(3, 2, figsize=(14, 10))
    for ax, (title, sl) in zip(axes.flat, groups.items()):
        for j in range(sl.start, sl.stop):
            ax.plot(t, f["joint_pos"][:, j], lw=1, label=lib.joint_names[j].removesuffix("_joint"))
        ax.set_title(title)
        ax.set_xlabel("time (s)")
        ax.set_ylabel("joint position (rad)")
        ax.legend(fontsize=6, ncol=2)
    ax = axes.flat[5]
    ax.plot(f["root_pos"][:, 0], f["root_pos"][:, 1], "k-", lw=1.5)
    ax.plot(f["root_pos"][0, 0], f["root_pos"][0, 1], "go", label="start")
    ax.plot(f["root_pos"][-1, 0], f["root_pos"][-1, 1], "rs", label="end")
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_title(
        f"root path (height {f['root_pos'][:, 2].min():.2f}-{f['root_pos'][:, 2].max():.2f} m)"
    )
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.legend(fontsize=8)
    fig.suptitle(f"{lib.path.name}: {clip} ({len(t)} frames, {t[-1]:.1f} s at {lib.fps:g} Hz)")
    fig.tight_layout()
    try:
        return atomic_write(out, lambda tmp: fig.savefig(tmp, dpi=90, format="png"))
    finally:
        plt.close(fig)
