"""Clean up a solved trajectory (filter, replant, limits, floor) and report its quality and fidelity."""

from .cleanup import CleanupParams, cleanup
from .collisions import CollisionScan, CollisionScanner
from .fidelity import FidelityParams, GeometryScanner, fidelity_report, keypoints_for
from .quality import quality_report
from .replant import LegReplanter, ReplantParams
from .resample import resample_held

__all__ = [
    "CleanupParams",
    "CollisionScan",
    "CollisionScanner",
    "FidelityParams",
    "GeometryScanner",
    "LegReplanter",
    "ReplantParams",
    "cleanup",
    "fidelity_report",
    "keypoints_for",
    "quality_report",
    "resample_held",
]
