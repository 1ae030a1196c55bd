"""CEM planner, trajectory samplers and the DINO distance.

The planner is tested against a stub world model whose tokens encode the pose reached by the
actions (random Fourier features of (x, y, yaw)), so the goal tokens of a target pose have a known
optimum: the DINO distance is 0 exactly at the target pose and grows smoothly away from it.
"""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from rae_nwm_jax.eval.trajectory_metrics import ate
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import CEMConfig, cem_plan, cem_update, plan_sharded, stride_actions
from rae_nwm_jax.planning.scores import dino_distance
from fixtures_cem import C, D, L, TRACES, encode_pose, stub_problems, stub_rollout, stub_variables

# --- samplers ---------------------------------------------------------------------------------


@pytest.mark.parametrize("p, steps", [(3, 8), (2, 5), (3, 16), (1, 8)])
def test_interpolate_matches_torch_align_corners(p, steps):
    # Parity vs torch F.interpolate(linear, align_corners=True); float32, tolerance 1e-6.
    ctrl = np.random.default_rng(p).normal(size=(p, 2)).astype(np.float32)
    ref = torch.nn.functional.interpolate(torch.from_numpy(ctrl.T)[None], size=steps, mode="linear",
                                          align_corners=True)[0].numpy().T
    np.testing.assert_allclose(ts.interpolate_align_corners(jnp.asarray(ctrl), steps), ref, atol=1e-6)


def test_line_candidate_yaw_by_hand():
    # One (dx, dy, b): every step is the same; heading atan2(dy, dx) is turned on the first step
    # only, and b*pi is added to the last step exactly once.
    ctrl = jnp.array([[1 / 64, 1 / 64, 0.5]])
    a = ts.candidate_actions(ctrl, 4)
    np.testing.assert_allclose(a[:, :2], np.full((4, 2), 1 / 64), atol=1e-7)
    np.testing.assert_allclose(a[:, 2], [np.pi / 4, 0, 0, 0.5 * np.pi], atol=1e-6)
    np.testing.assert_allclose(ts.predicted_trajectory(a), np.outer(np.arange(1, 5), [1, 1]), atol=1e-5)


def test_curve_candidate_yaw_is_heading_difference():
    ctrl = jnp.array([[0.02, 0.0, 0.0], [0.02, 0.02, 0.0], [0.0, 0.02, -0.25]])
    a = np.asarray(ts.candidate_actions(ctrl, 5))
    np.testing.assert_allclose(a[[0, 2, 4], :2], np.asarray(ctrl[:, :2]), atol=1e-7)
    heading = np.arctan2(a[:, 1], a[:, 0])
    np.testing.assert_allclose(np.cumsum(a[:, 2]), heading + np.r_[0, 0, 0, 0, -0.25 * np.pi], atol=1e-6)


def test_stride_actions_sums_groups():
    a = jnp.arange(24, dtype=jnp.float32).reshape(1, 8, 3)
    np.testing.assert_allclose(stride_actions(a, 2)[0, 0], a[0, 0] + a[0, 1])
    assert stride_actions(a, 4).shape == (1, 2, 3)


def test_priors_and_errors():
    mu, sigma = ts.get_prior("scand").arrays(3)
    assert mu.shape == sigma.shape == (3, 3) and mu[0, 0] == np.float32(0.015)
    with pytest.raises(KeyError, match="known"):
        ts.get_prior("habitat")
    with pytest.raises(ValueError, match="unknown CEM trajectory 'spline'"):
        CEMConfig(trajectory="spline")
    with pytest.raises(ValueError, match="num_elites"):
        CEMConfig(num_elites=1)
    with pytest.raises(ValueError, match="multiple"):
        CEMConfig(horizon=8, rollout_stride=3)


