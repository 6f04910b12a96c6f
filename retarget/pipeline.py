"""One clip from HumanMotion to RobotTrajectory: source cleaning -> targets -> IK -> cleanup ->
quality report.

The report joins the retargeter's own figures (post/quality.py) and the independent fidelity
figures (post/fidelity.py: the definitions a checker outside Stubborn would use).

A `Retargeter` holds everything that is expensive to build (robot geometry, one IK solver per body
map, the collision scanner) and is reused for every clip a process handles.
"""

from __future__ import annotations

import copy
import time
from dataclasses import dataclass, field, replace

import mujoco
import numpy as np

from ..motionlib.robot import robot_geometry, urdf_collision_model
from ..motionlib.trajectory import RobotTrajectory
from .ik import IKFailed, IKParams, IKSolver, MinkIK, PlacoIK
from .io import HumanMotion, MotionFileError, SourceCleanParams, clean_source
from .mapping import (
    BodyMap,
    CalibrationParams,
    ContactParams,
    LowTrunkParams,
    SupportParams,
    blend_frames,
    body_map_for,
    build_targets,
    load_body_map,
)
from .post import (
    CleanupParams,
    CollisionScanner,
    FidelityParams,
    GeometryScanner,
    LegReplanter,
    cleanup,
    fidelity_report,
    keypoints_for,
    quality_report,
    resample_held,
)

SOLVERS = ("mink", "placo")


@dataclass(frozen=True)
class RetargetConfig:
    """solver: "mink" or "placo"; body_map: map name or toml path (None: by source format);
    max_ik_fps: sources faster than this (AMASS at 100-250 Hz) are decimated by a whole factor
    before the IK, which then runs at 50-60 Hz; the library resamples to its own rate anyway."""

    solver: str = "mink"
    body_map: str | None = None
    max_ik_fps: float = 60.0
    source: SourceCleanParams = field(default_factory=SourceCleanParams)  # glitch repair
    ik: IKParams = field(default_factory=IKParams)
    contact: ContactParams = field(default_factory=ContactParams)
    calibration: CalibrationParams = field(default_factory=CalibrationParams)
    support: SupportParams = field(default_factory=SupportParams)  # boxes the human stands on
    low_trunk: LowTrunkParams = field(default_factory=LowTrunkParams)  # trunk weight when low
    cleanup: CleanupParams = field(default_factory=CleanupParams)
    fidelity: FidelityParams = field(default_factory=FidelityParams)


def decimate(human: HumanMotion, max_fps: float) -> HumanMotion:
    """Every n-th frame, n the smallest whole factor that brings the rate to max_fps or below."""
    factor = int(np.ceil(human.fps / max_fps - 1e-9))
    if factor <= 1:
        return human
    return replace(
        human,
        fps=human.fps / factor,
        joint_pos_w=human.joint_pos_w[::factor],
        joint_quat_w=human.joint_quat_w[::factor],
    )


def _floor_model(robot) -> mujoco.MjModel:
    """The URDF's collision geometry against the floor only: the cleanup lifts the robot out of the
    floor by what a mesh check measures, and scans no self-collision pair on the way."""
    model = copy.deepcopy(urdf_collision_model(robot.cfg))
    model.geom_contype[model.geom_bodyid > 0] = 0
    return model


class IKError(MotionFileError):
    """The IK failed on a frame of a clip."""


