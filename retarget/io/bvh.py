"""BVH motion capture files: reader, writer, forward kinematics and conversion to HumanMotion.

The reader accepts any joint hierarchy, any per-joint channel order, End Sites, tabs or spaces
and CRLF line endings. Every problem with a file raises ``MotionFileError`` naming the file,
the line and (for MOTION data) the frame; frames are counted from 0, lines from 1.

Conventions (as in LAFAN1, see docs/REFERENCES.md):
- a joint's local rotation is the product of its rotation channels in channel order
  (intrinsic), e.g. ``Zrotation Yrotation Xrotation`` gives R = Rz(a) Ry(b) Rx(c), degrees;
- position channels replace the matching component of the joint's OFFSET (the root's
  position channels are absolute: adding the OFFSET as well would double the translation);
- quaternions are wxyz (``stubborn.motionlib.quat``).
"""

from __future__ import annotations

import io
import os
import tempfile
import warnings
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from ...motionlib import quat as Q
from .human import HumanMotion, MotionFileError

ROTATION_CHANNELS = ("Xrotation", "Yrotation", "Zrotation")
POSITION_CHANNELS = ("Xposition", "Yposition", "Zposition")
CHANNEL_AXIS = {name: i for i, name in enumerate(POSITION_CHANNELS)} | {
    name: i for i, name in enumerate(ROTATION_CHANNELS)
}

LAFAN1_JOINT_NAMES = (
    "Hips",
    "LeftUpLeg", "LeftLeg", "LeftFoot", "LeftToe",
    "RightUpLeg", "RightLeg", "RightFoot", "RightToe",
    "Spine", "Spine1", "Spine2", "Neck", "Head",
    "LeftShoulder", "LeftArm", "LeftForeArm", "LeftHand",
    "RightShoulder", "RightArm", "RightForeArm", "RightHand",
)  # fmt: skip

# Y-up -> Z-up: x' = x, y' = -z, z' = y. A +90 degree rotation about X (det +1).
Y_UP_TO_Z_UP = np.array([[1.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0.0, 1.0, 0.0]])
CM_TO_M = 0.01


@dataclass
class BvhClip:
    """A parsed BVH file, in the file's own frame and units.

    Attributes:
        joint_names: (J,) joint names in file (depth-first) order; End Sites are not joints.
        parents: (J,) int, parent index per joint, -1 for a root; parents[j] < j.
        offsets: (J, 3) file units (LAFAN1: cm), OFFSET of each joint in its parent's frame.
        channels: J tuples of channel names, e.g. ("Zrotation", "Yrotation", "Xrotation").
        frame_time: seconds per frame.
        motion: (T, C) float64 raw channel values (positions in file units, rotations in degrees),
            columns in joint order then channel order.
        path: the file it was read from (or "<string>").
        end_sites: joint index -> (3,) End Site OFFSET in that joint's frame, file units.
    """

    joint_names: list[str]
    parents: np.ndarray
    offsets: np.ndarray
    channels: list[tuple[str, ...]]
    frame_time: float
    motion: np.ndarray
    path: str = "<string>"
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)

    @property
    def num_frames(self) -> int:
        return int(self.motion.shape[0])

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    def channel_columns(self) -> list[range]:
        """Column range of ``motion`` holding each joint's channels, (J,) ranges."""
        columns, start = [], 0
        for names in self.channels:
            columns.append(range(start, start + len(names)))
            start += len(names)
        return columns


# ----------------------------------------------------------------------------------------
# Reading


