"""A mink task that keeps the spatial relations between body parts: an interaction-mesh cost.

After OmniRetarget (Yang et al., arXiv:2509.26633, docs/REFERENCES.md): instead of matching each
point on its own, match each point's offset from its neighbours, so that where the robot cannot
reach every target (its proportions are not the human's, a constraint holds a limb back) the
error goes where it changes the pose's shape least. For N robot points and their human
counterparts,

    p_i = x_b(i) + R_b(i) l_i        (m, world: a point l_i fixed in body b(i))
    h_i                              (m, the human's joint, uniformly scaled: any origin)
    L = I - W,  W_ij = k_ij / sum_j k_ij,  k_ij = exp(-|h_i - h_j|^2 / (2 sigma^2)),  k_ii = 0

error e = (L (x) I3)(p - h) (3N,): the difference of the robot's and the human's Laplacian
coordinates p_i - sum_j W_ij p_j, and Jacobian (L (x) I3) J_p with J_p the points' stacked
translational Jacobians. The error is blind to a common translation of all points: it fixes the
shape, and the bodies' own position targets (mink_tasks.py) fix where the shape is.

Where this fills a gap the paper leaves open to us: OmniRetarget's mesh is a Delaunay
tetrahedralisation of the points, rebuilt each frame, with uniform weights over each vertex's
neighbours. Near-planar poses (standing, arms down) make that tetrahedralisation flip from frame
to frame, and each flip is a step change of the cost, i.e. jerk in the solution. The Gaussian
kernel above gives the same locality (near points dominate each vertex's neighbourhood, far ones
vanish) and changes smoothly with the pose. `sigma` (m) sets the neighbourhood's reach.

Joints the mesh leaves alone (`still_joints`, default in IKParams: the wrists): a hand's point
sits centimetres from its wrist axes, so the wrists are the cheapest lever on it, and the mesh,
which cannot be met exactly (the G1's proportions are not the human's), swung them. On the first
30 s of the shared walk4 the wrists' mean |acceleration| went 4.8 -> 11.1 rad/s^2, and a 2-frame
source glitch changed the wrists for 3 s after it instead of not at all; the hands' orientation
is the orientation targets' business. A point below such a joint is moved up its chain to the
joint's anchor (on the topmost still joint of its chain: for a hand, the wrist roll's, on the
forearm), which no still joint moves, and its human counterpart to the same fraction of the
segment from the nearest mesh point above it (the elbow: p_h = h_a + f (h_i - h_a), f from the
robot's zero pose). The mesh then cannot move those joints, and its Jacobian is still the exact
derivative of its error: zeroing the joints' Jacobian columns instead (the points left on the
hands) let the wrists move the points behind the mesh's back, and the quickstart walk's wrists
swung by up to 1.2 rad twice a stride (joint jerk 283 -> 1,121 rad/s^3; 684 this way).

Robust cost (`huber`, m): the G1 cannot keep every relation (its shoulders do not raise an arm
to the vertical), and a squared cost on one unkept relation bends the rest of the body after it
(with the arms overhead the trunk tilted 3 -> 8 deg from the human's). Each point's residual
r_i = |e_i| is charged Huber's loss instead, quadratic up to `huber` and linear beyond, by the
usual reweighting: its rows' cost is scaled by sqrt(min(1, huber / r_i)) at each linearisation.
"""

from __future__ import annotations

import mink
import mujoco
import numpy as np

from .mink_limits import dof_chains


