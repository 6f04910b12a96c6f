"""Source cleaning: motion no human can make, found on the parsed source and repaired before the IK.

Motion capture leaves glitches: a solver picks the wrong of two fits and a joint's frame turns
half a turn for a frame or two, a marker swaps or jumps away and back. The IK follows them: one
such frame throws a robot limb through half a turn and back at many times its velocity limit, and
the cleanup's filters then smear it over a second. Found on the source's joint poses:

- rotation spikes: a joint's local rotation (in its parent's frame; the root's world rotation)
  leaves its track faster than `max_angular_speed` and comes back as fast within
  `max_glitch_s`, the frames on either side of the run being within `max_angular_speed` of each
  other. A fast real motion does not come back to where it was: it is left alone.
- root translation spikes: the same for the root's world position and `max_root_speed`.
- bone jumps: a joint whose offset in its parent's frame is more than `bone_tolerance` from its
  median over the clip (BVH and SMPL skeletons have rigid bones, fixed in their parent's
  frame): over the run of such frames, the one of the bone's two joints that leaves its path
  (`displaced_joints`) is displaced. A marker jump that keeps the bone's length is one too.

Repair: per run of bad frames of a joint, its local rotation is slerped, its local offset (its
position in the parent's frame) interpolated linearly, between the nearest good frames on either
side (a run at a clip end holds the nearest good frame), and the world poses of the repaired
frames are recomposed down the tree; a displaced joint's children keep their world positions.
Frames with nothing to repair keep their values bit for bit, and a clip with nothing to repair
is returned as it came. A spike touching the first or last frame has no good frame on one side
to tell it from the motion and is not repaired.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from ...motionlib import quat as Q
from .human import HumanMotion, local_pose, world_pose


@dataclass(frozen=True)
class SourceCleanParams:
    """What counts as impossible (module docstring); `repair` False leaves every source as read."""

    repair: bool = True
    # rad/s. The fastest joint rotations measured in people are elbow extension in baseball
    # pitching, 2300-2500 deg/s = 40-44 rad/s (Fleisig et al. 1995, Am J Sports Med 23:233), and
    # a kick's knee extension, ~30 rad/s (Lees & Nolan 1998, J Sports Sci 16:211); a half-turn
    # flip for one frame is pi * fps = 94 rad/s at 30 fps. The spike rule (out and back) keeps
    # real fast motion safe even near the threshold.
    max_angular_speed: float = 40.0
    # m/s of the root (pelvis): the fastest sprint on record peaks at 12.3 m/s (Bolt, Berlin
    # 2009; Graubner & Nixdorf 2011, New Studies in Athletics 26:19).
    max_root_speed: float = 15.0
    # m: skin-marker soft-tissue artefacts move markers 1-3 cm against the bone (Leardini et al.
    # 2005, Gait & Posture 21:212); a solved skeleton's bones are rigid, so 5 cm is a jump.
    bone_tolerance: float = 0.05
    max_glitch_s: float = 0.1  # s, longest spike repaired: 3 frames at 30 fps, 12 at 120 Hz


@dataclass
class SourceRepairs:
    """What `clean_source` repaired: runs of (joint name, kind "rotation" / "position", first
    frame, last frame), source frames; frames: (T,) bool frames with any repair."""

    frames: np.ndarray
    runs: list[tuple[str, str, int, int]] = field(default_factory=list)

    def figures(self) -> dict[str, float]:
        """The quality report's counts: frames with any repair, distinct joints repaired."""
        return {
            "source_repaired_frames": float(self.frames.sum()),
            "source_repaired_joints": float(len({joint for joint, *_ in self.runs})),
        }


