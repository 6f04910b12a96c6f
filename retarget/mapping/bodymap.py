"""Human -> G1 body maps (`data/lafan1_map.toml`, `data/smpl_map.toml`): which human joint drives
which robot body, with what weights and orientation offset, and how segments are scaled.

The files are the documentation of the conventions (read `data/lafan1_map.toml`'s header); this
module only reads and checks them.
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ...motionlib import quat as Q
from ...motionlib.robot import data_path
from ..io import HumanMotion, MotionFileError

FEET = ("left", "right")


@dataclass(frozen=True)
class BodyTarget:
    """One mapped robot body.

    robot: G1 body name. joint: human joint giving the position; orientation_joint: human joint
    giving the orientation (the same unless the map says otherwise). Weights are mink FrameTask
    costs (per metre, per radian). offset: (4,) wxyz, R_robot = R_human * offset. point_at: robot
    bodies whose mean default-pose origin is the point matched to the human joint (empty: the
    body origin). foot: "left"/"right" for the feet (contact handling), else None.
    align_human / align_robot: (from, to) points ("a+b": midpoint) of a bone whose robot direction
    is turned onto the human's per clip (calibration.py); empty: the offset as given.
    """

    robot: str
    joint: str
    orientation_joint: str
    position_weight: float
    orientation_weight: float
    offset: np.ndarray
    point_at: tuple[str, ...] = ()
    foot: str | None = None
    align_human: tuple[str, ...] = ()
    align_robot: tuple[str, ...] = ()


@dataclass(frozen=True)
class Chain:
    """A scale chain: scale = robot chain length / human chain length (both sides averaged).

    human/robot: paths of joint/body names, one per side. segments: human joints whose incoming
    segment (parent -> joint) this chain scales. root: this chain also scales the root trajectory.
    override: a fixed scale instead of the computed one.
    """

    name: str
    human: tuple[tuple[str, ...], ...]
    robot: tuple[tuple[str, ...], ...]
    segments: tuple[str, ...]
    root: bool = False
    override: float | None = None


@dataclass(frozen=True)
class BodyMap:
    """A whole map file. contact: {"left_heel": joint, "left_toe": joint, "right_heel": ..., ...}."""

    name: str
    path: Path
    root: str
    lateral_lower: tuple[str, str]
    lateral_upper: tuple[str, str]
    contact: dict
    chains: tuple[Chain, ...]
    bodies: tuple[BodyTarget, ...]

    @property
    def root_chain(self) -> Chain:
        return next(c for c in self.chains if c.root)

    def required_joints(self) -> list[str]:
        """Every human joint the map reads, in a stable order."""
        names = [self.root, *self.lateral_lower, *self.lateral_upper, *self.contact.values()]
        for b in self.bodies:
            names += [b.joint, b.orientation_joint]
            names += [j for spec in b.align_human for j in spec.split("+")]
        for c in self.chains:
            names += [j for path in c.human for j in path]
        return list(dict.fromkeys(names))

    def check(self, human: HumanMotion) -> None:
        """Raise MotionFileError naming every mapped joint the skeleton lacks."""
        have = set(human.joint_names)
        missing = [j for j in self.required_joints() if j not in have]
        if missing:
            raise MotionFileError(
                human.source_file,
                f"skeleton lacks joint(s) {', '.join(missing)} needed by the body map {self.path.name} "
                f"(it has {', '.join(human.joint_names)})",
            )

    def foot_body(self, foot: str) -> BodyTarget:
        return next(b for b in self.bodies if b.foot == foot)


def load_body_map(name_or_path: str | Path) -> BodyMap:
    """Read a map: "lafan1", "smpl" (bundled files) or a path to a toml file of the same schema."""
    path = Path(name_or_path)
    if not path.suffix:
        path = data_path(f"{name_or_path}_map.toml")
    try:
        doc = tomllib.loads(path.read_text())
    except (OSError, tomllib.TOMLDecodeError) as exc:
        raise ValueError(f"{path}: cannot read the body map ({exc})") from None
    try:
        source = doc["source"]
        bodies = tuple(_body(b) for b in doc["body"])
        chains = tuple(
            Chain(
                name=c["name"],
                human=tuple(tuple(p) for p in c["human"]),
                robot=tuple(tuple(p) for p in c["robot"]),
                segments=tuple(c["segments"]),
                root=bool(c.get("root", False)),
                override=float(c["override"]) if "override" in c else None,
            )
            for c in doc["chain"]
        )
        contact = {
            f"{foot}_{part}": doc["contact"][f"{foot}_{part}"]
            for foot in FEET
            for part in ("heel", "toe")
        }
        bmap = BodyMap(
            name=source["format"],
            path=path,
            root=source["root"],
            lateral_lower=tuple(source["lateral_lower"]),
            lateral_upper=tuple(source["lateral_upper"]),
            contact=contact,
            chains=chains,
            bodies=bodies,
        )
    except KeyError as exc:
        raise ValueError(f"{path}: body map misses key {exc}") from None
    except ValueError as exc:
        raise ValueError(f"{path}: {exc}") from None
    if sum(c.root for c in chains) != 1:
        raise ValueError(f"{path}: exactly one [[chain]] must have root = true")
    for foot in FEET:
        if sum(b.foot == foot for b in bodies) != 1:
            raise ValueError(f"{path}: exactly one [[body]] must have foot = {foot!r}")
    return bmap


def _body(b: dict) -> BodyTarget:
    offset = Q.normalize(np.asarray(b.get("offset", [1.0, 0.0, 0.0, 0.0]), dtype=np.float64))
    align = {side: tuple(b.get(f"align_{side}", ())) for side in ("human", "robot")}
    if any(len(v) not in (0, 2) for v in align.values()) or (not align["human"]) != (
        not align["robot"]
    ):
        raise ValueError(f"body {b['robot']}: align_human and align_robot must be [from, to] pairs")
    return BodyTarget(
        robot=b["robot"],
        joint=b["joint"],
        orientation_joint=b.get("orientation_joint", b["joint"]),
        position_weight=float(b["position_weight"]),
        orientation_weight=float(b["orientation_weight"]),
        offset=offset,
        point_at=tuple(b.get("point_at", ())),
        foot=b.get("foot"),
        align_human=align["human"],
        align_robot=align["robot"],
    )


def body_map_for(source_format: str) -> str:
    """Bundled map name for a HumanMotion.source_format."""
    return "smpl" if source_format.startswith("amass") else "lafan1"
