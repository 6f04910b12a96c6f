"""Per-frame quality figures of a stored clip, and the clip's worst windows.

Everything is computed from what the library stores (`frames/body_pos_w`, `body_quat_w`,
`source_keypoints`, `clips/support`) and the robot model (`motionlib.robot`), vectorised over
the clip's frames; nothing here knows how the clip was made. Definitions, frame t:

- keypoint error (mm): mean over the stored source keypoints k that name a robot body b of
  |x_k(t) - (p_b(t) + R_b(t) l_b)|, where x_k is the stored scaled source keypoint, p_b, R_b the
  stored body pose and l_b the body's matched point (`point_at` of the body map in `data/` whose
  [source] format begins the clip's source format; the body origin otherwise). This is the
  world-frame distance the retargeter minimises (quality `target_err_*`), not the heading-aligned
  `keypoint_err_*` of fidelity.py. NaN where the clip has no skeleton.
- foot slide (cm/s): over the feet (`data/g1.toml` bodies.feet) that are planted, the largest
  horizontal speed of the centre of the foot's contact spheres (central differences). A foot is
  planted when its lowest sphere point is within `plant_height` of the ground under it and the
  source's ankle and toe keypoints of that side (the foot body's keypoint and "<side>_toe") both
  move slower than `slow_speed` horizontally (fidelity.py's rule, on the stored scaled skeleton);
  in a clip without skeleton, low is enough (touch-downs and toe-offs then count too).
- penetration (mm): the deepest point of any robot collision geom (the model builder's fitted
  capsules, spheres, cylinders) below the ground under it, 0 if none is below. The ground under
  a geom is the floor (z = 0) or the top of a support box whose solid footprint (stored footprint
  less `box_margin`) holds the geom's centre, on the frames within `box_near_time` of a foot
  standing on the box where no source keypoint is more than `box_human_inside` inside it (the
  rule of fidelity.py's box penetration: elsewhere the box was never there).

Worst windows: per figure, the `windows` non-overlapping windows of `window` seconds with the
largest mean, found greedily; ranked by mean / target (targets.FrameTargets).
"""

from __future__ import annotations

import functools
import tomllib
from dataclasses import dataclass
from importlib import resources

import mujoco
import numpy as np

from .. import quat as Q
from ..robot import body_names, load_robot_config, robot_geometry, robot_geoms
from .targets import FrameTargets

METRICS = ("keypoint_err_mm", "foot_slide_cm_s", "penetration_mm")
LABELS = {
    "keypoint_err_mm": "keypoint error (mm)",
    "foot_slide_cm_s": "foot slide (cm/s)",
    "penetration_mm": "penetration (mm)",
}


@dataclass(frozen=True)
class FrameMetricParams:
    """Thresholds of the definitions in the module docstring (robot metres, seconds)."""

    plant_height: float = 0.02  # m: a foot whose lowest point is this close to the ground is low
    slow_speed: float = 0.25  # m/s: source ankle and toe slower than this: the foot is planted
    box_margin: float = 0.05  # m the stored footprints are padded by (the retargeter's default)
    box_near_time: float = 1.0  # s: a box counts this close to a foot standing on it ...
    box_human_inside: float = 0.03  # m: ... unless a source keypoint is this deep inside it
    window: float = 1.0  # s, length of a worst window
    windows: int = 3  # worst windows per figure


@dataclass(frozen=True)
class Window:
    """A worst window: frames [start, stop) of the clip, the figure's mean over it, and that mean
    over the figure's target."""

    metric: str
    start: int
    stop: int
    mean: float
    ratio: float


@dataclass
class FrameMetrics:
    """The per-frame figures (T,) of one clip, in the units of their names."""

    keypoint_err_mm: np.ndarray
    foot_slide_cm_s: np.ndarray
    penetration_mm: np.ndarray

    def get(self, metric: str) -> np.ndarray:
        return getattr(self, metric)


@dataclass(frozen=True)
class RobotParts:
    """What the figures need from the robot model: collision geoms in their bodies' frames (geom
    body index (G,), pos (G, 3) m, quat (G, 4) wxyz, type (G,), radius (G,) m, half-length (G,)
    m) and per foot the indexes of its contact spheres among them."""

    body_names: tuple[str, ...]
    geom_body: np.ndarray
    geom_pos: np.ndarray
    geom_quat: np.ndarray
    geom_type: np.ndarray
    radius: np.ndarray
    half_length: np.ndarray
    feet: tuple[np.ndarray, ...]
    foot_bodies: tuple[str, ...]