class Retargeter:
    def __init__(self, config: RetargetConfig = RetargetConfig()):
        if config.solver not in SOLVERS:
            raise ValueError(f"unknown solver {config.solver!r}; choose from {', '.join(SOLVERS)}")
        self.config = config
        self.robot = robot_geometry()
        self.scanner = CollisionScanner(self.robot, _floor_model(self.robot))
        # every body pair that may collide, on the same geometry (the cleanup's self check)
        self.self_scanner = CollisionScanner(self.robot, urdf_collision_model(self.robot.cfg))
        self.replant = LegReplanter(self.robot, config.cleanup.replant)
        self._maps: dict[str, BodyMap] = {}
        self._solvers: dict[str, IKSolver] = {}
        self._geometry: GeometryScanner | None = None  # built on first use (compiles the meshes)

    def body_map(self, human: HumanMotion) -> BodyMap:
        key = self.config.body_map or body_map_for(human.source_format)
        if key not in self._maps:
            self._maps[key] = load_body_map(key)
        return self._maps[key]

    def _solver(self, bmap: BodyMap) -> IKSolver:
        key = str(bmap.path)
        if key not in self._solvers:
            bodies = tuple(b.robot for b in bmap.bodies)
            backend = PlacoIK if self.config.solver == "placo" else MinkIK
            self._solvers[key] = backend(self.robot, bodies, self.config.ik)
        return self._solvers[key]

    def retarget(
        self, human: HumanMotion, fps: float | None = None
    ) -> tuple[RobotTrajectory, dict[str, float]]:
        """The cleaned robot trajectory (quality report attached) and stage times (s). The
        fidelity figures compare it with the source as repaired (`io/cleaning.py`); how much was
        repaired is in the report (source_repaired_frames, source_repaired_joints).

        fps: the rate of the returned trajectory (the library's), resampled with the planted
        feet held (`post/resample.py`); None: the IK's rate (the source's, at most max_ik_fps).
        The quality report is of the IK's frames, the fidelity figures of the returned ones."""
        times = {}
        t0 = time.perf_counter()
        # glitches are found at the source rate, before decimation drops frames around them
        human, repairs = clean_source(human, self.config.source)
        source_fps = human.fps
        human = decimate(human, self.config.max_ik_fps)
        start_s = human.source_range_s[0] if human.source_range_s else 0.0
        source_range_s = (start_s, start_s + (human.num_frames - 1) / human.fps)
        bmap = self.body_map(human)
        cfg = self.config
        targets = build_targets(
            human, bmap, self.robot, cfg.contact, cfg.calibration, cfg.support, cfg.low_trunk
        )
        t1 = time.perf_counter()
        try:
            qpos = self._solver(bmap).solve(targets, human.fps).qpos
        except IKFailed as exc:
            cause = exc.cause
            problem = f"IK failed ({type(cause).__name__}: {cause})"
            raise IKError(human.source_file, problem, frame=exc.frame) from cause
        if not np.isfinite(qpos).all():
            frame = int(np.argmax(~np.isfinite(qpos).all(axis=1)))
            raise IKError(human.source_file, "IK produced NaN/Inf", frame=frame)
        t2 = time.perf_counter()
        blend = blend_frames(self.config.contact, human.fps)
        qpos, lift = cleanup(
            qpos,
            targets,
            self.robot,
            self.scanner,
            self.replant,
            human.fps,
            self.config.cleanup,
            blend,
            self.self_scanner,
        )
        t3 = time.perf_counter()
        quality = quality_report(qpos, targets, self.robot, human.fps, lift, fk=self.replant.fk)
        quality.update(repairs.figures())
        traj = RobotTrajectory(
            name=human.name,
            fps=human.fps,
            root_pos=qpos[:, :3].copy(),
            root_quat=qpos[:, 3:7].copy(),
            joint_pos=qpos[:, self.robot.joint_qpos].copy(),
            source_file=human.source_file,
            source_format=human.source_format,
            source_range_s=source_range_s,
            source_fps=source_fps,
            quality=quality,
            # support above the floor and the scaled source skeleton, for the library (schema 2)
            flat_ground=targets.support.flat_ground.copy(),
            support_boxes=[b.to_dict() for b in targets.support.boxes],
            source_keypoints=targets.source_keypoints,
            source_keypoint_names=targets.source_keypoint_names,
        )
        if fps is not None:
            traj = resample_held(traj, fps, targets.anchor_state, self.robot, self.replant.fk)
        traj.quality.update(self.fidelity(human, traj))
        times.update(targets=t1 - t0, ik=t2 - t1, cleanup=t3 - t2, quality=time.perf_counter() - t3)
        return traj, times

    def fidelity(self, human: HumanMotion, traj: RobotTrajectory) -> dict[str, float]:
        """The independent fidelity figures (post/fidelity.py) of a clip; none when the source
        skeleton lacks the keypoint joints (a custom body map's skeleton)."""
        keypoints = keypoints_for(human.source_format)
        needed = {*keypoints.human, *(j for side in keypoints.feet.values() for j in side[:2])}
        if not needed <= set(human.joint_names):
            return {}
        if self._geometry is None:  # the robot bodies it reads are the same for every source format
            self._geometry = GeometryScanner(keypoints, self.robot.cfg)
        return fidelity_report(human, traj, self._geometry, keypoints, self.config.fidelity)
