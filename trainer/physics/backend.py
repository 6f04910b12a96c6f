"""The physics interface of the trainer: :class:`PhysicsBackend` and the randomized parameters
it takes (:class:`PhysicsParams`).

Everything that crosses :class:`PhysicsBackend` is a torch tensor on the backend's ``device``;
nothing above it (env, rewards, runner) touches a MuJoCo type, so a GPU backend (MuJoCo Warp,
:mod:`.warp`) can replace the CPU one (:mod:`.cpu`) without changing the env.

State layout (MuJoCo's, also MuJoCo Warp's), J = robot joints in ``RobotConfig.joint_names`` order:
    qpos (N, 7 + J) = [root_pos_w (3) m, root_quat_w (4) wxyz, joint_pos (J) rad]
    qvel (N, 6 + J) = [root_lin_vel_w (3) m/s, root_ang_vel_b (3) rad/s (root body frame), joint_vel (J) rad/s]
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from dataclasses import dataclass, fields

import torch


@dataclass
class PhysicsParams:
    """Randomized physical parameters of E envs (paper Table: domain randomization); J joints, L links.

    All are factors or offsets on the model's nominal values, so :meth:`nominal` is the unrandomized
    robot. ``friction`` is an absolute coefficient.
    """

    friction: torch.Tensor
    """(E,) sliding friction coefficient of every floor contact (MuJoCo has one; see env docs)."""
    kp_scale: torch.Tensor
    """(E, J) factor on each joint's position gain."""
    kd_scale: torch.Tensor
    """(E, J) factor on each joint's damping gain."""
    armature_scale: torch.Tensor
    """(E, J) factor on each joint's armature (reflected rotor inertia)."""
    link_mass_scale: torch.Tensor
    """(E, L) factor on each link's mass (and inertia, same shape and density)."""
    base_mass_add: torch.Tensor
    """(E,) kg added to the base body (inertia scaled by the new/old mass ratio)."""
    base_com_add: torch.Tensor
    """(E, 3) m added to the base body's centre of mass, in the base body frame."""

    @classmethod
    def nominal(
        cls,
        num_envs: int,
        num_joints: int,
        num_links: int,
        friction: float = 1.0,
        device: torch.device | str = "cpu",
    ) -> PhysicsParams:
        ones = lambda *s: torch.ones(*s, device=device)  # noqa: E731
        return cls(
            friction=torch.full((num_envs,), friction, device=device),
            kp_scale=ones(num_envs, num_joints),
            kd_scale=ones(num_envs, num_joints),
            armature_scale=ones(num_envs, num_joints),
            link_mass_scale=ones(num_envs, num_links),
            base_mass_add=torch.zeros(num_envs, device=device),
            base_com_add=torch.zeros(num_envs, 3, device=device),
        )

    def __getitem__(self, idx) -> PhysicsParams:
        return PhysicsParams(**{f.name: getattr(self, f.name)[idx] for f in fields(self)})


