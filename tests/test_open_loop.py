"""Open-loop prediction and planning evaluation.

Stub world models with known answers: a "pose oracle" whose tokens encode the absolute pose and
which predicts exactly the pose the (composed) action leads to, so every horizon's DINO distance
must be 0 (catches frame / sign / composition errors in the logged actions); a "copy" model that
must score exactly the copy-last-frame baseline; and a tiny random CDiT-DH for the plumbing.
"""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax import geometry
from rae_nwm_jax.data import actions as actions_lib
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.token_cache import cache_tokens
from rae_nwm_jax.eval import open_loop as ol
from rae_nwm_jax.eval import planning as pl
from rae_nwm_jax.eval.trajectories import Trajectory, load_trajectories
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.model.world_model import WorldModelConfig
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import CEMConfig

from helpers import random_variables, tiny_encode

SPACING = 0.3
L, D = 4, 8
REG = SamplerConfig(method="dino_reg")


def pose_tokens(pos, yaw):
    """``[..., L, D]``: (x, y, cos, sin, 1, 0...) at every position; DINO distance 0 iff same pose."""
    code = jnp.stack([pos[..., 0], pos[..., 1], jnp.cos(yaw), jnp.sin(yaw), jnp.ones_like(yaw)], -1)
    code = jnp.concatenate([code, jnp.zeros((*code.shape[:-1], D - 5))], -1)
    return jnp.broadcast_to(code[..., None, :], (*code.shape[:-1], L, D))


def oracle_apply(variables, x_t, t, y, x_cond, rel_t):
    """Moves the last context pose by the normalized action ``y`` (metres = waypoints * SPACING)."""
    last = x_cond[:, -1, 0]
    pose = jnp.stack([last[:, 0], last[:, 1], jnp.arctan2(last[:, 3], last[:, 2])], -1)
    step = actions_lib.action_to_metric(y, SPACING)
    new = geometry.compose(pose, step)
    return pose_tokens(new[:, :2], new[:, 2])


def copy_apply(variables, x_t, t, y, x_cond, rel_t):
    return x_cond[:, -1]


def pose_trajectory(seed, length=40):
    rng = np.random.default_rng(seed)
    yaws = np.cumsum(rng.normal(0, 0.3, length)) + rng.uniform(-3, 3)
    pos = np.cumsum(0.3 * np.stack([np.cos(yaws), np.sin(yaws)], 1), 0) + rng.normal(0, 3, 2)
    yaws = np.asarray(geometry.wrap_angle(yaws))
    tokens = np.asarray(pose_tokens(jnp.asarray(pos, jnp.float32), jnp.asarray(yaws, jnp.float32)))
    return Trajectory(f"t{seed}", tokens, pos, yaws, SPACING)


def test_direct_action_is_the_goal_pose_in_the_current_frame():
    tr = pose_trajectory(0)
    steps = ol.step_actions_at(tr, 5, 8)
    direct = actions_lib.compose_deltas(steps)
    want = actions_lib.goal_actions(tr.positions, tr.yaws, 5, [13], SPACING)[0]
    np.testing.assert_allclose(direct, want, atol=1e-5)


def test_windows_respect_context_and_horizon():
    trajs = [pose_trajectory(0, 30), pose_trajectory(1, 10)]
    w = ol.windows(trajs, 4, 8, stride=1)
    assert all(t >= 3 and t + 8 <= len(trajs[i]) - 1 for i, t in w)
    assert {i for i, _ in w} == {0}  # 10 frames < 4 + 8: the short one has no window
    assert len(ol.windows(trajs, 4, 8, stride=1, max_windows=5)) == 5
    assert ol.windows(trajs, 4, 40, stride=1) == []


