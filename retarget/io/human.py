"""The source-independent human motion that every reader (BVH, AMASS) produces for the retargeter."""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np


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
