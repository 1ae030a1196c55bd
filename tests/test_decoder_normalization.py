"""A decoder must read tokens normalized as the tokens are (docs/evaluation.md#eval): ``eval`` and
``plan --score lpips`` refuse a mismatch naming both sides, ``--ignore-decoder-normalization`` opts out,
and the eval report's header states what the tokens are.

The world model is a stand-in (no compile but the copy stub's sampler in the header test): only the
wiring and the messages are under test."""

import json
import types

import jax
import numpy as np
import pytest

from rae_nwm_jax import api, cli
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.token_cache import cache_tokens
from rae_nwm_jax.encoders.rae_decoder import (DecoderNormalizationMismatch, RAEDecoder, RAEDecoderConfig,
                                              check_decoder_normalization, decoder_normalizes, save_rae_decoder)
from rae_nwm_jax.flow.samplers import SamplerConfig

from helpers import tiny_encode

DEC = RAEDecoderConfig(in_dim=32, hidden=32, depth=1, heads=2, mlp_dim=64, patch=4, grid=2)


class Reached(Exception):
    """Raised by a stand-in for the step after the checks: the run went past them."""


def _decoder(folder, with_stats: bool):
    """A random decoder folder; ``with_stats``: converted with latent statistics (it un-normalizes)."""
    rng = np.random.default_rng(0)
    shapes = jax.eval_shape(lambda: RAEDecoder(DEC).init(jax.random.key(0), np.zeros((1, 4, 32), np.float32)))
    variables = jax.tree.map(lambda s: (0.02 * rng.normal(size=s.shape)).astype(np.float32), shapes)
    if with_stats:
        variables["constants"] |= {"latent_mean": np.zeros((4, 32), np.float32), "latent_var": np.ones((4, 32), np.float32)}
    save_rae_decoder(folder, DEC, variables)
    return folder


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    """Data, three caches of one tiny encoder (recorded RAE-normalized, raw, unknown), two decoders and a
    random encoder folder of the decoder's width (eval re-encodes decoded frames)."""
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted

    root = tmp_path_factory.mktemp("decnorm")
    nwm_format.write_synthetic_dataset(root / "data", "recon", 3, 12, image_hw=(12, 16), num_test=2)
    for name, ident in (("norm", {"stats_sha256": "s"}), ("raw", {"stats_sha256": None}), ("unknown", {"tiny": 1})):
        cache_tokens(root / "data", root / name, tiny_encode, encoder_id=ident, image_size=8, progress=False)
    _decoder(root / "dec_raw", False)
    _decoder(root / "dec_norm", True)
    hf = {"model_type": "dinov2", "hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
          "mlp_ratio": 2, "patch_size": 14, "image_size": 28, "layer_norm_eps": 1e-6, "hidden_act": "gelu",
          "layerscale_value": 1.0}
    cfg = dinov2.DinoV2Config.from_hf(hf)
    shapes = jax.eval_shape(lambda: dinov2.DinoV2(cfg).init(jax.random.key(0), np.zeros((1, 28, 28, 3)))["params"])
    save_converted(root / "enc", json.dumps(hf), jax.tree.map(lambda s: np.zeros(s.shape, np.float32), shapes))
    return root


def _world_model(normalized_tokens=None):
    copy = lambda variables, x_t, t, y, x_cond, rel_t: x_cond[:, -1]  # noqa: E731
    return types.SimpleNamespace(variables={}, apply_fn=copy, encoder=None, normalized_tokens=normalized_tokens,
                                 source="stand-in", cfg=types.SimpleNamespace(in_dim=32, grid=2, context=4),
                                 sampler_for=lambda *a: SamplerConfig(method="dino_reg"))


def test_check_names_both_sides_in_both_directions():
    raw, norm = {"constants": {}}, {"constants": {"latent_var": np.ones((1, 4))}}
    assert not decoder_normalizes(raw) and decoder_normalizes(norm)
    with pytest.raises(DecoderNormalizationMismatch, match=r"the tokens of token cache C are RAE-normalized, but "
                       r"the decoder D was converted without latent statistics \(it decodes raw tokens\): convert "
                       r"it with --stats.*or pass --ignore-decoder-normalization"):
        check_decoder_normalization(raw, True, "token cache C", "D")
    with pytest.raises(DecoderNormalizationMismatch, match=r"the tokens of token cache C are raw \(un-normalized\), "
                       r"but the decoder D was converted with latent statistics.*convert it without --stats"):
        check_decoder_normalization(norm, False, "token cache C", "D")
    for variables, normalized in ((raw, False), (norm, True), (raw, None), (norm, None)):  # agreeing, or unknown
        check_decoder_normalization(variables, normalized, "token cache C", "D")


