"""Collision avoidance as a bound on the QP step: on MuJoCo's own contacts, one `mj_collision` per
QP step (`ContactGapLimit`, every pair of a model), or on a list of geom pairs (`GapLimit`, for
geoms that move between frames: the support boxes of `mink_boxes.py`).

MuJoCo reports a contact for a geom pair whose signed distance is below the sum of the two geoms'
margins, with its own broadphase, midphase and pair filters (contype/conaffinity, `<exclude>`,
the parent filter), in C. With the margin of every moving geom set to d_det / 2 and that of every
world geom (the floor) to d_world - d_det / 2, one call finds every moving pair closer than
d_det and every geom closer than d_world to the world. A contact c gives the signed distance
d_c, the normal n_c (from geom 1 to geom 2) and the midpoint p_c of the nearest points
p_1,2 = p_c -/+ n_c d_c / 2. To first order a step dq changes the distance by

    dd_c = n_c^T (J_2(p_2) - J_1(p_1)) dq = n_c^T (J_2(p_c) - J_1(p_c)) dq

(J_i(p): translational Jacobian of the point p fixed to body i; each point may slide to p_c
along n_c since n^T J(p + t n) = n^T J(p) - t n^T [n]x J_rot = n^T J(p)), and each step must
satisfy

    -dd_c <= gain * (d_c - d_min)

so a step closes at most `gain` of the gap above the minimum distance d_min, and inside it the
step must open the gap by `gain` of the shortfall. The Jacobian is MuJoCo's (`mj_jac`) written
for all contacts at once: with the com-based axis (w_i, v_i) of dof i (`cdof`) and
r = p - subtree_com of the root (the moving bodies form one tree),
n^T J(p) e_i = n . v_i + (r x n) . w_i on the dofs between the root and the body, 0 elsewhere.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np
from mink.limits.collision_avoidance_limit import compute_contact_normal_jacobian


def dof_chains(model: mujoco.MjModel) -> np.ndarray:
    """(nbody, nv) 1 on the dofs between the root and each body (parents precede children)."""
    chain = np.zeros((model.nbody, model.nv))
    for b in range(1, model.nbody):
        chain[b] = chain[model.body_parentid[b]]
        chain[b, model.dof_bodyid == b] = 1.0
    return chain


class ContactGapLimit(mink.Limit):
    """mink's `CollisionAvoidanceLimit` bound on the contacts of one `mj_collision` call.

    The bound differs from mink 1.3's in two corrections our step sizes need: mink divides the
    gap by dt though our QP variable is a step (a 1/60 s step may close 60 gaps), and inside
    d_min it only forbids approaching, so a pair a linearisation error pushed into contact is
    never pushed out and sinks deeper frame after frame. The pairs are MuJoCo's instead of
    mink's list: mink calls mj_geomDistance from Python for every listed pair whose bounding
    spheres are near (about 80 of the G1's 576 on real motion), which costs more than MuJoCo's
    own detection of all of them. A convex pair gives one contact (MuJoCo's multi-contact is
    turned off: one row per pair, as mink), a plane against a mesh one per vertex within reach.

    `model` is changed in place, and nothing else reads what changes: the geom margins, the body
    margins MuJoCo's broadphase reads (the largest margin of the body's geoms, as its compiler
    sets them) and the multi-contact flag. Geoms on bodies welded to the world are "world"
    geoms: their contacts use `world_minimum_distance` and `world_detection_distance`.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        gain: float,
        minimum_distance: float,
        detection_distance: float,
        world_minimum_distance: float = 0.0,
        world_detection_distance: float | None = None,
    ):
        if world_detection_distance is None:
            world_detection_distance = detection_distance
        self.model = model
        self.gain = gain
        self.minimum_distance = minimum_distance
        self.detection_distance = detection_distance
        self.world_minimum_distance = world_minimum_distance
        self.world_detection_distance = world_detection_distance
        self.static = model.body_weldid == 0  # (nbody,) bodies that never move
        roots = np.unique(model.body_rootid[~self.static])
        if len(roots) != 1:
            raise ValueError(
                f"ContactGapLimit: the moving bodies form {len(roots)} trees: one limit per robot"
            )
        self.root = int(roots[0])
        world = self.static[model.geom_bodyid]
        # below d_det / 2 a world margin would be negative: 0, and the farther contacts dropped
        world_margin = max(world_detection_distance - detection_distance / 2, 0.0)
        model.geom_margin[:] = np.where(world, world_margin, detection_distance / 2)
        model.body_margin[:] = 0.0
        np.maximum.at(model.body_margin, model.geom_bodyid, model.geom_margin)
        model.opt.disableflags |= mujoco.mjtDisableBit.mjDSBL_MULTICCD
        self.chain = dof_chains(model)

    def distance_rows(self, data: mujoco.MjData) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """After `mj_collision` (and `mj_comPos`): the contacts' distances (K,) m, their body
        pairs (K, 2) and the rows dd/dq (K, nv) of the module docstring."""
        n = data.ncon
        con = data.contact
        bodies = self.model.geom_bodyid[con.geom[:n]]  # (K, 2)
        normal = con.frame[:n, :3]  # (K, 3) from geom 1 to geom 2
        r = con.pos[:n] - data.subtree_com[self.root]  # (K, 3) m
        axis = np.empty((n, 6))  # (r x n, n): its product with cdof (rotation, translation)
        axis[:, 0] = r[:, 1] * normal[:, 2] - r[:, 2] * normal[:, 1]
        axis[:, 1] = r[:, 2] * normal[:, 0] - r[:, 0] * normal[:, 2]
        axis[:, 2] = r[:, 0] * normal[:, 1] - r[:, 1] * normal[:, 0]
        axis[:, 3:] = normal
        rows = self.chain[bodies[:, 1]] - self.chain[bodies[:, 0]]
        rows *= axis @ data.cdof.T
        return con.dist[:n].copy(), bodies, rows

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        data = configuration.data  # kinematics and com frames current (mink's update)
        mujoco.mj_collision(self.model, data)
        if not data.ncon:  # only the contacts within reach become rows: a small QP
            return mink.Constraint()
        dist, bodies, rows = self.distance_rows(data)
        world = self.static[bodies].any(axis=1)
        keep = dist < np.where(world, self.world_detection_distance, self.detection_distance)
        if not keep.all():
            dist, world, rows = dist[keep], world[keep], rows[keep]
        d_min = np.where(world, self.world_minimum_distance, self.minimum_distance)
        return mink.Constraint(G=-rows, h=self.gain * (dist - d_min))


