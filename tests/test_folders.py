"""The one converted-model folder format (rae_nwm_jax.folders) behind the encoder, the RAE decoder and
the world model: each round-trips, folders from before the marker still read, and handing one kind's
folder to another's loader fails naming what the folder is and the command that makes the right one."""

import json
import shutil

import jax
import numpy as np
import pytest

from rae_nwm_jax import folders
from rae_nwm_jax.encoders import dinov2
from rae_nwm_jax.encoders.encoder import Encoder, load_converted, save_converted
from rae_nwm_jax.encoders.rae_decoder import RAEDecoderConfig, init_rae_decoder, load_rae_decoder, save_rae_decoder
from rae_nwm_jax.errors import InputError
from rae_nwm_jax.model.store import read_world_model_folder, save_world_model
from rae_nwm_jax.model.world_model import WorldModelConfig

from helpers import random_variables

WM = WorldModelConfig(in_dim=32, grid=2, hidden=32, depth=1, heads=2, head_hidden=32, head_depth=1, head_heads=2,
                      fourier_dim=8)
ENC_HF = {"hidden_size": 32, "num_hidden_layers": 1, "num_attention_heads": 2,
          "intermediate_size": 64, "patch_size": 14, "image_size": 28, "num_register_tokens": 2}


@pytest.fixture(scope="module")
def three(tmp_path_factory):
    """One folder of each kind, with the arrays that went in."""
    root = tmp_path_factory.mktemp("folders")
    wm_vars = random_variables(WM)
    save_world_model(root / "wm", WM, wm_vars, source="test")
    dec_cfg = RAEDecoderConfig(in_dim=32, hidden=32, depth=1, heads=2, mlp_dim=64, patch=4, grid=2)
    dec_vars = jax.tree.map(np.asarray, init_rae_decoder(dec_cfg, jax.random.key(0)))
    save_rae_decoder(root / "dec", dec_cfg, dec_vars)
    from transformers import Dinov2WithRegistersConfig

    hf = Dinov2WithRegistersConfig(**ENC_HF)
    enc_params = jax.tree.map(np.asarray, dinov2.init_params(dinov2.DinoV2Config.from_hf(hf), jax.random.key(1)))
    save_converted(root / "enc", hf.to_json_string(), enc_params)
    return root, {"wm": wm_vars, "dec": dec_vars, "enc": enc_params}


def _same(a, b):
    jax.tree.map(np.testing.assert_array_equal, a, b)  # also fails on differing structure


def test_each_kind_round_trips_with_its_marker(three):
    root, arrays = three
    assert {k: folders.folder_kind(root / k) for k in ("wm", "dec", "enc")} == {
        "wm": "world_model", "dec": "rae_decoder", "enc": "encoder"}
    cfg, variables = read_world_model_folder(root / "wm")
    assert cfg == WM and json.loads((root / "wm" / "config.json").read_text())["source"] == "test"
    _same(variables, arrays["wm"])
    _same(load_rae_decoder(root / "dec")[1], arrays["dec"])
    _same(load_converted(root / "enc")[1], arrays["enc"])
    assert folders.folder_kind(root) is None  # a plain folder is no model folder


def test_folders_from_before_the_marker_still_read(three, tmp_path):
    root, arrays = three
    for name in ("wm", "dec", "enc"):
        shutil.copytree(root / name, tmp_path / name)
        (tmp_path / name / folders.MARKER).unlink()
    (tmp_path / "enc" / "rae_nwm_encoder.json").write_text('{"format": "rae_nwm_jax.dinov2", "version": 1}\n')
    _same(read_world_model_folder(tmp_path / "wm")[1], arrays["wm"])  # told apart by config.json's "model" section
    _same(load_rae_decoder(tmp_path / "dec")[1], arrays["dec"])
    _same(Encoder.load(tmp_path / "enc", image_size=None).params, arrays["enc"])


@pytest.mark.parametrize("load, folder, is_a, command", [
    (read_world_model_folder, "dec", "converted RAE decoder", "convert raenwm"),
    (read_world_model_folder, "enc", "converted DINOv2 encoder", "convert raenwm"),
    (load_rae_decoder, "wm", "world-model", "convert rae-decoder"),
    (lambda p: Encoder.load(p), "dec", "", "convert dinov2"),
])
def test_the_wrong_kind_is_named(three, load, folder, is_a, command):
    root, _ = three
    with pytest.raises(InputError, match=f"{is_a}.*{command}"):
        load(root / folder)


def test_missing_arrays_and_broken_marker_are_clear_errors(three, tmp_path):
    root, _ = three
    shutil.copytree(root / "wm", tmp_path / "wm")
    shutil.rmtree(tmp_path / "wm" / "variables")
    with pytest.raises(FileNotFoundError, match="has no variables/ checkpoint"):
        read_world_model_folder(tmp_path / "wm")
    (tmp_path / "wm" / folders.MARKER).write_text('{"kind": "tokenizer"}')
    with pytest.raises(InputError, match="unknown folder kind 'tokenizer'"):
        read_world_model_folder(tmp_path / "wm")
    with pytest.raises(FileNotFoundError, match="does not exist"):
        load_rae_decoder(tmp_path / "nothing")
