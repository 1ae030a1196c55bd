"""RAE decoder: parity with transformers' ViTMAELayer stack, conversion, stats, CLI."""

import json

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from PIL import Image

from rae_nwm_jax.convert.torch_rae_decoder import convert_rae_decoder
from rae_nwm_jax.encoders.rae_decoder import (
    RAEDecoderConfig,
    decode,
    decode_unclamped,
    init_rae_decoder,
    load_rae_decoder,
    mae_sincos_pos_embed,
)
from rae_nwm_reference.rae_decoder import mae_pos_embed
from fixtures_torch import DECODER_TINY as TINY, save_torch_decoder


def _parity(tmp_path, tiny, batch):
    torch_dec, stats = save_torch_decoder(tmp_path, tiny)
    conv = convert_rae_decoder(tmp_path / "model.pt", tmp_path / "decoder_config.json", tmp_path / "stat.pt")
    assert conv.ignored_keys == ["mask_token"]
    z = torch.randn(batch, tiny["in_dim"], tiny["grid"], tiny["grid"], generator=torch.Generator().manual_seed(7))
    with torch.no_grad():
        ref_raw = torch_dec(z, stats["var"], stats["mean"], clamp=False).permute(0, 2, 3, 1).numpy()
        ref = torch_dec(z, stats["var"], stats["mean"]).permute(0, 2, 3, 1).numpy()
    tokens = jnp.asarray(z.flatten(2).transpose(1, 2).numpy())  # channels-last [B, L, D]
    vars_ = conv.variables
    got_raw = np.asarray(decode_unclamped(conv.cfg, vars_, tokens))
    got = np.asarray(decode(conv.cfg, vars_, tokens))
    # Compared against transformers' ViTMAELayer + the spec's embed/unpatchify; float32, tol 1e-4 abs.
    assert got.shape == (batch, tiny["patch"] * tiny["grid"], tiny["patch"] * tiny["grid"], 3)
    np.testing.assert_allclose(got_raw, ref_raw, atol=1e-4, rtol=0)
    np.testing.assert_allclose(got, ref, atol=1e-4, rtol=0)
    assert 0.05 < np.mean((ref > 0) & (ref < 1))  # the clamp did not flatten everything


def test_parity_tiny(tmp_path):
    _parity(tmp_path, TINY, batch=2)


@pytest.mark.slow
def test_parity_full_width_two_layers(tmp_path):
    full = dict(in_dim=768, hidden=1152, depth=2, heads=16, mlp_dim=4096, patch=16, grid=16)
    _parity(tmp_path, full, batch=1)


def test_pos_embed_matches_mae_layout():
    # Independent numpy transcription of MAE's get_2d_sincos_pos_embed vs ours (w-half first, zero CLS).
    np.testing.assert_allclose(mae_sincos_pos_embed(64, 5), mae_pos_embed(64, 5), atol=1e-6)
    assert np.all(mae_sincos_pos_embed(64, 5)[0] == 0)


def test_default_config_is_released_vit_xl():
    cfg = RAEDecoderConfig()
    assert (cfg.hidden, cfg.depth, cfg.heads, cfg.mlp_dim, cfg.ln_eps, cfg.image_size) == (1152, 28, 16, 4096, 1e-12, 256)


def test_config_json_and_missing_stats(tmp_path):
    save_torch_decoder(tmp_path, with_stats=False)
    hf = {"hidden_size": 32, "decoder_hidden_size": 64, "decoder_num_hidden_layers": 2,
          "decoder_num_attention_heads": 4, "decoder_intermediate_size": 96, "patch_size": 4,
          "image_size": 16, "layer_norm_eps": 1e-12, "hidden_act": "gelu"}
    (tmp_path / "decoder_config.json").write_text(json.dumps(hf))
    conv = convert_rae_decoder(tmp_path / "model.pt", config_json=tmp_path / "decoder_config.json")
    assert conv.cfg == RAEDecoderConfig(**TINY)
    assert "latent_var" not in conv.variables["constants"]
    hf["decoder_num_hidden_layers"] = 3
    (tmp_path / "decoder_config.json").write_text(json.dumps(hf))
    with pytest.raises(ValueError, match="disagrees"):
        convert_rae_decoder(tmp_path / "model.pt", config_json=tmp_path / "decoder_config.json")


