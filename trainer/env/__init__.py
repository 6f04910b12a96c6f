"""The tracking env (:class:`TrackingEnv`, rsl-rl ``VecEnv``, :mod:`.tracking_env`) and its terms:
observations, rewards, probabilistic termination, adaptive sampling, the precomputed reference,
reset noise / domain randomization / pushes, and their configuration (:mod:`.config`).

Imports: ``motionlib``, ``trainer.torch_math`` and ``trainer.physics`` only (never ``rl`` or
``eval``).
"""

from .config import EnvCfg
from .tracking_env import TrackingEnv

__all__ = ["EnvCfg", "TrackingEnv"]
