"""The BVH writer: text for a skeleton and its motion, written atomically."""

from __future__ import annotations

import io
import os

import numpy as np

from ....motionlib.files import atomic_write_text
from .clip import BvhClip


def _check_depth_first(parents: np.ndarray) -> None:
    """The MOTION columns follow the text's depth-first order, so the joints must already be in it."""
    stack: list[int] = []
    for j, p in enumerate(parents):
        while stack and stack[-1] != p:
            stack.pop()
        if (p < 0) != (not stack):
            raise ValueError(
                f"joint {j} (parent {p}) breaks depth-first order: the parent must be j-1 or its ancestor"
            )
        stack.append(j)


def format_bvh(
    joint_names: list[str],
    parents: np.ndarray,
    offsets: np.ndarray,
    channels: list[tuple[str, ...]],
    frame_time: float,
    motion: np.ndarray,
    *,
    end_sites: dict[int, np.ndarray] | None = None,
    float_format: str = "%.6f",
) -> str:
    """BVH text for a skeleton and its motion (T, C), tab-indented, LF line ends.

    ``end_sites`` maps joint index -> End Site OFFSET; None writes a zero End Site on every
    leaf joint (as LAFAN1 does). Numbers use ``float_format`` (LAFAN1 writes 6 decimals).
    """
    parents = np.asarray(parents)
    motion = np.atleast_2d(np.asarray(motion, dtype=np.float64))
    _check_depth_first(parents)
    if motion.shape[1] != sum(len(c) for c in channels):
        raise ValueError(
            f"motion has {motion.shape[1]} columns, the channels need {sum(len(c) for c in channels)}"
        )
    if end_sites is None:
        leaves = set(range(len(parents))) - {int(p) for p in parents}
        end_sites = {j: np.zeros(3) for j in leaves}
    children = {j: [k for k in range(len(parents)) if parents[k] == j] for j in range(len(parents))}

    def number(values) -> str:
        return " ".join(float_format % v for v in values)

    out = ["HIERARCHY"]

    def joint(j: int, depth: int) -> None:
        pad = "\t" * depth
        out.append(f"{pad}{'ROOT' if parents[j] < 0 else 'JOINT'} {joint_names[j]}")
        out.append(pad + "{")
        out.append(f"{pad}\tOFFSET {number(offsets[j])}")
        out.append(f"{pad}\tCHANNELS {len(channels[j])}" + "".join(" " + c for c in channels[j]))
        for k in children[j]:
            joint(k, depth + 1)
        if j in end_sites:
            out.extend(
                [
                    f"{pad}\tEnd Site",
                    pad + "\t{",
                    f"{pad}\t\tOFFSET {number(end_sites[j])}",
                    pad + "\t}",
                ]
            )
        out.append(pad + "}")

    for root in np.flatnonzero(parents < 0):
        joint(int(root), 0)
    out += ["MOTION", f"Frames: {motion.shape[0]}", f"Frame Time: {frame_time:.6f}"]
    rows = io.StringIO()
    np.savetxt(rows, motion, fmt=float_format, delimiter=" ")
    return "\n".join(out) + "\n" + rows.getvalue()


def write_bvh(
    path: str | os.PathLike,
    joint_names: list[str],
    parents: np.ndarray,
    offsets: np.ndarray,
    channels: list[tuple[str, ...]],
    frame_time: float,
    motion: np.ndarray,
    **format_options,
) -> None:
    """Write a BVH file atomically (temp file in the same folder, then os.replace).

    offsets: (J, 3) file units; motion: (T, C) raw channel values. ``format_options`` go to format_bvh.
    """
    text = format_bvh(joint_names, parents, offsets, channels, frame_time, motion, **format_options)
    atomic_write_text(path, text)


def write_clip(path: str | os.PathLike, clip: BvhClip, **format_options) -> None:
    """write_bvh for a BvhClip (keeps its End Sites)."""
    format_options.setdefault("end_sites", clip.end_sites)
    skeleton = (clip.joint_names, clip.parents, clip.offsets, clip.channels)
    write_bvh(path, *skeleton, clip.frame_time, clip.motion, **format_options)
