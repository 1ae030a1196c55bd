"""Closed-loop MiniWorld navigation: the executor respects walls, SPL is the textbook formula,
episodes are seeded and valid, and the whole loop (CEM with a tiny random world model, random walk,
greedy) runs end to end and reports consistent SR / SPL."""

import dataclasses
import json
import math

import jax
import numpy as np
import pytest

from rae_nwm_jax import geometry
from rae_nwm_jax.data import miniworld as mw
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import navigation as nav
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.model.world_model import CDiTDH, WorldModelConfig
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout

from helpers import miniworld_env_or_skip, random_variables, tiny_encode

pytestmark = pytest.mark.sim

# stop_distance < 0: the stop rule never fires, so every policy acts for all max_steps steps.
CFG = nav.NavConfig(episodes=2, max_steps=3, width=32, height=24, image_size=8, seed=10_000, stop_distance=-1.0)


@pytest.fixture(scope="module")
def env():
    env = miniworld_env_or_skip(32, 24)
    yield env
    env.close()


def test_move_stops_at_walls_and_is_exact_in_free_space(env):
    env.reset(seed=3)
    r = env.agent.radius
    # Facing the +x wall from 1 m away: a 3 m move must stop short of the wall, never through it.
    start = np.array([env.max_x - 1.0, -(env.min_z + env.max_z) / 2])
    pos, yaw, moved = nav.move(env, start, 0.0, (3.0, 0.0, 0.3))
    assert pos[0] <= env.max_x - r + 1e-9 and pos[0] > env.max_x - r - 0.06
    assert moved == pytest.approx(pos[0] - start[0]) and yaw == pytest.approx(0.3)
    np.testing.assert_allclose(mw.get_pose(env)[0], pos)
    # Free space: the move is the SE(2) action, expressed in the agent's frame (left = +y).
    centre = np.array([(env.min_x + env.max_x) / 2, -(env.min_z + env.max_z) / 2])
    if not nav._free(env, centre + [0, 0.5]) or not nav._free(env, centre):
        pytest.skip("the box sits in the room's centre for this seed")
    pos, _, moved = nav.move(env, centre, math.pi / 2, (0.0, 0.5, 0.0))  # facing +y, step left = -x
    np.testing.assert_allclose(pos, centre + [-0.5, 0.0], atol=1e-9)
    assert moved == pytest.approx(0.5)


def test_spl_matches_hand_computed_values():
    assert nav.spl(True, 4.0, 5.0) == pytest.approx(0.8)
    assert nav.spl(True, 4.0, 3.0) == pytest.approx(1.0)  # shorter than the straight line: capped at 1
    assert nav.spl(False, 4.0, 4.0) == 0.0
    rows = [{"success": True, "spl": 0.8, "stopped": True, "final_distance": 0.5, "steps": 3},
            {"success": False, "spl": 0.0, "stopped": True, "final_distance": 2.0, "steps": 5}]
    s = nav.summarize(rows)
    assert s["sr"] == 0.5 and s["spl"] == pytest.approx(0.4) and s["sr_stopped"] == 0.5
    assert s["final_distance"] == pytest.approx(1.25) and s["steps"] == 4


def test_greedy_goes_forward_only_after_an_improvement():
    act = nav.greedy_policy(0.25, 0.5)(None, np.zeros((3, 4, 8)), np.array([0.3, 0.3, 0.5]),
                                         np.array([np.inf, 0.4, 0.4]), None)
    np.testing.assert_allclose(act, [[0.25, 0, 0], [0.25, 0, 0], [0, 0, 0.5]])


def test_episodes_are_seeded_and_valid(env):
    a = nav.sample_episode(env, 10_007, CFG)
    b = nav.sample_episode(env, 10_007, CFG)
    assert a == b
    assert CFG.min_goal_dist <= a.geodesic <= CFG.max_goal_dist
    assert nav._free(env, a.goal_pos)
    assert env.min_x < a.goal_pos[0] < env.max_x and env.min_z < -a.goal_pos[1] < env.max_z
    # "bearing": the same goal, its view facing along the start-to-goal line (forward = (cos, sin) yaw)
    c = nav.sample_episode(env, 10_007, dataclasses.replace(CFG, goal_heading="bearing"))
    assert c.goal_pos == a.goal_pos and c.start_pos == a.start_pos
    line = np.subtract(c.goal_pos, c.start_pos) / c.geodesic
    np.testing.assert_allclose([math.cos(c.goal_yaw), math.sin(c.goal_yaw)], line, atol=1e-9)
    with pytest.raises(InvalidInputError, match="goal_heading"):
        nav.sample_episode(env, 10_007, dataclasses.replace(CFG, goal_heading="north"))


