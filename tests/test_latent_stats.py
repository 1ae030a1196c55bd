"""``rae-nwm stats``: RAE latent statistics of one's own encoder (docs/data.md#latent-statistics), their
streaming accumulation, and a token cache normalized with them."""

import json

import numpy as np
import pytest

from rae_nwm_jax import cli
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.token_cache import TokenCache
from rae_nwm_jax.encoders import latent_stats

IMAGE = 28  # 2x2 patches of 14 px
FRAMES = {"run_0": 7, "run_1": 5, "run_2": 6}  # run_2 is the test split


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """A random 1-layer DINOv2 folder (hidden 32) and a data root of random-noise frames."""
    import jax

    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted

    root = tmp_path_factory.mktemp("stats")
    hf = {"model_type": "dinov2_with_registers", "hidden_size": 32, "num_hidden_layers": 1,
          "num_attention_heads": 2, "mlp_ratio": 2, "patch_size": 14, "image_size": IMAGE,
          "num_register_tokens": 4, "layer_norm_eps": 1e-6, "hidden_act": "gelu", "layerscale_value": 1.0}
    cfg = dinov2.DinoV2Config.from_hf(hf)
    shapes = jax.eval_shape(lambda: dinov2.DinoV2(cfg).init(
        jax.random.key(0), np.zeros((1, IMAGE, IMAGE, 3), np.float32))["params"])
    rng = np.random.default_rng(0)
    save_converted(root / "enc", json.dumps(hf), jax.tree.map(
        lambda s: (0.3 * rng.normal(size=s.shape)).astype(np.float32), shapes))
    for name, n in FRAMES.items():
        frames = rng.integers(0, 256, (n, 30, 40, 3), dtype=np.uint8)
        nwm_format.write_trajectory(root / "data" / "mybot" / name, frames, np.cumsum(np.ones((n, 2)), 0), np.zeros(n))
    nwm_format.write_splits(root / "data" / "data_splits", "mybot", {"train": ["run_0", "run_1"], "test": ["run_2"]})
    # Raw tokens of every frame, encoded by cache-tokens itself: the reference the statistics must match.
    assert cli.main(["cache-tokens", "--data", str(root / "data"), "--encoder", str(root / "enc"), "--out",
                     str(root / "raw"), "--image-size", str(IMAGE), "--batch", "4", "--unnormalized"]) == 0
    return root


def _train_tokens(cache):
    store = TokenCache(cache)
    return np.concatenate([np.asarray(store.tokens("mybot", n), np.float64) for n in ("run_0", "run_1")])


def test_stats_are_numpys_over_the_training_frames_and_normalize_a_cache(setup, capsys):
    out = setup / "stats.npz"
    assert cli.main(["stats", "--data", str(setup / "data"), "--encoder", str(setup / "enc"), "--out", str(out),
                     "--image-size", str(IMAGE), "--batch", "4"]) == 0
    assert "12 frames of the train split" in capsys.readouterr().out
    z = _train_tokens(setup / "raw")  # [12, 4, 32], the train split only
    mean, var = latent_stats.load_stats(out)
    assert mean.shape == var.shape == (32, 2, 2)  # the authors' [D, h, w]
    # Same frames, same program as cache-tokens: only the float32 rounding of the written statistics differs.
    np.testing.assert_allclose(latent_stats.to_token_layout(mean, (2, 2), 32), z.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(latent_stats.to_token_layout(var, (2, 2), 32), z.var(0), rtol=1e-6, atol=1e-9)
    assert var.min() > 1e-3  # random frames: every element varies, so normalizing is a real test
    # cache-tokens --stats with them: RAE-normalized tokens, per position and channel mean 0 and variance
    # var / (var + 1e-5) (RAE's eps) on the same frames, to float32 rounding (1e-5 absolute).
    assert cli.main(["cache-tokens", "--data", str(setup / "data"), "--encoder", str(setup / "enc"), "--out",
                     str(setup / "norm"), "--image-size", str(IMAGE), "--batch", "4", "--stats", str(out)]) == 0
    assert TokenCache(setup / "norm").normalized is True
    zn = _train_tokens(setup / "norm")
    v = latent_stats.to_token_layout(var, (2, 2), 32)
    np.testing.assert_allclose(zn.mean(0), 0.0, atol=1e-5)
    np.testing.assert_allclose(zn.var(0), v / (v + latent_stats.RAE_EPS), atol=1e-5)
    np.testing.assert_allclose(zn.var(0), 1.0, atol=1e-2)


def test_max_frames_takes_evenly_spaced_frames(setup, capsys):
    out = setup / "five.npz"
    assert cli.main(["stats", "--data", str(setup / "data"), "--encoder", str(setup / "enc"), "--out", str(out),
                     "--image-size", str(IMAGE), "--batch", "4", "--max-frames", "5"]) == 0
    capsys.readouterr()
    z = _train_tokens(setup / "raw")[np.round(np.linspace(0, 11, 5)).astype(int)]  # frames 0, 3, 6 of run_0, ...
    mean, var = (latent_stats.to_token_layout(s, (2, 2), 32) for s in latent_stats.load_stats(out))
    np.testing.assert_allclose(mean, z.mean(0), rtol=1e-6, atol=1e-7)
    np.testing.assert_allclose(var, z.var(0), rtol=1e-6, atol=1e-9)


def test_the_accumulator_is_exact_where_sums_of_squares_cancel():
    # Channels whose mean is 1e4 times their spread: E[x^2] - E[x]^2 in float64 keeps ~8 of 16 digits
    # there; the merged Welford update keeps the variance to 1e-9 relative for any batching.
    rng = np.random.default_rng(0)
    z = 1e4 + 1e-2 * rng.standard_normal((300, 4, 3))
    ref = z.var(0)
    for cuts in ([300], [1, 299], [7, 100, 0, 193]):
        acc = latent_stats.StatsAccumulator()
        for part in np.split(z, np.cumsum(cuts)[:-1]):
            acc.update(part)
        assert acc.count == 300
        np.testing.assert_allclose(acc.m2 / acc.count, ref, rtol=1e-9)
        np.testing.assert_allclose(acc.mean, z.mean(0), rtol=1e-15)
    with pytest.raises(ValueError, match=r"expected tokens \[B, 4, 3\]"):
        acc.update(np.zeros((2, 4, 5)))


def test_bad_inputs_are_named(setup, tmp_path, capsys):
    base = ["stats", "--data", str(setup / "data"), "--encoder", str(setup / "enc"), "--image-size", str(IMAGE)]
    for argv, needle in (([*base, "--out", str(tmp_path / "s.pt")], "written as an .npz"),
                         ([*base, "--out", str(tmp_path / "s.npz"), "--split", "val"], "val/traj_names.txt is missing"),
                         ([*base, "--out", str(tmp_path / "s.npz"), "--datasets", "nobot"], "nobot/train/traj_names.txt")):
        assert cli.main(argv) == 2
        err = capsys.readouterr().err
        assert needle in err and "Traceback" not in err, err
    assert not (tmp_path / "s.npz").exists()
