"""ONNX export of a tracking policy for deployment, with the metadata BeyondMimic/mjlab stacks read.

The graph maps ``obs`` (batch, D) float32, the actor observation of
:mod:`stubborn.trainer.env.observations` (terms and order in the ``observation_names`` /
``observation_dims`` metadata; D = 157 for the default proprioceptive layout), to ``actions``
(batch, 29), the deterministic action (the Gaussian's mean); joint position targets are
``default_joint_pos + action_scale * actions`` (metadata ``action_offset`` "default"), or the
reference motion's joint positions at the frame being stepped to ``+ action_scale * actions``
("reference": a residual policy), tracked by PD gains ``joint_stiffness`` / ``joint_damping``.
The observation normalizer is folded into the first linear layer, so the graph is a plain MLP
(Gemm / Elu) fed with raw observations.

Metadata (``metadata_props``; lists are comma-separated, as mjlab writes them):

    joint_names, joint_stiffness (N m/rad), joint_damping (N m s/rad), default_joint_pos (rad),
    action_scale (rad per unit action), observation_names, anchor_body_name, body_names (the tracked
    bodies), command_names ("motion"), run_path (the checkpoint's file name), and Stubborn's own:
    observation_dims (sizes of observation_names' terms), observation_layout ("proprioceptive":
    the actor reads joint encoders, IMU, last action and the reference only; "privileged": it also
    reads observation_privileged_terms, which need a state estimator, e.g. anchor_pos and the
    world root height), root_body_name, robot_fingerprint, policy_dt (s), iteration (PPO
    iterations of the checkpoint), action_offset ("default" or "reference", above), terrain
    ("off": trained on a flat floor; "library": with each clip's support boxes from the library
    in its physics, :mod:`stubborn.trainer.env.terrain`) and terrain_box_margin (m the stored
    box footprints were shrunk by).

That is everything a deployment stack needs besides the robot model: :mod:`stubborn.trainer.eval.sim2sim`
runs a policy from this file and its metadata alone.

Stubborn's observation terms are named after what they are, not after mjlab's terms: ``anchor_pos``
and ``anchor_ori`` are taken in the yaw-aligned root frames (drift invariant), which mjlab's
``motion_anchor_pos_b`` / ``motion_anchor_ori_b`` are not, so a stack must compute them as the env
module documents.
"""

from __future__ import annotations

import copy
import logging
import warnings
from pathlib import Path

import onnx
import torch
from rsl_rl.modules import EmpiricalNormalization

from ...motionlib.files import atomic_write
from ...motionlib.robot import RobotConfig, load_robot_config
from ..env.observations import Dims, layout_kind
from .checkpoint import checkpoint_config, inference_policy, read_checkpoint


def fold_normalizer(onnx_module: torch.nn.Module) -> torch.nn.Module:
    """A copy of rsl-rl's ONNX wrapper (``MLPModel.as_onnx``) with its observation normalizer
    (x - mean) / (std + eps) folded into the first linear layer:
    W' = W diag(1 / (std + eps)), b' = b - W' mean (computed in float64)."""
    module = copy.deepcopy(onnx_module)
    norm = module.obs_normalizer
    if isinstance(norm, EmpiricalNormalization):
        first = module.mlp[0]
        if not isinstance(first, torch.nn.Linear):
            raise TypeError(f"cannot fold the normalizer into a {type(first).__name__}")
        inv = 1.0 / (norm.std.double() + norm.eps)
        weight = first.weight.double() * inv
        bias = first.bias.double() - weight @ norm.mean.double()
        with torch.no_grad():
            first.weight.copy_(weight)
            first.bias.copy_(bias)
        module.obs_normalizer = torch.nn.Identity()
    return module


def policy_metadata(state: dict, checkpoint: str | Path, robot: RobotConfig) -> dict[str, str]:
    """The ``metadata_props`` of the exported model (module docstring)."""
    layout = state["obs_layout"]["actor"]
    env = checkpoint_config(state).env
    dims = Dims(robot.num_joints, len(robot.tracked_bodies), 0)
    kind, privileged = layout_kind(env.observations, dims)
    return {
        "joint_names": _csv(robot.joint_names),
        "joint_stiffness": _csv(robot.kp),
        "joint_damping": _csv(robot.kd),
        "default_joint_pos": _csv(robot.default_joint_pos),
        "action_scale": _csv(robot.action_scale),
        "action_offset": env.action_offset,
        "terrain": "off" if env.terrain.enabled is False else "library",
        "terrain_box_margin": f"{env.terrain.box_margin:g}",
        "observation_names": _csv(name for name, _ in layout),
        "observation_dims": _csv(int(n) for _, n in layout),
        "observation_layout": kind,
        "observation_privileged_terms": _csv(privileged),
        "root_body_name": robot.root_body,
        "anchor_body_name": robot.anchor_body,
        "body_names": _csv(robot.tracked_bodies),
        "command_names": "motion",
        "run_path": Path(checkpoint).name,
        "robot_fingerprint": robot.fingerprint,
        "policy_dt": f"{robot.policy_dt:g}",
        "iteration": str(int(state["iter"])),
    }


def _csv(values) -> str:
    # 6 significant digits: exact for the configuration's gains, 1e-6 relative for derived scales.
    return ",".join(f"{v:.6g}" if isinstance(v, float) else str(v) for v in values)


def export_onnx(
    checkpoint: str | Path, out: str | Path, robot: RobotConfig | None = None
) -> dict[str, str]:
    """Write the checkpoint's policy to ``out`` (one self-contained .onnx file, written atomically,
    dynamic batch size, opset 18); returns the metadata written."""
    robot = robot or load_robot_config()
    state = read_checkpoint(checkpoint, robot)
    module = fold_normalizer(inference_policy(state).as_onnx(verbose=False)).eval()
    obs_dim = sum(n for _, n in state["obs_layout"]["actor"])
    # torch's exporter logs a warning per torchvision op it cannot register and warns about
    # pytree internals: noise for a plain MLP.
    logging.getLogger("torch.onnx._internal.exporter._registration").setLevel(logging.ERROR)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        program = torch.onnx.export(
            module,
            (torch.zeros(1, obs_dim),),
            input_names=["obs"],
            output_names=["actions"],
            dynamic_shapes=({0: torch.export.Dim("batch")},),
            opset_version=18,
            dynamo=True,
            verbose=False,
        )
    model = program.model_proto  # weights inline: one file, as deployment stacks load it
    metadata = policy_metadata(state, checkpoint, robot)
    for key, value in metadata.items():
        model.metadata_props.append(onnx.StringStringEntryProto(key=key, value=value))
    onnx.checker.check_model(model)
    atomic_write(out, lambda tmp: onnx.save(model, tmp))  # mode from the umask, as any file
    return metadata
