"""Stubborn checkpoints: what one holds, writing it atomically, reading it on any device, and
refusing one that does not fit.

A checkpoint is a ``torch.save`` dict: rsl-rl's own keys (``actor_state_dict``,
``critic_state_dict``, ``optimizer_state_dict``, ``iter``, ``infos``; see ``PPO.save``) plus

    checkpoint_version   CHECKPOINT_VERSION
    iter                 completed PPO iterations (a resumed run starts at this index)
    config               the resolved TrainCfg (to_dict)
    obs_layout           group -> [(term, columns)], derived from config.env.observations
    robot_fingerprint    the robot model the policy drives
    library_*            identity of the motion library (AdpS weights are per library frame)
    sampler              AdpS weights
    joint_names, num_diverged
    rng                  {"torch": CPU generator state, "cuda": [per-device states] or None,
                          "env": the env generator's state, "env_device": its device type}

Devices. Tensors are read with ``map_location`` (default CPU), so a checkpoint written on a GPU
loads on a CPU-only machine and the reverse. Random states are not portable between device
types (a CUDA generator's Philox state is 16 bytes, a CPU one's Mersenne Twister 5056): when the
env's device type differs from the one that saved, :func:`restore_rng` seeds the env's generator
from a hash of the saved state instead (deterministic, but another stream), and CUDA states are
restored only where CUDA devices exist.

A run folder holds ``model_<iter>.pt`` files: :func:`prune_checkpoints` keeps the last few and
every N-th iteration's (``runner.keep_last``, ``runner.keep_every``), :func:`latest_checkpoint`
finds the newest one that loads (``train --resume RUN_DIR``), skipping damaged ones.
"""

from __future__ import annotations

import hashlib
import io
import logging
import os
import re
from pathlib import Path

import torch
from rsl_rl.models import MLPModel
from rsl_rl.utils import resolve_class
from tensordict import TensorDict

from ...motionlib.files import atomic_write_bytes
from ...motionlib.robot import RobotConfig, load_robot_config
from ..env.observations import Dims, obs_layout
from .config import TrainCfg, from_dict, rsl_rl_config, to_dict

CHECKPOINT_VERSION = 2
log = logging.getLogger(__name__)


class CheckpointMismatch(ValueError):
    """A file is no Stubborn checkpoint, or does not fit this robot, library, layout or network."""


# ------------------------------------------------------------------------------------- write
def rng_state(env_generator: torch.Generator) -> dict:
    """Every random stream a resumed run continues."""
    cuda = torch.cuda.get_rng_state_all() if torch.cuda.is_available() else None
    return {
        "torch": torch.get_rng_state(),
        "cuda": cuda,
        "env": env_generator.get_state(),
        "env_device": env_generator.device.type,
    }


def save_checkpoint(state: dict, path: str | os.PathLike) -> Path:
    """Write ``state`` to ``path`` atomically (temp file + fsync + rename: a crash or a power cut
    never leaves a truncated file there); adds ``checkpoint_version``. Serialized in memory
    first, so its size is checked against the free space before anything is written; a full disk
    raises :class:`~stubborn.motionlib.files.WriteError` naming the file and the size."""
    buf = io.BytesIO()
    torch.save({**state, "checkpoint_version": CHECKPOINT_VERSION}, buf)
    return atomic_write_bytes(path, buf.getbuffer())


_NUMBERED = re.compile(r"model_(\d+)\.pt")


def numbered_checkpoints(folder: str | os.PathLike) -> list[tuple[int, Path]]:
    """The run folder's ``model_<iter>.pt`` files, (iteration, path), oldest first."""
    found = [(_NUMBERED.fullmatch(p.name), p) for p in Path(folder).glob("model_*.pt")]
    return sorted((int(m.group(1)), p) for m, p in found if m and p.is_file())


def prune_checkpoints(folder: str | os.PathLike, keep_last: int, keep_every: int) -> list[Path]:
    """Delete the numbered checkpoints that are neither among the ``keep_last`` newest nor at a
    multiple of ``keep_every`` iterations (0: none kept for that); returns the deleted ones."""
    numbered = numbered_checkpoints(folder)
    old = numbered[: max(0, len(numbered) - keep_last)]
    gone = [p for it, p in old if not (keep_every > 0 and it % keep_every == 0)]
    for p in gone:
        p.unlink(missing_ok=True)
    return gone


def latest_checkpoint(folder: str | os.PathLike) -> tuple[Path, list[str]]:
    """The newest numbered checkpoint of a run folder that loads, and a warning for each newer
    one that does not (a run killed while the disk was full, a file damaged after)."""
    skipped = []
    for _, path in reversed(numbered_checkpoints(folder)):
        try:
            load_checkpoint(path)
        except CheckpointMismatch as exc:
            skipped.append(f"skipping {path}: {str(exc).removeprefix(f'{path}: ')}")
            continue
        return path, skipped
    found = f"none of its {len(skipped)} checkpoints loads: {'; '.join(skipped)}"
    raise FileNotFoundError(f"{folder}: {found if skipped else 'no checkpoint model_<iter>.pt'}")


