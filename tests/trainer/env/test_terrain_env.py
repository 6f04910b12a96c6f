"""Terrain in the tracking env: each env gets its own clip's support boxes, a robot whose
reference stands on a box stands on it in physics, a pool too small is refused, episodes start on
box frames only with terrain on, a fallen start drops onto the box top, and a library without
boxes builds the model it always did."""

from __future__ import annotations

import dataclasses

import mujoco
import numpy as np
import pytest
import torch

from stubborn.motionlib.library import solid_boxes
from stubborn.trainer.config import EnvCfg
from stubborn.trainer.env import TrackingEnv
from stubborn.trainer.physics import drop_and_settle
from stubborn.trainer.physics.model import add_contact_sensors, build_training_spec
from tests.fixtures.libraries import ROBOT, write_library

TOP = 0.3  # m
UNDER = {"lo": [-0.6, -0.6], "hi": [0.6, 0.6], "top": TOP}  # under a robot swaying in place
BESIDE = {"lo": [1.5, -0.5], "hi": [2.5, 0.5], "top": 0.2}
MARGIN = 0.0  # TerrainCfg.box_margin's default


@pytest.fixture(scope="module")
def libs(tmp_path_factory):
    d = tmp_path_factory.mktemp("terrain")
    stand = ROBOT.default_root_height
    flat = write_library(d / "flat.h5", [("flat", 80, 0.0)])
    # one flat clip and two on boxes, whose robots stand TOP m up
    mixed = write_library(
        d / "mixed.h5",
        [("flat", 80, 0.0), ("one", 80, 0.0), ("two", 80, 0.0)],
        boxes={"one": [UNDER], "two": [UNDER, BESIDE]},
        heights={"one": stand + TOP, "two": stand + TOP},
    )
    return {"flat": flat, "mixed": mixed}


def quiet_cfg(num_envs: int, **terrain) -> EnvCfg:
    cfg = EnvCfg(num_envs=num_envs, action_offset="reference")
    cfg.observations.noise_enabled = False
    cfg.domain_rand.enabled = False
    cfg.push.enabled = False
    cfg.reset = dataclasses.replace(
        cfg.reset, **{f.name: 0.0 for f in dataclasses.fields(cfg.reset)}
    )
    cfg.termination.p_term = 0.0  # keep every robot in its episode
    cfg.terrain = dataclasses.replace(cfg.terrain, **terrain)
    return cfg


def starts(env: TrackingEnv, names: list[str]) -> torch.Tensor:
    by_name = {c.name: c for c in env.clips}
    return torch.tensor([by_name[n].start for n in names])


def test_each_env_gets_its_clips_boxes_and_stands_on_them(libs):
    names = ["flat", "one", "two", "flat", "one", "two"]
    env = TrackingEnv(quiet_cfg(len(names)), libs["mixed"], seed=0)
    assert env.terrain.enabled and env.backend.num_boxes == 2
    env.reset(torch.arange(len(names)), start_frames=starts(env, names))
    for i, name in enumerate(names):
        boxes = {"flat": [], "one": [UNDER], "two": [UNDER, BESIDE]}[name]
        lo, hi = solid_boxes(boxes, MARGIN)
        placed = (env.backend.box_hi_w[i] > env.backend.box_lo_w[i]).all(-1)
        assert int(placed.sum()) == len(boxes)
        assert torch.allclose(env.backend.box_lo_w[i, : len(boxes)], torch.tensor(lo).float())
        assert torch.allclose(env.backend.box_hi_w[i, : len(boxes)], torch.tensor(hi).float())
        # and the env's own physics model holds them there
        model = env.backend.models[i]
        pool = [model.geom(f"terrain_box_{k}").id for k in range(2)]
        for k in range(len(boxes)):
            assert np.allclose(model.geom_pos[pool[k]], 0.5 * (lo[k] + hi[k]))
        for k in range(len(boxes), 2):
            assert model.geom_pos[pool[k], 2] < -10  # parked far below the floor
    zero = torch.zeros(len(names), env.num_actions)
    for _ in range(40):
        env.step(zero)
    ref_z = env.reference(env.frame).root_pos[:, 2]
    err = ref_z - env.backend.qpos[:, 2]
    # The fixture's reference root is a little above where the default pose stands; a robot on a
    # box misses its reference by the same amount as one on the floor: the box holds it up.
    assert abs(float(err[0])) < 0.1
    assert torch.allclose(err, err[0].expand_as(err), atol=0.01), err.tolist()

    # an env moved to a flat clip gets its boxes parked
    env.reset(torch.tensor([1]), start_frames=starts(env, ["flat"]))
    assert not bool((env.backend.box_hi_w[1] > env.backend.box_lo_w[1]).all(-1).any())


