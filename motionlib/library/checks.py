"""Value checks: what a checksum cannot vouch for (values written wrong in the first place).

The writer applies :class:`ValueChecks` to every new clip and the reader to what it loads, so a
library that was written also opens; NaN/Inf are refused on open with the clip and frame.
"""

from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ..robot import RobotConfig, build_mj_model, load_robot_config
from .schema import READ_BLOCK, ClipInfo, LibraryError


@dataclass(frozen=True)
class ValueChecks:
    """Checks on the values of a library, which a checksum cannot vouch for (it only proves the
    bytes are those written). The writer applies them to every new clip and
    :meth:`MotionLibrary.open` to what it loads, so a library that was written also opens.

    joint_limit_tol: rad a joint may lie outside the model's range (retargeting holds the range;
        the margin admits imported clips that graze it, a corrupt value is far outside).
    quat_norm_tol: allowed | |q| - 1 | of the stored (normalised, float32) quaternions.
    joint_vel_tol: rad/s allowed between joint_vel and the central differences of joint_pos,
        which is how the writer derives it (float32 rounding gives ~1e-5 rad/s at 50 Hz).
    root_vel_tol: m/s allowed between the root body's linear velocity and d(root_pos)/dt.
    """

    joint_limit_tol: float = 0.1
    quat_norm_tol: float = 1e-3
    joint_vel_tol: float = 1e-2
    root_vel_tol: float = 1e-2


def model_joint_limits(model, robot: RobotConfig) -> np.ndarray:
    """(J, 2) rad position ranges of the robot's joints, in its joint order."""
    return np.array([model.joint(name).range for name in robot.joint_names], dtype=np.float64)


def library_joint_limits(attrs: dict, num_joints: int) -> np.ndarray | None:
    """(J, 2) rad: the ranges stored with the library, or for one written before they were stored,
    the bundled robot's if it is the library's robot; None (no limit check) otherwise."""
    if "joint_limits" in attrs:
        lim = np.asarray(json.loads(attrs["joint_limits"]), dtype=np.float64)
        return lim if lim.shape == (num_joints, 2) else None
    robot = load_robot_config()
    if str(attrs["robot_fingerprint"]) != robot.fingerprint:
        return None
    return model_joint_limits(build_mj_model(robot), robot)