class _Tokens:
    """The HIERARCHY section as a stream of (token, line number) pairs."""

    def __init__(self, lines: list[str], path: str):
        self.items = [(tok, n + 1) for n, text in enumerate(lines) for tok in text.split()]
        self.pos = 0
        self.path = path

    def at_end(self) -> bool:
        return self.pos >= len(self.items)

    def peek(self) -> tuple[str, int]:
        return self.items[self.pos]

    def next(self) -> tuple[str, int]:
        item = self.items[self.pos]
        self.pos += 1
        return item

    def error(self, problem: str, line: int | None = None) -> MotionFileError:
        if line is None and self.items:
            line = self.items[min(self.pos, len(self.items) - 1)][1]
        return MotionFileError(self.path, problem, line=line)

    def expect(self, word: str, context: str) -> int:
        if self.at_end():
            raise self.error(
                f"file truncated: expected '{word}' {context}, found the end of the file"
            )
        tok, line = self.next()
        if tok != word:
            raise self.error(f"expected '{word}' {context}, found '{tok}'", line)
        return line

    def floats(self, count: int, context: str) -> np.ndarray:
        values = []
        for _ in range(count):
            if self.at_end():
                raise self.error(f"file truncated: {context} needs {count} numbers")
            tok, line = self.next()
            try:
                value = float(tok)
            except ValueError:
                raise self.error(f"{context} needs {count} numbers, found '{tok}'", line) from None
            if not np.isfinite(value):
                raise self.error(f"{context} has a non-finite value '{tok}'", line)
            values.append(value)
        return np.array(values)


@dataclass
class _Hierarchy:
    names: list[str] = field(default_factory=list)
    parents: list[int] = field(default_factory=list)
    offsets: list[np.ndarray] = field(default_factory=list)
    channels: list[tuple[str, ...]] = field(default_factory=list)
    end_sites: dict[int, np.ndarray] = field(default_factory=dict)


def _parse_hierarchy(lines: list[str], path: str, has_motion: bool) -> _Hierarchy:
    """Parse the lines before MOTION into joints (depth-first order)."""
    tokens = _Tokens(lines, path)
    if tokens.at_end() or tokens.peek()[0] != "HIERARCHY":
        found = "an empty file" if tokens.at_end() else f"'{tokens.peek()[0]}'"
        line = None if tokens.at_end() else tokens.peek()[1]
        raise MotionFileError(
            path, f"not a BVH file: it must start with HIERARCHY, found {found}", line=line
        )
    tokens.next()
    hierarchy = _Hierarchy()
    while not tokens.at_end():
        tok, line = tokens.next()
        if tok == "}":
            raise tokens.error("unbalanced braces: '}' closes no joint block", line)
        if tok != "ROOT":
            raise tokens.error(f"expected ROOT, found '{tok}'", line)
        _parse_joint(tokens, hierarchy, parent=-1, keyword_line=line, has_motion=has_motion)
    if not hierarchy.names:
        raise tokens.error("the HIERARCHY declares no ROOT joint")
    return hierarchy


def _joint_name(tokens: _Tokens, keyword_line: int) -> str:
    """Name tokens on the keyword's line (names may hold spaces; '{' may share the line)."""
    words = []
    while not tokens.at_end() and tokens.peek()[1] == keyword_line and tokens.peek()[0] != "{":
        words.append(tokens.next()[0])
    if not words:
        raise tokens.error("a ROOT/JOINT keyword without a joint name", keyword_line)
    return " ".join(words)


def _parse_joint(
    tokens: _Tokens, h: _Hierarchy, parent: int, keyword_line: int, has_motion: bool
) -> None:
    """Parse one ROOT/JOINT block (the keyword already consumed) and its children."""
    name = _joint_name(tokens, keyword_line)
    index = len(h.names)
    h.names.append(name)
    h.parents.append(parent)
    h.offsets.append(None)
    h.channels.append(None)
    tokens.expect("{", f"after joint '{name}'")
    while True:
        if tokens.at_end():
            raise _unclosed_block(tokens, name, keyword_line, has_motion)
        tok, line = tokens.next()
        if tok == "OFFSET":
            h.offsets[index] = tokens.floats(3, f"OFFSET of joint '{name}'")
        elif tok == "CHANNELS":
            h.channels[index] = _parse_channels(tokens, name, line)
        elif tok == "JOINT":
            _parse_joint(tokens, h, index, line, has_motion)
        elif tok == "End":
            _parse_end_site(tokens, h, index, line, has_motion)
        elif tok == "}":
            break
        else:
            raise tokens.error(f"unexpected '{tok}' in joint '{name}'", line)
    if h.offsets[index] is None:
        raise tokens.error(f"joint '{name}' has no OFFSET", keyword_line)
    if h.channels[index] is None:
        raise tokens.error(f"joint '{name}' has no CHANNELS line", keyword_line)


