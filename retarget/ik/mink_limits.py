"""Collision avoidance as a bound on the QP step: mink's `CollisionAvoidanceLimit`, corrected.

For every geom pair closer than `collision_detection_distance` (signed distance d, contact-normal
Jacobian J_n of the pair, both as mink computes them), each step dq of the QP must satisfy

    -J_n dq <= gain * (d - d_min)

so a step closes at most `gain` of the gap above the minimum distance d_min, and inside it the step
must open the gap by `gain` of the shortfall.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian


class GapLimit(mink.CollisionAvoidanceLimit):
    """mink 1.3's bound with the two corrections our step sizes need.

    Why not mink's own bound: it divides the gap by dt though our QP variable is a step (a 1/60 s
    step may close 60 gaps), and inside d_min it only forbids approaching, so a pair a
    linearisation error pushed into contact is never pushed out and sinks deeper frame after frame.
    Pairs (`geom_id_pairs`: adjacent and welded bodies excluded) and rows are mink's.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        geom_pairs,
        gain: float,
        minimum_distance_from_collisions: float,
        collision_detection_distance: float,
    ):
        super().__init__(
            model,
            geom_pairs,
            gain=gain,
            broadphase=False,
            minimum_distance_from_collisions=minimum_distance_from_collisions,
            collision_detection_distance=collision_detection_distance,
        )
        pairs = np.array(self.geom_id_pairs, dtype=int).reshape(-1, 2)
        rbound = model.geom_rbound
        bounded = (rbound[pairs[:, 0]] > 0.0) & (rbound[pairs[:, 1]] > 0.0)
        self._bounded = np.flatnonzero(bounded)  # pairs with finite bounding spheres ...
        self._unbounded = np.flatnonzero(~bounded)  # ... and the others (a plane and a geom)
        plane = rbound[pairs[self._unbounded, 0]] <= 0.0
        self._plane = np.where(plane, pairs[self._unbounded, 0], pairs[self._unbounded, 1])
        self._other = np.where(plane, pairs[self._unbounded, 1], pairs[self._unbounded, 0])
        self._g1, self._g2 = pairs[bounded, 0], pairs[bounded, 1]
        self._reach = rbound[self._g1] + rbound[self._g2]  # m, sum of bounding-sphere radii
        self.fromto = np.empty(6)  # the last pair's nearest points, from mj_geomDistance
        self._normal = np.empty(3)
        self._jac = (np.empty((3, model.nv)), np.empty((3, model.nv)))
        self._body = model.geom_bodyid.copy()

    def _normal_row(
        self, model: mujoco.MjModel, data: mujoco.MjData, g1: int, g2: int
    ) -> np.ndarray:
        """(nv,) d(distance)/dq of the pair along its contact normal, from `fromto`: mink's
        `compute_contact_normal_jacobian`, without the Jacobian of a geom on the world body (the
        floor), which is zero."""
        b1, b2 = self._body[g1], self._body[g2]
        if b1 and b2:
            return compute_contact_normal_jacobian(
                model, data, g1, g2, self.fromto, self._normal, *self._jac
            )
        normal = self._normal
        normal[:] = self.fromto[3:] - self.fromto[:3]
        mujoco.mju_normalize3(normal)
        jac = self._jac[0]
        if b2:
            mujoco.mj_jac(model, data, jac, None, self.fromto[3:], b2)
            return normal @ jac
        mujoco.mj_jac(model, data, jac, None, self.fromto[:3], b1)
        return -(normal @ jac)

    def near_pairs(self, data: mujoco.MjData, distance: float) -> np.ndarray:
        """Indices into `geom_id_pairs` of the pairs that may be closer than `distance` (m): their
        bounding spheres are, or one of them has none."""
        near = self._bounded
        if near.size:
            diff = data.geom_xpos[self._g1] - data.geom_xpos[self._g2]
            bound = self._reach + distance
            near = near[np.einsum("ij,ij->i", diff, diff) <= bound * bound]
        if not self._unbounded.size:
            return near
        # a geom against a plane: its bounding sphere within `distance` of the plane (normal: z
        # axis of the plane frame), or no bounding sphere at all
        normal = data.geom_xmat[self._plane].reshape(-1, 3, 3)[:, :, 2]
        height = np.einsum(
            "ij,ij->i", normal, data.geom_xpos[self._other] - data.geom_xpos[self._plane]
        )
        r = self.model.geom_rbound[self._other]
        close = (r <= 0.0) | (height - r <= distance)
        if not near.size:  # the floor limit: planes only
            return self._unbounded[close]
        return np.sort(np.concatenate([self._unbounded[close], near]))

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        model, data = self.model, configuration.data
        reach = self.collision_detection_distance
        rows, h = [], []
        # As mink: below `broadphase_min_pairs` pairs the prefilter costs more than it saves.
        few = self.max_num_contacts < self.broadphase_min_pairs
        for idx in range(self.max_num_contacts) if few else self.near_pairs(data, reach):
            g1, g2 = self.geom_id_pairs[idx]
            dist = mujoco.mj_geomDistance(model, data, g1, g2, reach, self.fromto)
            if dist >= reach - 1e-12:
                continue
            row = self._normal_row(model, data, g1, g2)
            rows.append(-row if dist >= 0 else row)  # -(distance gradient): flips when d < 0
            h.append(self.gain * (dist - self.minimum_distance_from_collisions))
        if not rows:  # only the pairs within reach become rows: a small QP
            return mink.Constraint()
        return mink.Constraint(G=np.stack(rows), h=np.array(h))
