"""Hugging Face DINOv2 folder -> Flax parameters: key coverage, layouts, file formats, errors."""

import json

import numpy as np
import pytest
import torch
import transformers
from safetensors.numpy import load_file, save_file
from fixtures_torch import make_hf_model

from rae_nwm_jax import cli
from rae_nwm_jax.convert import hf_dinov2
from rae_nwm_jax.encoders import dinov2
from rae_nwm_jax.api import load_encoder
from rae_nwm_jax.encoders.encoder import Encoder, load_converted, save_converted

CONFIGS = {
    "dinov2": (False, {}),
    "dinov2_no_mask_token": (False, {"use_mask_token": False}),
    "registers": (True, {}),
    "registers_swiglu_no_qkv_bias": (True, {"use_swiglu_ffn": True, "qkv_bias": False, "num_register_tokens": 2}),
}


def flat(tree):
    return {"/".join(k): np.asarray(v) for k, v in dinov2._flatten(tree).items()}


@pytest.mark.parametrize("name", CONFIGS)
def test_expected_keys_are_exactly_what_transformers_saves(tmp_path, name):
    # The key/shape table is written from the config; transformers' own checkpoint is the reference.
    registers, extra = CONFIGS[name]
    make_hf_model(tmp_path, registers, layers=2, image_size=56, **extra)
    saved = {k: v.shape for k, v in load_file(tmp_path / "model.safetensors").items()}
    assert hf_dinov2.expected_hf_shapes(dinov2.load_hf_config(tmp_path)) == saved


@pytest.mark.parametrize("name", CONFIGS)
def test_mapped_tree_is_the_flax_tree_and_layouts_are_right(tmp_path, name):
    registers, extra = CONFIGS[name]
    make_hf_model(tmp_path, registers, layers=2, image_size=56, **extra)
    cfg, params = hf_dinov2.load_hf_params(tmp_path)
    want = {"/".join(k): v.shape for k, v in dinov2._flatten(dinov2.param_shapes(cfg)).items()}
    assert {k: v.shape for k, v in flat(params).items()} == want
    state = load_file(tmp_path / "model.safetensors")
    p = flat(params)
    np.testing.assert_array_equal(p["layer_1/attention/value/kernel"], state["encoder.layer.1.attention.attention.value.weight"].T)
    np.testing.assert_array_equal(
        p["embeddings/patch_embeddings/kernel"][3, 5, 2], state["embeddings.patch_embeddings.projection.weight"][:, 2, 3, 5]
    )
    np.testing.assert_array_equal(p["layer_0/norm2/scale"], state["encoder.layer.0.norm2.weight"])


def test_pytorch_bin_with_transformers5_native_names_gives_the_same_params(tmp_path):
    # model.state_dict() in transformers 5 uses q_proj/o_proj/gate_proj/up_proj/down_proj names.
    model = make_hf_model(tmp_path / "st", True, use_swiglu_ffn=True, image_size=56)
    native = model.state_dict()
    assert any(".q_proj." in k for k in native) and any(".gate_proj." in k for k in native)
    (tmp_path / "bin").mkdir()
    (tmp_path / "bin" / "config.json").write_text((tmp_path / "st" / "config.json").read_text())
    torch.save(native, tmp_path / "bin" / "pytorch_model.bin")
    _, from_st = hf_dinov2.load_hf_params(tmp_path / "st")
    _, from_bin = hf_dinov2.load_hf_params(tmp_path / "bin")
    a, b = flat(from_st), flat(from_bin)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


def test_sharded_and_bfloat16_checkpoints(tmp_path):
    make_hf_model(tmp_path / "ref", False, image_size=56)
    state = load_file(tmp_path / "ref" / "model.safetensors")
    shard = tmp_path / "sharded"
    shard.mkdir()
    (shard / "config.json").write_text((tmp_path / "ref" / "config.json").read_text())
    keys = sorted(state)
    save_file({k: state[k] for k in keys[:5]}, shard / "a.safetensors")
    save_file({k: state[k] for k in keys[5:]}, shard / "b.safetensors")
    index = {"weight_map": {k: "a.safetensors" if i < 5 else "b.safetensors" for i, k in enumerate(keys)}}
    (shard / "model.safetensors.index.json").write_text(json.dumps(index))
    for k, v in hf_dinov2.read_state_dict(shard).items():
        np.testing.assert_array_equal(v, state[k])
    from safetensors.torch import save_file as save_torch

    bf = tmp_path / "bf16"
    bf.mkdir()
    (bf / "config.json").write_text((tmp_path / "ref" / "config.json").read_text())
    save_torch({k: torch.from_numpy(v).bfloat16() for k, v in state.items()}, bf / "model.safetensors")
    got = hf_dinov2.read_state_dict(bf)
    assert all(v.dtype == np.float32 for v in got.values())
    np.testing.assert_allclose(got["layernorm.weight"], state["layernorm.weight"], rtol=1e-2)


