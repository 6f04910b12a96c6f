"""The BVH reader: any joint hierarchy, any per-joint channel order, End Sites, tabs or spaces,
CRLF line endings. Every problem raises ``MotionFileError`` naming the file, the line (from 1)
and, in the MOTION data, the frame (from 0).
"""

from __future__ import annotations

import os
import warnings
from dataclasses import dataclass, field

import numpy as np

from ..human import MotionFileError
from .clip import CHANNEL_AXIS, POSITION_CHANNELS, ROTATION_CHANNELS, BvhClip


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
