"""Scale a human motion to the G1's proportions, from both skeletons' own segment lengths.

Per chain (leg, trunk, arm; `[[chain]]` in the body map): scale = G1 length / human length, where
the human length is the sum of the rest-offset lengths along the chain (pose independent) and the
G1 length the sum of body-to-body distances in the default pose. The scaled human is rebuilt down
the human's own tree, each segment scaled by its chain:

    scaled[root] = s_root * (p_root - (0, 0, ground))
    scaled[j]    = scaled[parent(j)] + s_chain(j) * (p_j - p_parent(j))

so the ground (the human height that maps to the robot's floor, z = 0) is fixed and strides scale
with the legs. No per-body table: a chain's `override` replaces its computed factor.
"""

from __future__ import annotations

import numpy as np

from ...motionlib.robot import RobotGeometry
from ..io import HumanMotion
from .bodymap import BodyMap


def chain_scales(bmap: BodyMap, human: HumanMotion, robot: RobotGeometry) -> dict[str, float]:
    """Scale factor per chain name (dimensionless)."""
    lengths = np.linalg.norm(human.rest_offsets, axis=1)
    scales = {}
    for chain in bmap.chains:
        if chain.override is not None:
            scales[chain.name] = chain.override
            continue
        human_len = np.mean([_human_path_length(human, lengths, path) for path in chain.human])
        robot_len = np.mean(
            [sum(robot.distance(a, b) for a, b in zip(path, path[1:])) for path in chain.robot]
        )
        if not human_len > 1e-6:
            raise ValueError(
                f"{human.source_file}: chain {chain.name!r} has zero length in the source skeleton"
            )
        scales[chain.name] = float(robot_len / human_len)
    return scales


def _human_path_length(human: HumanMotion, lengths: np.ndarray, path: tuple[str, ...]) -> float:
    """Sum of segment lengths from path[0] down the tree to each next joint of the path."""
    total = 0.0
    for a, b in zip(path, path[1:]):
        ia, j = human.index(a), human.index(b)
        while j != ia:  # walk up from b to a, counting every segment (intermediate joints included)
            if j < 0:
                raise ValueError(f"{human.source_file}: {b} is not below {a} in the skeleton")
            total += lengths[j]
            j = int(human.parents[j])
    return total


def scale_positions(
    human: HumanMotion, bmap: BodyMap, scales: dict[str, float], ground: float
) -> np.ndarray:
    """(T, J, 3) m: every joint of the scaled human (see module docstring)."""
    per_joint = np.full(len(human.joint_names), scales[bmap.root_chain.name])
    for chain in bmap.chains:
        for name in chain.segments:
            if name in human.joint_names:
                per_joint[human.index(name)] = scales[chain.name]
    p = human.joint_pos_w
    out = np.empty_like(p)
    floor = np.array([0.0, 0.0, ground])
    for j, parent in enumerate(human.parents):
        if parent < 0:
            out[:, j] = scales[bmap.root_chain.name] * (p[:, j] - floor)
        else:
            out[:, j] = out[:, parent] + per_joint[j] * (p[:, j] - p[:, parent])
    return out
