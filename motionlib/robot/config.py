"""The G1 robot configuration, read in one place from `data/g1.toml`.

Joint order, default pose, gains, limits and body lists all come from that file; nothing else in
Stubborn hard-codes them. Arrays are in the robot's joint order (Unitree's).
"""

from __future__ import annotations

import functools
import hashlib
import json
import os
import tomllib
from dataclasses import dataclass
from importlib import metadata, resources
from pathlib import Path

import numpy as np

# A folder laid out like example-robot-data's `robots/g1_description` (`urdf/<file>.urdf` and the
# `meshes/` it names) that replaces the installed example-robot-data: machines that cannot install
# the 131 MB wheel get only this folder (benchmarks/gpu_bundle.py makes it).
DESCRIPTION_ENV = "STUBBORN_G1_DESCRIPTION"


def data_path(name: str) -> Path:
    """Path of a file shipped in `stubborn.data` (the repository's `data/` folder)."""
    return Path(str(resources.files("stubborn.data").joinpath(name)))


def example_robot_data_share() -> Path:
    """example-robot-data ships files only (no Python module): they live under the cmeel prefix.

    Found through the installed distribution's metadata, so it works wherever pip put it (a venv,
    user site, or a venv that sees the system site-packages).
    """
    try:
        dist = metadata.distribution("example-robot-data")
    except metadata.PackageNotFoundError:
        raise FileNotFoundError(
            "example-robot-data is not installed; run `pip install example-robot-data==6.0.0`"
        ) from None
    share = Path(str(dist.locate_file("cmeel.prefix/share/example-robot-data")))
    if not share.is_dir():
        raise FileNotFoundError(
            f"example-robot-data is installed but {share} is missing; reinstall it with "
            "`pip install --force-reinstall example-robot-data==6.0.0`"
        )
    return share


def urdf_path(relpath: str) -> Path:
    """The robot's URDF: under $STUBBORN_G1_DESCRIPTION when set, else in example-robot-data.

    `relpath` is the URDF's path inside example-robot-data's share folder
    (`robots/g1_description/urdf/g1_29dof_rev_1_0.urdf`); a description folder holds its last two
    parts (`urdf/g1_29dof_rev_1_0.urdf`), and the meshes beside `urdf/` (see model.py).
    """
    description = os.environ.get(DESCRIPTION_ENV)
    if not description:
        return example_robot_data_share() / relpath
    path = Path(description).joinpath(*Path(relpath).parts[-2:])
    if not path.is_file():
        raise FileNotFoundError(
            f"{DESCRIPTION_ENV}={description}: {path} is missing; point {DESCRIPTION_ENV} at a "
            "g1_description folder (urdf/ and meshes/, as benchmarks/gpu_bundle.py writes it) "
            "or unset it to use the installed example-robot-data"
        )
    return path


@dataclass(frozen=True, eq=False)  # identity hash: cached per loaded file
class RobotConfig:
    """Everything Stubborn needs to know about the robot besides its URDF.

    Per-joint arrays are (J,) in joint order: kp (N m/rad), kd (N m s/rad), armature (kg m^2),
    effort_limit (N m), velocity_limit (rad/s), default_joint_pos (rad).
    """

    name: str
    urdf_path: Path
    root_body: str
    anchor_body: str
    sim_dt: float
    decimation: int
    default_root_height: float
    joint_names: tuple[str, ...]
    default_joint_pos: np.ndarray
    kp: np.ndarray
    kd: np.ndarray
    armature: np.ndarray
    effort_limit: np.ndarray
    velocity_limit: np.ndarray
    tracked_bodies: tuple[str, ...]
    feet: tuple[str, ...]
    hands: tuple[str, ...]
    allowed_contacts: tuple[str, ...]
    mesh_to: str
    self_pairs: tuple[tuple[str, str], ...]
    config_bytes: bytes

    @property
    def num_joints(self) -> int:
        return len(self.joint_names)

    @property
    def policy_dt(self) -> float:
        return self.sim_dt * self.decimation

    @property
    def action_scale(self) -> np.ndarray:
        """BeyondMimic's per-joint action scale 0.25 * effort / kp (rad per unit action)."""
        return 0.25 * self.effort_limit / self.kp

    @functools.cached_property
    def fingerprint(self) -> str:
        """sha256 over the URDF bytes and this configuration: identifies the robot in every library.

        The configuration is hashed as parsed values (canonical JSON), so editing a comment in the
        TOML file does not orphan the libraries and checkpoints made with it.
        """
        h = hashlib.sha256()
        h.update(self.urdf_path.read_bytes())
        parsed = tomllib.loads(self.config_bytes.decode())
        h.update(json.dumps(parsed, sort_keys=True, separators=(",", ":")).encode())
        return h.hexdigest()[:16]


@functools.lru_cache(maxsize=4)
def load_robot_config(path: str | None = None) -> RobotConfig:
    """Read the robot configuration (default: the bundled `data/g1.toml`)."""
    cfg_path = Path(path) if path else data_path("g1.toml")
    raw = cfg_path.read_bytes()
    doc = tomllib.loads(raw.decode())
    robot = doc["robot"]
    motors = doc["motors"]
    joints = doc["joints"]
    for j in joints:
        if j["motor"] not in motors:
            raise ValueError(f"{cfg_path}: joint {j['name']} uses unknown motor {j['motor']!r}")

    def per_joint(key: str) -> np.ndarray:
        return np.array([motors[j["motor"]][key] for j in joints], dtype=np.float64)

    return RobotConfig(
        name=robot["name"],
        urdf_path=urdf_path(robot["urdf_relpath"]),
        root_body=robot["root_body"],
        anchor_body=robot["anchor_body"],
        sim_dt=float(robot["sim_dt"]),
        decimation=int(robot["decimation"]),
        default_root_height=float(robot["default_root_height"]),
        joint_names=tuple(j["name"] for j in joints),
        default_joint_pos=np.array([j["default"] for j in joints], dtype=np.float64),
        kp=per_joint("kp"),
        kd=per_joint("kd"),
        armature=per_joint("armature"),
        effort_limit=per_joint("effort"),
        velocity_limit=per_joint("velocity"),
        tracked_bodies=tuple(doc["bodies"]["tracked"]),
        feet=tuple(doc["bodies"]["feet"]),
        hands=tuple(doc["bodies"]["hands"]),
        allowed_contacts=tuple(doc["bodies"]["allowed_contacts"]),
        mesh_to=doc["collision"]["mesh_to"],
        self_pairs=tuple(tuple(p) for p in doc["collision"]["self_pairs"]),
        config_bytes=raw,
    )
