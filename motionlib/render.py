"""Headless rendering of robot motion with MuJoCo (EGL) to mp4 or gif.

MuJoCo picks its GL backend when first imported: `stubborn/__init__.py` defaults MUJOCO_GL to "egl"
(Mesa's EGL works headless on these machines). A machine without EGL needs a display
(MUJOCO_GL=glfw) or OSMesa (MUJOCO_GL=osmesa with libosmesa6 installed).
"""

from __future__ import annotations

import os
from pathlib import Path

import mujoco
import numpy as np

from .files import atomic_write
from .robot import build_mj_spec


def render_qpos(
    qpos: np.ndarray,
    fps: float,
    out: str | os.PathLike,
    *,
    model: mujoco.MjModel | None = None,
    width: int = 640,
    height: int = 480,
    track_body: str = "pelvis",
    max_seconds: float | None = None,
    ghost_qpos: np.ndarray | None = None,
    ghost_rgba: tuple[float, float, float, float] = (0.3, 0.6, 1.0, 0.35),
    skeleton: np.ndarray | None = None,
    skeleton_names: list[str] | tuple[str, ...] = (),
    boxes: list[dict] = (),
) -> Path:
    """Render a qpos trajectory (T, nq) played at `fps` to `out` (.mp4 or .gif) with a tracking camera.

    ghost_qpos (T, nq), if given, is drawn in the same scene as a translucent second robot (e.g. the
    reference motion beside the simulated one). The camera follows `track_body` at 3 m,
    three-quarter view from the front left.
    skeleton (T, S, 3) m world, if given, is drawn over the robot as a stick figure (the scaled
    source skeleton, keypoints named by skeleton_names: robot body names and "<side>_toe"; see
    `skeleton_bones`), and boxes (dicts lo, hi (2,) m, top m) as translucent boxes on the floor:
    what the retarget was asked to follow, and what the source stood on.
    Returns the output path.
    """
    import imageio.v3 as iio

    out = Path(out)
    if out.suffix.lower() not in (".mp4", ".gif"):
        raise ValueError(f"{out}: output must end in .mp4 or .gif")
    if model is None:
        model = build_mj_spec().compile()
    data = mujoco.MjData(model)
    frames_out = []
    video_fps = min(fps, 30.0) if out.suffix.lower() == ".mp4" else min(fps, 15.0)
    step = max(1, int(round(fps / video_fps)))
    n = qpos.shape[0] if max_seconds is None else min(qpos.shape[0], int(max_seconds * fps))
    cam = mujoco.MjvCamera()
    cam.type = mujoco.mjtCamera.mjCAMERA_FREE
    cam.distance, cam.azimuth, cam.elevation = 3.0, 120.0, -15.0
    body_id = model.body(track_body).id
    ghost = mujoco.MjData(model) if ghost_qpos is not None else None
    vopt, pert = mujoco.MjvOption(), mujoco.MjvPerturb()
    bones = skeleton_bones(model, skeleton_names) if skeleton is not None else []
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for t in range(0, n, step):
            data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(model, data)
            # up with the robot where it stands on a box
            x, y, z = data.xpos[body_id]
            cam.lookat[:] = [x, y, max(0.8, z)]
            renderer.update_scene(data, camera=cam)
            if ghost is not None:
                # The reference is drawn from a second MjData into the same scene, then tinted.
                ghost.qpos[:] = ghost_qpos[t]
                mujoco.mj_kinematics(model, ghost)
                first = renderer.scene.ngeom
                mujoco.mjv_addGeoms(
                    model, ghost, vopt, pert, mujoco.mjtCatBit.mjCAT_DYNAMIC, renderer.scene
                )
                for i in range(first, renderer.scene.ngeom):
                    renderer.scene.geoms[i].rgba[:] = ghost_rgba
            _add_boxes(renderer.scene, boxes)
            if skeleton is not None and np.isfinite(skeleton[t]).all():
                _see_through(model, renderer.scene)
                _add_stick_figure(renderer.scene, skeleton[t], bones)
            frames_out.append(renderer.render().copy())
    video = np.stack(frames_out)

    def write(tmp: Path) -> None:
        if out.suffix.lower() == ".gif":
            iio.imwrite(tmp, video, duration=1000.0 / (fps / step), loop=0)
        else:
            # imageio's FFMPEG plugin (imageio-ffmpeg ships its own ffmpeg binary)
            iio.imwrite(
                tmp, video, fps=fps / step, plugin="FFMPEG", codec="libx264", macro_block_size=8
            )

    atomic_write(out, write, suffix=".tmp" + out.suffix)  # imageio picks the format by it
    return out