def check_values(
    fields: dict[str, np.ndarray],
    clips: list[ClipInfo],
    fps: float,
    joint_limits: np.ndarray | None,
    joint_names: list[str],
    body_names: list[str],
    checks: ValueChecks,
    root_body: str | None = None,
) -> tuple[str, str] | None:
    """The first value that fails :class:`ValueChecks` in frames laid out as in a library (global
    frame index, ``clips`` in order): (clip name, message naming field, frame and values), or None.

    Checks what is present: joint_pos within ``joint_limits`` (J, 2) rad + tol; root_quat and
    body_quat_w of unit norm; joint_vel equal to the central differences of joint_pos (one-sided
    at clip ends, as the writer derives them); the root body's body_lin_vel_w (if ``root_body``,
    default the first of ``body_names``, is loaded) equal to those of root_pos.
    """
    n = next(iter(fields.values())).shape[0] if fields else 0
    if n == 0:
        return None
    dt = 1.0 / fps
    starts = np.repeat([c.start for c in clips], [c.length for c in clips])
    stops = np.repeat([c.stop for c in clips], [c.length for c in clips])
    root_body = body_names[0] if root_body is None and body_names else root_body
    root = body_names.index(root_body) if root_body in body_names else None
    if joint_limits is not None:
        low = (joint_limits[:, 0] - checks.joint_limit_tol).astype(np.float32)
        high = (joint_limits[:, 1] + checks.joint_limit_tol).astype(np.float32)
    lo_n2, hi_n2 = (1 - checks.quat_norm_tol) ** 2, (1 + checks.quat_norm_tol) ** 2
    for lo in range(0, n, READ_BLOCK):
        hi = min(n, lo + READ_BLOCK)
        t = np.arange(lo, hi)
        prev, nxt = np.maximum(t - 1, starts[lo:hi]), np.minimum(t + 1, stops[lo:hi] - 1)
        span = ((nxt - prev) * dt).astype(np.float32)
        span = np.where(
            span > 0, span, np.float32(np.inf)
        )  # a one-frame clip: derivative 0, as the writer's
        bad: list[
            tuple[int, int, str]
        ] = []  # (rank, global frame, message) of each check's first failure
        if "joint_pos" in fields and joint_limits is not None:
            q = fields["joint_pos"][lo:hi]
            over = (q < low) | (q > high)  # (T, J)
            if over.any():
                f, j = np.argwhere(over)[0]
                bad.append(
                    (
                        0,
                        lo + f,
                        f"joint_pos of {joint_names[j]} is {q[f, j]:.4g} rad at frame {{}}, "
                        f"outside its range [{joint_limits[j, 0]:.3f}, "
                        f"{joint_limits[j, 1]:.3f}] rad by "
                        f"more than {checks.joint_limit_tol:g} rad",
                    )
                )
        for key in ("root_quat", "body_quat_w"):
            if key not in fields:
                continue
            x = fields[key][lo:hi]
            norm2 = np.einsum(
                "...i,...i->...", x, x
            )  # |q|^2, float32 (exact enough for the tolerance)
            off = (norm2 < lo_n2) | (norm2 > hi_n2)
            if off.any():
                idx = np.argwhere(off)[0]
                norm = np.sqrt(norm2)
                body = f" (body {body_names[idx[1]]})" if key == "body_quat_w" else ""
                bad.append(
                    (
                        0,
                        lo + idx[0],
                        f"{key}{body} has norm {norm[tuple(idx)]:.4g} at frame {{}}; "
                        "quaternions must be of unit length",
                    )
                )
        pairs = [("joint_pos", "joint_vel", None, checks.joint_vel_tol, "rad/s")]
        if root is not None:
            pairs.append(("root_pos", "body_lin_vel_w", root, checks.root_vel_tol, "m/s"))
        for pos_key, vel_key, body, tol, unit in pairs:
            if pos_key not in fields or vel_key not in fields:
                continue
            pos = fields[pos_key]
            fd = (pos[nxt] - pos[prev]) / span[
                :, None
            ]  # float32: ~1e-4 m/s at 100 m from the origin
            vel = fields[vel_key][lo:hi] if body is None else fields[vel_key][lo:hi, body]
            err = np.abs(vel - fd) > tol
            if err.any():
                f, j = np.argwhere(err)[0]
                what = (
                    f"joint_vel of {joint_names[j]}"
                    if body is None
                    else f"body_lin_vel_w of {root_body}"
                )
                bad.append(
                    (
                        1,
                        lo + f,
                        f"{what} is {vel[f, j]:.4g} {unit} at frame {{}}, but the positions at the "
                        f"library's rate ({fps} Hz) give {fd[f, j]:.4g} {unit}",
                    )
                )
        if bad:
            # Values out of range before inconsistent velocities: a wrong position also makes the
            # velocities of its neighbours disagree, but the position is the one to name.
            _, frame, message = min(bad)
            clip = next(c for c in clips if c.start <= frame < c.stop)
            local = frame - clip.start
            return clip.name, message.format(
                f"{local}" + (f" (global frame {frame})" if local != frame else "")
            )
    return None


def raise_not_finite(
    path: Path, key: str, data: np.ndarray, first: int, clips: list[ClipInfo]
) -> None:
    # A row sum is non-finite iff a value in it is NaN/Inf (finite float32 sums cannot overflow
    # float64), so the cheap check above only falls through to this exact search on failure.
    frame = first + int(np.argmax(~np.isfinite(data).all(axis=1)))
    clip = next((c for c in clips if c.start <= frame < c.stop), None)
    local = frame - clip.start if clip else frame
    raise LibraryError(
        path,
        f"{key} is NaN or Inf at frame {local} (global frame {frame}); re-create this clip",
        clip=clip.name if clip else None,
    )
