"""Support boxes as obstacles of the IK: every robot collision geom is kept out of them.

The boxes a clip's human stands on (`mapping/support.py`) are only known per clip, so the IK's
model carries a fixed pool of world box geoms (`motionlib.robot.box_pool`); before each
frame the boxes that constrain it (`Support.near`) are written into the pool (`place_boxes`) and
the rest parked far below the floor. The bound on the step is `GapLimit`'s: for each box and
robot geom closer than the detection distance, with signed distance d,

    -J_n dq <= gain * d        (d >= -release)

so no step closes more than `gain` of the gap, and a geom just inside a box is pushed out. A geom
deeper than `release` is left free: a box is only an estimate, and a leg that lags the human onto
it (a jump onto a high box, joint speeds at their limits) would be thrown out of it through the
nearest face, a jump of the whole robot; it follows its targets out instead. Only pairs whose
robot geom's bounding sphere is within reach of the (axis-aligned) box are queried.

The boxes may live in a model of their own (`geometry`: the URDF's meshes where the IK collides
simplified hulls, `IKParams.collision_hull_tolerance`), posed at the IK's configuration when a
box is placed. A box face against a flat hull face gives one arbitrary witness point per pair,
and a shin pushed along the face by its target then turned into it by the millimetre, step after
step, until the release let it through; on the URDF's curved meshes the witness moves with the
turn.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from ...motionlib.robot import place_boxes
from .mink_limits import GapLimit


class BoxLimit(GapLimit):
    """`GapLimit` between the pool box geoms `pool` and `robot_geoms`, boxes placed by `place`;
    `geometry`: the model the pairs are measured in, if not the configuration's (same tree and
    geom ids; module docstring)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        pool: np.ndarray,
        robot_geoms: list[int],
        gain: float,
        detect: float,
        release: float,
        geometry: mujoco.MjModel | None = None,
    ):
        self.pool = np.asarray(pool, dtype=int)
        self.release = release
        self._data = None if geometry is None else mujoco.MjData(geometry)
        super().__init__(
            geometry if geometry is not None else model,
            [(self.pool.tolist(), robot_geoms)],
            gain=gain,
            minimum_distance_from_collisions=0.0,
            collision_detection_distance=detect,
        )
        pairs = np.array(self.geom_id_pairs, dtype=int).reshape(-1, 2)
        is_box = np.isin(pairs, self.pool)
        self._box = np.where(is_box[:, 0], pairs[:, 0], pairs[:, 1])  # (P,) geom ids
        self._geom = np.where(is_box[:, 0], pairs[:, 1], pairs[:, 0])
        self._slot = np.searchsorted(self.pool, self._box)  # (P,) pool index of each pair's box
        self.placed = 0  # boxes in the pool now
        self._key: tuple | None = None

    def forget(self) -> None:
        """The next `place` writes its boxes whatever its key."""
        self._key = None

    def place(self, lo: np.ndarray, hi: np.ndarray, key: tuple | None = None) -> None:
        """Boxes lo/hi (n, 3) m world corners into the pool (the first len(pool) of them);
        nothing is rewritten while `key` (e.g. the indices of the boxes) stays the same."""
        if key is not None and key == self._key:
            return
        n = min(len(lo), len(self.pool))
        place_boxes(self.model, self.pool, lo[:n], hi[:n])
        self.placed, self._key = n, key

    def near_pairs(self, data: mujoco.MjData, distance: float) -> np.ndarray:
        """Pairs whose robot geom's bounding sphere is within `distance` of a placed box."""
        if not self.placed:
            return np.zeros(0, dtype=int)
        live = np.flatnonzero(self._slot < self.placed)
        box, geom = self._box[live], self._geom[live]
        m = self.model
        gap = np.abs(data.geom_xpos[geom] - data.geom_xpos[box]) - m.geom_size[box]
        dist = np.linalg.norm(np.maximum(gap, 0.0), axis=1) - m.geom_rbound[geom]
        return live[dist <= distance]

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        if not self.placed:
            return mink.Constraint()
        data = configuration.data
        if self._data is not None:
            data = self._data
            data.qpos[:] = configuration.q
            mujoco.mj_kinematics(self.model, data)
            mujoco.mj_comPos(self.model, data)
        c = self.constraint(data)
        if c.inactive:
            return c
        keep = c.h >= -self.gain * self.release  # h = gain * d (minimum distance 0)
        if keep.all():
            return c
        return mink.Constraint(G=c.G[keep], h=c.h[keep]) if keep.any() else mink.Constraint()