# -------------------------------------------------------------------------------------- read
def load_checkpoint(path: str | os.PathLike, map_location: str | torch.device = "cpu") -> dict:
    """Read a Stubborn checkpoint, its tensors moved to ``map_location``.

    Raises FileNotFoundError for a missing file and :class:`CheckpointMismatch` for anything that
    is not a checkpoint of this version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such checkpoint")
    try:
        state = torch.load(path, map_location=map_location, weights_only=False)
    except Exception as exc:  # arbitrary bytes raise anything from UnpicklingError to RuntimeError
        raise CheckpointMismatch(
            f"{path}: not a Stubborn checkpoint ({type(exc).__name__}: {exc})"
        ) from None
    if not isinstance(state, dict) or "checkpoint_version" not in state:
        raise CheckpointMismatch(f"{path}: not a Stubborn checkpoint")
    if state["checkpoint_version"] != CHECKPOINT_VERSION:
        raise CheckpointMismatch(
            f"{path}: checkpoint version {state['checkpoint_version']}, this Stubborn "
            f"reads {CHECKPOINT_VERSION}; export it with the Stubborn that wrote it"
        )
    return state


def checkpoint_config(state: dict) -> TrainCfg:
    return from_dict(TrainCfg, state["config"])


def expected_layout(state: dict, robot: RobotConfig) -> dict[str, list[tuple[str, int]]]:
    """The layout this code builds from the checkpoint's own configuration (the critic's contact
    count is the saved one: it depends on the physics backend, not the configuration)."""
    saved_contacts = dict(_layout(state)["critic"]).get("contacts", 0)
    dims = Dims(robot.num_joints, len(robot.tracked_bodies), saved_contacts)
    return obs_layout(checkpoint_config(state).env.observations, dims)


def read_checkpoint(
    path: str | os.PathLike,
    robot: RobotConfig | None = None,
    map_location: str | torch.device = "cpu",
) -> dict:
    """A checkpoint whose robot and actor observations are the ones this Stubborn builds.

    Raises :class:`CheckpointMismatch` (a ValueError) for a file that is no Stubborn checkpoint, a
    checkpoint of another robot, or one whose policy reads another observation layout.
    """
    robot = robot or load_robot_config()
    state = load_checkpoint(path, map_location)
    if state["robot_fingerprint"] != robot.fingerprint:
        raise CheckpointMismatch(
            f"{path}: trained for robot {state['robot_fingerprint']}, this robot is "
            f"{robot.fingerprint} ({robot.name})"
        )
    saved = _layout(state)["actor"]
    expected = expected_layout(state, robot)["actor"]
    if saved != expected:
        raise CheckpointMismatch(
            f"{path}: the policy reads observations {layout_str(saved)}; from its "
            f"configuration this Stubborn builds {layout_str(expected)}"
        )
    return state


def _layout(state: dict) -> dict[str, list[tuple[str, int]]]:
    return {k: [(str(n), int(c)) for n, c in v] for k, v in state["obs_layout"].items()}


def layout_str(layout) -> str:
    return ", ".join(f"{name}({n})" for name, n in layout)


def check_compatible(
    state: dict,
    env,
    path: str | os.PathLike,
    same_library: bool = True,
    cfg: TrainCfg | None = None,
) -> None:
    """Refuse a checkpoint made for another robot or observation layout than ``env``'s (a
    :class:`~stubborn.trainer.env.TrackingEnv`); with ``same_library`` (resume: the AdpS weights
    are per library frame) also one trained on another library; with ``cfg`` (resume) one whose
    networks differ from the ones ``cfg`` builds."""
    if state["robot_fingerprint"] != env.robot.fingerprint:
        raise CheckpointMismatch(
            f"{path}: trained for robot {state['robot_fingerprint']}, "
            f"this robot is {env.robot.fingerprint}"
        )
    if _layout(state) != env.obs_layout:
        raise CheckpointMismatch(
            f"{path}: the policy reads observations {layout_str(_layout(state)['actor'])}, "
            f"this env builds {layout_str(env.obs_layout['actor'])}"
        )
    if same_library and state["library_id"] != env.library_id:
        raise CheckpointMismatch(
            f"{path}: trained on {state['library_path']} ({state['library_frames']} frames); "
            f"its AdpS weights do not fit {env.library_path} ({env.num_frames} frames)"
        )
    if cfg is not None:
        saved = to_dict(checkpoint_config(state).policy)
        if to_dict(cfg.policy) != saved:
            raise CheckpointMismatch(
                f"{path}: its networks are {saved}; this run's configuration asks for "
                f"{to_dict(cfg.policy)} (drop the policy.* overrides to resume)"
            )


def restore_rng(state: dict, env_generator: torch.Generator) -> None:
    """Continue the saved random streams (module docstring: across device types the env's
    generator is reseeded from the saved state)."""
    rng = state["rng"]
    torch.set_rng_state(rng["torch"].cpu())
    if rng.get("cuda") and torch.cuda.is_available():
        states = [s.cpu() for s in rng["cuda"]][: torch.cuda.device_count()]
        torch.cuda.set_rng_state_all(states)
    saved = rng["env"].cpu()
    if rng.get("env_device", "cpu") == env_generator.device.type:
        env_generator.set_state(saved)
        return
    seed = int.from_bytes(hashlib.sha256(saved.numpy().tobytes()).digest()[:8], "little")
    env_generator.manual_seed(seed)
    log.info(
        "env random state saved on %s, resumed on %s: env generator reseeded from it",
        rng.get("env_device"),
        env_generator.device.type,
    )


def inference_policy(state: dict, device: str | torch.device = "cpu") -> MLPModel:
    """The checkpoint's actor (rsl-rl ``MLPModel``, observation normalizer included) in eval mode;
    called on observations it returns the deterministic action (the Gaussian's mean)."""
    actor_class, actor_cfg = resolve_class(rsl_rl_config(checkpoint_config(state))["actor"])
    obs_dim = sum(n for _, n in _layout(state)["actor"])
    probe = TensorDict({"actor": torch.zeros(1, obs_dim)}, batch_size=[1])
    actor = actor_class(
        probe, {"actor": ["actor"]}, "actor", len(state["joint_names"]), **actor_cfg
    )
    actor.load_state_dict({k: v.to("cpu") for k, v in state["actor_state_dict"].items()})
    return actor.to(device).eval()
