"""The reference motion as the env reads it: per library frame, the root state in the world frame
and the tracked bodies in the reference's own yaw-aligned root frame (paper Appendix),
precomputed once for the whole library."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ...motionlib.library import MotionLibrary
from ..torch_math import to_yaw_frame, yaw_align
from .rewards import TrackingState


@dataclass
class Reference:
    """The reference at a batch of frames (views into the precomputed table)."""

    root_pos: torch.Tensor  # (N, 3) world
    root_quat: torch.Tensor  # (N, 4) world
    root_lin_vel: torch.Tensor  # (N, 3) world
    root_ang_vel: torch.Tensor  # (N, 3) world
    tracking: TrackingState  # yaw-aligned bodies, joints


class ReferenceTable:
    """Everything the env reads from the reference, per library frame.

    The yaw-aligned body quantities of the reference depend on the frame only, so aligning them
    once here takes their cost off every step; the table replaces the library's arrays.
    """

    def __init__(self, lib: MotionLibrary, root_body: str, device: torch.device):
        fields = {}
        root = lib.body_names.index(root_body)
        chunk = 65536
        parts = []
        for start in range(0, lib.num_frames, chunk):
            idx = torch.arange(start, min(start + chunk, lib.num_frames), device=device)
            g = lib.gather(idx)
            p_tilde, q_tilde = yaw_align(
                g["root_pos"], g["root_quat"], g["body_pos_w"], g["body_quat_w"]
            )
            cols = {
                "root_pos": g["root_pos"],
                "root_quat": g["root_quat"],
                "root_lin_vel": g["body_lin_vel_w"][:, root],
                "root_ang_vel": g["body_ang_vel_w"][:, root],
                "joint_pos": g["joint_pos"],
                "joint_vel": g["joint_vel"],
                "body_pos": p_tilde,
                "body_quat": q_tilde,
                "body_lin_vel": to_yaw_frame(g["root_quat"], g["body_lin_vel_w"]),
                "body_ang_vel": to_yaw_frame(g["root_quat"], g["body_ang_vel_w"]),
            }
            if not fields:
                col = 0
                for key, value in cols.items():
                    shape = value.shape[1:]
                    fields[key] = (col, col + shape.numel(), shape)
                    col += shape.numel()
            parts.append(torch.cat([v.reshape(len(idx), -1) for v in cols.values()], dim=1))
        self._table = torch.cat(parts).contiguous()
        self._fields = fields

    def __call__(self, frames: torch.Tensor) -> Reference:
        """The reference at global frames (E,) long."""
        rows = self._table.index_select(0, frames)
        n = rows.shape[0]
        f = {k: rows[:, a:b].view(n, *shape) for k, (a, b, shape) in self._fields.items()}
        tracking = TrackingState(
            f["joint_pos"],
            f["joint_vel"],
            f["body_pos"],
            f["body_quat"],
            f["body_lin_vel"],
            f["body_ang_vel"],
        )
        return Reference(
            f["root_pos"], f["root_quat"], f["root_lin_vel"], f["root_ang_vel"], tracking
        )

    def joint_pos(self, frames: torch.Tensor) -> torch.Tensor:
        """The reference joint positions (E, J) rad at global frames (E,) long (one column slice:
        what residual actions add to every step)."""
        a, b, _ = self._fields["joint_pos"]
        return self._table.index_select(0, frames)[:, a:b]
