"""Linear dynamics probe: analytic R^2 on synthetic linear systems, controls, pairs, report."""

import json

import jax
import numpy as np
import pytest

from rae_nwm_jax.eval.trajectories import Trajectory
from rae_nwm_jax.eval.probe import (LinearDynamicsProbe, ProbeConfig, ProbePairs,
                                    evaluate_probe, fit_probe, global_r2, probe_pairs, probe_r2_curve,
                                    write_probe_report)

L, D = 4, 8


def linear_system(n, a_true, b_true, noise, seed):
    """Pairs of ``y = z + z A + a B + noise * eps`` with ``z, a, eps ~ N(0, I)``, one "trajectory"."""
    rng = np.random.default_rng(seed)
    z = rng.normal(size=(n, L, D))
    a = rng.normal(size=(n, 3))
    y = z + z @ a_true + (a @ b_true)[:, None, :] + noise * rng.normal(size=(n, L, D))
    idx = np.arange(n)
    return ProbePairs([np.concatenate([z, y]).astype(np.float32)], np.zeros(n, int), idx, idx + n,
                      a.astype(np.float32))


@pytest.fixture(scope="module")
def system():
    rng = np.random.default_rng(0)
    a_true = 0.3 * rng.normal(size=(D, D)) / np.sqrt(D)
    b_true = 0.5 * rng.normal(size=(3, D))
    return a_true, b_true, 0.5


# Weight decay 0 so the fitted optimum is the true map; lr large enough to converge in 320 steps.
FAST = ProbeConfig(epochs=20, batch_size=256, lr=2e-2, weight_decay=0.0, warmup_frac=0.05)


def test_global_r2_by_hand():
    # y = [1, 2, 3, 4]: mean 2.5, SST = 5; one error of 1 -> R^2 = 1 - 1/5.
    assert global_r2(np.array([1.0, 2, 3, 5]), np.array([1.0, 2, 3, 4])) == pytest.approx(0.8)
    assert global_r2(np.ones((2, 3)) * 2.5, np.array([[1.0, 2, 3], [4, 2.5, 2.5]])) == pytest.approx(0.0)


def test_zero_init_predicts_no_change():
    z = np.random.default_rng(0).normal(size=(2, L, D)).astype(np.float32)
    a = np.ones((2, 3), np.float32)
    for bias in (True, False):
        model = LinearDynamicsProbe(D, bias)
        params = model.init(jax.random.key(0), z, a)
        np.testing.assert_array_equal(model.apply(params, z, a), z)
        assert ("bias" in params["params"]["A"]) == bias and "bias" not in params["params"]["B"]


def test_fitted_r2_equals_analytic_value(system):
    # Population values with z, a ~ N(0, I): per-element Var(y) = (|I + A|_F^2 + |B|_F^2) / D + s^2;
    # the true map leaves SSE/n = s^2, and with shuffled actions the best B is 0, leaving |B|_F^2 / D.
    # Tolerance 0.01: finite-sample spread of SSE/SST over 65k test elements is ~0.002.
    a_true, b_true, s = system
    var_y = (np.sum((np.eye(D) + a_true) ** 2) + np.sum(b_true ** 2)) / D + s ** 2
    r2_true = 1 - s ** 2 / var_y
    r2_shuffled = 1 - (s ** 2 + np.sum(b_true ** 2) / D) / var_y
    train = linear_system(4096, a_true, b_true, s, seed=1)
    test = linear_system(2048, a_true, b_true, s, seed=2)

    params = fit_probe(train, FAST, jax.random.key(0))
    assert evaluate_probe(params, test, jax.random.key(1)) == pytest.approx(r2_true, abs=0.01)
    np.testing.assert_allclose(params["A"]["kernel"], a_true, atol=0.05)
    np.testing.assert_allclose(params["B"]["kernel"], b_true, atol=0.05)

    rng = np.random.default_rng(3)
    params = fit_probe(train.with_shuffled_actions(rng), FAST, jax.random.key(0))
    r2 = evaluate_probe(params, test.with_shuffled_actions(rng), jax.random.key(1))
    assert r2 == pytest.approx(r2_shuffled, abs=0.01)


def test_spatial_shuffle_destroys_spatially_structured_dynamics():
    # Tokens that differ per position: y_l = z_l + c_l. Shuffling the input positions breaks the
    # residual z_l term, so the R^2 collapses while the unshuffled probe is near perfect.
    rng = np.random.default_rng(4)
    n = 1024
    offsets = rng.normal(size=(L, D))
    z = rng.normal(size=(n, L, D)) + 3 * offsets
    y = z + 0.05 * rng.normal(size=(n, L, D))
    idx = np.arange(n)
    pairs = ProbePairs([np.concatenate([z, y]).astype(np.float32)], np.zeros(n, int), idx, idx + n,
                       np.zeros((n, 3), np.float32))
    cfg = ProbeConfig(epochs=5, batch_size=128, lr=1e-2, weight_decay=0.0)
    plain = evaluate_probe(fit_probe(pairs, cfg, jax.random.key(0)), pairs, jax.random.key(1))
    shuf_params = fit_probe(pairs, cfg, jax.random.key(0), spatial_shuffle=True)
    shuffled = evaluate_probe(shuf_params, pairs, jax.random.key(1), spatial_shuffle=True)
    assert plain > 0.99 and shuffled < 0.6 * plain


