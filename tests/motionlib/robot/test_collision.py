"""The simplified collision hulls: within tolerance of the URDF's, same model otherwise."""

import mujoco
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from scipy.spatial import ConvexHull

from stubborn.motionlib.robot import (
    hull_collision_model,
    robot_geometry,
    self_collision_pairs,
    urdf_collision_model,
)
from stubborn.motionlib.robot.collision import simplify_hull


@settings(max_examples=25, deadline=None)
@given(st.integers(0, 10_000), st.sampled_from([1e-3, 1e-2, 5e-2]))
def test_simplified_hull_holds_every_point_within_tolerance(seed, tolerance):
    rng = np.random.default_rng(seed)
    points = rng.normal(size=(400, 3)) * rng.uniform(0.05, 1.0, size=3)  # m, an ellipsoid cloud
    kept = simplify_hull(points, tolerance)
    hull = ConvexHull(points)
    assert {tuple(p) for p in kept} <= {tuple(p) for p in points[hull.vertices]}
    planes = ConvexHull(kept).equations
    outside = points @ planes[:, :3].T + planes[:, 3]
    assert outside.max() <= tolerance + 1e-12


def test_hull_model_is_the_urdf_model_with_smaller_hulls():
    full = urdf_collision_model()
    hull = hull_collision_model(None, 5e-4)
    assert (hull.nbody, hull.ngeom, hull.njnt, hull.nexclude) == (
        full.nbody,
        full.ngeom,
        full.njnt,
        full.nexclude,
    )
    np.testing.assert_array_equal(hull.geom_contype, full.geom_contype)
    np.testing.assert_array_equal(hull.geom_type, full.geom_type)
    graph = lambda m: [m.mesh_graph[a] for a in m.mesh_graphadr if a >= 0]  # noqa: E731
    assert sum(graph(hull)) < 0.3 * sum(graph(full))
    with pytest.raises(ValueError, match="tolerance"):
        hull_collision_model(None, 0.0)


def test_hull_distances_read_at_most_a_little_too_far():
    """On random poses, every robot pair apart by less than 5 cm (`mj_geomDistance`): the
    simplified hulls lie inside the URDF's, so their distance is never smaller, and at most ~2
    tolerances larger."""
    tol = 5e-4
    robot = robot_geometry()
    full, hull = urdf_collision_model(), hull_collision_model(None, tol)
    datas = [mujoco.MjData(full), mujoco.MjData(hull)]
    rng = np.random.default_rng(0)
    lo, hi = full.jnt_range[1:].T
    pairs = np.array(self_collision_pairs(full))
    gaps, fromto = [], np.empty(6)
    for _ in range(20):
        q = robot.default_qpos.copy()
        q[7:] = rng.uniform(lo, hi)
        for m, d in zip((full, hull), datas):
            d.qpos[:] = q
            mujoco.mj_kinematics(m, d)
        # the pairs whose bounding spheres are near
        centre = datas[0].geom_xpos[pairs]  # (P, 2, 3)
        gap = np.linalg.norm(centre[:, 0] - centre[:, 1], axis=1) - full.geom_rbound[pairs].sum(1)
        for a, b in pairs[gap < 0.05]:
            d_full, d_hull = (
                mujoco.mj_geomDistance(m, d, a, b, 0.05, fromto)
                for m, d in zip((full, hull), datas)
            )
            if 0.0 < d_full < 0.05:
                gaps.append(d_hull - d_full)
    gaps = np.array(gaps)
    assert len(gaps) > 100
    assert gaps.min() > -1e-5
    assert gaps.max() < 2.5 * tol