@functools.lru_cache(maxsize=1)
def robot_parts() -> RobotParts:
    model = robot_geometry().model  # shared, read only: one copy of the meshes in memory
    geoms = np.array(robot_geoms(model))
    spheres = {model.geom(n).id for sole in robot_geometry().soles.values() for n in sole.geoms}
    feet = tuple(
        np.array([i for i, g in enumerate(geoms) if model.geom_bodyid[g] == model.body(b).id])
        for b in load_robot_config().feet
    )
    if not all(len(f) and set(geoms[f].tolist()) <= spheres for f in feet):
        raise ValueError("robot model: a foot's collision geoms are not its contact spheres")
    kind = model.geom_type[geoms]
    return RobotParts(
        body_names=tuple(body_names(model)),
        geom_body=model.geom_bodyid[geoms] - 1,  # library body index: MuJoCo's id - 1 (no world)
        geom_pos=model.geom_pos[geoms].copy(),
        geom_quat=model.geom_quat[geoms].copy(),
        geom_type=kind,
        radius=model.geom_size[geoms, 0].copy(),
        half_length=np.where(kind == mujoco.mjtGeom.mjGEOM_SPHERE, 0.0, model.geom_size[geoms, 1]),
        feet=feet,
        foot_bodies=tuple(load_robot_config().feet),
    )


@functools.lru_cache(maxsize=4)
def matched_points(source_format: str) -> dict[str, np.ndarray]:
    """Robot body -> (3,) m matched point in its frame, from the body map in data/ whose [source]
    format begins `source_format` (empty: body origins)."""
    geometry = robot_geometry()
    for entry in resources.files("stubborn.data").iterdir():
        if not entry.name.endswith("_map.toml"):
            continue
        doc = tomllib.loads(entry.read_text())
        fmt = doc.get("source", {}).get("format", "")
        if fmt and source_format.startswith(fmt):
            return {
                b["robot"]: geometry.local_point(b["robot"], tuple(b.get("point_at", ())))
                for b in doc.get("body", [])
            }
    return {}


def geom_lowest(parts: RobotParts, body_pos: np.ndarray, body_quat: np.ndarray):
    """Centres (T, G, 3) m and lowest points' heights (T, G) m of the collision geoms, from body
    poses body_pos (T, B, 3) m and body_quat (T, B, 4) wxyz (world)."""
    bp, bq = body_pos[:, parts.geom_body], body_quat[:, parts.geom_body]
    centre = bp + Q.rotate(bq, np.broadcast_to(parts.geom_pos, bp.shape))
    gq = Q.mul(bq, np.broadcast_to(parts.geom_quat, bq.shape))
    axis_z = np.abs(Q.rotate(gq, np.broadcast_to([0.0, 0.0, 1.0], bp.shape))[..., 2])
    # a cylinder's rim reaches down r * sin(tilt); a capsule's or sphere's cap reaches down r
    cylinder = parts.geom_type == mujoco.mjtGeom.mjGEOM_CYLINDER
    reach = np.where(cylinder, parts.radius * np.sqrt(np.clip(1 - axis_z**2, 0, 1)), parts.radius)
    return centre, centre[..., 2] - parts.half_length * axis_z - reach


def ground_under(
    xy: np.ndarray,
    boxes: list[dict],
    keypoints: np.ndarray | None,
    fps: float,
    p: FrameMetricParams,
) -> np.ndarray:
    """(T, G) m height of the ground under points xy (T, G, 2) m: the floor, or the top of a
    support box that counts on that frame (module docstring)."""
    T = xy.shape[0]
    ground = np.zeros(xy.shape[:2])
    near_frames = int(round(p.box_near_time * fps))
    for box in boxes:
        lo, hi, top = np.asarray(box["lo"]), np.asarray(box["hi"]), float(box["top"])
        mid = 0.5 * (lo + hi)
        lo, hi = np.minimum(lo + p.box_margin, mid), np.maximum(hi - p.box_margin, mid)
        counts = np.zeros(T, bool)
        for a, z in box.get("segments", []):
            counts[max(0, a - near_frames) : min(T, z + near_frames)] = True
        if keypoints is not None:
            lo3, hi3 = np.array([*lo, 0.0]), np.array([*hi, top])
            kp = np.nan_to_num(keypoints, nan=-1e3)
            inside = np.all((kp > lo3 + p.box_human_inside) & (kp < hi3 - p.box_human_inside), -1)
            counts &= ~inside.any(axis=1)
        over = np.all((xy > lo) & (xy < hi), axis=-1) & counts[:, None]
        ground = np.where(over, np.maximum(ground, top), ground)
    return ground