def test_probe_pairs_action_by_hand():
    # Moving along +y in the world while facing +y (yaw pi/2): forward is +x in the robot frame.
    pos = np.array([[0.0, 0.0], [0.0, 0.5], [0.0, 1.0], [-0.5, 1.0]])
    yaw = np.array([np.pi / 2, np.pi / 2, np.pi / 2, np.pi])
    tokens = np.arange(4 * L * D, dtype=np.float32).reshape(4, L, D)
    pairs = probe_pairs([Trajectory("hand", tokens, pos, yaw, spacing=0.25)], k=2)
    assert len(pairs) == 2
    # Pair 0: 1 m forward = 4 spacings -> 4/64; no turn. Pair 1: (0, 0.5) -> (-0.5, 1.0) is
    # 0.5 m forward and 0.5 m to the left (+y) -> (2, 2)/64, turn +pi/2.
    np.testing.assert_allclose(pairs.actions, [[4 / 64, 0, 0], [2 / 64, 2 / 64, np.pi / 2]], atol=1e-6)
    z, a, zn = pairs.batch(np.array([1]))
    np.testing.assert_array_equal(z[0], tokens[1])
    np.testing.assert_array_equal(zn[0], tokens[3])
    with pytest.raises(ValueError, match="longer than k"):
        probe_pairs([Trajectory("hand", tokens, pos, yaw, spacing=0.25)], k=4)


def _walk(seed, t=40):
    """A random planar walk whose tokens are a fixed linear function of its pose plus noise."""
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(scale=0.2, size=t))
    pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw)], -1), axis=0)
    w = np.random.default_rng(99).normal(size=(4, L, D))
    feats = np.concatenate([pos, np.cos(yaw)[:, None], np.sin(yaw)[:, None]], -1)
    tokens = np.einsum("tf,fld->tld", feats, w) + 0.1 * rng.normal(size=(t, L, D))
    return Trajectory(f"walk{seed}", tokens.astype(np.float32), pos, yaw, spacing=0.25)


def test_r2_curve_and_report(tmp_path):
    train = [_walk(i) for i in range(4)]
    test = [_walk(10 + i) for i in range(2)]
    cfg = ProbeConfig(epochs=2, batch_size=32, lr=1e-2)
    res = probe_r2_curve(train, test, ks=[1, 2], cfg=cfg, key=jax.random.key(0))
    assert set(res) == {1, 2}
    assert set(res[1]) == {"tokens", "spatial_shuffle", "action_shuffle"}
    assert all(np.isfinite(v) and v <= 1 for r in res.values() for v in r.values())
    paths = write_probe_report(res, tmp_path / "probe", title="synthetic")
    saved = json.loads(open(paths["json"]).read())
    assert saved["r2"]["2"]["tokens"] == pytest.approx(res[2]["tokens"])
    md = open(paths["md"]).read()
    assert "| k (frames) | tokens | spatial_shuffle | action_shuffle |" in md and "| 2 (0.5 s) |" in md
    assert open(paths["png"], "rb").read(8) == b"\x89PNG\r\n\x1a\n"
    with pytest.raises(ValueError, match="controls"):
        probe_r2_curve(train, test, ks=[1], controls=["pixels"])


def _patch_tokens(images):
    """A stand-in encoder: 2x2 patches of an 8x8 image, first D channels -> [B, 4, D]."""
    b = images.shape[0]
    patches = images.reshape(b, 2, 4, 2, 4, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, 4, 48)
    return patches[..., :D]


def test_cli_probe_on_a_token_cache(tmp_path, capsys):
    from rae_nwm_jax.cli import main
    from rae_nwm_jax.data import nwm_format, token_cache

    data = tmp_path / "data"
    nwm_format.write_synthetic_dataset(data, "recon", 3, 12, image_hw=(12, 16), num_test=1)
    token_cache.cache_tokens(data, tmp_path / "cache", _patch_tokens, encoder_id={"name": "patches"},
                             image_size=8, dtype="float32", batch_size=4, progress=False)
    out = tmp_path / "probe"
    argv = ["probe", "--cache", str(tmp_path / "cache"), "--data", str(data), "--dataset", "recon",
            "--out", str(out), "--ks", "1", "2", "--epochs", "1", "--batch", "8"]
    assert main(argv) == 0
    assert "| 1 (0.25 s) |" in capsys.readouterr().out
    r2 = json.loads((out / "probe_r2.json").read_text())["r2"]
    assert set(r2) == {"1", "2"} and (out / "probe_r2.png").is_file()
    # A cache without this dataset: a clear error naming what to run, exit code 2.
    assert main([*argv[:2], str(tmp_path / "nocache"), *argv[3:]]) == 2
    assert "cache-tokens" in capsys.readouterr().err
