"""Picking a physics backend by name: ``cpu`` (:mod:`.cpu`), ``warp`` (:mod:`.warp`, imported only
when asked for: it needs the ``gpu`` extra) or ``auto``."""

from __future__ import annotations

import warnings

import torch

from ...motionlib.robot import RobotConfig
from .backend import PhysicsBackend
from .cpu import MujocoCpuBackend

BACKENDS = ("auto", "cpu", "warp")


def resolve_backend(name: str, device: torch.device | str) -> str:
    """``cpu`` or ``warp`` for a backend setting; ``auto`` is MuJoCo Warp on a CUDA device (when the
    ``gpu`` extra is installed) and MuJoCo on the CPU otherwise."""
    if name not in BACKENDS:
        raise ValueError(f"physics backend must be one of {', '.join(BACKENDS)}, got {name!r}")
    if name != "auto":
        return name
    if torch.device(device).type != "cuda":
        return "cpu"
    try:
        import mujoco_warp  # noqa: F401
    except ImportError:
        warnings.warn(
            "CUDA device but no MuJoCo Warp: physics runs on the CPU "
            '(pip install -e ".[gpu]" for the GPU backend)',
            stacklevel=2,
        )
        return "cpu"
    return "warp"


def make_backend(
    name: str,
    robot: RobotConfig,
    num_envs: int,
    body_names: tuple[str, ...],
    device: torch.device | str,
    base_body: str = "torso_link",
    max_qvel: float = 1000.0,
    nthread: int = 0,
    nconmax: int = 48,
    njmax: int = 320,
    num_boxes: int = 0,
) -> PhysicsBackend:
    """The physics backend ``name`` (see :func:`resolve_backend`) for ``num_envs`` envs.

    ``nthread`` only applies to the CPU backend, ``nconmax`` / ``njmax`` only to MuJoCo Warp;
    ``num_boxes`` is the terrain pool of each env (:meth:`PhysicsBackend.set_boxes`)."""
    if resolve_backend(name, device) == "cpu":
        return MujocoCpuBackend(
            robot,
            num_envs,
            body_names,
            base_body=base_body,
            nthread=nthread,
            max_qvel=max_qvel,
            device=device,
            num_boxes=num_boxes,
        )
    from .warp import MujocoWarpBackend

    return MujocoWarpBackend(
        robot,
        num_envs,
        body_names,
        base_body=base_body,
        max_qvel=max_qvel,
        device=device,
        nconmax=nconmax,
        njmax=njmax,
        num_boxes=num_boxes,
    )
