"""Clean up a solved trajectory (filter, replant, limits, floor) and report its quality."""

from .cleanup import CleanupParams, cleanup
from .collisions import CollisionScan, CollisionScanner
from .quality import quality_report
from .replant import LegReplanter, ReplantParams

__all__ = [
    "CleanupParams",
    "CollisionScan",
    "CollisionScanner",
    "LegReplanter",
    "ReplantParams",
    "cleanup",
    "quality_report",
]
