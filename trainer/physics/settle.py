"""Dropping robots to the floor and letting them settle, through the :class:`PhysicsBackend`
interface only (any backend can do it): the fallen states a recovery test starts from."""

from __future__ import annotations

import torch

from .backend import PhysicsBackend


def drop_and_settle(
    backend: PhysicsBackend, qpos: torch.Tensor, clearance: float, steps: int, substeps: int
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Drop every env's robot from ``qpos`` (N, 7 + J) and let it come to rest: the fallen states
    a recovery test starts from, batched, through the interface only (any backend can do it).

    Each root is first raised so that its lowest body origin (of ``backend.body_names``) sits
    ``clearance`` m above the ground under it (the floor, z = 0, or a terrain box's top:
    :meth:`PhysicsBackend.ground_height`), released at rest, then simulated for ``steps`` x
    ``substeps`` substeps with the joints' position targets held at the drop pose (the motors
    keep the pose while the robot lands). Returns the settled qpos (N, 7 + J), qvel (N, 6 + J)
    and a (N,) bool flag of envs whose physics diverged on the way (rolled back by the backend:
    their state is not a settled one). The backend is left in the settled state.
    """
    N = backend.num_envs
    ids = torch.arange(N, device=backend.device)
    qpos = qpos.to(backend.device, torch.float32).clone()
    qvel = torch.zeros(N, qpos.shape[1] - 1, device=backend.device)
    backend.set_state(ids, qpos, qvel)
    pos = backend.body_pos_w  # (N, B, 3) m
    above = pos[..., 2] - backend.ground_height(pos[..., :2])
    qpos[:, 2] += clearance - above.min(dim=1).values
    backend.set_state(ids, qpos, qvel)
    targets = qpos[:, 7:].unsqueeze(1).expand(N, substeps, qpos.shape[1] - 7).contiguous()
    diverged = torch.zeros(N, dtype=torch.bool, device=backend.device)
    for _ in range(steps):
        backend.step(targets)
        diverged |= backend.diverged
    return backend.qpos.clone(), backend.qvel.clone(), diverged
