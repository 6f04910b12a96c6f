"""The one G1 robot module: configuration, MuJoCo/Pinocchio models, batched FK and geometry."""

from .collision import (
    box_pool,
    hull_collision_model,
    place_boxes,
    robot_geoms,
    self_collision_pairs,
    urdf_collision_model,
)
from .config import RobotConfig, data_path, example_robot_data_share, load_robot_config
from .geometry import RobotGeometry, Sole, robot_geometry
from .kinematics import BatchedFK
from .model import (
    COLLISION_GROUP,
    body_names,
    build_mj_model,
    build_mj_spec,
    build_pin_model,
    chain_hinges,
    joint_qpos_indices,
    mj_qpos_to_pin_q,
)

__all__ = [
    "COLLISION_GROUP",
    "BatchedFK",
    "RobotConfig",
    "RobotGeometry",
    "Sole",
    "body_names",
    "box_pool",
    "build_mj_model",
    "build_mj_spec",
    "build_pin_model",
    "chain_hinges",
    "data_path",
    "example_robot_data_share",
    "hull_collision_model",
    "joint_qpos_indices",
    "load_robot_config",
    "mj_qpos_to_pin_q",
    "place_boxes",
    "robot_geometry",
    "robot_geoms",
    "self_collision_pairs",
    "urdf_collision_model",
]