def _unclosed_block(tokens: _Tokens, name: str, opened: int, has_motion: bool) -> MotionFileError:
    if has_motion:
        return tokens.error(
            f"unbalanced braces: the block of '{name}' (line {opened}) is not closed before MOTION"
        )
    return tokens.error(
        f"file truncated: the block of '{name}' (line {opened}) never closes and there is no MOTION"
    )


def _parse_channels(tokens: _Tokens, joint: str, line: int) -> tuple[str, ...]:
    if tokens.at_end():
        raise tokens.error(f"file truncated: CHANNELS of joint '{joint}' has no count", line)
    tok, count_line = tokens.next()
    if not tok.isdigit() or int(tok) > 6:
        raise tokens.error(
            f"CHANNELS of joint '{joint}' needs a count from 0 to 6, found '{tok}'", count_line
        )
    names = []
    for _ in range(int(tok)):
        if tokens.at_end():
            raise tokens.error(
                f"file truncated: CHANNELS of joint '{joint}' lists fewer than {tok} names", line
            )
        channel, channel_line = tokens.next()
        if channel not in CHANNEL_AXIS:
            known = ", ".join(POSITION_CHANNELS + ROTATION_CHANNELS)
            raise tokens.error(
                f"unknown channel '{channel}' in joint '{joint}' (known: {known})", channel_line
            )
        if channel in names:
            raise tokens.error(
                f"channel '{channel}' appears twice in joint '{joint}'", channel_line
            )
        names.append(channel)
    return tuple(names)


def _parse_end_site(
    tokens: _Tokens, h: _Hierarchy, parent: int, line: int, has_motion: bool
) -> None:
    tokens.expect("Site", "after 'End'")
    tokens.expect("{", "after 'End Site'")
    offset = None
    while True:
        if tokens.at_end():
            raise _unclosed_block(tokens, f"End Site of {h.names[parent]}", line, has_motion)
        tok, tok_line = tokens.next()
        if tok == "OFFSET":
            offset = tokens.floats(3, f"End Site OFFSET of joint '{h.names[parent]}'")
        elif tok == "}":
            break
        else:
            raise tokens.error(
                f"unexpected '{tok}' in the End Site of '{h.names[parent]}'", tok_line
            )
    if offset is None:
        raise tokens.error(f"the End Site of joint '{h.names[parent]}' has no OFFSET", line)
    h.end_sites[parent] = offset


def _find_line(lines: list[str], start: int, first_word: str) -> int | None:
    """Index of the first line at or after ``start`` whose first token is ``first_word``."""
    for i in range(start, len(lines)):
        words = lines[i].split(None, 1)
        if words and words[0] == first_word:
            return i
    return None


def _header_value(lines: list[str], i: int, label: str, path: str) -> tuple[str, int]:
    """The value after ``label`` (e.g. 'Frames:') on the next non-blank line from i; returns (value, next i)."""
    while i < len(lines) and not lines[i].strip():
        i += 1
    if i >= len(lines):
        raise MotionFileError(
            path, f"file truncated: the MOTION section has no '{label}' line", line=len(lines)
        )
    text = " ".join(lines[i].split())  # "Frame\tTime:" reads as "Frame Time:"
    if not text.startswith(label):
        raise MotionFileError(
            path, f"expected '{label}' in the MOTION section, found '{text[:40]}'", line=i + 1
        )
    return text[len(label) :].strip(), i + 1