class InteractionMeshTask(mink.Task):
    """Laplacian-coordinate cost over the points of N bodies (module docstring)."""

    def __init__(
        self,
        model: mujoco.MjModel,
        bodies: tuple[str, ...],
        sigma: float,
        still_joints: tuple[str, ...] = (),
        huber: float = 0.0,
    ):
        """bodies: the N bodies whose points form the mesh; sigma (m): the kernel's reach;
        still_joints: hinge joints the task does not move (module docstring: the points below
        them move up to the topmost one's anchor); huber (m): a point's residual beyond which its
        cost grows linearly (0: quadratic)."""
        if sigma <= 0.0:
            raise ValueError(f"interaction mesh sigma must be > 0 m, got {sigma}")
        self.body_ids = np.array([model.body(b).id for b in bodies])
        N = len(bodies)
        self._pivots = _pivots(model, self.body_ids, {model.joint(j).id for j in still_joints})
        super().__init__(cost=np.zeros(3 * N), gain=1.0, lm_damping=0.0)
        self.k = 3 * N
        self.sigma = float(sigma)
        self.huber = float(huber)
        self.local = np.zeros((N, 3))  # m, the points in their bodies' frames
        self.human = np.zeros((N, 3))  # m, the human's points
        self.laplacian = np.zeros((N, N))  # L = I - W, rows of inactive points zero
        self._eye = np.eye(N)
        self._off_diagonal = 1.0 - self._eye
        self._root = int(model.body_rootid[self.body_ids[0]])
        self._zero_pose = mujoco.MjData(model)  # the robot's zero pose, for the fractions
        mujoco.mj_kinematics(model, self._zero_pose)
        self._matched = self.body_ids.copy()  # the bodies the points were given on
        self.fraction = np.ones(N)  # of the segment from the ancestor's point (pivoted points)
        for i, (body, anchor, _) in self._pivots.items():
            self.body_ids[i] = body
            self.local[i] = anchor
        self._chain_points = dof_chains(model)[self.body_ids][:, None, :]  # (N, 1, nv)

    def set_points(self, local: np.ndarray) -> None:
        """local (N, 3) m: the matched point of each body, in its frame. A pivoted point stays
        on its joint's anchor; its fraction of the segment from its ancestor's point is set here."""
        d = self._zero_pose
        world = d.xpos[self._matched] + np.einsum(
            "nij,nj->ni", d.xmat[self._matched].reshape(-1, 3, 3), local
        )  # (N, 3) m, the matched points in the zero pose
        for i in range(len(local)):
            if i not in self._pivots:
                self.local[i] = local[i]
        pivot = self._robot_points(d)
        for i, (_, _, a) in self._pivots.items():
            self.fraction[i] = np.linalg.norm(pivot[i] - world[a]) / np.linalg.norm(
                world[i] - world[a]
            )

    def set_target(self, human: np.ndarray, weight: np.ndarray) -> None:
        """human (N, 3) m: the human's points this frame; weight (N,) per-point cost (per m), 0
        leaves a point out of the mesh (it is nobody's neighbour)."""
        self.human[:] = human
        for i, (_, _, a) in self._pivots.items():
            self.human[i] = human[a] + self.fraction[i] * (human[i] - human[a])
        human = self.human
        active = (weight > 0.0).astype(float)
        diff = human[:, None] - human[None]  # (N, N, 3) m
        k = np.exp(np.einsum("ijk,ijk->ij", diff, diff) * (-0.5 / self.sigma**2))
        k *= active[:, None] * active[None] * self._off_diagonal
        total = k.sum(axis=1, keepdims=True)
        k /= np.where(total > 0.0, total, 1.0)  # W: rows of points without neighbours zero
        np.subtract(self._eye, k, out=self.laplacian)
        self.laplacian *= active[:, None]
        self.cost[:] = np.repeat(weight, 3)

    def compute_qp_residual(self, configuration: mink.Configuration):
        # the error and the Jacobian from one evaluation of the points, with Huber's reweighting
        data = configuration.data
        points = self._robot_points(data)
        error = (self.laplacian @ (points - self.human)).reshape(-1)
        cost = self.cost
        if self.huber > 0.0:  # each point's rows reweighted at this linearisation
            norm = np.linalg.norm(error.reshape(-1, 3), axis=1)  # (N,) m
            factor = np.sqrt(np.minimum(1.0, self.huber / np.maximum(norm, 1e-12)))
            self.cost = cost * np.repeat(factor, 3)
        try:
            return self._weighted_residual(error, self._jacobian(data, points))
        finally:
            self.cost = cost

    def _robot_points(self, data: mujoco.MjData) -> np.ndarray:
        """(N, 3) m world positions of the robot's points."""
        rot = data.xmat[self.body_ids].reshape(-1, 3, 3)
        return data.xpos[self.body_ids] + np.einsum("nij,nj->ni", rot, self.local)

    def compute_error(self, configuration: mink.Configuration) -> np.ndarray:
        residual = self._robot_points(configuration.data) - self.human
        return (self.laplacian @ residual).reshape(-1)

    def compute_jacobian(self, configuration: mink.Configuration) -> np.ndarray:
        data = configuration.data
        return self._jacobian(data, self._robot_points(data))

    def _jacobian(self, data: mujoco.MjData, points: np.ndarray) -> np.ndarray:
        """(3N, nv) of the error, at the robot's points (N, 3) m. All points at once from the
        dofs' motion axes (MuJoCo's cdof, [angular, linear] at the tree's centre of mass c,
        current after mink's update): a dof moves point p at v + w x (p - c) if it lies between
        the root and p's body; what mj_jac gives point by point, without a loop over them."""
        r = points - data.subtree_com[self._root]  # (N, 3) m
        w, v = data.cdof[:, :3].T, data.cdof[:, 3:].T  # (3, nv) each
        jac = np.empty((len(r), 3, w.shape[1]))  # (N, 3, nv): v + w x r, row by row
        jac[:, 0] = v[0] + w[1] * r[:, 2, None] - w[2] * r[:, 1, None]
        jac[:, 1] = v[1] + w[2] * r[:, 0, None] - w[0] * r[:, 2, None]
        jac[:, 2] = v[2] + w[0] * r[:, 1, None] - w[1] * r[:, 0, None]
        jac *= self._chain_points
        return (self.laplacian @ jac.reshape(len(r), -1)).reshape(self.k, -1)


def _pivots(model: mujoco.MjModel, body_ids: np.ndarray, still: set[int]) -> dict:
    """Point index -> (body, anchor (3,) m in it, ancestor point index) for the points below a
    still joint: the topmost still joint's body and anchor, and the nearest mesh point above."""
    pivots = {}
    for i, b in enumerate(body_ids):
        top, body = None, int(b)
        while body > 0:
            first = model.body_jntadr[body]
            for j in range(first, first + model.body_jntnum[body]):
                if j in still:
                    top = j
            body = model.body_parentid[body]
        if top is None:
            continue
        pivot = int(model.jnt_bodyid[top])
        above, ancestor = model.body_parentid[pivot], None
        while above > 0 and ancestor is None:
            hits = np.flatnonzero(body_ids == above)
            ancestor = int(hits[0]) if len(hits) else None
            above = model.body_parentid[above]
        if ancestor is None:
            raise ValueError(
                f"interaction mesh: body {model.body(int(b)).name!r} is below the still joint "
                f"{model.joint(top).name!r} and no mesh body is above it; add one (the elbow for "
                "a hand) or leave the joint moving"
            )
        pivots[i] = (pivot, model.jnt_pos[top].copy(), ancestor)
    return pivots
