"""Quaternion helpers (numpy), wxyz everywhere, batched over leading axes.

Conventions: a quaternion ``q`` of shape (..., 4) is (w, x, y, z), unit norm, and rotates vectors
from the body frame to the world frame: v_w = R(q) v_b. scipy's Rotation (xyzw) is used for the
conversions it does well; the conversion to and from xyzw happens only here.
"""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation


def wxyz_to_xyzw(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 1:4], q[..., :1]], axis=-1)


def xyzw_to_wxyz(q: np.ndarray) -> np.ndarray:
    return np.concatenate([q[..., 3:4], q[..., :3]], axis=-1)


def normalize(q: np.ndarray) -> np.ndarray:
    return q / np.linalg.norm(q, axis=-1, keepdims=True)


def canonical(q: np.ndarray) -> np.ndarray:
    """Same rotation with w >= 0 (q and -q are the same rotation)."""
    return np.where(q[..., :1] < 0.0, -q, q)


def mul(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Hamilton product a * b, shapes broadcast: (..., 4)."""
    aw, ax, ay, az = np.moveaxis(a, -1, 0)
    bw, bx, by, bz = np.moveaxis(b, -1, 0)
    return np.stack(
        [
            aw * bw - ax * bx - ay * by - az * bz,
            aw * bx + ax * bw + ay * bz - az * by,
            aw * by - ax * bz + ay * bw + az * bx,
            aw * bz + ax * by - ay * bx + az * bw,
        ],
        axis=-1,
    )


def conj(q: np.ndarray) -> np.ndarray:
    return q * np.array([1.0, -1.0, -1.0, -1.0], dtype=q.dtype)


def cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """a x b of vectors (..., 3), broadcast: np.cross's arithmetic without its axis handling
    (same result, 1.5-2.5x faster on the batches of the hot paths)."""
    out = np.empty(np.broadcast_shapes(a.shape, b.shape), dtype=np.result_type(a, b))
    a0, a1, a2 = a[..., 0], a[..., 1], a[..., 2]
    b0, b1, b2 = b[..., 0], b[..., 1], b[..., 2]
    out[..., 0] = a1 * b2 - a2 * b1
    out[..., 1] = a2 * b0 - a0 * b2
    out[..., 2] = a0 * b1 - a1 * b0
    return out


def rotate(q: np.ndarray, v: np.ndarray) -> np.ndarray:
    """Rotate vectors v (..., 3) by quaternions q (..., 4)."""
    w = q[..., :1]
    u = q[..., 1:4]
    t = 2.0 * cross(u, v)
    return v + w * t + cross(u, t)


def from_matrix(m: np.ndarray) -> np.ndarray:
    """Rotation matrices (..., 3, 3) -> quaternions (..., 4) wxyz, w >= 0."""
    shape = m.shape[:-2]
    q = Rotation.from_matrix(m.reshape(-1, 3, 3)).as_quat()
    return canonical(xyzw_to_wxyz(q)).reshape(*shape, 4)


def to_matrix(q: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) wxyz -> rotation matrices (..., 3, 3)."""
    shape = q.shape[:-1]
    return Rotation.from_quat(wxyz_to_xyzw(q.reshape(-1, 4))).as_matrix().reshape(*shape, 3, 3)


def from_axis_angle(rotvec: np.ndarray) -> np.ndarray:
    """Rotation vectors (..., 3) rad -> quaternions (..., 4) wxyz."""
    shape = rotvec.shape[:-1]
    q = Rotation.from_rotvec(rotvec.reshape(-1, 3)).as_quat()
    return xyzw_to_wxyz(q).reshape(*shape, 4)


def log(q: np.ndarray) -> np.ndarray:
    """SO(3) log: quaternions (..., 4) -> rotation vectors (..., 3) rad, angle in [0, pi]."""
    q = canonical(q)
    v = q[..., 1:4]
    s = np.linalg.norm(v, axis=-1, keepdims=True)
    angle = 2.0 * np.arctan2(s, q[..., :1])
    # angle / s -> 2 as s -> 0 (first-order expansion), avoids 0/0.
    scale = np.where(s > 1e-12, angle / np.maximum(s, 1e-12), 2.0)
    return v * scale


def yaw(q: np.ndarray) -> np.ndarray:
    """Yaw angle psi (...,) rad of the Z-Y-X decomposition R = Rz(psi) Ry(theta) Rx(phi)."""
    w, x, y, z = np.moveaxis(q, -1, 0)
    return np.arctan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def from_yaw(psi: np.ndarray) -> np.ndarray:
    """Quaternions (..., 4) of pure rotations about +z by psi (...,) rad."""
    psi = np.asarray(psi)
    zeros = np.zeros_like(psi)
    return np.stack([np.cos(psi / 2), zeros, zeros, np.sin(psi / 2)], axis=-1)


def slerp(q0: np.ndarray, q1: np.ndarray, t: np.ndarray) -> np.ndarray:
    """Spherical interpolation between q0 and q1 (..., 4) at fractions t (...,), shortest path."""
    dot = np.sum(q0 * q1, axis=-1)
    q1 = np.where(dot[..., None] < 0.0, -q1, q1)
    dot = np.abs(dot)
    t = np.asarray(t)[..., None]
    theta = np.arccos(np.clip(dot, -1.0, 1.0))[..., None]
    sin_theta = np.sin(theta)
    near = sin_theta < 1e-6
    safe = np.where(near, 1.0, sin_theta)
    w0 = np.where(near, 1.0 - t, np.sin((1.0 - t) * theta) / safe)
    w1 = np.where(near, t, np.sin(t * theta) / safe)
    return normalize(w0 * q0 + w1 * q1)
