"""The G1 with the URDF's own collision geometry, and which of its body pairs may collide.

`build_mj_model()` fits capsules to the collision meshes (fast physics). Checking and avoiding
self-collision and floor contact needs the geometry itself: `urdf_collision_model()` keeps the
meshes (MuJoCo collides their convex hulls), the foot spheres and the shoulder cylinders, and lets
every body pair collide except a body and its nearest ancestor that has collision geometry
(bodies on fixed joints belong to their parent). The floor plane collides with every robot geom.
A pool of world boxes waits below the floor for obstacles known only per clip (the support boxes
the human stands on: `box_pool`, `place_boxes`).

`hull_collision_model(cfg, tolerance)` is the same model for a solver that calls MuJoCo's
collision thousands of times: each collision mesh becomes the hull of a subset of its convex
hull's vertices (`simplify_hull`) that leaves no vertex more than `tolerance` outside any face
plane. MuJoCo's distance between two convex meshes walks the hulls' vertex graphs (the G1's hold
up to 2,167 vertices); with a few hundred the calls take about half the time, and distances are
overestimated by at most about twice the tolerance (a hull inside the mesh's).
"""

from __future__ import annotations

import dataclasses
import functools

import mujoco
import numpy as np
from scipy.spatial import ConvexHull

from .config import RobotConfig, load_robot_config
from .model import build_mj_model, build_mj_spec


def urdf_collision_model(cfg: RobotConfig | None = None) -> mujoco.MjModel:
    """The model described in the module docstring (shared: copy it before changing it).

    It also holds `BOX_POOL` world box geoms named `support_box_<i>` (for obstacles only known
    per clip, placed in a copy by `place_boxes`), parked far below the floor, where they touch
    nothing: in the one model, the meshes are compiled once for every user."""
    return _urdf_model(cfg or load_robot_config())


BOX_POOL = 8  # world boxes in the model
BOX_PARK_Z = -100.0  # m, where an unused pool box waits: far from every robot geom


def add_parked_boxes(spec: mujoco.MjSpec, n: int, prefix: str, **geom) -> None:
    """``n`` box geoms ``<prefix><i>`` on the world body, parked at BOX_PARK_Z (`place_boxes`
    moves them); ``geom``: their other MjsGeom attributes (contact bits, friction, ...)."""
    for i in range(n):
        spec.worldbody.add_geom(
            name=f"{prefix}{i}",
            type=mujoco.mjtGeom.mjGEOM_BOX,
            size=[0.01, 0.01, 0.01],
            pos=[0.0, 0.0, BOX_PARK_Z],
            **geom,
        )


def hull_collision_model(cfg: RobotConfig | None, tolerance: float) -> mujoco.MjModel:
    """`urdf_collision_model()` with every collision mesh simplified to within `tolerance` m
    (module docstring; shared: copy it before changing it). Same bodies, geoms, pairs and ids."""
    if not tolerance > 0.0:
        raise ValueError(f"hull_collision_model: tolerance must be > 0 m, got {tolerance}")
    return _hull_model(cfg or load_robot_config(), float(tolerance))


def simplify_hull(points: np.ndarray, tolerance: float) -> np.ndarray:
    """A subset (M, 3) of the convex hull vertices of `points` (N, 3) whose hull leaves every
    point within `tolerance` of each of its face planes: from the extremes along the axes, each
    round adds, per face, the point farthest outside it (quickhull's rule, stopped early)."""
    hull_pts = points[ConvexHull(points).vertices]
    keep = set(np.concatenate([hull_pts.argmin(axis=0), hull_pts.argmax(axis=0)]).tolist())
    while True:
        planes = ConvexHull(hull_pts[sorted(keep)]).equations  # (F, 4): n . x + c <= 0 inside
        outside = hull_pts @ planes[:, :3].T + planes[:, 3]  # (N, F) m
        far = outside.argmax(axis=0)[outside.max(axis=0) > tolerance]
        new = set(far.tolist()) - keep
        if not new:
            return hull_pts[sorted(keep)]
        keep |= new


@functools.lru_cache(maxsize=2)
def _hull_model(cfg: RobotConfig, tolerance: float) -> mujoco.MjModel:
    full = _urdf_model(cfg)
    spec = _urdf_spec(cfg)
    for mesh in spec.meshes:
        m = mujoco.mj_name2id(full, mujoco.mjtObj.mjOBJ_MESH, mesh.name)
        if full.mesh_graphadr[m] < 0:  # no hull: only visual geoms use it
            continue
        first = full.mesh_vertadr[m]
        vert = full.mesh_vert[first : first + full.mesh_vertnum[m]].astype(np.float64)
        # the compiler moved the vertices into the mesh's inertial frame (mesh_pos, mesh_quat);
        # given back in the file's frame, it places the new mesh where the old one was
        rot = np.empty(9)
        mujoco.mju_quat2Mat(rot, full.mesh_quat[m])
        kept = simplify_hull(vert, tolerance) @ rot.reshape(3, 3).T + full.mesh_pos[m]
        mesh.file = ""
        mesh.scale = [1.0, 1.0, 1.0]
        mesh.uservert = kept.ravel().tolist()  # no faces: MuJoCo takes the hull
    return spec.compile()


