"""Physics of the trainer: the :class:`PhysicsBackend` interface (:mod:`.backend`), the training
model both MuJoCo backends build (:mod:`.model`), MuJoCo on the CPU (:mod:`.cpu`) and MuJoCo Warp
(:mod:`.warp`, optional ``gpu`` extra), picking one by name (:mod:`.choose`) and settling dropped
robots through the interface (:mod:`.settle`).

Imports: ``motionlib`` and ``trainer.torch_math`` only. Neither backend imports the other; only
:func:`make_backend` names both (the Warp one lazily).
"""

from .backend import PhysicsBackend, PhysicsParams
from .choose import BACKENDS, make_backend, resolve_backend
from .cpu import MujocoCpuBackend, available_cores
from .settle import drop_and_settle

__all__ = [
    "BACKENDS",
    "MujocoCpuBackend",
    "PhysicsBackend",
    "PhysicsParams",
    "available_cores",
    "drop_and_settle",
    "make_backend",
    "resolve_backend",
]