def test_oracle_model_scores_zero_at_every_horizon_and_copy_matches_baseline():
    # Tolerance 1e-5: float32 rounding of the pose composition; any frame error gives O(0.01..1).
    trajs = [pose_trajectory(s) for s in range(3)]
    # Each horizon its own windows (window_frames=None); rollouts at 4 fps and at 1 fps, where each
    # step's action is 4 logged steps composed in SE(2): the oracle is exact for both.
    cfg = ol.PredictionConfig(horizons=(1, 4, 8, 64), rollout_lengths=(8,), rollout_fps=(4, 1), stride=5,
                              window_frames=None, batch_size=4, sampler=REG)
    res = ol.evaluate_prediction(oracle_apply, {}, trajs, jax.random.key(0), cfg)
    assert set(res["direct"]) == {1, 4, 8} and any("64" in s for s in res["skipped"])
    for h, m in res["direct"].items():
        assert m["dino"]["mean"] < 1e-5 and m["copy_last"]["mean"] > 1e-3, h
    assert set(k for k in res["rollout_4fps"] if isinstance(k, int)) == {1, 2, 3, 4, 5, 8}
    assert set(k for k in res["rollout_1fps"] if isinstance(k, int)) == {4, 8}
    for name in ("rollout_4fps", "rollout_1fps"):
        assert max(res[name]["per_step_dino_mean"]) < 1e-5, name
    assert len(res["rollout_1fps"]["per_step_dino_mean"]) == 2 and res["rollout_1fps"]["seconds_per_step"] == 1.0
    copy = ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), cfg)
    for m in [*copy["direct"].values(), *(v for k, v in copy["rollout_4fps"].items() if isinstance(k, int))]:
        assert m["dino"]["mean"] == pytest.approx(m["copy_last"]["mean"], abs=1e-6)


def test_logs_shorter_than_the_windows_are_refused_with_what_fits_and_the_flags():
    """Trajectories of 20 and 14 frames against the authors' 64-frame windows: the error names the
    longest length, the context, the horizons and rollouts that fit and the flags; the suggested
    settings then evaluate."""
    trajs = [pose_trajectory(0, 20), pose_trajectory(1, 14)]
    with pytest.raises(ValueError) as e:
        ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), ol.PredictionConfig(sampler=REG))
    msg = str(e.value)
    assert "no horizon fits the test trajectories" in msg and "context (4 frames) + --window-frames 64" in msg
    assert "no trajectory has 68 frames (2 test trajectories, the longest 20 frames)" in msg
    assert "at most 16 frames, e.g. horizons [4, 8, 16], rollouts [16]" in msg
    assert "--window-frames 16 --horizons 4 8 16 --rollouts 16" in msg and "--horizons, --rollouts and" in msg
    fits = ol.PredictionConfig(horizons=(4, 8, 16), rollout_lengths=(16,), window_frames=16, sampler=REG)
    res = ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), fits)
    assert res["windows"] == {"direct 4": 1, "direct 8": 1, "direct 16": 1, "rollout_4fps": 1} and not res["skipped"]
    # Without shared windows (window_frames None) each horizon needs only its own frames; a 1 fps
    # rollout's suggestion is a multiple of 4 frames.
    each = ol.PredictionConfig(horizons=(32,), rollout_lengths=(24,), rollout_fps=(1,), window_frames=None,
                               sampler=REG)
    with pytest.raises(ValueError, match=r"context \(4 frames\) \+ its own horizon .* no trajectory has 28 frames"
                                         r".* e.g. horizons \[1, 2, 4, 8, 16\], rollouts \[16\]"):
        ol.evaluate_prediction(copy_apply, {}, [pose_trajectory(0, 21)], jax.random.key(0), each)


def test_decoded_metrics_equal_token_metrics_for_an_exact_decoder():
    # decode: tokens [B, 4, D] as a 2x2 "image" with D channels; encode: its exact inverse, so the
    # re-encoded DINO distance must equal the token-space one (abs 1e-6).
    trajs = [pose_trajectory(s) for s in range(2)]
    decode = lambda z: np.asarray(z).reshape(-1, 2, 2, D)
    encode = lambda img: np.asarray(img).reshape(-1, L, D)
    cfg = ol.PredictionConfig(horizons=(4,), rollout_lengths=(4,), stride=7, window_frames=4, batch_size=4,
                              sampler=REG)
    res = ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), cfg, decode_fn=decode, encode_fn=encode)
    for m in (res["direct"][4], res["rollout_4fps"][4]):
        assert m["dino_decoded"]["mean"] == pytest.approx(m["dino"]["mean"], abs=1e-6)
    with pytest.raises(ValueError, match="encode_fn"):
        ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), cfg, decode_fn=decode)