@functools.lru_cache(maxsize=2)
def _urdf_model(cfg: RobotConfig) -> mujoco.MjModel:
    return _urdf_spec(cfg).compile()


def _urdf_spec(cfg: RobotConfig) -> mujoco.MjSpec:
    spec = build_mj_spec(dataclasses.replace(cfg, mesh_to="mesh", self_pairs=()))
    add_parked_boxes(spec, BOX_POOL, "support_box_", contype=1, conaffinity=1)
    # The exclusions are decided here; MuJoCo's parent filter would also drop a body against a
    # parent that has no geometry of its own.
    spec.option.disableflags |= mujoco.mjtDisableBit.mjDSBL_FILTERPARENT
    for geom in spec.geoms:
        if geom.conaffinity:
            geom.contype = 1
    model = build_mj_model(cfg)  # the same body tree, cheaper to compile than the meshes
    for a, b in sorted(_excluded_bodies(model)):
        spec.add_exclude(bodyname1=model.body(a).name, bodyname2=model.body(b).name)
    return spec


def _rigid_owner(model: mujoco.MjModel) -> np.ndarray:
    """(nbody,) for each body the nearest ancestor-or-self that has a joint (world: 0)."""
    owner = np.arange(model.nbody)
    for b in range(1, model.nbody):
        if model.body_jntnum[b] == 0:
            owner[b] = owner[model.body_parentid[b]]
    return owner


def _excluded_bodies(model: mujoco.MjModel) -> set[tuple[int, int]]:
    """Body pairs (a < b) that never collide: within one rigid group, and a group against the
    nearest ancestor group with collision geometry."""
    rigid = _rigid_owner(model)
    has_geom = {int(rigid[model.geom_bodyid[g]]) for g in robot_geoms(model)}
    groups: dict[int, list[int]] = {}
    for b in range(1, model.nbody):
        groups.setdefault(int(rigid[b]), []).append(b)
    out = set()
    for owner, members in groups.items():
        out |= {(a, b) for a in members for b in members if a < b}
        a = int(model.body_parentid[owner])
        while a > 0 and int(rigid[a]) not in has_geom:
            a = int(model.body_parentid[a])
        if a > 0:
            out |= {(min(x, y), max(x, y)) for x in groups[int(rigid[a])] for y in members}
    return out


def robot_geoms(model: mujoco.MjModel) -> list[int]:
    """Geom ids of the robot's collision geoms (on a moving body, with contact affinity)."""
    return [g for g in range(model.ngeom) if model.geom_conaffinity[g] and model.geom_bodyid[g] > 0]


def box_pool(model: mujoco.MjModel) -> np.ndarray:
    """Geom ids (BOX_POOL,) of the pool boxes of `urdf_collision_model()`, in order."""
    names = [model.geom(g).name for g in range(model.ngeom)]
    return np.array([g for g, n in enumerate(names) if n.startswith("support_box_")], dtype=int)


def place_boxes(model: mujoco.MjModel, pool: np.ndarray, lo: np.ndarray, hi: np.ndarray) -> None:
    """Put axis-aligned boxes lo/hi (n, 3) m (world corners, n <= len(pool)) into the first n
    pool geoms and park the others. Writes every field MuJoCo's collision reads for a box on the
    world body: position, half sizes, bounding sphere and local bounding box (mj_kinematics
    then places it; call it after this)."""
    n = len(lo)
    if n > len(pool):
        raise ValueError(
            f"place_boxes: {n} boxes for a pool of {len(pool)} box geoms: place at most that many "
            "(the model holds BOX_POOL)"
        )
    half = np.maximum(0.5 * (np.asarray(hi) - np.asarray(lo)), 1e-4)
    model.geom_pos[pool[:n]] = 0.5 * (np.asarray(hi) + np.asarray(lo))
    model.geom_size[pool[:n]] = half
    model.geom_pos[pool[n:]] = (0.0, 0.0, BOX_PARK_Z)
    model.geom_size[pool[n:]] = 0.01
    model.geom_rbound[pool] = np.linalg.norm(model.geom_size[pool], axis=1)
    model.geom_aabb[pool, :3] = 0.0  # (centre, half sizes) in the geom frame
    model.geom_aabb[pool, 3:] = model.geom_size[pool]


def self_collision_pairs(model: mujoco.MjModel) -> list[tuple[int, int]]:
    """Geom id pairs (g1 < g2) of `urdf_collision_model()` that may collide with each other."""
    excluded = {tuple(sorted((int(s >> 16), int(s & 0xFFFF)))) for s in model.exclude_signature}
    geoms = robot_geoms(model)
    pairs = []
    for i, a in enumerate(geoms):
        for b in geoms[i + 1 :]:
            ba, bb = int(model.geom_bodyid[a]), int(model.geom_bodyid[b])
            if ba != bb and (min(ba, bb), max(ba, bb)) not in excluded:
                pairs.append((a, b))
    return pairs
