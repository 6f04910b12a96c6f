"""What every IK backend implements: `IKSolver.solve(targets, fps) -> IKSolution`.

A backend solves a whole clip frame by frame: the first frame from the default pose placed on the
pelvis target, iterated to convergence; every later frame warm-started from the previous solution.
Whatever goes wrong on a frame is raised as `IKFailed`, which names the frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from ..mapping import IKTargets


def _avoided_pairs() -> tuple[tuple[str, str], ...]:
    """The body pairs real motion capture brings into contact (measured on LAFAN1 with the URDF's
    collision meshes): hands and forearms against the pelvis, hips, thighs, torso, head and the
    other hand; the upper arms against the torso and, crouching, the thigh; leg against leg; thigh,
    knee and foot against the pelvis and the hip. Every pair that may collide costs about 3x the
    IK time (mostly pairs that never meet)."""
    pairs = []
    for s, o in (("left", "right"), ("right", "left")):
        hand = (
            f"{s}_elbow_link",
            f"{s}_wrist_roll_link",
            f"{s}_wrist_pitch_link",
            f"{s}_wrist_yaw_link",
        )
        near = (
            "pelvis_contour_link",
            f"{s}_hip_pitch_link",
            f"{s}_hip_roll_link",
            f"{s}_hip_yaw_link",
            f"{s}_knee_link",
            "torso_link",
        )
        pairs += [(h, t) for h in hand for t in near]
        pairs += [
            (f"{s}_shoulder_yaw_link", t)
            for t in (f"{s}_hip_yaw_link", f"{s}_hip_roll_link", f"{s}_knee_link")
        ]
        pairs += [(h, f"{o}_wrist_yaw_link") for h in hand[1:3]] + [
            (f"{s}_wrist_yaw_link", f"{o}_wrist_yaw_link")
        ]
        pairs += [
            (f"{s}_wrist_yaw_link", "head_link"),
            (f"{s}_shoulder_yaw_link", "torso_link"),
            (f"{s}_ankle_pitch_link", f"{o}_knee_link"),
            (f"{s}_ankle_roll_link", f"{o}_knee_link"),
            (f"{s}_hip_roll_link", "pelvis_contour_link"),
            (f"{s}_knee_link", "pelvis_contour_link"),
            (f"{s}_ankle_roll_link", f"{s}_hip_roll_link"),
            (f"{s}_ankle_pitch_link", f"{s}_hip_roll_link"),
        ]
    pairs += [("left_knee_link", "right_knee_link"), ("left_hip_yaw_link", "right_hip_yaw_link")]
    return tuple(pairs)


@dataclass(frozen=True)
class IKParams:
    """Solver settings shared by the IK backends."""

    max_iters: int = 1  # QP steps per frame after the first (see mink_backend's docstring)
    first_iters: int = 300  # QP steps allowed for the first frame
    first_dt: float = 0.01  # s of joint-speed budget per first-frame step
    tol: float = 1e-3  # stop a frame's iterations when the step's largest entry is below (rad or m)
    first_tol: float = 1e-6
    posture_weight: float = 0.05  # PostureTask cost per joint
    damping: float = 1e-3  # Levenberg-Marquardt damping of the QP
    collision: bool = True
    collision_margin: float = 0.005  # m, minimum distance kept between paired geoms
    collision_gain: float = 0.5  # fraction of the gap to a collision one step may close
    floor_detect: float = 0.05  # m, sole height below which a foot sphere is kept off the floor
    # (and the distance below which a robot geom is kept out of a support box)
    support_boxes: int = 8  # support boxes (mapping/support.py) one frame avoids, 0: none (the
    # model holds motionlib.robot.BOX_POOL = 8 of them)
    support_box_depth: float = 0.2  # m a box reaches below the floor (only its top and sides act)
    support_box_release: float = 0.01  # m: a geom deeper inside a box is left free (mink_boxes)
    # m, distance below which a pair becomes a constraint: more than a hand moves relative to the
    # body in one step, so that no step crosses a geom between two linearisations (the backtracking
    # of a sinking step catches the rest); on LAFAN1, 0.06 keeps the same mesh self-collision
    # figures as 0.15 for less than half the IK time
    collision_detect: float = 0.06
    backtracks: int = 4  # step halvings allowed where a step sinks a self-collision pair
    # body pairs kept apart (on the URDF's collision geometry); empty: every pair that may collide
    collision_bodies: tuple[tuple[str, str], ...] = _avoided_pairs()


@dataclass(frozen=True)
class IKSolution:
    """qpos (T, nq): MuJoCo layout, root position m, root quaternion wxyz, joints rad.
    first_frame_iters: QP steps on frame 0; iterations: QP steps on all later frames."""

    qpos: np.ndarray
    first_frame_iters: int
    iterations: int


class IKFailed(RuntimeError):
    """The solver failed on `frame` of a clip; `cause` is what was raised there."""

    def __init__(self, frame: int, cause: BaseException):
        super().__init__(f"frame {frame}: {type(cause).__name__}: {cause}")
        self.frame = frame
        self.cause = cause


class IKSolver(Protocol):
    """An IK backend, built once per robot and body list and reused for every clip."""

    params: IKParams

    def solve(self, targets: IKTargets, fps: float) -> IKSolution:
        """Solve every frame of `targets` (sampled at `fps` Hz); raises IKFailed."""
        ...
