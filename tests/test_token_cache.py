"""Token cache: exact storage, resumable caching, and the pipeline reading tokens instead of JPEGs."""

import json
import shutil

import jax
import jax.numpy as jnp
import ml_dtypes
import numpy as np
import pytest

from rae_nwm_jax.data import nwm_format as nf
from rae_nwm_jax.data import pipeline, token_cache
from rae_nwm_jax.data.bad_input import DataError
from rae_nwm_jax.errors import InvalidInputError

SIZE = 16
SPACINGS = {"toy": 0.3}
ENCODER_ID = {"path": "fake", "config_sha256": "0"}
PROJ = np.random.default_rng(0).normal(size=(3, 8)).astype(np.float32)


@jax.jit
def _fake_encoder(images):
    """[B, 16, 16, 3] in [0, 1] -> [B, 16, 8]: 4x4-patch means through a fixed random projection."""
    b = images.shape[0]
    patches = images.reshape(b, 4, 4, 4, 4, 3).mean(axis=(2, 4)).reshape(b, 16, 3)
    return patches @ PROJ + jnp.arange(16.0)[:, None] / 16


class Counting:
    def __init__(self, fail_after=None):
        self.calls, self.fail_after = 0, fail_after

    def __call__(self, images):
        assert images.shape[0] == 4 and images.min() >= 0 and images.max() <= 1
        if self.fail_after is not None and self.calls >= self.fail_after:
            raise KeyboardInterrupt("simulated interruption")
        self.calls += 1
        return _fake_encoder(images)


@pytest.fixture()
def root(tmp_path):
    nf.write_synthetic_dataset(tmp_path / "data", "toy", 3, 10, image_hw=(12, 16), num_test=0)
    return tmp_path / "data"


def _expected_tokens(traj):
    frames = np.stack([nf.load_frame(traj.frame_path(t), SIZE) for t in range(len(traj))])
    return np.asarray(_fake_encoder(nf.to_encoder_range(nf.to_model_range(frames))))


def _cache(root, out, fn=None, **kw):
    return token_cache.cache_tokens(root, out, fn or Counting(), encoder_id=ENCODER_ID, image_size=SIZE,
                                    batch_size=4, progress=False, **kw)


@pytest.mark.parametrize("dtype,tol", [("float32", 1e-6), ("float16", 2e-3), ("bfloat16", 1.6e-2)])
def test_cache_holds_the_encoder_output(root, tmp_path, dtype, tol):
    _cache(root, tmp_path / "c", dtype=dtype)
    cache = token_cache.TokenCache(tmp_path / "c")
    index = json.loads((tmp_path / "c" / "index.json").read_text())
    assert index["dtype"] == dtype and index["image_size"] == SIZE and index["token_shape"] == [16, 8]
    assert index["datasets"]["toy"] == {"traj_0": 10, "traj_1": 10, "traj_2": 10}
    for traj in nf.load_split(root, "toy", "train"):
        stored = cache.tokens("toy", traj.name)
        assert stored.dtype == {"bfloat16": ml_dtypes.bfloat16}.get(dtype, np.dtype(dtype))
        # Tolerance: the storage dtype's rounding of values of magnitude < 2 (bf16 8 bits mantissa).
        np.testing.assert_allclose(np.asarray(stored, np.float32), _expected_tokens(traj), atol=tol, rtol=tol)


def test_interrupted_cache_resumes_without_redoing_finished_trajectories(root, tmp_path):
    full = tmp_path / "full"
    _cache(root, full)
    # 10 frames per trajectory at batch 4 = 3 calls each; fail during the second trajectory.
    with pytest.raises(KeyboardInterrupt):
        _cache(root, tmp_path / "r", Counting(fail_after=4))
    part = tmp_path / "r" / "toy"
    assert (part / "traj_0.done").is_file() and not (part / "traj_1.done").exists()
    assert not list(part.glob("*.partial"))  # nothing half-written survives
    again = Counting()
    _cache(root, tmp_path / "r", again)
    assert again.calls == 6  # only traj_1 and traj_2
    a, b = token_cache.TokenCache(full), token_cache.TokenCache(tmp_path / "r")
    for name in ["traj_0", "traj_1", "traj_2"]:
        np.testing.assert_array_equal(a.tokens("toy", name).view(np.uint16), b.tokens("toy", name).view(np.uint16))
    with pytest.raises(ValueError, match="dtype"):
        _cache(root, tmp_path / "r", dtype="float16")