@pytest.fixture(scope="module")
def tiny_setup(tmp_path_factory):
    """Synthetic data root, its token cache and a tiny random world model saved as a checkpoint."""
    from rae_nwm_jax.model.store import save_world_model

    root = tmp_path_factory.mktemp("ol")
    nwm_format.write_synthetic_dataset(root / "data", "recon", 3, 20, image_hw=(12, 16), num_test=2)
    cache_tokens(root / "data", root / "cache", tiny_encode, encoder_id={"tiny": 1}, image_size=8,
                 dtype="float32", batch_size=8, progress=False)
    wm = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1,
                          head_heads=2, fourier_dim=8)
    save_world_model(root / "ckpt", wm, random_variables(wm))
    return root


def test_cached_tokens_equal_encoded_frames(tiny_setup):
    trajs = load_trajectories(tiny_setup / "data", "recon", cache=tiny_setup / "cache")
    again = load_trajectories(tiny_setup / "data", "recon", encode_fn=tiny_encode, image_size=8)
    assert [t.name for t in trajs] == ["traj_1", "traj_2"] and trajs[0].tokens.shape == (20, 4, 32)
    np.testing.assert_allclose(trajs[0].tokens, again[0].tokens, atol=1e-6)
    with pytest.raises(ValueError, match="token cache"):
        load_trajectories(tiny_setup / "data", "recon")


def test_eval_cli_end_to_end(tiny_setup, capsys, monkeypatch):
    # With a decoder, the encoder to re-encode its frames and a DINOv2 without registers (random weights
    # of the right kinds): the token-space distance and the authors' image DINO under distinct names;
    # direct predictions are scored the authors' time-mode way, rollout steps their rollout way.
    import transformers

    real_saved, modes = ol.saved_prediction, set()
    monkeypatch.setattr(ol, "saved_prediction", lambda x, size, mode="time": (modes.add(mode), real_saved(x, size, mode))[1])

    from rae_nwm_jax.cli import main
    from rae_nwm_jax.encoders.rae_decoder import RAEDecoderConfig, init_rae_decoder, save_rae_decoder
    from rae_nwm_jax.eval.pixel_metrics import DINO_METRIC_DIR

    small = dict(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64, image_size=224)
    transformers.Dinov2WithRegistersModel(transformers.Dinov2WithRegistersConfig(
        num_register_tokens=2, patch_size=112, **small)).save_pretrained(tiny_setup / "enc")  # 2x2 tokens of 32
    transformers.Dinov2Model(transformers.Dinov2Config(patch_size=14, **small)).save_pretrained(
        tiny_setup / "weights" / DINO_METRIC_DIR)
    dec = RAEDecoderConfig(in_dim=32, hidden=32, depth=1, heads=2, mlp_dim=64, patch=4, grid=2)
    save_rae_decoder(tiny_setup / "dec", dec, init_rae_decoder(dec, jax.random.key(0)))
    out = tiny_setup / "out"
    rc = main(["eval", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
               "--dataset", "recon", "--cache", str(tiny_setup / "cache"), "--out", str(out),
               "--horizons", "4", "8", "--rollouts", "8", "--sampler-steps", "2", "--stride", "5", "--window-frames", "8",
               "--batch", "4", "--encoder", str(tiny_setup / "enc"), "--decoder", str(tiny_setup / "dec"),
               "--pixel-weights", str(tiny_setup / "weights"), "--pixel-metrics", "dino_image"])
    assert rc == 0, capsys.readouterr().err
    res = json.loads((out / "open_loop.json").read_text())
    trajs = load_trajectories(tiny_setup / "data", "recon", cache=tiny_setup / "cache")
    n = len(ol.windows(trajs, 4, 8, stride=5))  # the same windows for both horizons and the rollout
    assert res["direct"]["4"]["dino"]["n"] == res["direct"]["8"]["dino"]["n"] == n
    assert res["windows"] == {"direct 4": n, "direct 8": n, "rollout_4fps": n}
    assert len(res["rollout_4fps"]["per_step_dino_mean"]) == 8
    m = res["direct"]["4"]
    assert {"dino", "dino_decoded", "dino_image"} <= set(m) and m["dino_image"]["n"] == n
    assert 0 < m["dino_image"]["mean"] < 2
    md = (out / "open_loop.md").read_text()
    # Rollout rows also carry the authors' name of the step (evaluate.py's frame{i}, counted from 0).
    for row in ("direct 1s", "direct 2s", "rollout_4fps 1s (frame3)", "rollout_4fps 2s (frame7)"):
        assert f"| {row} |" in md
    assert [res["rollout_4fps"][str(k)]["authors_key"] for k in (1, 4, 8)] == ["frame0", "frame3", "frame7"]
    assert modes == {"time", "rollout"}
    assert "| dino (tokens) | dino (tokens) std | copy last (tokens) | dino_decoded | dino_image |" in md
    assert "token space" in md and "image-space DINO" in md
    # The authors' default windows need 64 future frames: these 20-frame trajectories have none.
    assert main(["eval", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
                 "--dataset", "recon", "--cache", str(tiny_setup / "cache"), "--out", str(tiny_setup / "o2"),
                 "--sampler-steps", "1"]) == 2
    assert "no trajectory has 68 frames" in capsys.readouterr().err
    for png in ("dino_vs_horizon.png", "rollout_4fps_dino_per_step.png"):
        assert (out / png).stat().st_size > 1000
    assert main(["eval", "--checkpoint", str(tiny_setup / "ckpt"), "--data", str(tiny_setup / "data"),
                 "--dataset", "recon", "--out", str(out)]) == 2
    assert "--cache" in capsys.readouterr().err


