"""The frame-indexed motion library (HDF5): the contract between retargeting and training.

The modules, bottom up (imports point one way, towards the schema):

- :mod:`.schema`: the file layout and its versions, the clip table, :class:`LibraryError`.
- :mod:`.support`: schema version 2's flat-ground flags, source skeleton and support boxes.
- :mod:`.checks`: :class:`ValueChecks`, what a checksum cannot vouch for.
- :mod:`.integrity`: checksums, the clip table's digest, damaged chunks, unopenable files.
- :mod:`.reader`: :class:`MotionLibrary`, a library loaded for batched gathers.
- :mod:`.writer`: :class:`LibraryWriter`, clips added atomically, one writer at a time.
- :mod:`.verify`: :func:`verify_library`, the report of `inspect-motion --verify`.

The public names are re-exported here: ``from stubborn.motionlib.library import MotionLibrary``.
"""

from .checks import ValueChecks, check_values
from .integrity import Damage, find_damage
from .reader import MotionLibrary
from .schema import DEFAULT_FPS, READABLE_SCHEMAS, SCHEMA_VERSION, ClipInfo, LibraryError
from .support import solid_boxes
from .verify import VerifyReport, verify_library
from .writer import LibraryWriter

__all__ = [
    "DEFAULT_FPS",
    "READABLE_SCHEMAS",
    "SCHEMA_VERSION",
    "ClipInfo",
    "Damage",
    "LibraryError",
    "LibraryWriter",
    "MotionLibrary",
    "ValueChecks",
    "VerifyReport",
    "check_values",
    "find_damage",
    "solid_boxes",
    "verify_library",
]