def angle_between(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(...,) rad rotation angle between quaternions a and b (..., 4) wxyz, either sign."""
    return 2.0 * np.arccos(np.clip(np.abs(np.sum(a * b, axis=-1)), 0.0, 1.0))


def spikes(distance, T: int, fps: float, max_speed: float, max_run: int) -> np.ndarray:
    """(T, J) bool: frames t+1..t+k (k <= max_run) of a track that leaves frame t faster than
    max_speed, comes back as fast at t+k+1, and whose frames t and t+k+1 are within max_speed
    of each other. distance(k) gives (T-k, J) distances between frames i and i+k."""
    jump = distance(1) * fps > max_speed  # (T-1, J) the step from frame i to i+1
    bad = np.zeros((T, jump.shape[1]), bool)
    for k in range(1, max_run + 1):
        n = T - k - 1  # starts t with a frame t+k+1 after the run
        if n <= 0:
            break
        back = distance(k + 1) * fps / (k + 1) <= max_speed  # (n, J)
        start = jump[:n] & jump[k : k + n] & back
        for i in range(1, k + 1):
            bad[i : i + n] |= start
    return bad


def displaced_joints(
    pos: np.ndarray, offset: np.ndarray, parents: np.ndarray, tolerance: float
) -> np.ndarray:
    """(T, J) bool joints displaced off their bones: over each run of frames where a joint's
    offset in its parent's frame (`local_pose`, (T, J, 3) m) is more than tolerance from its
    median, the one of the two joints that strays further from the straight line between its
    world positions pos (T, J, 3) m just before and just after the run (the other moves on with
    the body)."""
    T, J = pos.shape[:2]
    displaced = np.zeros((T, J), bool)
    for c in np.flatnonzero(parents >= 0):
        p = parents[c]
        off = np.linalg.norm(offset[:, c] - np.median(offset[:, c], axis=0), axis=-1)  # (T,) m
        for first, last in _runs(off > tolerance):
            frames, a, b, s = _bracket(first, last, T)
            stray = [
                np.linalg.norm(
                    pos[frames, j] - pos[a, j] - (pos[b, j] - pos[a, j]) * s[:, None], axis=-1
                ).max()
                for j in (c, p)
            ]
            displaced[frames, c if stray[0] >= stray[1] else p] = True
    return displaced


def _runs(mask: np.ndarray) -> list[tuple[int, int]]:
    """[first, last] frame pairs of the runs of True in mask (T,)."""
    edges = np.flatnonzero(np.diff(np.concatenate([[0], mask.astype(np.int8), [0]])))
    return [(int(a), int(b) - 1) for a, b in edges.reshape(-1, 2)]


def _bracket(first: int, last: int, T: int) -> tuple[np.ndarray, ...]:
    """Frames first..last (n,), the good frames before and after them (n,) each (the other one at
    a clip end), and the interpolation fraction (n,) between those two."""
    frames = np.arange(first, last + 1)
    before, after = first - 1, last + 1
    if before < 0:
        before = after
    if after >= T:
        after = before
    span = max(after - before, 1)
    return (
        frames,
        np.full(len(frames), before),
        np.full(len(frames), after),
        (frames - before) / span,
    )


def clean_source(
    human: HumanMotion, params: SourceCleanParams = SourceCleanParams()
) -> tuple[HumanMotion, SourceRepairs]:
    """`human` with its impossible frames repaired (module docstring), and what was repaired."""
    T, J = human.joint_pos_w.shape[:2]
    none = SourceRepairs(np.zeros(T, bool))
    if not params.repair or T < 3:
        return human, none
    q_local, offset = local_pose(human)
    max_run = max(1, int(round(params.max_glitch_s * human.fps)))
    rotation = spikes(
        lambda k: angle_between(q_local[k:], q_local[:-k]),
        T,
        human.fps,
        params.max_angular_speed,
        max_run,
    )
    root = human.parents < 0
    position = np.zeros((T, J), bool)
    position[:, root] = spikes(
        lambda k: np.linalg.norm(offset[k:, root] - offset[:-k, root], axis=-1),
        T,
        human.fps,
        params.max_root_speed,
        max_run,
    )
    displaced = displaced_joints(human.joint_pos_w, offset, human.parents, params.bone_tolerance)
    position |= displaced
    repaired = (rotation | position).any(axis=1)
    if not repaired.any():
        return human, none

    runs = []
    q_new, offset_new = q_local.copy(), offset.copy()
    for kind, mask in (("rotation", rotation), ("position", position)):
        for j in np.flatnonzero(mask.any(axis=0)):
            for first, last in _runs(mask[:, j]):
                frames, a, b, s = _bracket(first, last, T)
                if kind == "rotation":
                    q_new[frames, j] = Q.slerp(q_local[a, j], q_local[b, j], s)
                else:
                    offset_new[frames, j] = (
                        offset[a, j] + (offset[b, j] - offset[a, j]) * s[:, None]
                    )
                runs.append((human.joint_names[j], kind, first, last))
    # A displaced joint's children stay where they were: their offsets from its repaired place.
    for j in np.flatnonzero(displaced.any(axis=0)):
        t = np.flatnonzero(displaced[:, j])
        p = human.parents[j]
        moved = (
            offset_new[t, j]
            if p < 0
            else human.joint_pos_w[t, p] + Q.rotate(human.joint_quat_w[t, p], offset_new[t, j])
        )
        for c in np.flatnonzero(human.parents == j):
            offset_new[t, c] = Q.rotate(
                Q.conj(human.joint_quat_w[t, j]), human.joint_pos_w[t, c] - moved
            )
    pos, quat = human.joint_pos_w.copy(), human.joint_quat_w.copy()
    pos[repaired], quat[repaired] = world_pose(human.parents, q_new[repaired], offset_new[repaired])
    return replace(human, joint_pos_w=pos, joint_quat_w=quat), SourceRepairs(repaired, runs)
