"""The 3D scene of the viewer (viser): the G1 with its visual meshes, the stored source skeleton,
the support boxes and the floor.

The robot is drawn the way `motionlib/render.py` draws it, from the one model builder
(`build_mj_model`, through `robot_geometry`): each body's visual mesh geoms (the URDF's meshes and colours) hang under a
frame node per body, and a frame is shown by setting those nodes to the stored body poses
(`frames/body_pos_w`, `body_quat_w`): no kinematics in the viewer.
"""

from __future__ import annotations

import mujoco
import numpy as np
import viser

from ..render import skeleton_bones
from ..robot import body_names, robot_geometry

SKELETON_RGB = (255, 90, 25)  # the orange of render.py's stick figure
BOX_RGB = (140, 115, 75)


class RobotScene:
    """Scene nodes of one server: `show(body_pos (B, 3), body_quat (B, 4), keypoints (S, 3))`."""

    def __init__(self, server: viser.ViserServer, opacity: float = 0.8):
        self.server = server
        model = robot_geometry().model  # the model builder's G1, shared read only (metrics.py)
        self.model = model
        self.names = body_names(model)
        scene = server.scene
        scene.set_up_direction("+z")
        # viser's default distance fog washes out a robot a few metres away
        scene.configure_fog(near=20.0, far=80.0, enabled=False)
        scene.add_grid(
            "/floor",
            width=40.0,
            height=40.0,
            plane="xy",
            cell_size=0.5,
            section_size=1.0,
            cell_color=(170, 175, 180),
            section_color=(120, 125, 130),
            plane_color=(205, 210, 215),
            plane_opacity=0.0,
            shadow_opacity=0.3,
        )
        self.bodies = [scene.add_frame(f"/robot/{n}", show_axes=False) for n in self.names]
        self.meshes = []
        for g in range(model.ngeom):
            body = model.geom_bodyid[g]
            # the URDF's visual geoms: no contacts (motionlib/robot/model.py `_is_visual`)
            if body == 0 or model.geom_type[g] != mujoco.mjtGeom.mjGEOM_MESH:
                continue
            if model.geom_contype[g] or model.geom_conaffinity[g]:
                continue
            m = model.geom_dataid[g]
            v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
            f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
            self.meshes.append(
                scene.add_mesh_simple(
                    f"/robot/{self.names[body - 1]}/mesh{g}",
                    vertices=model.mesh_vert[v0 : v0 + nv].astype(np.float32),
                    faces=model.mesh_face[f0 : f0 + nf].astype(np.uint32),
                    color=tuple(int(255 * c) for c in model.geom_rgba[g, :3]),
                    opacity=opacity,
                    position=model.geom_pos[g],
                    wxyz=model.geom_quat[g],
                )
            )
        self.skeleton = None
        self.joints = None
        self.bones: list[tuple[int, int]] = []
        self.boxes: list = []

    def set_opacity(self, opacity: float) -> None:
        for mesh in self.meshes:
            mesh.opacity = opacity

    def set_robot_visible(self, visible: bool) -> None:
        for body in self.bodies:
            body.visible = visible

    def set_clip(self, keypoint_names: list[str], has_skeleton: bool, boxes: list[dict]) -> None:
        """Skeleton bones and support boxes of a newly selected clip."""
        scene = self.server.scene
        for node in (self.skeleton, self.joints, *self.boxes):
            if node is not None:
                node.remove()
        self.skeleton = self.joints = None
        self.boxes = []
        self.bones = skeleton_bones(self.model, keypoint_names) if has_skeleton else []
        if self.bones:
            S = len(keypoint_names)
            self.skeleton = scene.add_line_segments(
                "/skeleton/bones",
                points=np.zeros((len(self.bones), 2, 3), np.float32),
                colors=SKELETON_RGB,
                thickness=4.0,
                thickness_units="screen",
            )
            self.joints = scene.add_point_cloud(
                "/skeleton/joints",
                points=np.zeros((S, 3), np.float32),
                colors=SKELETON_RGB,
                point_size=0.045,
                point_shape="circle",
            )
        for i, box in enumerate(boxes):
            lo, hi, top = np.asarray(box["lo"]), np.asarray(box["hi"]), float(box["top"])
            self.boxes.append(
                scene.add_box(
                    f"/support/box{i}",
                    color=BOX_RGB,
                    dimensions=(*(hi - lo), top),
                    position=(*(0.5 * (hi + lo)), 0.5 * top),
                    opacity=0.75,
                )
            )

    def show(self, body_pos: np.ndarray, body_quat: np.ndarray, keypoints) -> None:
        """One frame: body poses (B, 3) m / (B, 4) wxyz world, keypoints (S, 3) m or None."""
        with self.server.atomic():
            for node, p, q in zip(self.bodies, body_pos, body_quat):
                node.position = p
                node.wxyz = q
            if self.skeleton is not None and keypoints is not None:
                ok = np.isfinite(keypoints).all(axis=1)
                pts = np.where(ok[:, None], keypoints, np.nan)
                bones = [(a, b) for a, b in self.bones if ok[a] and ok[b]]
                segs = np.array([[pts[a], pts[b]] for a, b in bones], np.float32).reshape(-1, 2, 3)
                self.skeleton.points = segs
                self.joints.points = pts[ok].astype(np.float32)