@pytest.mark.slow  # compiles CEM with the tiny CDiT-DH
def test_navigate_end_to_end_with_baselines(env, tmp_path):
    wm = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1,
                          head_heads=2, fourier_dim=8)
    variables = random_variables(wm)
    cem = CEMConfig(num_samples=4, horizon=4, num_elites=2)
    prior = ts.get_prior("default")
    policies = {"cem": nav.cem_policy(WorldModelRollout(CDiTDH(wm).apply, SamplerConfig(num_steps=1)), variables,
                                      cem, prior, CFG.spacing),
                "random": nav.random_policy(prior, cem.horizon, CFG.spacing),
                "greedy": nav.greedy_policy(CFG.greedy_step, CFG.greedy_turn)}
    report = nav.navigate(tiny_encode, CFG, jax.random.key(1), policies=policies)
    assert set(report["summary"]) == set(policies) and len(report["episodes"]) == 2
    for name, results in report["results"].items():
        s = report["summary"][name]
        assert 0.0 <= s["spl"] <= s["sr"] <= 1.0
        for r, ep in zip(results, report["episodes"]):
            assert r["steps"] == CFG.max_steps and len(r["track"]) == r["steps"] + 1 and not r["stopped"]
            # the path is the sum of the moves between the recorded positions (all inside the room)
            track = np.array(r["track"])
            assert r["path_length"] == pytest.approx(np.linalg.norm(np.diff(track, axis=0), axis=1).sum())
            assert (track[:, 0] > env.min_x).all() and (track[:, 0] < env.max_x).all()
            assert r["success"] == (r["final_distance"] <= 1.0)
            start = np.array(ep["start_pos"])
            assert np.linalg.norm(np.array(r["track"][0]) - start) == 0.0
    # every policy's observed frames: the start view plus one per executed step
    for name, results in report["results"].items():
        assert [len(v) for v in report["views"][name]] == [r["steps"] + 1 for r in results]
    assert report["goal_images"].shape == (2, CFG.image_size, CFG.image_size, 3)
    paths = nav.write_report(report, tmp_path)
    saved = json.loads(paths["json"].read_text())
    assert saved["summary"] == report["summary"] and "views" not in saved and "goal_images" not in saved
    from PIL import Image

    with Image.open(paths["strip"]) as im:  # start, goal and views of each episode
        assert im.size[0] > 300 and im.size[1] > 100
    text = paths["md"].read_text()
    assert "| cem |" in text and "| random |" in text and "| greedy |" in text
    # stop threshold above any DINO distance: every policy stops at once, never reaching a goal >= 2 m away
    eager = nav.navigate(tiny_encode, nav.NavConfig(**{**CFG.__dict__, "stop_distance": 3.0}), jax.random.key(1),
                         policies={"greedy": policies["greedy"]})
    r = eager["results"]["greedy"]
    assert all(x["stopped"] and x["steps"] == 0 and x["path_length"] == 0 and not x["success"] for x in r)


def test_navigate_cli_names_a_missing_encoder(tmp_path, capsys):
    from rae_nwm_jax.cli import main

    rc = main(["navigate", "--checkpoint", str(tmp_path / "ckpt"), "--encoder", str(tmp_path / "enc"),
               "--out", str(tmp_path / "out")])
    assert rc == 2 and str(tmp_path / "enc") in capsys.readouterr().err


def test_privileged_straight_line_policy_succeeds_with_spl_one(env):
    # An oracle that knows the goal pose drives straight at it (0.5 m per step): wherever the box does
    # not block the line, it must end within 1 m with path = straight-line distance, i.e. SPL = 1.
    cfg = nav.NavConfig(**{**CFG.__dict__, "max_steps": 14, "episodes": 3})
    envs = [env]
    episodes = [nav.sample_episode(env, cfg.seed + i, cfg) for i in range(3)]
    results = []
    for ep in episodes:
        env.reset(seed=ep.seed)

        def oracle(context, goal, d_now, d_prev, key):
            pos, yaw = mw.get_pose(env)
            rel = np.asarray(geometry.rotate(np.subtract(ep.goal_pos, pos), -yaw))
            n = np.linalg.norm(rel)
            return (np.append(rel * min(1.0, 0.5 / n) if n > 0 else rel, 0.0))[None]

        goal = tiny_encode(nav.observe(env, ep.goal_pos, ep.goal_yaw, cfg.image_size)[None])
        results += nav.run_policy(oracle, envs, [ep], goal, tiny_encode, cfg, jax.random.key(0))
    reached = [r for r in results if r["success"]]
    assert len(reached) >= 2
    for r in reached:
        assert r["final_distance"] < 1e-6 and r["spl"] == pytest.approx(1.0, abs=1e-6)