_BONE_RGBA = np.array([1.0, 0.35, 0.1, 0.9], dtype=np.float32)
_BOX_RGBA = np.array([0.55, 0.45, 0.3, 0.6], dtype=np.float32)


def skeleton_bones(
    model: mujoco.MjModel, names: list[str] | tuple[str, ...]
) -> list[tuple[int, int]]:
    """Bones (i, j) between keypoints named by robot bodies: each keypoint joins its nearest
    ancestor body in the robot's tree that is also a keypoint; "<side>_toe" joins that side's
    ankle (the keypoint whose body name starts with "<side>_ankle")."""
    index = {n: i for i, n in enumerate(names)}
    bones = []
    for i, name in enumerate(names):
        if name.endswith("_toe"):
            side = name[: -len("_toe")]
            ankle = next((j for n, j in index.items() if n.startswith(f"{side}_ankle")), None)
            if ankle is not None:
                bones.append((ankle, i))
            continue
        try:
            body = model.body(name).id
        except KeyError:
            continue
        body = model.body_parentid[body]
        while body > 0 and model.body(body).name not in index:
            body = model.body_parentid[body]
        if body > 0:
            bones.append((index[model.body(body).name], i))
    return bones


def _see_through(model: mujoco.MjModel, scene: mujoco.MjvScene, alpha: float = 0.45) -> None:
    """Make the robot's geoms translucent so the stick figure inside it shows."""
    for i in range(scene.ngeom):
        g = scene.geoms[i]
        if g.objtype == mujoco.mjtObj.mjOBJ_GEOM and model.geom_bodyid[g.objid] > 0:
            g.rgba[3] = min(g.rgba[3], alpha)


def _new_geom(scene: mujoco.MjvScene):
    if scene.ngeom >= scene.maxgeom:
        return None
    geom = scene.geoms[scene.ngeom]
    scene.ngeom += 1
    return geom


def _add_stick_figure(
    scene: mujoco.MjvScene, points: np.ndarray, bones: list[tuple[int, int]]
) -> None:
    """Capsules between keypoints (S, 3) m and spheres at them, as scene user geoms."""
    eye = np.eye(3).flatten()
    for a, b in bones:
        geom = _new_geom(scene)
        if geom is None:
            return
        mujoco.mjv_initGeom(
            geom, mujoco.mjtGeom.mjGEOM_CAPSULE, np.zeros(3), np.zeros(3), eye, _BONE_RGBA
        )
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, 0.012, points[a], points[b])
    for p in points:
        geom = _new_geom(scene)
        if geom is None:
            return
        mujoco.mjv_initGeom(
            geom, mujoco.mjtGeom.mjGEOM_SPHERE, np.full(3, 0.022), p, eye, _BONE_RGBA
        )


def _add_boxes(scene: mujoco.MjvScene, boxes) -> None:
    """Each support box (lo, hi (2,) m footprint, top m) from the floor to its top."""
    eye = np.eye(3).flatten()
    for box in boxes:
        geom = _new_geom(scene)
        if geom is None:
            return
        lo, hi, top = np.asarray(box["lo"]), np.asarray(box["hi"]), float(box["top"])
        half = np.array([*(hi - lo) / 2, top / 2])
        centre = np.array([*(hi + lo) / 2, top / 2])
        mujoco.mjv_initGeom(geom, mujoco.mjtGeom.mjGEOM_BOX, half, centre, eye, _BOX_RGBA)