def _tampered(tmp_path, edit):
    make_hf_model(tmp_path / "hf", True, layers=2, image_size=56)
    state = load_file(tmp_path / "hf" / "model.safetensors")
    edit(state)
    save_file(state, tmp_path / "hf" / "model.safetensors")
    return tmp_path / "hf"


def test_missing_unexpected_and_wrong_shape_keys_are_all_listed(tmp_path, capsys):
    def edit(state):
        del state["encoder.layer.1.mlp.fc2.bias"]
        del state["embeddings.register_tokens"]
        state["encoder.layer.0.bogus.weight"] = np.zeros(3, np.float32)
        state["layernorm.weight"] = np.zeros(31, np.float32)

    folder = _tampered(tmp_path, edit)
    with pytest.raises(ValueError) as e:
        hf_dinov2.load_hf_params(folder)
    msg = str(e.value)
    for part in ["missing keys (2)", "encoder.layer.1.mlp.fc2.bias", "embeddings.register_tokens",
                 "unexpected keys (1): encoder.layer.0.bogus.weight", "layernorm.weight: (31,) != expected (32,)"]:
        assert part in msg
    assert cli.main(["convert", "dinov2", str(folder), str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "encoder.layer.1.mlp.fc2.bias" in err and "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_config_with_more_layers_than_the_weights(tmp_path):
    folder = _tampered(tmp_path, lambda state: None)
    cfg = json.loads((folder / "config.json").read_text())
    cfg["num_hidden_layers"] = 3
    (folder / "config.json").write_text(json.dumps(cfg))
    with pytest.raises(ValueError, match=r"missing keys \(18\): encoder\.layer\.2\."):
        load_encoder(folder)


def test_folders_without_weights_or_config(tmp_path, capsys):
    make_hf_model(tmp_path / "hf", False, image_size=56)
    (tmp_path / "hf" / "model.safetensors").unlink()
    with pytest.raises(FileNotFoundError, match="has no weights: expected one of model.safetensors"):
        load_encoder(tmp_path / "hf")
    assert cli.main(["convert", "dinov2", str(tmp_path / "hf"), str(tmp_path / "out")]) == 2
    assert "has no weights" in capsys.readouterr().err
    (tmp_path / "empty").mkdir()
    with pytest.raises(FileNotFoundError, match="has no config.json"):
        load_encoder(tmp_path / "empty")
    with pytest.raises(ValueError, match="not a converted encoder folder.*load_encoder"):
        Encoder.load(tmp_path / "hf")  # the wrapper alone reads converted folders (no convert/ import)
    (tmp_path / "vit").mkdir()
    transformers.ViTConfig().save_pretrained(tmp_path / "vit")
    with pytest.raises(ValueError, match="model_type is 'vit'"):
        load_encoder(tmp_path / "vit")


def test_converted_folder_round_trip_with_stats(tmp_path):
    make_hf_model(tmp_path / "hf", True, image_size=56)
    var = np.random.default_rng(0).uniform(1, 2, (32, 16, 16)).astype(np.float32)
    torch.save({"var": torch.from_numpy(var)}, tmp_path / "stat.pt")
    assert cli.main(["convert", "dinov2", str(tmp_path / "hf"), str(tmp_path / "out"), "--stats", str(tmp_path / "stat.pt")]) == 0
    _, direct = hf_dinov2.load_hf_params(tmp_path / "hf")
    cfg, restored = load_converted(tmp_path / "out")
    a, b = flat(direct), flat(restored)
    assert a.keys() == b.keys() and all(np.array_equal(a[k], b[k]) for k in a)
    assert cfg == dinov2.load_hf_config(tmp_path / "hf")
    enc = load_encoder(tmp_path / "out")  # picks up the bundled stats.npz
    np.testing.assert_array_equal(enc.raw_stats[1], var)
    np.testing.assert_array_equal(enc.raw_stats[0], 0)
    # A converted folder converts again, stats carried along.
    hf_dinov2.convert_dinov2(tmp_path / "out", tmp_path / "again")
    assert (tmp_path / "again" / "stats.npz").is_file()


def test_converted_checkpoint_with_a_wrong_shape(tmp_path):
    make_hf_model(tmp_path / "hf", False, image_size=56)
    _, params = hf_dinov2.load_hf_params(tmp_path / "hf")
    params["layer_0"]["mlp"]["fc1"]["kernel"] = params["layer_0"]["mlp"]["fc1"]["kernel"][:, :64]
    save_converted(tmp_path / "out", (tmp_path / "hf" / "config.json").read_text(), params)
    with pytest.raises(ValueError, match=r"layer_0/mlp/fc1/kernel: \(32, 64\) != expected \(32, 128\)"):
        load_encoder(tmp_path / "out")