def _eval(setup, cache, decoder, *flags):
    return ["eval", "--checkpoint", "wm", "--data", str(setup / "data"), "--dataset", "recon", "--cache",
            str(setup / cache), "--encoder", str(setup / "enc"), "--decoder", str(setup / decoder),
            "--out", str(setup / "ev"), "--horizons", "4", "--rollouts", "4", "--window-frames", "4", *flags]


def test_eval_refuses_a_decoder_normalized_unlike_the_tokens(setup, monkeypatch, capsys):
    from rae_nwm_jax.eval import trajectories

    def reached(*a, **k):
        raise Reached

    monkeypatch.setattr(trajectories, "load_trajectories", reached)  # the step after the checks
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: _world_model())
    for cache, decoder, needle in (("norm", "dec_raw", "are RAE-normalized"), ("raw", "dec_norm", "are raw")):
        assert cli.main(_eval(setup, cache, decoder)) == 2
        err = capsys.readouterr().err
        assert f"the tokens of token cache {setup / cache} {needle}" in err and str(setup / decoder) in err, err
        assert "--ignore-decoder-normalization" in err and "Traceback" not in err
        with pytest.raises(Reached):  # the explicit opt-out goes on
            cli.main(_eval(setup, cache, decoder, "--ignore-decoder-normalization"))
    with pytest.raises(Reached):  # agreeing sides
        cli.main(_eval(setup, "norm", "dec_norm"))
    # A cache that does not say: the model's training tokens decide, and are named.
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: _world_model(normalized_tokens=True))
    assert cli.main(_eval(setup, "unknown", "dec_raw")) == 2
    assert "the tokens of world model wm (its training tokens) are RAE-normalized" in capsys.readouterr().err
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: _world_model())
    with pytest.raises(Reached):  # unknown on both sides: nothing to check
        cli.main(_eval(setup, "unknown", "dec_raw"))


def test_plan_lpips_refuses_a_decoder_normalized_unlike_the_tokens(setup, monkeypatch, capsys):
    from rae_nwm_jax.eval import planning as ep

    def reached(*a, **k):
        raise Reached

    def score(decoder_dir, pixel_weights):  # the LPIPS score without its weight files: only its decoder matters
        from rae_nwm_jax.encoders.rae_decoder import load_rae_decoder

        return ep.PlanningScore(None, {"decoder": load_rae_decoder(decoder_dir)[1], "lpips": None})

    monkeypatch.setattr(ep, "lpips_planning_score", score)
    monkeypatch.setattr(ep, "compare_planners", reached)
    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: _world_model())

    def plan(cache, decoder, *flags):
        return ["plan", "--checkpoint", "wm", "--cache", str(setup / cache), "--data", str(setup / "data"),
                "--dataset", "recon", "--out", str(setup / "pl"), "--score", "lpips", "--decoder", str(setup / decoder),
                "--pixel-weights", str(setup), "--horizon", "4", "--problems", "all", *flags]

    for cache, decoder, needle in (("norm", "dec_raw", "without latent statistics"),
                                   ("raw", "dec_norm", "converted with latent statistics")):
        assert cli.main(plan(cache, decoder)) == 2
        err = capsys.readouterr().err
        assert f"token cache {setup / cache}" in err and str(setup / decoder) in err and needle in err, err
        with pytest.raises(Reached):
            cli.main(plan(cache, decoder, "--ignore-decoder-normalization"))
    with pytest.raises(Reached):
        cli.main(plan("raw", "dec_raw"))


@pytest.mark.parametrize("cache, says", [("norm", "in the RAE-normalized token space"),
                                         ("raw", "in the raw (un-normalized) token space"), ("unknown", None)])
def test_eval_header_states_what_the_tokens_are(setup, monkeypatch, cache, says):
    from rae_nwm_jax.runners.evaluate import EvalJob, run_eval
    from rae_nwm_jax.eval.open_loop import PredictionConfig

    monkeypatch.setattr(api, "load_world_model", lambda *a, **k: _world_model())
    out = setup / f"header_{cache}"
    res = run_eval(EvalJob(checkpoint="wm", data=str(setup / "data"), dataset="recon", cache=str(setup / cache),
                           out=str(out), prediction=PredictionConfig(horizons=(4,), rollout_lengths=(), window_frames=4,
                                                                     batch_size=4)))
    md = (out / "open_loop.md").read_text()
    assert res.results["tokens_normalized"] == {"norm": True, "raw": False, "unknown": None}[cache]
    assert json.loads((out / "open_loop.json").read_text())["tokens_normalized"] == res.results["tokens_normalized"]
    if says:
        assert f"dino (tokens): the distance between predicted and logged tokens {says};" in md
    else:
        assert "dino (tokens): the distance between predicted and logged tokens;" in md
        assert "normalized" not in md