def test_pipeline_reads_tokens_with_the_same_samples(root, tmp_path):
    _cache(root, tmp_path / "c", dtype="float32")
    cfg = pipeline.SamplingConfig(context=2, goals_per_obs=3, max_horizon=4, image_size=SIZE)
    kw = dict(seed=1, shard_index=0, shard_count=1)
    imgs = pipeline.open_source(root, ["toy"], "train", cfg=cfg, spacings=SPACINGS)
    toks = pipeline.open_source(root, ["toy"], "train", cfg=cfg, spacings=SPACINGS, token_cache=tmp_path / "c")
    bi = next(pipeline.make_iterator(imgs, 4, **kw))
    bt = next(pipeline.make_iterator(toks, 4, **kw))
    assert bt["context"].shape == (4, 2, 16, 8) and bt["goals"].shape == (4, 3, 16, 8)
    for key in ["actions", "rel_t", "offsets", "t", "traj"]:
        np.testing.assert_array_equal(bi[key], bt[key])
    # Encoding the image pipeline's context (mapped to [0, 1]) gives the cached tokens.
    enc = np.asarray(_fake_encoder(nf.to_encoder_range(bi["context"].reshape(-1, SIZE, SIZE, 3))))
    np.testing.assert_allclose(bt["context"].reshape(enc.shape), enc, atol=1e-6)


def test_missing_and_corrupt_inputs(root, tmp_path):
    (root / "toy" / "traj_1" / "3.jpg").write_bytes(b"junk")
    with pytest.raises(DataError, match="3.jpg"):
        _cache(root, tmp_path / "e")
    log = _cache(root, tmp_path / "s", policy="skip")
    assert log.counts == {"corrupt_image": 1}
    cfg = pipeline.SamplingConfig(context=2, goals_per_obs=2, max_horizon=4, image_size=SIZE)
    with pytest.raises(DataError, match="traj_1") as info:
        pipeline.open_source(root, ["toy"], "train", cfg=cfg, spacings=SPACINGS, token_cache=tmp_path / "s")
    assert info.value.kind == "missing_tokens"
    src = pipeline.open_source(root, ["toy"], "train", cfg=cfg, spacings=SPACINGS, token_cache=tmp_path / "s",
                               policy="skip")
    assert [t.name for t in src.trajs[0]] == ["traj_0", "traj_2"] and src.log.counts == {"missing_tokens": 1}
    with pytest.raises(FileNotFoundError, match="cache-tokens"):
        token_cache.TokenCache(tmp_path / "nowhere")