def test_flat_floor_drops_the_robots_of_box_clips(libs):
    """The same episodes with terrain off: the box clips' robots fall TOP m short."""
    names = ["flat", "one"]
    cfg = quiet_cfg(2, enabled=False)
    cfg.sampling.flat_ground_only = False  # start on the box frames anyway
    env = TrackingEnv(cfg, libs["mixed"], seed=0)
    assert env.backend.num_boxes == 0
    env.reset(torch.arange(2), start_frames=starts(env, names))
    for _ in range(40):
        env.step(torch.zeros(2, env.num_actions))
    err = env.reference(env.frame).root_pos[:, 2] - env.backend.qpos[:, 2]
    assert float(err[1] - err[0]) > TOP - 0.1


def test_a_pool_too_small_is_refused(libs):
    with pytest.raises(ValueError, match=r"'two' has 2 support boxes.*pool_size = 1"):
        TrackingEnv(quiet_cfg(2, pool_size=1), libs["mixed"])


def test_start_frames_with_and_without_terrain(libs):
    """Every frame of the box clips is off flat ground: they start episodes only with terrain."""
    on = TrackingEnv(quiet_cfg(2), libs["mixed"])
    off = TrackingEnv(quiet_cfg(2, enabled=False), libs["mixed"])
    gen = torch.Generator().manual_seed(0)
    clip_of = lambda env: env.clip_index[env.sampler.sample(4000, generator=gen)]  # noqa: E731
    assert set(clip_of(on).tolist()) == {0, 1, 2}
    assert set(clip_of(off).tolist()) == {0}


def test_fallen_start_lands_on_the_box_top(libs):
    env = TrackingEnv(quiet_cfg(2), libs["mixed"])
    env.reset(torch.arange(2), start_frames=starts(env, ["one", "flat"]))
    qpos = env.backend.qpos.clone()
    qpos[:, 3:7] = torch.tensor([0.7071, 0.0, -0.7071, 0.0])  # lying on the back
    settled, _, bad = drop_and_settle(env.backend, qpos, 0.1, 50, env.decimation)
    assert not bool(bad.any())
    assert TOP < float(settled[0, 2]) < TOP + 0.3  # on the box top, not inside it or the floor
    assert float(settled[1, 2]) < 0.3


def test_a_library_without_boxes_builds_the_model_it_always_did(libs):
    env = TrackingEnv(quiet_cfg(2), libs["flat"])
    assert not env.terrain.enabled and env.backend.num_boxes == 0
    spec = build_training_spec(ROBOT)
    add_contact_sensors(spec, env.backend.contact_body_names)
    before = spec.compile()
    size = mujoco.mj_sizeModel(before)
    assert mujoco.mj_sizeModel(env.backend.model) == size
    a, b = np.empty(size, np.uint8), np.empty(size, np.uint8)
    mujoco.mj_saveModel(before, None, a)
    mujoco.mj_saveModel(env.backend.model, None, b)
    assert np.array_equal(a, b)


def test_box_randomization_stays_in_its_ranges(libs):
    env = TrackingEnv(quiet_cfg(2, pos_xy=0.03, friction=(0.4, 0.6)), libs["mixed"])
    ids = torch.tensor([2] * 500)  # clip "two": both boxes
    lo, hi, mu = env.terrain.draw(ids, torch.Generator().manual_seed(0))
    base_lo, base_hi = env.terrain.lo[2], env.terrain.hi[2]
    shift = lo - base_lo
    assert torch.allclose(hi - base_hi, shift, atol=1e-6)  # the footprint moves, its size does not
    assert float(shift[..., :2].abs().max()) <= 0.03 and float(shift[..., :2].abs().max()) > 0.02
    assert float(shift[..., 2].abs().max()) == 0.0
    assert float(mu.min()) >= 0.4 and float(mu.max()) <= 0.6
    assert torch.equal(mu[:, 0], mu[:, 1])  # one friction per env
    # a flat clip's parked rows stay parked
    lo, hi, _ = env.terrain.draw(torch.zeros(50, dtype=torch.long), torch.Generator())
    assert not bool((hi > lo).all(-1).any())