def test_fit_prior_recovers_the_control_points_of_logged_windows():
    # Two logged 8-step windows whose poses are exactly two curve candidates' paths (start-frame
    # cumsum of the steps, headings along them, b * pi more at the end), placed at arbitrary world
    # poses: the fit must give back their control points' mean and spread per point.
    from types import SimpleNamespace

    from rae_nwm_jax.geometry import rotate

    h, spacing = 8, 0.25
    ctrls = np.array([[[0.012, 0.0, 0.0], [0.010, 0.004, 0.0], [0.008, 0.009, 0.06]],
                      [[0.014, 0.001, 0.0], [0.012, -0.004, 0.0], [0.009, -0.007, -0.02]]], np.float32)
    trajs = []
    for ctrl, (x0, y0, yaw0) in zip(ctrls, ((1.0, -2.0, 0.7), (-3.0, 0.5, -2.9))):
        acts = np.asarray(ts.candidate_actions(jnp.asarray(ctrl), h), np.float64)
        pts = np.concatenate([[[0.0, 0.0]], np.asarray(ts.predicted_trajectory(jnp.asarray(acts)))]) * spacing
        yaws = np.concatenate([[0.0], np.cumsum(acts[:, 2])])
        trajs.append(SimpleNamespace(positions=rotate(pts, yaw0) + (x0, y0), yaws=yaws + yaw0))
    prior = ts.fit_prior(trajs, spacing, horizon=h)
    mu, sigma = prior.arrays(3)
    np.testing.assert_allclose(mu[:, :2], ctrls[:, :, :2].mean(0), atol=2e-6)
    np.testing.assert_allclose(sigma[:, :2], np.maximum(ctrls[:, :, :2].std(0), 1e-4), atol=2e-6)
    np.testing.assert_allclose(mu[:, 2], ctrls[:, -1, 2].mean(), atol=2e-6)  # b: the last point's, shared
    np.testing.assert_allclose(sigma[:, 2], ctrls[:, -1, 2].std(), atol=2e-6)
    assert prior.per_point
    with pytest.raises(ValueError, match="2 windows"):
        ts.fit_prior(trajs[:1], spacing, horizon=h)


def test_per_point_prior_file_round_trip_and_errors(tmp_path):
    prior = ts.ControlPointPrior(((0.01, 0.0, 0.0), (0.009, 0.001, 0.0), (0.008, 0.0, 0.1)),
                     ((0.004, 0.002, 0.1), (0.004, 0.006, 0.1), (0.005, 0.009, 0.1)))
    back = ts.get_prior(str(prior.save(tmp_path / "p.json")))
    assert back == prior
    np.testing.assert_allclose(back.arrays(3)[1][2], (0.005, 0.009, 0.1), rtol=1e-6)
    with pytest.raises(ValueError, match="3 control points but the trajectory uses 1"):
        prior.arrays(1)  # a 3-point prior under the line trajectory
    one = ts.get_prior(str(ts.ControlPointPrior((0.01, 0.0, 0.0), (0.01, 0.01, 0.1)).save(tmp_path / "one.json")))
    assert not one.per_point and one.arrays(1)[0].shape == (1, 3)
    (tmp_path / "bad.json").write_text('{"mu": [[0.01, 0.0, 0.0]], "sigma": [0.01, 0.01, 0.1]}')
    with pytest.raises(ValueError, match="bad.json: mu and sigma"):
        ts.get_prior(str(tmp_path / "bad.json"))


# --- scores -----------------------------------------------------------------------------------


def test_dino_distance_vs_torch_and_properties():
    rng = np.random.default_rng(0)
    a, b = rng.normal(size=(2, 3, 5, 7)).astype(np.float32)
    # Parity vs the reference formula in torch (F.normalize over channels); tolerance 1e-6.
    ref = (1 - (torch.nn.functional.normalize(torch.from_numpy(a), dim=-1)
                * torch.nn.functional.normalize(torch.from_numpy(b), dim=-1)).sum(-1)).mean(-1)
    np.testing.assert_allclose(dino_distance(jnp.asarray(a), jnp.asarray(b)), ref.numpy(), atol=1e-6)
    np.testing.assert_allclose(dino_distance(jnp.asarray(a), 3.0 * jnp.asarray(a)), 0.0, atol=1e-6)
    np.testing.assert_allclose(dino_distance(jnp.asarray(a), -jnp.asarray(a)), 2.0, atol=1e-6)
    with pytest.raises(ValueError, match="token shapes"):
        dino_distance(jnp.zeros((4, 8)), jnp.zeros((4, 6)))


# --- CEM --------------------------------------------------------------------------------------


def test_cem_update_by_hand():
    samples = jnp.array([[[0.0]], [[1.0]], [[2.0]], [[10.0]]]).repeat(3, -1)
    scores = jnp.array([0.3, 0.1, 0.2, 5.0])
    mu, sigma, elite = cem_update(samples, scores, 3)
    np.testing.assert_allclose(mu, np.ones((1, 3)))
    np.testing.assert_allclose(sigma, np.ones((1, 3)))  # unbiased std of {0, 1, 2}
    np.testing.assert_allclose(elite, [0.1, 0.2, 0.3])