class PhysicsBackend(ABC):
    """Batched rigid-body physics of ``num_envs`` copies of the robot on a floor, each env with up
    to ``num_boxes`` static boxes standing on it (terrain, :meth:`set_boxes`; none by default).

    Derived quantities (body poses/velocities, contact forces) are refreshed by :meth:`step` and
    :meth:`set_state`; :meth:`push` changes only the velocities the next step starts from.
    """

    num_envs: int
    num_boxes: int = 0
    """P, terrain boxes each env holds (parked far below the floor when unused)."""
    box_lo_w: torch.Tensor
    """(N, P, 3) m, world: lower corner of each env's boxes (as :meth:`set_boxes` placed them)."""
    box_hi_w: torch.Tensor
    """(N, P, 3) m, world: upper corner; a box with hi <= lo in any axis is parked."""
    num_joints: int
    device: torch.device
    body_names: tuple[str, ...]
    """Bodies whose poses and velocities are read (B)."""
    contact_body_names: tuple[str, ...]
    """Bodies whose floor contact force is read (C)."""
    link_names: tuple[str, ...]
    """Bodies whose masses :class:`PhysicsParams` scales (L)."""
    sim_dt: float
    joint_limits: torch.Tensor
    """(J, 2) rad, lower and upper position limit of each joint."""

    @abstractmethod
    def set_state(self, env_ids: torch.Tensor, qpos: torch.Tensor, qvel: torch.Tensor) -> None:
        """Reset envs ``env_ids`` (E,) long to qpos (E, 7 + J), qvel (E, 6 + J) (module layout)."""

    @abstractmethod
    def step(self, joint_targets: torch.Tensor) -> None:
        """Take S substeps of sim_dt; ``joint_targets`` (N, S, J) rad is the position target of each."""

    @abstractmethod
    def push(self, env_ids: torch.Tensor, lin_vel_w: torch.Tensor, ang_vel_w: torch.Tensor) -> None:
        """Add (E, 3) m/s and (E, 3) rad/s, world frame, to the root velocity of envs ``env_ids``."""

    @abstractmethod
    def set_params(self, env_ids: torch.Tensor, params: PhysicsParams) -> None:
        """Give envs ``env_ids`` (E,) the randomized parameters ``params`` (E rows)."""

    def set_boxes(
        self,
        env_ids: torch.Tensor,
        lo: torch.Tensor,
        hi: torch.Tensor,
        friction: torch.Tensor | None = None,
    ) -> None:
        """Place the terrain boxes of envs ``env_ids`` (E,): axis-aligned, world corners lo, hi
        (E, P, 3) m; rows with hi <= lo in any axis are parked. ``friction`` (E, P): their
        friction coefficient (default: unchanged; :meth:`set_params` gives them the floor's)."""
        if self.num_boxes == 0 and lo.shape[1] == 0:
            return
        if lo.shape[1:] != (self.num_boxes, 3) or hi.shape != lo.shape:
            raise ValueError(
                f"set_boxes: box corners of shape {tuple(lo.shape)} / {tuple(hi.shape)} for a "
                f"pool of {self.num_boxes} boxes per env: expected (E, {self.num_boxes}, 3)"
            )
        ids = env_ids.to(self.device)
        self.box_lo_w[ids] = lo.to(self.device, torch.float32)
        self.box_hi_w[ids] = hi.to(self.device, torch.float32)
        self._place_boxes(ids, friction)

    def _place_boxes(self, env_ids: torch.Tensor, friction: torch.Tensor | None) -> None:
        """Write ``box_lo_w`` / ``box_hi_w`` rows ``env_ids`` into the physics model."""
        raise NotImplementedError(f"{type(self).__name__} has no terrain boxes")

    def ground_height(self, xy: torch.Tensor) -> torch.Tensor:
        """(N, K) m: the height of the ground under points xy (N, K, 2) m, world: the top of the
        highest box of the env whose footprint holds the point, 0 (the floor) elsewhere."""
        if self.num_boxes == 0:
            return torch.zeros(xy.shape[:2], device=xy.device)
        lo, hi = self.box_lo_w.unsqueeze(1), self.box_hi_w.unsqueeze(1)  # (N, 1, P, 3)
        p = xy.unsqueeze(2)  # (N, K, 1, 2)
        solid = (hi > lo).all(-1)
        inside = ((p >= lo[..., :2]) & (p <= hi[..., :2])).all(-1) & solid
        return torch.where(inside, hi[..., 2], 0.0).amax(-1).clamp_min(0.0)

    @property
    @abstractmethod
    def qpos(self) -> torch.Tensor:
        """(N, 7 + J) current positions."""

    @property
    @abstractmethod
    def qvel(self) -> torch.Tensor:
        """(N, 6 + J) current velocities."""

    @property
    @abstractmethod
    def body_pos_w(self) -> torch.Tensor:
        """(N, B, 3) m, body frame origins, world frame."""

    @property
    @abstractmethod
    def body_quat_w(self) -> torch.Tensor:
        """(N, B, 4) wxyz body orientations, world frame."""

    @property
    @abstractmethod
    def body_lin_vel_w(self) -> torch.Tensor:
        """(N, B, 3) m/s, velocity of each body frame origin, world frame."""

    @property
    @abstractmethod
    def body_ang_vel_w(self) -> torch.Tensor:
        """(N, B, 3) rad/s, world frame."""

    @property
    @abstractmethod
    def contact_forces(self) -> torch.Tensor:
        """(N, C, 3) N, net floor contact force on each contact body during the last substep
        (zero right after :meth:`set_state`, before any contact has been solved)."""

    @property
    @abstractmethod
    def diverged(self) -> torch.Tensor:
        """(N,) bool: the last :meth:`step` went non-finite or exploded in these envs. Their state
        was rolled back to the step's start; the caller must :meth:`set_state` them."""


class StoredStateBackend(PhysicsBackend):
    """The read side of :class:`PhysicsBackend` served from tensors that a backend keeps current
    after every ``set_state``/``step``: ``_qpos`` (N, 7 + J), ``_qvel`` (N, 6 + J), ``_bodies`` =
    (pos (N, B, 3), quat (N, B, 4), lin_vel (N, B, 3), ang_vel (N, B, 3)), ``_contact`` (N, C, 3),
    ``_diverged`` (N,). Both MuJoCo backends store their state this way."""

    _qpos: torch.Tensor
    _qvel: torch.Tensor
    _bodies: tuple[torch.Tensor, ...] | list[torch.Tensor]
    _contact: torch.Tensor
    _diverged: torch.Tensor

    @property
    def qpos(self) -> torch.Tensor:
        return self._qpos

    @property
    def qvel(self) -> torch.Tensor:
        return self._qvel

    @property
    def body_pos_w(self) -> torch.Tensor:
        return self._bodies[0]

    @property
    def body_quat_w(self) -> torch.Tensor:
        return self._bodies[1]

    @property
    def body_lin_vel_w(self) -> torch.Tensor:
        return self._bodies[2]

    @property
    def body_ang_vel_w(self) -> torch.Tensor:
        return self._bodies[3]

    @property
    def contact_forces(self) -> torch.Tensor:
        return self._contact

    @property
    def diverged(self) -> torch.Tensor:
        return self._diverged