def planted_trajectory(seed, prior, horizon):
    """A trajectory whose first ``horizon`` steps are a curve candidate drawn from ``prior``; the
    goal frame's tokens are the stub's encoding of that candidate's end pose (see stub_rollout)."""
    rng = np.random.default_rng(seed)
    mu, sigma = prior.arrays(3)
    ctrl = jnp.asarray(mu + sigma * rng.normal(size=mu.shape), jnp.float32)
    acts = ts.candidate_actions(ctrl, horizon)
    xy = np.asarray(ts.predicted_trajectory(acts)) * SPACING
    yaw0, p0 = rng.uniform(-3, 3), rng.normal(0, 3, 2)
    length = 4 + horizon
    pos = np.zeros((length, 2)) + p0
    pos[4:] = p0 + np.asarray(geometry.rotate(xy, yaw0))
    yaws = np.full(length, yaw0)
    yaws[4:] = yaw0 + np.cumsum(np.asarray(acts[:, 2]))
    tokens = np.zeros((length, L, D), np.float32)
    tokens[-1] = np.asarray(stub_tokens(ts.predicted_trajectory(acts)[-1], acts[:, 2].sum()))
    return Trajectory(f"p{seed}", tokens, pos, np.asarray(geometry.wrap_angle(yaws)), SPACING), np.asarray(xy)