def _parse_motion_header(lines: list[str], start: int, path: str) -> tuple[int, float, int]:
    """Read 'Frames:' and 'Frame Time:' after the MOTION line; returns (frames, frame_time, first data index)."""
    value, i = _header_value(lines, start, "Frames:", path)
    if not value.isdigit():
        raise MotionFileError(path, f"'Frames:' needs a whole number, found '{value}'", line=i)
    frames = int(value)
    if frames == 0:
        raise MotionFileError(path, "the clip has zero frames ('Frames: 0')", line=i)
    value, i = _header_value(lines, i, "Frame Time:", path)
    try:
        frame_time = float(value)
    except ValueError:
        raise MotionFileError(
            path, f"'Frame Time:' needs a number of seconds, found '{value}'", line=i
        ) from None
    if not (np.isfinite(frame_time) and frame_time > 0.0):
        raise MotionFileError(
            path, f"'Frame Time:' must be a positive number of seconds, found '{value}'", line=i
        )
    return frames, frame_time, i


def _data_rows(lines: list[str], start: int) -> tuple[list[str], list[int]]:
    """Non-blank lines from ``start`` and their 1-based line numbers."""
    rows = lines[start:]
    numbers = list(range(start + 1, len(lines) + 1))
    while (
        rows and not rows[-1].strip()
    ):  # trailing newlines are common; only they are cheap to drop
        rows.pop()
        numbers.pop()
    if any(not row.strip() for row in rows):
        kept = [(row, n) for row, n in zip(rows, numbers) if row.strip()]
        rows, numbers = [r for r, _ in kept], [n for _, n in kept]
    return rows, numbers


def _check_row_lengths(
    rows: list[str], numbers: list[int], frames: int, width: int, path: str
) -> None:
    counts = np.fromiter((len(row.split()) for row in rows), dtype=np.int64, count=len(rows))
    bad = np.flatnonzero(counts != width)
    if bad.size:
        f = int(bad[0])
        if f == len(rows) - 1 and counts[f] < width and len(rows) <= frames:
            problem = f"file truncated: the last frame line has {counts[f]} of {width} numbers"
        else:
            problem = f"frame line has {counts[f]} numbers, the HIERARCHY's channels need {width}"
        raise MotionFileError(path, problem, frame=f, line=numbers[f])
    if len(rows) != frames:
        hint = " (file truncated?)" if len(rows) < frames else ""
        problem = f"'Frames:' says {frames} but {len(rows)} frame lines follow{hint}"
        raise MotionFileError(path, problem, line=numbers[-1])


def _parse_floats(rows: list[str], numbers: list[int], width: int, path: str) -> np.ndarray:
    """(T, width) float64 from the frame lines; one C-level parse of the joined block."""
    with warnings.catch_warnings():
        # numpy signals a token it cannot read with a DeprecationWarning and a short result.
        warnings.simplefilter("error", DeprecationWarning)
        try:
            values = np.fromstring("\n".join(rows), dtype=np.float64, sep=" ")
        except (ValueError, DeprecationWarning):
            values = None
    if values is None or values.size != len(rows) * width:
        _raise_first_bad_number(rows, numbers, path)
    return values.reshape(len(rows), width)


def _raise_first_bad_number(rows: list[str], numbers: list[int], path: str) -> None:
    """Slow path, only for a broken file: find the token that is not a number."""
    for f, row in enumerate(rows):
        for tok in row.split():
            try:
                float(tok)
            except ValueError:
                raise MotionFileError(
                    path, f"'{tok}' is not a number", frame=f, line=numbers[f]
                ) from None
    raise MotionFileError(path, "the MOTION data could not be read as numbers", line=numbers[0])


def _check_finite(motion: np.ndarray, h: _Hierarchy, numbers: list[int], path: str) -> None:
    bad = ~np.isfinite(motion)
    if bad.any():
        f, c = (int(i) for i in np.argwhere(bad)[0])
        joint, channel = [(name, ch) for name, chs in zip(h.names, h.channels) for ch in chs][c]
        raise MotionFileError(
            path,
            f"non-finite value {motion[f, c]} in {joint} {channel} (column {c})",
            frame=f,
            line=numbers[f],
        )


