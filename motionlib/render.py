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

from stubborn.motionlib.robot import build_mj_spec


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
) -> Path:
    """Render a qpos trajectory (T, nq) played at `fps` to `out` (.mp4 or .gif) with a tracking camera.

    ghost_qpos (T, nq), if given, is drawn in the same scene as a translucent second robot (e.g. the
    reference motion beside the simulated one). The camera follows `track_body` at 3 m, three-quarter view from the front left.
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
    with mujoco.Renderer(model, height=height, width=width) as renderer:
        for t in range(0, n, step):
            data.qpos[:] = qpos[t]
            mujoco.mj_kinematics(model, data)
            cam.lookat[:] = [data.xpos[body_id][0], data.xpos[body_id][1], 0.8]
            renderer.update_scene(data, camera=cam)
            if ghost is not None:
                # The reference is drawn from a second MjData into the same scene, then tinted.
                ghost.qpos[:] = ghost_qpos[t]
                mujoco.mj_kinematics(model, ghost)
                first = renderer.scene.ngeom
                mujoco.mjv_addGeoms(model, ghost, vopt, pert, mujoco.mjtCatBit.mjCAT_DYNAMIC, renderer.scene)
                for i in range(first, renderer.scene.ngeom):
                    renderer.scene.geoms[i].rgba[:] = ghost_rgba
            frames_out.append(renderer.render().copy())
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.with_name(f".{out.stem}.tmp{out.suffix}")
    if out.suffix.lower() == ".gif":
        iio.imwrite(tmp, np.stack(frames_out), duration=1000.0 / (fps / step), loop=0)
    else:
        # imageio's FFMPEG plugin (imageio-ffmpeg ships its own ffmpeg binary)
        iio.imwrite(tmp, np.stack(frames_out), fps=fps / step, plugin="FFMPEG", codec="libx264",
                    macro_block_size=8)
    os.replace(tmp, out)
    return out