LINE_TARGETS = [[[0.02, 0.006, 0.05]], [[0.01, -0.008, -0.1]], [[0.025, 0.0, 0.0]]]
WIDE_LINE_PRIOR = ts.ControlPointPrior((0.015, 0.0, 0.0), (0.01, 0.01, 0.2))


@pytest.mark.parametrize("stride", [1, 2])
def test_cem_line_finds_known_optimum(stride):
    # The line family has one candidate per final pose, so reaching the goal pins the whole path.
    # Bound: ATE < 0.05 waypoint spacings on paths ~6-13 spacings long (observed ~0.01).
    variables = stub_variables()
    cfg = CEMConfig(num_samples=120, horizon=8, num_elites=5, opt_steps=10, trajectory="line",
                    rollout_stride=stride)
    context, goal, true_traj = stub_problems(variables, LINE_TARGETS, cfg.horizon)
    mu0, sigma0 = WIDE_LINE_PRIOR.arrays(1)
    res = cem_plan(variables, context, goal, mu0, sigma0, jax.random.key(0),
                   rollout_fn=stub_rollout, cfg=cfg)
    assert res.trajectory.shape == (3, 8, 2) and res.actions.shape == (3, 8, 3)
    errs = np.asarray(ate(res.trajectory, true_traj))
    assert errs.max() < 0.05, errs
    assert np.all(np.asarray(res.score) < 1e-3)
    # The elite scores improve over the optimisation.
    assert np.all(res.elite_scores[:, -1, 0] <= res.elite_scores[:, 0, 0])


def test_cem_curve_reaches_goal_pose():
    # Curves reaching the same final pose are equally good, so only the final pose is pinned.
    variables = stub_variables(1)
    cfg = CEMConfig(num_samples=120, horizon=8, num_elites=5, opt_steps=12, trajectory="curve")
    target = [[0.015, 0.0, 0.0], [0.015, 0.01, 0.0], [0.01, 0.015, 0.1]]
    context, goal, true_traj = stub_problems(variables, [target], cfg.horizon)
    true_yaw = ts.candidate_actions(jnp.asarray(target), 8)[:, 2].sum()
    mu0, sigma0 = ts.ControlPointPrior((0.015, 0.0, 0.0), (0.008, 0.008, 0.2)).arrays(3)
    res = cem_plan(variables, context, goal, mu0, sigma0, jax.random.key(1),
                   rollout_fn=stub_rollout, cfg=cfg)
    assert np.linalg.norm(res.trajectory[0, -1] - true_traj[0, -1]) < 0.3
    assert abs(float(res.final_yaw[0] - true_yaw)) < 0.05


def test_cem_compiles_once_per_shape():
    variables = stub_variables()
    cfg = CEMConfig(num_samples=16, horizon=4, num_elites=3, opt_steps=2, trajectory="curve")
    mu0, sigma0 = ts.get_prior("recon").arrays(3)
    context = jnp.zeros((2, C, L, D))
    goal = encode_pose(variables, jnp.zeros((2, 2)), jnp.zeros((2,)))
    TRACES["n"] = 0
    cem_plan(variables, context, goal, mu0, sigma0, jax.random.key(0), rollout_fn=stub_rollout, cfg=cfg)
    traced = TRACES["n"]
    assert traced > 0
    other = stub_variables(5)  # new values, same shapes: no retrace
    for seed in range(3):
        cem_plan(other, context + seed, goal * 0.5, mu0 * 2, sigma0, jax.random.key(seed),
                 rollout_fn=stub_rollout, cfg=cfg)
    assert TRACES["n"] == traced