def test_stats_without_mean_and_channels_last_layout(tmp_path):
    torch_dec, stats = save_torch_decoder(tmp_path, with_stats=False)
    torch.save({"var": stats["var"][None]}, tmp_path / "stat.pt")  # [1, D, h, w], no mean
    conv = convert_rae_decoder(tmp_path / "model.pt", stats=tmp_path / "stat.pt")
    c = conv.variables["constants"]
    assert not c["latent_mean"].any()
    # token l = h*grid + w, channel d  <->  var[d, h, w]
    np.testing.assert_array_equal(c["latent_var"][1 * 4 + 2, 5], stats["var"][5, 1, 2].numpy())


def test_bad_inputs_name_the_problem(tmp_path):
    torch_dec, _ = save_torch_decoder(tmp_path)
    sd = torch_dec.reference_state_dict()
    del sd["decoder_layers.1.output.dense.bias"]
    sd["decoder_norm.weight"] = torch.zeros(3)
    torch.save(sd, tmp_path / "broken.pt")
    with pytest.raises(ValueError, match=r"decoder_layers\.1\.output\.dense\.bias[\s\S]*decoder_norm\.weight"):
        convert_rae_decoder(tmp_path / "broken.pt")
    (tmp_path / "trunc.pt").write_bytes((tmp_path / "model.pt").read_bytes()[:500])
    with pytest.raises(ValueError, match="truncated"):
        convert_rae_decoder(tmp_path / "trunc.pt")
    torch.save({"blocks.0.attn.qkv.weight": torch.zeros(3, 3)}, tmp_path / "other.pt")
    with pytest.raises(ValueError, match="not an RAE"):
        convert_rae_decoder(tmp_path / "other.pt")
    cfg = RAEDecoderConfig(**TINY)
    with pytest.raises(ValueError, match=r"\[B, 16, 32\]"):
        decode(cfg, {}, jnp.zeros((1, 15, 32)))  # checked before any weight is touched


def test_convert_save_load_and_cli_decode(tmp_path):
    from rae_nwm_jax.cli import main

    save_torch_decoder(tmp_path)
    out = tmp_path / "dec"
    args = [str(tmp_path / "model.pt"), str(out), "--config", str(tmp_path / "decoder_config.json")]
    assert main(["convert", "rae-decoder", *args, "--stats", str(tmp_path / "stat.pt")]) == 0
    conv = convert_rae_decoder(tmp_path / "model.pt", tmp_path / "decoder_config.json", tmp_path / "stat.pt")
    cfg, loaded = load_rae_decoder(out)
    assert cfg == conv.cfg
    tokens = np.random.default_rng(0).standard_normal((3, 16, 32)).astype(np.float32)
    np.save(tmp_path / "tokens.npy", tokens)
    assert main(["decode", str(out), str(tmp_path / "tokens.npy"), "--out", str(tmp_path / "png")]) == 0
    pngs = sorted((tmp_path / "png").glob("*.png"))
    assert len(pngs) == 3
    expect = np.asarray(decode(conv.cfg, conv.variables, jnp.asarray(tokens)))
    got = np.asarray(Image.open(pngs[1]), np.float32) / 255
    assert got.shape == (16, 16, 3)
    assert np.abs(got - expect[1]).max() <= 0.5 / 255 + 1e-6


def test_converted_tree_matches_flax_init(tmp_path):
    save_torch_decoder(tmp_path, with_stats=False)
    conv = convert_rae_decoder(tmp_path / "model.pt", tmp_path / "decoder_config.json")
    init = jax.eval_shape(lambda key: init_rae_decoder(conv.cfg, key), jax.random.key(0))
    shapes = lambda tree: jax.tree.map(lambda a: tuple(a.shape), tree)
    assert shapes(conv.variables) == shapes(dict(init))
