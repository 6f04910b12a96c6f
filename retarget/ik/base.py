"""What every IK backend implements: `IKSolver.solve(targets, fps) -> IKSolution`.

A backend solves a whole clip frame by frame: the first frame from the default pose placed on the
pelvis target, iterated to convergence; every later frame warm-started from the previous solution.
Whatever goes wrong on a frame is raised as `IKFailed`, which names the frame.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import mujoco
import numpy as np

from ..mapping import IKTargets


@dataclass(frozen=True)
class IKParams:
    """Solver settings shared by the IK backends (placo has no collision constraints and damps
    its own QP: `damping` and the fields from `collision` on act in mink only)."""

    max_iters: int = 1  # QP steps per frame after the first (see mink_backend's docstring)
    first_iters: int = 300  # QP steps allowed for the first frame
    first_dt: float = 0.01  # s of joint-speed budget per first-frame step
    tol: float = 1e-3  # stop a frame's iterations when the step's largest entry is below (rad or m)
    first_tol: float = 1e-6
    posture_weight: float = 0.05  # PostureTask cost per joint, toward the default pose
    # (joint, cost): PostureTask costs other than posture_weight. The shoulder yaw turns the upper
    # arm about itself. Near the shoulder's gimbal (roll near +-pi/2) pitch and yaw turn the arm
    # about one axis, and at the light default cost the IK trades one for the other and drifts onto
    # the Euler-equivalent branch of the same upper arm (pitch + pi, roll pi - roll, yaw + pi),
    # whose roll is pinned at its limit once the arm comes down. A twist cost keeps the small yaw.
    posture_joints: tuple[tuple[str, float], ...] = (
        ("left_shoulder_yaw_joint", 1.0),
        ("right_shoulder_yaw_joint", 1.0),
    )
    # PostureTask cost per joint toward the previous frame's solution (rad^-1): keeps a joint that
    # the bodies' targets leave free (a shoulder near its pitch-roll singularity) where it was
    previous_weight: float = 0.3
    # the IK's joint-speed budget, as a fraction of the robot's velocity limits: where the targets
    # demand more (a shoulder crossing between its pitch branches) the step saturates below the
    # limit, so a reference never asks a tracking policy for the motors' full speed
    speed_fraction: float = 0.85
    # rad, the IK's upper range of both shoulder pitches (the URDF allows 2.67). Positive pitch
    # swings the arm back; a human extends the shoulder about 60 deg (1.05 rad). Beyond, pitch only
    # opens a second branch of the pitch-roll-yaw chain: near +2.67 with roll at its range the arm
    # points sideways-down or sideways-up with a twisted upper arm, and an arm that enters it on
    # the way through the horizontal stays trapped there with both joints at their ranges (seen
    # on real dance capture, far from the keypoints)
    shoulder_pitch_max: float = 1.2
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
    # m, how far the IK's collision meshes may lie inside the URDF's (each becomes the hull of a
    # subset of its hull's vertices, motionlib.robot.hull_collision_model): MuJoCo's mesh distance
    # walks the hulls' vertex graphs, and with 100-360 vertices instead of up to 2,167 it takes
    # about half the time. A pair's distance then reads at most ~1.7x this too far (0.8 mm at
    # 0.5 mm, over a 30 s dance), inside the 3 mm margin above; the cleanup and every check
    # measure the URDF's meshes. 0: the URDF's meshes
    collision_hull_tolerance: float = 0.0005
    # Interaction mesh (mink only, ik/mink_mesh.py): cost per m of each mapped point's Laplacian
    # coordinate (its offset from its neighbours) against the uniformly scaled human's, where the
    # body is low (on the ground; `mesh_weight_upright` below); 0: no mesh at all.
    # The bodies' position costs are 2-20 per m. On the first 60 s of the shared walk4 / ground1,
    # keypoint error mm (joint jerk), quadratic mesh (mesh_huber 0): 0: 62.2 / 57.3 (203 / 164);
    # 40: 58.9 / 49.2 (229 / 152); 50: 59.0 / 48.4 (236 / 156); 60: 59.3 / 47.8 (250 / 159);
    # 60 with mesh_huber 0.08: 59.0 / 47.9 (242 / 162); and the hands' points moved to the forearm
    # (ik/mink_mesh.py, still joints): 55.4 / 46.8 (261 / 167)
    mesh_weight: float = 60.0
    # the same where the body is upright (mapping/targets.py, `low`: 0 upright, 1 on the ground;
    # mesh_weight between). Standing, the mesh draws a swinging hand towards the thigh as the
    # human's is, and the collision bounds then open the gap by turning the hand: the shared
    # walk4's first 40 s, left hand over 20 deg off its orientation target in 14% of frames at 60,
    # 3% at 30, 0.6% at 20 (keypoint error 56.2 / 56.0 / 56.3 mm); on the ground the relations
    # between hands, knees and feet are what the mesh is for (ground1's first 60 s: 46.8 mm at
    # 60, 49.2 at 30, 50.8 at 20)
    mesh_weight_upright: float = 20.0
    # m, the reach of a point's neighbourhood (its Gaussian kernel): 0.25-0.4 trade the walk
    # (58.8-60.2 mm at 60) against the ground routine (48.4-46.1)
    mesh_sigma: float = 0.3
    # m, a point's residual beyond which its mesh cost grows linearly, not quadratically (Huber):
    # a relation the G1 cannot keep (arms overhead) stops bending the rest of the body after it.
    # benchmarks/retarget_real.py, all 32 variants (the hands' points still on the hands),
    # keypoint error mm of the arms-overhead dance / obstacles (mesh off: 64.6 / 66.4): 0
    # (quadratic): 70.6 / 74.9; 0.05: 61.3 / 64.3; 0.08: 60.9 / 66.5; 0.1: 62.0 / 66.7.
    # Planted-foot slide on ground1 (off: 1.92 cm/s): 0.05: 2.26, 0.08: 1.96, 0.1: 1.94 (one
    # landing at 152 s decides it: 3.8 vs 6.4 cm/s over its 5 s); with the forearm points
    # 0.06 / 0.08 / 0.1: 2.20 / 2.03 / 2.05
    mesh_huber: float = 0.08
    # hinges the mesh does not move (ik/mink_mesh.py: it swung the wrists to reach the hands);
    # the points below them move to the topmost one's anchor (the hands' to the wrist roll)
    mesh_still_joints: tuple[str, ...] = tuple(
        f"{side}_wrist_{axis}_joint"
        for side in ("left", "right")
        for axis in ("roll", "pitch", "yaw")
    )
    backtracks: int = 4  # step halvings allowed where a step sinks a self-collision pair
    # Rejoining a limb caught on another branch (mink only, ik/mink_rejoin.py):
    rejoin: bool = True  # False: never re-seed
    # the legs too: their feet's targets hold them on their branch, and on the shared clips a
    # knee is up to 0.19 m off its target on the right one (its re-seeds cost IK time only)
    rejoin_legs: bool = False
    # m: a limb whose tracked bodies stay farther than this from their targets is off (on the
    # shared LAFAN1 clips no arm body is ever 0.15 m off; one caught overhead is 0.25-0.5 m off)
    rejoin_error: float = 0.18
    rejoin_after: float = 0.2  # s off before the limb is re-seeded ...
    rejoin_retry: float = 0.5  # ... and again every so many s while it stays off
    rejoin_iters: int = 40  # first-frame QP steps from each seed
    rejoin_gain: float = 0.5  # the best re-seed wins below this fraction of the limb's cost,
    # and only on another branch: some joint this far (rad) from the limb's (an arm caught
    # overhead is about pi off; one that lags behind a fast human arm is near and catches up)
    rejoin_branch: float = 1.0
    # posture cost (per rad; the bodies' are 5 per m) that pulls the limb to the re-seed ...
    rejoin_weight: float = 10.0
    rejoin_reach: float = 0.2  # rad: ... until every joint is this close ...
    rejoin_max: float = 0.5  # s: ... or for at most this long
    # the seeds: the default pose with joints (names ending so) changed: none, and the arms
    # raised forward to 160 deg (shoulder pitch -2.8 rad), the branch that reaches overhead
    rejoin_seeds: tuple[tuple[tuple[str, float], ...], ...] = (
        (),
        (("shoulder_pitch_joint", -2.8),),
    )

    def upper_ranges(self) -> dict[str, float]:
        """Joint -> the IK's upper range (rad), where it is narrower than the URDF's."""
        return {f"{s}_shoulder_pitch_joint": self.shoulder_pitch_max for s in ("left", "right")}


def extrapolate_root(q1: np.ndarray, q0: np.ndarray) -> np.ndarray:
    """Constant-velocity root pose (7,) from the last two qpos (nq,): position 2 p1 - p0, and the
    rotation from q0 to q1 applied once more (wxyz). Backends warm-start a frame from the previous
    solution with this root (a rigid motion of the whole robot, which changes no self-collision
    distance)."""
    g = 2.0 * q1[:7] - q0[:7]
    # one frame's quaternions: MuJoCo's C products, ~50x faster than the batched numpy ones
    step, conj, quat = np.empty(4), np.empty(4), np.empty(4)
    mujoco.mju_negQuat(conj, q0[3:7])
    mujoco.mju_mulQuat(step, q1[3:7], conj)
    mujoco.mju_mulQuat(quat, step, q1[3:7])
    mujoco.mju_normalize4(quat)
    g[3:7] = quat
    return g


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