class GapLimit(mink.CollisionAvoidanceLimit):
    """mink 1.3's bound, with `ContactGapLimit`'s two corrections, over a list of geom pairs.

    For geoms whose pairs a fixed MuJoCo model cannot hold (the support boxes, moved between
    frames: `BoxLimit`). Pairs (`geom_id_pairs`: adjacent and welded bodies excluded) and rows
    are mink's: one mj_geomDistance per pair `near_pairs` returns.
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
        self.fromto = np.empty(6)  # the last pair's nearest points, from mj_geomDistance
        self._normal = np.empty(3)
        self._jac = (np.empty((3, model.nv)), np.empty((3, model.nv)))
        self._body = model.geom_bodyid.copy()

    def _normal_row(
        self, model: mujoco.MjModel, data: mujoco.MjData, g1: int, g2: int
    ) -> np.ndarray:
        """(nv,) d(distance)/dq of the pair along its contact normal, from `fromto`: mink's
        `compute_contact_normal_jacobian`, without the Jacobian of a geom on the world body (a
        support box), which is zero."""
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
        """Indices into `geom_id_pairs` of the pairs that may be closer than `distance` (m): all
        of them here; a subclass that knows its geoms narrows the list (`BoxLimit`)."""
        return np.arange(self.max_num_contacts)

    def compute_qp_inequalities(
        self, configuration: mink.Configuration, dt: float
    ) -> mink.Constraint:
        return self.constraint(configuration.data)

    def constraint(self, data: mujoco.MjData) -> mink.Constraint:
        """The bound at `data` (of `self.model`: kinematics and com frames current)."""
        model = self.model
        reach = self.collision_detection_distance
        rows, h = [], []
        for idx in self.near_pairs(data, reach):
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