def parse_bvh_text(text: str, path: str = "<string>") -> BvhClip:
    """Parse BVH text. ``path`` only names the source in errors and in the result."""
    lines = text.lstrip("\ufeff").splitlines()  # splitlines also ends lines at CR (CRLF files)
    motion_index = _find_line(lines, 0, "MOTION")
    hierarchy_lines = lines if motion_index is None else lines[:motion_index]
    h = _parse_hierarchy(hierarchy_lines, path, has_motion=motion_index is not None)
    if motion_index is None:
        raise MotionFileError(
            path, "file truncated: no MOTION section after the HIERARCHY", line=len(lines)
        )
    width = sum(len(c) for c in h.channels)
    if width == 0:
        raise MotionFileError(
            path, "the HIERARCHY declares no channels: there is no motion to read"
        )
    frames, frame_time, start = _parse_motion_header(lines, motion_index + 1, path)
    rows, numbers = _data_rows(lines, start)
    if not rows:
        problem = f"file truncated: 'Frames:' says {frames} but no frame lines follow"
        raise MotionFileError(path, problem, line=len(lines))
    _check_row_lengths(rows, numbers, frames, width, path)
    motion = _parse_floats(rows, numbers, width, path)
    _check_finite(motion, h, numbers, path)
    return BvhClip(
        joint_names=h.names,
        parents=np.array(h.parents, dtype=np.int64),
        offsets=np.array(h.offsets, dtype=np.float64).reshape(-1, 3),
        channels=h.channels,
        frame_time=frame_time,
        motion=motion,
        path=path,
        end_sites=h.end_sites,
    )


def parse_bvh(path: str | os.PathLike) -> BvhClip:
    """Read a BVH file. Raises MotionFileError for a missing, unreadable or malformed file."""
    path = str(path)
    try:
        with open(path, encoding="utf-8", errors="replace", newline="") as f:
            text = f.read()
    except OSError as e:
        raise MotionFileError(path, f"cannot read the file ({e.strerror})") from None
    return parse_bvh_text(text, path)


# ----------------------------------------------------------------------------------------
# Forward kinematics

_AXES = np.eye(3)


def _axis_quat(axis: int, degrees: np.ndarray) -> np.ndarray:
    """(T,) degrees about X/Y/Z (axis 0/1/2) -> (T, 4) wxyz."""
    half = np.deg2rad(degrees) / 2.0
    return np.concatenate([np.cos(half)[:, None], np.sin(half)[:, None] * _AXES[axis]], axis=1)


def _local_transform(clip: BvhClip, joint: int, columns: range) -> tuple[np.ndarray, np.ndarray]:
    """Local rotation (T, 4) wxyz and translation (T, 3) file units of one joint, all frames."""
    T = clip.num_frames
    rotation = np.tile([1.0, 0.0, 0.0, 0.0], (T, 1))
    translation = np.tile(clip.offsets[joint], (T, 1))
    for name, column in zip(clip.channels[joint], columns):
        values = clip.motion[:, column]
        if name in ROTATION_CHANNELS:
            # Intrinsic: each later channel rotates about the already-rotated axes (right-multiply).
            rotation = Q.mul(rotation, _axis_quat(CHANNEL_AXIS[name], values))
        else:
            translation[:, CHANNEL_AXIS[name]] = values  # replaces the OFFSET component
    return rotation, translation