@pytest.mark.cross_program
def test_plan_sharded_matches_unsharded():
    # 8 problems on the 8 fake CPU devices: the same numbers as the unsharded program for the same
    # key (tolerance 1e-5), with the result spread over the devices. 5 problems are padded to 8 and
    # equal the first 5 (problem i always uses fold_in(key, i)); that reuses the sharded compile.
    assert jax.device_count() == 8
    variables = stub_variables()
    cfg = CEMConfig(num_samples=24, horizon=4, num_elites=3, opt_steps=2, trajectory="line")
    ctrls = [[[0.01 + 0.002 * i, 0.001 * i, 0.0]] for i in range(8)]
    context, goal, _ = stub_problems(variables, ctrls, cfg.horizon)
    mu0, sigma0 = WIDE_LINE_PRIOR.arrays(1)
    key = jax.random.key(3)
    ref = cem_plan(variables, context, goal, mu0, sigma0, key, rollout_fn=stub_rollout, cfg=cfg)
    out = plan_sharded(variables, context, goal, mu0, sigma0, key, rollout_fn=stub_rollout, cfg=cfg)
    for a, b in zip(ref, out):
        np.testing.assert_allclose(a, b, atol=1e-5)
    assert len(out.score.sharding.device_set) == 8
    assert not out.actions.sharding.is_fully_replicated
    five = plan_sharded(variables, context[:5], goal[:5], mu0, sigma0, key, rollout_fn=stub_rollout, cfg=cfg)
    for a, b in zip(ref, five):
        np.testing.assert_allclose(a[:5], b, atol=1e-5)
    # Per-problem keys (the planning server's): the keys fold_in would make give the same plans,
    # typed or raw, padded like the problems; the wrong number of keys is refused.
    keys = jax.vmap(jax.random.fold_in, in_axes=(None, 0))(key, jnp.arange(5))
    for given in (keys, jax.random.key_data(keys)):
        per = plan_sharded(variables, context[:5], goal[:5], mu0, sigma0, given, rollout_fn=stub_rollout, cfg=cfg)
        for a, b in zip(five, per):
            np.testing.assert_allclose(a, b, atol=1e-5)
    with pytest.raises(ValueError, match="keys of shape"):
        cem_plan(variables, context[:5], goal[:5], mu0, sigma0, keys[:4], rollout_fn=stub_rollout, cfg=cfg)


def test_cem_plan_shape_errors():
    variables = stub_variables()
    cfg = CEMConfig(num_samples=8, horizon=4, num_elites=2, trajectory="curve")
    mu0, sigma0 = ts.get_prior("default").arrays(1)  # line-shaped prior for a curve sampler
    with pytest.raises(ValueError, match="curve"):
        cem_plan(variables, jnp.zeros((1, C, L, D)), jnp.zeros((1, L, D)), mu0, sigma0,
                 jax.random.key(0), rollout_fn=stub_rollout, cfg=cfg)
    with pytest.raises(ValueError, match="goal"):
        cem_plan(variables, jnp.zeros((1, C, L, D)), jnp.zeros((1, L + 1, D)), *ts.DATASET_PRIORS["default"].arrays(3),
                 jax.random.key(0), rollout_fn=stub_rollout, cfg=cfg)


@pytest.mark.slow  # tiny weights, but the CDiT compiled inside both scans takes a while on 2 cores
def test_cem_with_tiny_world_model():
    # End to end through flow.rollout with the tiny CDiT-DH (random weights): shapes and ranges.
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.model.world_model import CDiTDH, abstract_variables, config_from_dict
    from rae_nwm_jax.planning.cem import WorldModelRollout

    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    # Random weights of the right tree (compiling the reference init is slow on CPU).
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: 0.1 * rng.normal(size=s.shape).astype(np.float32),
                             abstract_variables(wm))
    model = CDiTDH(wm)
    rollout_fn = WorldModelRollout(model.apply, SamplerConfig(num_steps=2))
    assert rollout_fn == WorldModelRollout(model.apply, SamplerConfig(num_steps=2))  # reuses the compile
    cfg = CEMConfig(num_samples=4, horizon=2, num_elites=2, opt_steps=1, trajectory="line")
    k = jax.random.split(jax.random.key(1), 2)
    context = jax.random.normal(k[0], (2, wm.context, wm.tokens, wm.in_dim))
    goal = jax.random.normal(k[1], (2, wm.tokens, wm.in_dim))
    res = cem_plan(variables, context, goal, *ts.get_prior("recon").arrays(1), jax.random.key(2),
                   rollout_fn=rollout_fn, cfg=cfg)
    assert res.actions.shape == (2, 2, 3) and res.elite_scores.shape == (2, 1, 2)
    assert np.all(np.isfinite(res.score)) and np.all((res.score >= 0) & (res.score <= 2))