def frame_metrics(
    body_pos: np.ndarray,
    body_quat: np.ndarray,
    keypoints: np.ndarray | None,
    keypoint_names: list[str] | tuple[str, ...],
    source_format: str,
    boxes: list[dict],
    fps: float,
    params: FrameMetricParams = FrameMetricParams(),
) -> FrameMetrics:
    """The figures of the module docstring for one clip: body_pos (T, B, 3) m, body_quat
    (T, B, 4) wxyz (world, the library's body order), keypoints (T, S, 3) m or None, fps Hz."""
    parts = robot_parts()
    T = body_pos.shape[0]
    index = {n: i for i, n in enumerate(parts.body_names)}
    kp_err = np.full(T, np.nan)
    if keypoints is not None:
        local = matched_points(source_format)
        ks = [k for k, n in enumerate(keypoint_names) if n in index]
        bs = [index[keypoint_names[k]] for k in ks]
        offsets = np.array([local.get(keypoint_names[k], np.zeros(3)) for k in ks])
        pts = body_pos[:, bs] + Q.rotate(
            body_quat[:, bs], np.broadcast_to(offsets, (T, len(bs), 3))
        )
        dist = np.linalg.norm(keypoints[:, ks] - pts, axis=-1)  # (T, K) m, NaN without skeleton
        seen = np.isfinite(dist).any(axis=1)
        kp_err[seen] = 1e3 * np.nanmean(dist[seen], axis=1)

    centre, lowest = geom_lowest(parts, body_pos, body_quat)
    ground = ground_under(centre[..., :2], boxes, keypoints, fps, params)
    penetration = 1e3 * np.maximum(ground - lowest, 0.0).max(axis=1)

    slide = np.zeros(T)
    names = list(keypoint_names)
    for foot, body in zip(parts.feet, parts.foot_bodies):
        planted = (lowest[:, foot] - ground[:, foot]).min(axis=1) < params.plant_height
        toe = f"{body.split('_')[0]}_toe"
        if keypoints is not None and body in names and toe in names:
            for k in (names.index(body), names.index(toe)):
                # NaN (no skeleton on these frames) compares False: not slow, not planted
                planted &= _horizontal_speed(keypoints[:, k], fps) < params.slow_speed
        speed = _horizontal_speed(centre[:, foot].mean(axis=1), fps)
        slide = np.maximum(slide, np.where(planted, 100 * speed, 0.0))
    return FrameMetrics(kp_err, slide, penetration)


def _horizontal_speed(track: np.ndarray, fps: float) -> np.ndarray:
    """(T,) m/s horizontal speed of a point track (T, 3) m, central differences."""
    if len(track) < 2:
        return np.zeros(len(track))
    return np.linalg.norm(np.gradient(track[:, :2], axis=0), axis=-1) * fps


def worst_windows(
    metrics: FrameMetrics,
    targets: FrameTargets,
    fps: float,
    params: FrameMetricParams = FrameMetricParams(),
) -> list[Window]:
    """The worst windows of every figure (module docstring), worst (highest ratio) first."""
    out = []
    for metric in METRICS:
        x = metrics.get(metric)
        T = len(x)
        n = max(1, min(T, int(round(params.window * fps))))
        # window means over the frames with a value (a clip without skeleton has none)
        valid = np.isfinite(x)
        sums = np.concatenate([[0.0], np.cumsum(np.where(valid, x, 0.0))])
        counts = np.concatenate([[0], np.cumsum(valid)])
        num, cnt = sums[n:] - sums[:-n], counts[n:] - counts[:-n]
        mean = np.where(cnt > 0, num / np.maximum(cnt, 1), -np.inf)  # (T - n + 1,) by start
        target = getattr(targets, metric)
        for _ in range(params.windows):
            s = int(np.argmax(mean))
            if not np.isfinite(mean[s]) or mean[s] <= 0.0:
                break
            out.append(Window(metric, s, s + n, float(mean[s]), float(mean[s] / target)))
            mean[max(0, s - n + 1) : s + n] = -np.inf  # no overlap with the chosen window
    return sorted(out, key=lambda w: -w.ratio)


def downsample_max(x: np.ndarray, points: int) -> tuple[np.ndarray, np.ndarray]:
    """(first frame of each bin (P,), max of each bin (P,)) of x (T,) in at most `points` bins:
    a plot of a long clip keeps its peaks. NaN bins stay NaN."""
    T = len(x)
    step = max(1, int(np.ceil(T / max(points, 1))))
    starts = np.arange(0, T, step)
    pad = np.full(len(starts) * step, np.nan)
    pad[:T] = x
    bins = pad.reshape(-1, step)
    valid = np.isfinite(bins).any(axis=1)
    peak = np.full(len(starts), np.nan)
    peak[valid] = np.nanmax(bins[valid], axis=1)
    return starts, peak
