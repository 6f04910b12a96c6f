"""Solve `IKTargets` into robot configurations, frame by frame (`IKSolver`: mink or placo)."""

from .base import IKFailed, IKParams, IKSolution, IKSolver
from .mink_backend import MinkIK
from .placo_backend import PlacoIK

__all__ = ["IKFailed", "IKParams", "IKSolution", "IKSolver", "MinkIK", "PlacoIK"]