def stub_tokens(xy_wp, yaw):
    """End pose (waypoint units, start frame) -> tokens ``[..., L, D]``: random Fourier features,
    so the DINO distance is 0 at the pose and grows smoothly away from it."""
    f = jnp.asarray(np.random.default_rng(7).normal(size=(D // 2, 3)), jnp.float32)
    arg = jnp.stack([xy_wp[..., 0] / 5, xy_wp[..., 1] / 5, yaw], -1) @ f.T
    code = jnp.concatenate([jnp.cos(arg), jnp.sin(arg)], -1)
    return jnp.broadcast_to(code[..., None, :], (*code.shape[:-1], L, D))


def stub_rollout(variables, context, actions, frames_per_step, key):
    xy = ts.predicted_trajectory(actions)
    return stub_tokens(xy, jnp.cumsum(actions[..., 2], -1))


def test_planning_recovers_planted_trajectories_better_than_baselines():
    # CEM (eval.planning.evaluate_planning) against a stub whose final token encodes the end
    # pose must find the logged curve: ATE well below both world-model-free baselines'.
    from rae_nwm_jax.eval.trajectory_metrics import summarize

    prior = ts.ControlPointPrior((0.02, 0.0, 0.0), (0.01, 0.01, 0.05))
    cem = CEMConfig(num_samples=32, horizon=8, num_elites=4, opt_steps=3)
    trajs = [planted_trajectory(s, prior, cem.horizon)[0] for s in range(4)]
    key = jax.random.key(0)
    run = pl.evaluate_planning({}, trajs, rollout_fn=stub_rollout, cfg=cem, prior=prior, key=key, every=100,
                               batch_size=8)
    planned = summarize(run.metrics)
    base = {k: summarize(v) for k, v in pl.planning_baselines(trajs, cem, prior, key, every=100).items()}
    assert set(base) == {"random (prior sample)", "prior mean"}
    for b in base.values():
        assert planned["ate"] < 0.5 * b["ate"]
    assert planned["final_pos_err"] < 0.5


def test_prior_mean_baseline_is_exact_for_a_trajectory_at_the_prior_mean():
    # A logged trajectory that is exactly the prior's mean candidate: the "prior mean" baseline
    # must score ATE = RPE = 0 (abs 1e-4, float32), the random draw must not.
    prior = ts.ControlPointPrior((0.02, 0.003, 0.0), (0.01, 0.01, 0.05))
    cem = CEMConfig(num_samples=4, horizon=6, num_elites=2)
    tr = planted_trajectory(0, ts.ControlPointPrior(prior.mu, (0.0, 0.0, 0.0)), cem.horizon)[0]
    base = pl.planning_baselines([tr], cem, prior, jax.random.key(3), every=100)
    assert base["prior mean"]["ate"][0] < 1e-4 and base["prior mean"]["rpe"][0] < 1e-4
    assert base["prior mean"]["final_yaw_err"][0] < 1e-4
    assert base["random (prior sample)"]["ate"][0] > 1e-2


def test_pixel_metrics_compare_decoded_frames_with_the_real_frames(tiny_setup):
    # Synthetic frames are uniform grey (level synthetic_level(i, t) / 255). A decoder that paints
    # every prediction mid-grey makes both metrics analytic: mean |pred - gt| = |0.5 - level|, and
    # the Frechet distance of mean-colour features = |mu_gt - 0.5|^2 + tr(cov_gt) (pred cov is 0).
    # Tolerance 2/255: JPEG rounding of a flat image.
    trajs = load_trajectories(tiny_setup / "data", "recon", cache=tiny_setup / "cache")
    decode = lambda z: np.full((len(z), 8, 8, 3), 0.5, np.float32)
    encode = lambda img: np.ones((len(img), L, 32), np.float32)
    l1 = lambda a, b: np.abs(a - b).mean(axis=(1, 2, 3))
    colour = lambda img: np.asarray(img).mean(axis=(1, 2))
    h = 4
    cfg = ol.PredictionConfig(horizons=(h,), rollout_lengths=(), stride=3, window_frames=h, batch_size=4, sampler=REG,
                              metric_size=8)
    res = ol.evaluate_prediction(copy_apply, {}, trajs, jax.random.key(0), cfg, decode_fn=decode, encode_fn=encode,
                                 image_metrics={"l1": l1}, feature_fns={"fid_colour": colour})
    wins = ol.windows(trajs, 4, h, stride=3)
    levels = np.array([nwm_format.synthetic_level(int(trajs[i].name.split("_")[1]), t + h) for i, t in wins]) / 255
    m = res["direct"][h]
    assert m["l1"]["n"] == len(wins)
    assert m["l1"]["mean"] == pytest.approx(np.abs(0.5 - levels).mean(), abs=2 / 255)
    expected_fid = 3 * (levels.mean() - 0.5) ** 2 + 3 * levels.var(ddof=1)
    assert m["fid_colour"]["value"] == pytest.approx(expected_fid, abs=3e-3)
