"""Evaluating a checkpoint (what ``stubborn eval`` and ``stubborn play`` call): the nominal
rollouts of :mod:`stubborn.trainer.eval.rollout` and, if asked, the push and fallen-start tests,
into an :class:`~stubborn.trainer.eval.report.EvalReport`; and the reference drawn as the policy
tracks it (:func:`ghost_qpos`). At the top of the package beside :mod:`.train`: it reads
checkpoints (``rl``) and runs the evaluation (``eval``).
"""

from __future__ import annotations

from pathlib import Path

import torch

from ..motionlib.library import LibraryError, MotionLibrary
from ..motionlib.robot import load_robot_config
from .eval.recovery import FallenTest, PushTest
from .eval.report import SUCCESS_HEIGHT, EvalReport
from .eval.rollout import Evaluator
from .rl.checkpoint import check_compatible, inference_policy, read_checkpoint
from .rl.config import TrainCfg, from_dict
from .torch_math import quat_from_yaw, quat_mul, quat_rotate, yaw_from_quat


def evaluate_checkpoint(
    checkpoint: str | Path,
    motions: str | Path | None = None,
    *,
    clips: list[str] | None = None,
    push: PushTest | None = None,
    fallen: FallenTest | None = None,
    num_envs: int = 256,
    threads: int | None = None,
    device: str = "cpu",
    backend: str = "auto",
    success_height: float = SUCCESS_HEIGHT,
    record: bool = False,
    verify: bool = True,
    terrain: bool | None = None,
) -> EvalReport:
    """Evaluate a checkpoint's deterministic policy on a library (default the one it was trained
    on), all clips or the named ones: the nominal rollouts and, if asked, the push and fallen-start
    tests; see the module docstring for what is measured. ``backend`` is the physics (``auto``:
    MuJoCo Warp on a CUDA ``device``, MuJoCo on the CPU otherwise), whatever the policy was trained
    with: a policy trained on the GPU is judged on a CPU-only machine with CPU MuJoCo, not with
    Warp's slow CPU device. ``terrain`` True / False puts each clip's support boxes in the physics
    or not (``env.terrain.enabled``); None: as the policy was trained."""
    robot = load_robot_config()
    state = read_checkpoint(checkpoint, robot)
    if motions is None:
        motions = Path(state["library_path"])
        if not motions.exists():
            raise FileNotFoundError(
                f"{checkpoint} was trained on {motions}, which is not there: pass --motions"
            )
    motions = Path(motions)
    header = MotionLibrary.open(motions, fields=())
    if header.fingerprint != state["library_fingerprint"]:
        raise LibraryError(
            motions,
            f"was written for robot {header.fingerprint}; the policy {checkpoint} was "
            f"trained on motions of robot {state['library_fingerprint']}",
        )
    names = [c.name for c in header.clips]
    clip_ids = None if not clips else [names.index(header.clip(name).name) for name in clips]
    n_clips = len(header.clips) if clip_ids is None else len(clip_ids)
    n_trials = n_clips * max(1, push.trials if push else 1, fallen.trials if fallen else 1)
    cfg = from_dict(TrainCfg, state["config"])
    cfg.env.verify_library = verify
    cfg.env.backend = backend
    if terrain is not None:
        cfg.env.terrain.enabled = terrain
    evaluator = Evaluator(
        cfg.env,
        str(motions),
        max(1, min(num_envs, n_trials)),
        threads=threads,
        success_height=success_height,
        device=device,
    )
    check_compatible(state, evaluator.env, checkpoint, same_library=False)
    policy = inference_policy(state, device)
    results, trajectories, env_steps, wall = evaluator.run(
        policy, clip_ids, record=record and push is None
    )
    report = EvalReport(
        str(checkpoint),
        str(motions),
        results,
        push,
        success_height,
        wall,
        env_steps,
        fallen=fallen,
        trajectories=trajectories,
    )
    terrain = evaluator.env.terrain
    if terrain.enabled:
        ids = range(len(header.clips)) if clip_ids is None else clip_ids
        report.terrain = {header.clips[i].name: terrain.boxes(i) for i in ids}
    if push is not None:
        trials, skipped, traj, steps, secs = evaluator.run_push(
            policy, push, clip_ids, record=record
        )
        if not trials:
            raise ValueError(
                f"{motions}: no clip is long enough for the push test ({', '.join(skipped)}); "
                f"a clip needs {push.requirement(evaluator.env.step_dt)}"
            )
        report.push_trials, report.skipped["push"], report.trajectories = trials, skipped, traj
        report.env_steps, report.wall_s = report.env_steps + steps, report.wall_s + secs
    if fallen is not None:
        trials, skipped, steps, secs = evaluator.run_fallen(policy, fallen, clip_ids)
        if not trials:
            raise ValueError(
                f"{motions}: no clip is long enough for the fallen-start test "
                f"({', '.join(skipped)}); "
                f"a clip needs at least {fallen.min_window_s + evaluator.env.step_dt:g} s"
            )
        report.fallen_trials, report.skipped["fallen"] = trials, skipped
        report.env_steps, report.wall_s = report.env_steps + steps, report.wall_s + secs
    return report


def ghost_qpos(
    robot_qpos: torch.Tensor, ref_qpos: torch.Tensor, lateral_offset: float = 0.0
) -> torch.Tensor:
    """The reference as the policy tracks it, for drawing: (T, nq) qpos of the reference moved to
    the robot's pelvis (x, y) and heading (yaw), keeping its own height, tilt and joints, then
    ``lateral_offset`` m to the robot's left. Its bodies in the yaw-aligned root frame are the
    reference's, so what the picture shows apart is what MPBPE measures."""
    psi, psi_ref = yaw_from_quat(robot_qpos[:, 3:7]), yaw_from_quat(ref_qpos[:, 3:7])
    turn = quat_from_yaw(psi - psi_ref)
    pos = torch.cat([robot_qpos[:, :2], ref_qpos[:, 2:3]], dim=1)
    left = torch.tensor([0.0, lateral_offset, 0.0]).expand_as(pos)
    pos = pos + quat_rotate(quat_from_yaw(psi), left)
    return torch.cat([pos, quat_mul(turn, ref_qpos[:, 3:7]), ref_qpos[:, 7:]], dim=1)
