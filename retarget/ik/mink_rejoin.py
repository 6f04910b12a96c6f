"""Rejoining the human after the frame-by-frame IK was caught on another branch of a limb.

Warm-started from the previous frame, the IK follows a local minimum: an arm that went overhead
and came down with shoulder pitch and roll at their ranges (the Euler-equivalent branch of the
same upper arm) stays there for as long as the human's arm stays near it, and moving it back
costs the targets more before it costs less, so no step takes it. It then stays off the human
for seconds after the motion that put it there is over.

Per limb (each arm from the shoulder, and with `rejoin_legs` each leg from the hip: the hinges
between the limb's end and the trunk), `Rejoin` watches the IK's own position error of the limb's tracked bodies after
each frame's step. Where the largest stays above `IKParams.rejoin_error` for `rejoin_after`
seconds, the backend re-seeds the limb: the frame solved again from the same pose with that
limb's joints at each seed of `rejoin_seeds` (the default pose, and the default pose with the
listed joints changed: an arm raised forward to overhead, the one branch on which the G1's arm
reaches straight up, its shoulder roll stopping at 129 deg sideways), in the first frame's
small steps (`MinkIK._reseed`). If the limb's task cost at the best is below `rejoin_gain` x
the current one and the best is on another branch (a joint more than `rejoin_branch` rad from
the limb's: a limb that only lags behind a fast human one is near its re-seed, and catches up
by itself), its joints become a goal: a posture cost `rejoin_weight` per rad pulls the
limb's joints toward them, at the IK's speed budget and inside its collision constraints, until
every one is within `rejoin_reach` rad of it (or `rejoin_max` seconds have passed), and
ordinary tracking takes over on the right branch. A limb that stays off is re-seeded again every `rejoin_retry` seconds.
"""

from __future__ import annotations

import mujoco
import numpy as np

from ...motionlib.robot import chain_hinges


def limb_joints(model: mujoco.MjModel, ends: tuple[str, ...], trunk: str) -> list[np.ndarray]:
    """Hinge joint ids of each limb: those between each end body and the trunk body (the
    trunk's own chain, a waist, left out)."""
    shared = set(chain_hinges(model, model.body(trunk).id))
    return [
        np.array([j for j in chain_hinges(model, model.body(end).id) if j not in shared])
        for end in ends
    ]


class Rejoin:
    """The per-limb watch and goals of the module docstring, for one IK model and body list."""

    def __init__(
        self, model: mujoco.MjModel, body_ids: np.ndarray, default_qpos: np.ndarray, params
    ):
        self.params = params
        arms = limb_joints(model, ("left_wrist_yaw_link", "right_wrist_yaw_link"), "torso_link")
        legs = limb_joints(model, ("left_ankle_roll_link", "right_ankle_roll_link"), "pelvis")
        self.joints = arms + (legs if params.rejoin_legs else [])  # (L,) hinge joint ids
        self.qpos = [model.jnt_qposadr[j] for j in self.joints]
        # per limb, the seeds' values (S, n) of its joints: the default pose, changed per seed
        # where a joint's name ends with a listed name (a seed that changes none is left out)
        self.seeds = []
        for j, adr in zip(self.joints, self.qpos):
            names = [model.joint(int(i)).name for i in j]
            rows = []
            for seed in params.rejoin_seeds:
                row = default_qpos[adr].copy()
                for k, name in enumerate(names):
                    row[k] = next((v for end, v in seed if name.endswith(end)), row[k])
                if not any(np.array_equal(row, r) for r in rows):
                    rows.append(row)
            self.seeds.append(np.array(rows))
        self.dofs = [model.jnt_dofadr[j] for j in self.joints]
        # the task's bodies that each limb moves: its joints are on their chains
        chains = [set(chain_hinges(model, int(b))) for b in body_ids]
        self.bodies = [
            np.array([k for k, c in enumerate(chains) if c & set(j.tolist())], dtype=int)
            for j in self.joints
        ]
        # (L, K) 1 where a limb moves a body: every limb's largest error in one product
        self.member = np.zeros((len(self.joints), len(body_ids)))
        for limb, bodies in enumerate(self.bodies):
            self.member[limb, bodies] = 1.0
        self.reset(30.0)

    def reset(self, fps: float) -> None:
        """A new clip at `fps`: no limb is off, none has a goal."""
        p = self.params
        self.after = max(1, int(round(p.rejoin_after * fps)))
        self.retry = max(1, int(round(p.rejoin_retry * fps)))
        self.longest = max(1, int(round(p.rejoin_max * fps)))
        L = len(self.joints)
        self.off = np.zeros(L, int)  # frames each limb has been off in a row
        self.next_try = np.zeros(L, int)
        self.goal: list[np.ndarray | None] = [None] * L  # qpos of the limb's joints
        self.until = np.zeros(L, int)

    def due(self, t: int, error: np.ndarray) -> list[int]:
        """Limbs to re-seed at frame t, from the tracked bodies' position errors (K,) m."""
        off = (self.member * error).max(axis=1, initial=0.0) > self.params.rejoin_error
        self.off = np.where(off, self.off + 1, 0)
        free = np.array([g is None for g in self.goal])
        due = np.flatnonzero((self.off >= self.after) & (t >= self.next_try) & free)
        self.next_try[due] = t + self.retry
        return due.tolist()

    def start(self, limb: int, goal: np.ndarray, t: int) -> None:
        self.goal[limb] = goal
        self.until[limb] = t + self.longest

    def active(self) -> bool:
        return any(g is not None for g in self.goal)

    def pull(self, q: np.ndarray, t: int, target: np.ndarray, cost: np.ndarray) -> None:
        """Drop the goals limb pose q (nq,) has reached (or held too long) by frame t; write the
        others into the posture task's target (nq,) and cost (nv,) in place."""
        p = self.params
        for limb, goal in enumerate(self.goal):
            if goal is None:
                continue
            if np.abs(q[self.qpos[limb]] - goal).max() < p.rejoin_reach or t > self.until[limb]:
                self.goal[limb] = None
                self.off[limb] = 0
                continue
            target[self.qpos[limb]] = goal
            cost[self.dofs[limb]] = p.rejoin_weight
