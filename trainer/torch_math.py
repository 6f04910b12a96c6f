"""Quaternion and frame maths in torch for the trainer, batched over leading dimensions.

Conventions (the same as :mod:`stubborn.motionlib.quat`, which is the numpy twin used offline):
a quaternion ``q`` of shape (..., 4) is (w, x, y, z), unit norm, and rotates vectors from the body
frame to the world frame, v_w = R(q) v_b. Angles are in radians, positions in metres. Every function
works on any device and dtype and never loops over environments.

The drift-invariant yaw-aligned tracking representation of the paper (Appendix, "Drift-Invariant
Yaw-Aligned Tracking Representation") is :func:`yaw_align`; :func:`to_yaw_frame` expresses free
vectors (velocities) in the same heading-free frame.
"""

from __future__ import annotations

import torch


def quat_mul(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """Hamilton product a * b; shapes (..., 4) broadcast. R(a * b) = R(a) R(b)."""
    aw, ax, ay, az = a.unbind(-1)
    bw, bx, by, bz = b.unbind(-1)
    return torch.stack(
        (
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ),
        dim=-1,
    )


def quat_conj(q: torch.Tensor) -> torch.Tensor:
    """Conjugate (= inverse for unit quaternions), (..., 4)."""
    return torch.cat((q[..., :1], -q[..., 1:]), dim=-1)


def quat_rotate(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R(q) v for q (..., 4) and v (..., 3), shapes broadcast."""
    shape = torch.broadcast_shapes(q.shape[:-1], v.shape[:-1])
    w = q[..., :1]
    u = q[..., 1:].expand(*shape, 3)
    v = v.expand(*shape, 3)
    # v' = v + 2w (u x v) + 2 u x (u x v), the expanded sandwich product q v q*.
    t = 2.0 * torch.linalg.cross(u, v)
    return v + w * t + torch.linalg.cross(u, t)


def quat_rotate_inverse(q: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """R(q)^T v for q (..., 4) and v (..., 3), shapes broadcast."""
    return quat_rotate(quat_conj(q), v)


def quat_from_yaw(psi: torch.Tensor) -> torch.Tensor:
    """Quaternions (..., 4) of the rotations Rz(psi) about +z, psi (...,) rad."""
    half = 0.5 * psi
    zeros = torch.zeros_like(psi)
    return torch.stack((torch.cos(half), zeros, zeros, torch.sin(half)), dim=-1)


def yaw_from_quat(q: torch.Tensor) -> torch.Tensor:
    """Yaw psi (...,) rad in (-pi, pi] of the Z-Y-X decomposition R = Rz(psi) Ry(theta) Rx(phi).

    paper Appendix (yaw-aligned representation): psi = atan2(R[1,0], R[0,0]) since
    R[0,0] = cos(theta) cos(psi) and R[1,0] = cos(theta) sin(psi). Like every Z-Y-X decomposition
    it is ill-conditioned at pitch theta = +-pi/2 (body x axis vertical, e.g. lying prone), where
    both entries vanish; the paper accepts this and so do we (atan2 still returns a finite angle).
    """
    w, x, y, z = q.unbind(-1)
    return torch.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def yaw_quat(q: torch.Tensor) -> torch.Tensor:
    """The heading part Rz(psi) of q, as a quaternion (..., 4)."""
    return quat_from_yaw(yaw_from_quat(q))


def quat_error_angle(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """Geodesic angle (...,) rad in [0, pi] between unit quaternions q1 and q2 (..., 4).

    paper Eq. (1): e^q = 2 arccos(|<q1, q2>|). Evaluated as 2 atan2(||v||, |w|) with
    (w, v) = q1* q2, whose scalar part is exactly <q1, q2>: the two are equal for unit
    quaternions, but arccos near 1 loses all precision in float32 (angles below ~5e-4 rad read as 0)
    and needs clamping when rounding pushes |<q1, q2>| above 1; atan2 needs neither.
    """
    d = quat_mul(quat_conj(q1), q2)
    return 2.0 * torch.atan2(torch.linalg.vector_norm(d[..., 1:], dim=-1), d[..., 0].abs())


def quat_to_matrix(q: torch.Tensor) -> torch.Tensor:
    """Rotation matrices (..., 3, 3) of unit quaternions (..., 4)."""
    w, x, y, z = q.unbind(-1)
    return torch.stack(
        (
            1 - 2 * (y * y + z * z),
            2 * (x * y - w * z),
            2 * (x * z + w * y),
            2 * (x * y + w * z),
            1 - 2 * (x * x + z * z),
            2 * (y * z - w * x),
            2 * (x * z - w * y),
            2 * (y * z + w * x),
            1 - 2 * (x * x + y * y),
        ),
        dim=-1,
    ).reshape(*q.shape[:-1], 3, 3)


def quat_to_rot6d(q: torch.Tensor) -> torch.Tensor:
    """Continuous 6D orientation feature (..., 6): the first two columns of R(q), column-major.

    Unlike the quaternion it has no sign ambiguity (q and -q give the same feature), which is why
    it is the usual network input for orientations (Zhou et al. 2019; BeyondMimic's observations).
    """
    m = quat_to_matrix(q)
    return torch.cat((m[..., :, 0], m[..., :, 1]), dim=-1)


def projected_gravity(q: torch.Tensor) -> torch.Tensor:
    """Unit gravity direction (0, 0, -1) expressed in the body frame of q (..., 4) -> (..., 3)."""
    g = torch.tensor((0.0, 0.0, -1.0), dtype=q.dtype, device=q.device)
    return quat_rotate_inverse(q, g)


def to_yaw_frame(root_quat_w: torch.Tensor, vec_w: torch.Tensor) -> torch.Tensor:
    """Express world vectors in the yaw-aligned frame Psi of the root: Rz(psi)^T v.

    root_quat_w: (N, 4); vec_w: (N, 3) or (N, ..., 3), e.g. body velocities (N, B, 3). Only the
    heading is removed: pitch and roll stay in the vector, as in the paper's representation.
    """
    psi = yaw_from_quat(root_quat_w).reshape(-1, *([1] * (vec_w.dim() - 2)))
    c, s = torch.cos(psi), torch.sin(psi)
    x, y, z = vec_w.unbind(-1)
    # Rz(psi)^T = [[c, s, 0], [-s, c, 0], [0, 0, 1]].
    return torch.stack((c * x + s * y, -s * x + c * y, z), dim=-1)


def yaw_align(
    root_pos_w: torch.Tensor,
    root_quat_w: torch.Tensor,
    body_pos_w: torch.Tensor,
    body_quat_w: torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Body poses in the yaw-aligned root frame Psi (paper Appendix, T_i^Psi = (T_Psi^W)^-1 T_i^W).

    T_Psi^W = [Rz(psi), p_B^W] with psi the Z-Y-X yaw of the root (base) orientation, so
        p_tilde_i = Rz(psi)^T (p_i^W - p_B^W),   R_tilde_i = Rz(psi)^T R_i^W.

    Args:
        root_pos_w: (N, 3) base position p_B^W, metres.
        root_quat_w: (N, 4) base orientation R_B^W, wxyz.
        body_pos_w: (N, B, 3) body positions p_i^W, metres.
        body_quat_w: (N, B, 4) body orientations R_i^W, wxyz.

    Returns:
        p_tilde (N, B, 3) metres and q_tilde (N, B, 4) wxyz. Both are invariant to any rotation of
        the world about z and any translation (q_tilde up to the sign of the quaternion).
    """
    p_tilde = to_yaw_frame(root_quat_w, body_pos_w - root_pos_w.unsqueeze(-2))
    q_tilde = quat_mul(quat_conj(yaw_quat(root_quat_w)).unsqueeze(-2), body_quat_w)
    return p_tilde, q_tilde