def test_cache_tokens_cli_with_a_tiny_dinov2(tmp_path):
    transformers = pytest.importorskip("transformers")
    from rae_nwm_jax import cli
    from rae_nwm_jax.api import load_encoder

    config = transformers.Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                                    image_size=518, patch_size=14)
    transformers.Dinov2WithRegistersModel(config).save_pretrained(tmp_path / "enc")
    nf.write_synthetic_dataset(tmp_path / "data", "recon", 2, 5, image_hw=(24, 32), num_test=1)
    argv = ["cache-tokens", "--data", str(tmp_path / "data"), "--encoder", str(tmp_path / "enc"),
            "--out", str(tmp_path / "cache"), "--dtype", "float32", "--batch", "4", "--image-size", "56"]
    # No RAE statistics: refused (the authors' models expect normalized tokens) unless asked for.
    assert cli.main(argv) == 2 and not (tmp_path / "cache").exists()
    argv.append("--unnormalized")
    assert cli.main(argv) == 0
    cache = token_cache.TokenCache(tmp_path / "cache")
    assert cache.normalized is False and cache.index["normalized"] is False
    # --image-size reaches the encoder: 56 px frames are 4x4 patches of 14 px, not upsampled to 224
    assert cache.token_shape == (16, 32) and set(cache.index["datasets"]["recon"]) == {"traj_0", "traj_1"}
    assert cache.index["encoder"]["config_sha256"] is not None and cache.index["encoder"]["weights_sha256"]
    traj = nf.load_trajectory(tmp_path / "data", "recon", "traj_1")
    frames = np.stack([nf.load_frame(traj.frame_path(t), 56) for t in range(5)])
    enc = load_encoder(tmp_path / "enc", image_size=56)
    want = np.asarray(enc.encode(nf.to_encoder_range(nf.to_model_range(frames))))
    # Same encoder, same frames; batches of 4 (padded) vs 5: float32 reassociation only.
    np.testing.assert_allclose(cache.tokens("recon", "traj_1"), want, atol=1e-4)
    assert cli.main(argv) == 0  # a finished cache resumes to a no-op
    # Other weights under the same path and config: refused instead of mixing two encoders' tokens.
    transformers.Dinov2WithRegistersModel(config).save_pretrained(tmp_path / "enc")
    assert cli.main(argv) == 2


