"""The source-independent human motion that every reader (BVH, AMASS) produces for the retargeter."""

from __future__ import annotations

from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np

from ...motionlib import quat as Q


@dataclass
class HumanMotion:
    """Global joint poses of a human skeleton, Z-up, metres, quaternions wxyz.

    Attributes:
        name: clip name (see `clip_name`).
        source_file: path of the file it was read from.
        source_format: "lafan1-bvh", "bvh", "amass-smplh", "amass-smplx", ...
        fps: source frame rate (Hz).
        joint_names: (J,) joint names of the source skeleton.
        parents: (J,) parent index per joint, -1 for the root.
        joint_pos_w: (T, J, 3) metres, world frame (Z-up).
        joint_quat_w: (T, J, 4) wxyz, world frame orientation of each joint's frame.
        rest_offsets: (J, 3) metres, each joint's offset from its parent in the rest pose
            (used to measure segment lengths for scaling).
        meta: free-form extra information (e.g. AMASS gender, betas).
        source_range_s: (first, last) frame times (s) of the source file these frames are, when
            only part of it was read (`SourceRange`); None for the whole file.
    """

    name: str
    source_file: str
    source_format: str
    fps: float
    joint_names: list[str]
    parents: np.ndarray
    joint_pos_w: np.ndarray
    joint_quat_w: np.ndarray
    rest_offsets: np.ndarray
    meta: dict = field(default_factory=dict)
    source_range_s: tuple[float, float] | None = None

    @property
    def num_frames(self) -> int:
        return int(self.joint_pos_w.shape[0])

    def index(self, joint: str) -> int:
        return self.joint_names.index(joint)


class MotionFileError(ValueError):
    """A source motion file could not be read. The message names the file, the place and what to do."""

    def __init__(
        self, path: str, problem: str, *, frame: int | None = None, line: int | None = None
    ):
        where = str(path)
        if line is not None:
            where += f", line {line}"
        if frame is not None:
            where += f", frame {frame}"
        super().__init__(f"{where}: {problem}")
        self.path = str(path)
        self.problem = problem
        self.frame = frame
        self.line = line


def clip_name(path: str | Path, root: str | Path | None = None) -> str:
    """A clip's library name: its path below the folder `root` without suffix (e.g.
    `CMU/01/01_01_poses`), or the file stem when `root` is None or not above the file."""
    path = Path(path)
    if root is not None:
        root = Path(root)
        for p, r in ((path, root), (path.resolve(), root.resolve())):  # as given, then resolved
            try:
                return p.relative_to(r).with_suffix("").as_posix()
            except ValueError:
                pass
    return path.stem


@dataclass(frozen=True)
class SourceRange:
    """Seconds [start_s, end_s] of a source file to retarget (``--start`` / ``--end``); end_s None is
    the file's last frame. The frames kept are those whose time i / fps lies in the range, so the
    crop does not depend on the source rate's rounding."""

    start_s: float = 0.0
    end_s: float | None = None

    def __post_init__(self):
        if not (np.isfinite(self.start_s) and self.start_s >= 0):
            raise ValueError(f"--start must be a number of seconds >= 0, got {self.start_s}")
        if self.end_s is not None and not (np.isfinite(self.end_s) and self.end_s > self.start_s):
            raise ValueError(
                f"--end must be a number of seconds after --start ({self.start_s:g}), got {self.end_s}"
            )

    @property
    def whole(self) -> bool:
        return self.start_s == 0 and self.end_s is None

    def suffix(self) -> str:
        """What the clip name gets, e.g. ``_12.5-32s`` or ``_10s-end``; empty for the whole file."""
        if self.whole:
            return ""
        if self.end_s is None:
            return f"_{self.start_s:g}s-end"
        return f"_{self.start_s:g}-{self.end_s:g}s"

    def crop(self, human: HumanMotion) -> HumanMotion:
        """The frames of `human` in the range (its name stays: the caller names the clip with
        `suffix`); a range outside the file is a MotionFileError."""
        if self.whole:
            return human
        T = human.num_frames
        duration = (T - 1) / human.fps
        eps = 1e-6  # a range given to the frame's time (e.g. 1/30 s printed as 0.0333333) keeps it
        first = int(np.ceil(self.start_s * human.fps - eps))
        last = T - 1 if self.end_s is None else int(np.floor(self.end_s * human.fps + eps))
        if self.end_s is not None and self.end_s > duration + eps:
            raise MotionFileError(
                human.source_file,
                f"the file is {duration:.3f} s long: --end {self.end_s:g} is past its end "
                "(give an end within the file, or leave --end out for its last frame)",
            )
        if last - first + 1 < 2:
            raise MotionFileError(
                human.source_file,
                f"the file is {duration:.3f} s long: --start {self.start_s:g} leaves fewer than 2 "
                "frames to retarget (give an earlier --start)",
            )
        keep = slice(first, last + 1)
        return replace(
            human,
            joint_pos_w=human.joint_pos_w[keep],
            joint_quat_w=human.joint_quat_w[keep],
            source_range_s=(first / human.fps, last / human.fps),
        )


def local_pose(human: HumanMotion) -> tuple[np.ndarray, np.ndarray]:
    """Each joint's pose in its parent's frame: rotations (T, J, 4) wxyz and offsets (T, J, 3) m
    (the root's: its world rotation and position). `world_pose` composes them back."""
    q, p = human.joint_quat_w, human.joint_pos_w
    parent = np.where(human.parents < 0, np.arange(len(human.parents)), human.parents)
    root = human.parents < 0
    q_par = np.where(root[:, None], [1.0, 0.0, 0.0, 0.0], q[:, parent])
    p_par = np.where(root[:, None], 0.0, p[:, parent])
    inv = Q.conj(q_par)
    return Q.mul(inv, q), Q.rotate(inv, p - p_par)


def world_pose(
    parents: np.ndarray, q_local: np.ndarray, offset_local: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """World positions (T, J, 3) m and rotations (T, J, 4) wxyz from `local_pose`'s (T, J, 4)
    rotations and (T, J, 3) m offsets, parents before children (as every reader orders them)."""
    pos, quat = np.empty_like(offset_local), np.empty_like(q_local)
    for j, p in enumerate(parents):
        if p < 0:
            pos[:, j], quat[:, j] = offset_local[:, j], q_local[:, j]
        else:
            quat[:, j] = Q.mul(quat[:, p], q_local[:, j])
            pos[:, j] = pos[:, p] + Q.rotate(quat[:, p], offset_local[:, j])
    return pos, quat
