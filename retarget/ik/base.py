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
    # keep every body pair that may collide apart (all but a body and its nearest ancestor with
    # collision geometry, on the URDF's own geometry); False: the floor constraint only
    collision: bool = True
    # m, minimum distance kept between two robot geoms: a little slack for the cleanup's changes,
    # not more (on LAFAN1 dance1, 4-5 mm hold an arm back from the path a swing takes past the
    # torso, and the arm stays on its flipped branch for 30 s)
    collision_margin: float = 0.003
    collision_gain: float = 0.5  # fraction of the gap to a collision one step may close
    floor_detect: float = 0.05  # m, height below which a robot geom is kept off the floor
    # m, distance below which a pair becomes a constraint: more than a hand moves relative to the
    # body in one step, so that no step crosses a geom between two linearisations (the backtracking
    # of a sinking step catches the rest); on LAFAN1, 0.06 keeps the same mesh self-collision
    # figures as 0.15 for less than half the IK time
    collision_detect: float = 0.06
    backtracks: int = 4  # step halvings allowed where a step sinks a self-collision pair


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