def bvh_fk(clip: BvhClip) -> tuple[np.ndarray, np.ndarray]:
    """Forward kinematics of every frame at once, in the file's frame and units.

    Returns:
        pos: (T, J, 3) joint positions, file units (LAFAN1: cm, Y-up).
        quat: (T, J, 4) wxyz world orientation of each joint's frame (unit norm; the sign is
            not canonicalised, so it is continuous in time wherever the channels are).
    """
    T, J = clip.num_frames, clip.num_joints
    pos = np.empty((T, J, 3))
    quat = np.empty((T, J, 4))
    for j, columns in enumerate(clip.channel_columns()):
        rotation, translation = _local_transform(clip, j, columns)
        p = int(clip.parents[j])
        if p >= j:
            raise ValueError(
                f"joint {j} ({clip.joint_names[j]}) has parent {p}: parents must come first"
            )
        if p < 0:
            quat[:, j], pos[:, j] = rotation, translation
        else:
            quat[:, j] = Q.mul(quat[:, p], rotation)
            pos[:, j] = pos[:, p] + Q.rotate(quat[:, p], translation)
    return pos, Q.normalize(quat)


# ----------------------------------------------------------------------------------------
# Conversion to the retargeter's HumanMotion


def is_lafan1_skeleton(joint_names: list[str]) -> bool:
    return sorted(joint_names) == sorted(LAFAN1_JOINT_NAMES)


def _snap_fps(frame_time: float) -> float:
    """1 / frame_time, snapped to a whole number within 0.01 Hz: BVH writes 6 decimals (0.033333 s is 30 fps)."""
    fps = 1.0 / frame_time
    return float(round(fps)) if abs(fps - round(fps)) < 1e-2 else fps


def to_human_motion(clip: BvhClip, name: str | None = None) -> HumanMotion:
    """Convert a Y-up centimetre BVH clip (LAFAN1) to a Z-up metre HumanMotion.

    With C = Y_UP_TO_Z_UP (x' = x, y' = -z, z' = y, a +90 degree rotation about X, det +1)
    and q_c its quaternion:
        joint_pos_w  = C pos / 100                 # (T, J, 3) metres, Z-up
        joint_quat_w = q_c * q * conj(q_c)         # (T, J, 4) wxyz
        rest_offsets = C offsets / 100             # (J, 3) metres (the root's is its file OFFSET)
    The conjugation re-expresses each joint's local frame in Z-up as well, so the converted
    rest offsets and orientations compose exactly as the file's did:
    joint_pos_w[child] = joint_pos_w[parent] + R(joint_quat_w[parent]) rest_offsets[child],
    and all-zero rotation channels give identity orientations. Bones along local +X stay along +X.
    """
    pos, quat = bvh_fk(clip)
    q_c = Q.from_matrix(Y_UP_TO_Z_UP)
    lafan = is_lafan1_skeleton(clip.joint_names)
    return HumanMotion(
        name=name if name is not None else Path(clip.path).stem,
        source_file=clip.path,
        source_format="lafan1-bvh" if lafan else "bvh",
        fps=_snap_fps(clip.frame_time),
        joint_names=list(clip.joint_names),
        parents=clip.parents.copy(),
        joint_pos_w=pos @ Y_UP_TO_Z_UP.T * CM_TO_M,
        joint_quat_w=Q.mul(Q.mul(q_c, quat), Q.conj(q_c)),
        rest_offsets=clip.offsets @ Y_UP_TO_Z_UP.T * CM_TO_M,
        meta={"frame_time": clip.frame_time, "bvh_channels": [list(c) for c in clip.channels]},
    )


# ----------------------------------------------------------------------------------------
# Writing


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


def _umask() -> int:
    mask = os.umask(0)
    os.umask(mask)
    return mask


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
    path = Path(path)
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(fd, "w", encoding="utf-8", newline="") as f:
            f.write(text)
        os.chmod(tmp, 0o666 & ~_umask())  # mkstemp makes 0600 files; give the usual permissions
        os.replace(tmp, path)
    except BaseException:
        os.unlink(tmp)
        raise


def write_clip(path: str | os.PathLike, clip: BvhClip, **format_options) -> None:
    """write_bvh for a BvhClip (keeps its End Sites)."""
    format_options.setdefault("end_sites", clip.end_sites)
    skeleton = (clip.joint_names, clip.parents, clip.offsets, clip.channels)
    write_bvh(path, *skeleton, clip.frame_time, clip.motion, **format_options)