def test_cache_inputs_are_checked_and_damaged_entries_repaired(root, tmp_path):
    """A trajectory folder without traj_data.pkl is counted (skip) or named (error); a truncated
    .npy behind a .done marker is named when read and re-encoded by the next run; NaN tokens from
    the encoder or in a cached file are refused naming the file."""
    import shutil

    shutil.copytree(root / "toy" / "traj_2", root / "toy" / "traj_9")
    (root / "toy" / "traj_9" / nf.TRAJ_DATA).unlink()
    with pytest.raises(DataError, match="traj_9") as info:
        _cache(root, tmp_path / "e")
    assert info.value.kind == "missing_traj_data"
    log = _cache(root, tmp_path / "c", policy="skip")
    assert log.counts == {"missing_traj_data": 1}
    npy = tmp_path / "c" / "toy" / "traj_1.npy"
    good = np.load(npy).copy()
    with open(npy, "r+b") as f:
        f.truncate(npy.stat().st_size // 2)
    with pytest.raises(DataError, match="traj_1.npy") as info:
        token_cache.TokenCache(tmp_path / "c").tokens("toy", "traj_1")
    assert info.value.kind == "corrupt_tokens"
    again = Counting()
    _cache(root, tmp_path / "c", again, policy="skip")
    assert again.calls == 3  # only traj_1 (10 frames at batch 4) was redone
    np.testing.assert_array_equal(np.load(npy), good)
    nan_fn = lambda images: np.full((images.shape[0], 16, 8), np.nan, np.float32)  # noqa: E731
    log = _cache(root, tmp_path / "n", nan_fn, policy="skip")
    assert log.counts == {"missing_traj_data": 1, "nonfinite_tokens": 3} and "NaN" in log.report()
    bad = np.load(npy)
    bad[3] = np.nan  # a NaN in frame 3 (float32 storage, the default)
    np.save(npy, bad)
    traj = nf.load_trajectory(root, "toy", "traj_1")
    with pytest.raises(DataError, match="traj_1.npy") as info:
        token_cache.TokenCache(tmp_path / "c").frames(traj, [2, 3])
    assert info.value.kind == "nonfinite_tokens"


def test_nan_filled_cached_tokens_behind_a_done_marker_are_reencoded_on_resume(root, tmp_path):
    """A finished trajectory whose .npy holds NaN (or another shape) is re-encoded by the next run,
    which says how many it redid and why; the others are trusted and not encoded again."""
    _cache(root, tmp_path / "c")
    npy = tmp_path / "c" / "toy" / "traj_1.npy"
    good = np.load(npy).copy()
    np.save(npy, np.full_like(good, np.nan))
    np.save(tmp_path / "c" / "toy" / "traj_2.npy", good[:, :4])  # the wrong token shape
    again = Counting()
    log = _cache(root, tmp_path / "c", again)
    assert again.calls == 6  # traj_1 and traj_2 (3 calls each), not traj_0
    np.testing.assert_array_equal(np.load(npy), good)
    assert np.load(tmp_path / "c" / "toy" / "traj_2.npy").shape == good.shape
    assert log.redone == {"nonfinite_tokens": 1, "wrong_shape": 1} and log.total == 0
    report = log.redone_report()
    assert "re-encoded 2 finished trajectories" in report and "traj_1.npy" in report and "NaN" in report


def test_bfloat16_cache_with_nan_tokens_is_reencoded_on_resume(root, tmp_path):
    _cache(root, tmp_path / "c", dtype="bfloat16")
    npy = tmp_path / "c" / "toy" / "traj_0.npy"
    stored = np.load(npy)
    stored[4, 2, 1] = np.array(np.nan, ml_dtypes.bfloat16).view(np.uint16)
    np.save(npy, stored)
    again = Counting()
    log = _cache(root, tmp_path / "c", again, dtype="bfloat16")
    assert again.calls == 3 and log.redone == {"nonfinite_tokens": 1}
    assert np.isfinite(token_cache.TokenCache(tmp_path / "c").tokens("toy", "traj_0").astype(np.float32)).all()


def _encoder_folder(folder, weights=b"weights"):
    folder.mkdir(parents=True)
    (folder / "config.json").write_text('{"hidden_size": 8}')
    (folder / "params.msgpack").write_bytes(weights)
    return folder


def test_identical_encoder_at_another_path_resumes_the_cache(root, tmp_path):
    a = _encoder_folder(tmp_path / "enc_a")
    _cache_with = lambda folder, fn: token_cache.cache_tokens(  # noqa: E731
        root, tmp_path / "c", fn, encoder_id=token_cache.encoder_identity(folder), image_size=SIZE, batch_size=4,
        progress=False)
    _cache_with(a, Counting())
    b = tmp_path / "elsewhere" / "enc_copy"
    shutil.copytree(a, b)
    again = Counting()
    _cache_with(b, again)  # the same config, weights and stats: the same encoder
    assert again.calls == 0


def test_cache_of_another_encoder_is_refused_naming_the_field_that_differs(root, tmp_path):
    a = _encoder_folder(tmp_path / "enc_a")
    token_cache.cache_tokens(root, tmp_path / "c", Counting(), encoder_id=token_cache.encoder_identity(a),
                             image_size=SIZE, batch_size=4, progress=False)
    b = _encoder_folder(tmp_path / "enc_b", weights=b"other weights")
    with pytest.raises(InvalidInputError) as info:
        token_cache.cache_tokens(root, tmp_path / "c", Counting(), encoder_id=token_cache.encoder_identity(b),
                                 image_size=SIZE, batch_size=4, progress=False)
    msg = str(info.value)
    assert "weights_sha256 differs" in msg and str(a.resolve()) in msg and str(b.resolve()) in msg
    assert "config_sha256" not in msg and "{" not in msg  # one field named, no dicts dumped
    # A cache indexed before the weights digest existed keeps the folder path as its identity.
    index = json.loads((tmp_path / "c" / "index.json").read_text())
    del index["encoder"]["weights_sha256"]
    (tmp_path / "c" / "index.json").write_text(json.dumps(index))
    with pytest.raises(InvalidInputError, match="path differs"):
        token_cache.cache_tokens(root, tmp_path / "c", Counting(), encoder_id=token_cache.encoder_identity(b),
                                 image_size=SIZE, batch_size=4, progress=False)
