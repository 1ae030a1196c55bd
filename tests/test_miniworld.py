"""MiniWorld collector: pose conventions match real data, and an end-to-end collection reads back."""

import math

import numpy as np
import pytest

from rae_nwm_jax import geometry
from rae_nwm_jax.data import miniworld as mw
from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.data import pipeline

from helpers import miniworld_env_or_skip

pytestmark = pytest.mark.sim


@pytest.fixture(scope="module")
def env():
    env = miniworld_env_or_skip(80, 60)
    yield env
    env.close()


def test_forward_move_goes_along_yaw(env):
    # MiniWorld's own forward action must move the NWM pose along (cos yaw, sin yaw).
    env.reset(seed=1)
    p0, yaw = mw.get_pose(env)
    assert env.move_agent(0.3, 0.0), "start pose should leave room for a 0.3 m step"
    p1, yaw1 = mw.get_pose(env)
    np.testing.assert_allclose(p1 - p0, 0.3 * np.array([math.cos(yaw), math.sin(yaw)]), atol=1e-9)
    assert yaw1 == yaw
    # A left turn (MiniWorld's turn_agent(+deg)) is counter-clockwise: yaw grows, and a point on the
    # agent's left is at +y in its own frame.
    env.turn_agent(30)
    _, yaw2 = mw.get_pose(env)
    assert yaw2 == pytest.approx(yaw + math.radians(30))
    left = p1 + np.array([-math.sin(yaw), math.cos(yaw)])
    assert geometry.relative_pose(p1, yaw, left, yaw)[1] == pytest.approx(1.0)


def test_render_at_pose_is_a_function_of_the_pose(env):
    env.reset(seed=2)
    pos, yaw = mw.get_pose(env)
    a = mw.render_at_pose(env, pos, yaw)
    b = mw.render_at_pose(env, pos, yaw + 1.0)
    c = mw.render_at_pose(env, pos, yaw)
    assert a.shape == (60, 80, 3) and a.dtype == np.uint8
    np.testing.assert_array_equal(a, c)
    assert np.abs(a.astype(int) - b).mean() > 5
    np.testing.assert_allclose(mw.get_pose(env)[0], pos)


def test_collect_end_to_end(env, tmp_path):
    names = mw.collect(tmp_path, "OneRoom", trajectories=3, seed=5, steps=24, width=80, height=60,
                       progress=False)
    assert len(names) == 3
    train = nf.load_split(tmp_path, "miniworld", "train", min_length=24)
    test = nf.load_split(tmp_path, "miniworld", "test")
    assert [t.name for t in train] == names[:2] and [t.name for t in test] == names[2:]
    probe = mw.make_env("OneRoom", 80, 60, seed=5)
    for traj in train + test:
        steps = np.linalg.norm(np.diff(traj.positions, axis=0), axis=1)
        # Either a forward step of the nominal spacing or a turn in place.
        assert np.all((np.abs(steps - mw.STEP) < 1e-6) | (steps < 1e-9))
        moved = steps > 0
        heading = np.arctan2(*np.diff(traj.positions, axis=0)[moved].T[::-1])
        # Each forward step is along the heading recorded at the frame it arrives at.
        np.testing.assert_allclose(np.angle(np.exp(1j * (heading - traj.yaws[1:][moved]))), 0, atol=1e-6)
        # Re-rendering a recorded pose reproduces the stored frame (up to JPEG loss).
        probe.reset(seed=5 + names.index(traj.name))
        img = mw.render_at_pose(probe, traj.positions[7], traj.yaws[7])
        stored = np.asarray(nf.Image.open(traj.frame_path(7)))
        assert np.abs(img.astype(int) - stored).mean() < 4
        # The agent never overlaps a wall.
        for p in traj.positions:
            assert not probe.intersect(probe.agent, mw._world(p), probe.agent.radius)
    probe.close()
    cfg = pipeline.SamplingConfig(context=4, goals_per_obs=2, max_horizon=8, image_size=32)
    source = pipeline.open_source(tmp_path, ["miniworld"], "train", cfg=cfg)
    batch = next(pipeline.make_iterator(source, 2, seed=0, shard_index=0, shard_count=1))
    assert batch["context"].shape == (2, 4, 32, 32, 3)
    # Goals lie within 8 frames, i.e. at most 8 waypoint spacings: |dx|, |dy| <= 8 / 64 normalized.
    assert np.abs(batch["actions"][..., :2]).max() <= 8 / 64 + 1e-6


def test_collect_cli(env, tmp_path):
    from rae_nwm_jax import cli

    argv = ["collect", "miniworld", "--out", str(tmp_path), "--env", "OneRoom", "--trajectories", "2",
            "--seed", "3", "--steps", "6", "--width", "40", "--height", "30"]
    assert cli.main(argv) == 0
    assert len(nf.load_split(tmp_path, "miniworld", "train")) == 1
    assert cli.main(argv[:4] + ["--env", "NoSuchRoom"]) == 2  # a clear error, not a traceback


def test_a_collected_runs_name_gives_back_its_reset_seed():
    for env, seed, i in (("OneRoom", 0, 27), ("Maze_S3", 12, 3)):
        name = mw.trajectory_name(env, seed, i)
        assert name == f"{env}_{seed}_{i:04d}" and mw.reset_seed(name) == seed + i
