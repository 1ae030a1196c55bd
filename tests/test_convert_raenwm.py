"""`convert raenwm` / `export raenwm`: checkpoint formats, config inference, round trip, errors."""

import argparse

import jax
import numpy as np
import pytest
import torch

from rae_nwm_jax.cli import main
from rae_nwm_jax.convert.torch_raenwm import (
    convert_raenwm,
    convert_raenwm_to_dir,
    torch_key,
)
from rae_nwm_jax.model.store import read_world_model_folder
from rae_nwm_jax.model.world_model import WorldModelConfig
from rae_nwm_reference.cdit_dh import TorchCDiTDH
from fixtures_torch import CDIT_TINY as TINY, cdit_state_dict


def _training_checkpoint(model_sd, ema_sd, compiled=False):
    prefix = "_orig_mod." if compiled else ""
    return {
        "model": {prefix + k: v for k, v in model_sd.items()},
        "ema": ema_sd,
        "opt": {"state": {}, "param_groups": [{"lr": 1e-4}]},
        "args": argparse.Namespace(model="CDiT-B/2", lr=1e-4, context_size=2),
        "epoch": 3,
        "train_steps": 1234,
    }


def _leaf(variables, key):
    """The converted array for torch ``key`` (layout-independent check via sum/sorted values)."""
    for collection, tree in variables.items():
        for path, leaf in jax.tree_util.tree_flatten_with_path(tree)[0]:
            if torch_key(collection, tuple(p.key for p in path)) == key:
                return np.asarray(leaf)
    raise KeyError(key)


def test_training_checkpoint_ema_vs_model_and_compiled_prefix(tmp_path):
    model_sd, ema_sd = cdit_state_dict(0), cdit_state_dict(1)
    torch.save(_training_checkpoint(model_sd, ema_sd, compiled=True), tmp_path / "ckpt.pth.tar")
    key = "blocks.1.attn.qkv.weight"
    ema = convert_raenwm(tmp_path / "ckpt.pth.tar")  # default: ema
    model = convert_raenwm(tmp_path / "ckpt.pth.tar", weights="model")  # keys carry _orig_mod.
    np.testing.assert_array_equal(_leaf(ema.variables, key), ema_sd[key].numpy().T)
    np.testing.assert_array_equal(_leaf(model.variables, key), model_sd[key].numpy().T)
    assert ema.cfg == model.cfg == WorldModelConfig(**TINY)
    assert any("head_cond_projector.weight" in n for n in ema.notes)  # reported, not converted


def test_ema_only_and_bare_state_dict(tmp_path):
    sd = cdit_state_dict(2)
    torch.save({"ema": sd, "args": argparse.Namespace(model="CDiT-B/2")}, tmp_path / "ema_only.pt")
    torch.save(sd, tmp_path / "bare.pt")
    a, b = convert_raenwm(tmp_path / "ema_only.pt"), convert_raenwm(tmp_path / "bare.pt")
    jax.tree.map(np.testing.assert_array_equal, a.variables, b.variables)
    with pytest.raises(ValueError, match="no 'model' weights"):
        convert_raenwm(tmp_path / "ema_only.pt", weights="model")


def test_round_trip_is_bit_exact_and_loads_strictly_in_torch(tmp_path):
    sd = cdit_state_dict(3)
    torch.save(sd, tmp_path / "src.pt")
    convert_raenwm_to_dir(tmp_path / "src.pt", tmp_path / "a")
    assert main(["export", "raenwm", str(tmp_path / "a"), str(tmp_path / "exported.pt")]) == 0
    exported = torch.load(tmp_path / "exported.pt", weights_only=True)
    unused = ("head_cond_projector.", "final_cond_proj.")
    assert set(exported) == set(sd)
    for k, v in sd.items():
        if "feat_rope." in k:  # recomputed buffers: float64 -> float32 here, float32 in torch
            torch.testing.assert_close(exported[k], v, atol=1e-6, rtol=0)
        elif not k.startswith(unused):
            assert torch.equal(exported[k], v), k
    TorchCDiTDH(**TINY).load_state_dict(exported, strict=True)
    convert_raenwm_to_dir(tmp_path / "exported.pt", tmp_path / "b")
    (cfg_a, va), (cfg_b, vb) = read_world_model_folder(tmp_path / "a"), read_world_model_folder(tmp_path / "b")
    assert cfg_a == cfg_b
    jax.tree.map(np.testing.assert_array_equal, va, vb)


def test_heads_inference_without_rope_buffers(tmp_path):
    sizes = dict(hidden=64, heads=4, head_hidden=128, head_heads=2)
    sd = {k: v for k, v in cdit_state_dict(4, **sizes).items() if "feat_rope" not in k}
    torch.save(sd, tmp_path / "bare.pt")
    conv = convert_raenwm(tmp_path / "bare.pt")  # nothing recorded: reference head widths 64 / 128
    assert (conv.cfg.heads, conv.cfg.head_heads) == (1, 1)
    assert any("assumed head width 64" in n for n in conv.notes)
    assert convert_raenwm(tmp_path / "bare.pt", heads=4, head_heads=2).cfg == WorldModelConfig(**{**TINY, **sizes})
    torch.save({"model": sd, "args": argparse.Namespace(num_heads=8)}, tmp_path / "args.pt")
    assert convert_raenwm(tmp_path / "args.pt").cfg.heads == 8
    torch.save({k: v for k, v in cdit_state_dict(4).items() if "feat_rope" not in k}, tmp_path / "odd.pt")
    with pytest.raises(ValueError, match="pass --heads"):  # hidden 48 is no multiple of 64
        convert_raenwm(tmp_path / "odd.pt")


def test_bad_checkpoints_fail_with_one_clear_message(tmp_path):
    sd = cdit_state_dict(5)
    del sd["blocks.1.norm3.weight"]
    sd["dyn_gate.1.bias"] = torch.zeros(7)
    sd["blocks.0.extra.weight"] = torch.zeros(2)
    torch.save(sd, tmp_path / "bad.pt")
    with pytest.raises(ValueError) as e:
        convert_raenwm(tmp_path / "bad.pt")
    msg = str(e.value)
    assert "missing keys (1): ['blocks.1.norm3.weight']" in msg
    assert "dyn_gate.1.bias: (7,), expected (48,)" in msg
    assert "unknown keys (1): ['blocks.0.extra.weight']" in msg

    (tmp_path / "trunc.pth.tar").write_bytes((tmp_path / "bad.pt").read_bytes()[:4096])
    with pytest.raises(ValueError, match="truncated"):
        convert_raenwm(tmp_path / "trunc.pth.tar")
    torch.save({"decoder_embed.weight": torch.zeros(4, 4)}, tmp_path / "decoder.pt")
    with pytest.raises(ValueError, match="not a CDiT-DH"):
        convert_raenwm(tmp_path / "decoder.pt")
    torch.save({"opt": {}, "epoch": 1}, tmp_path / "no_weights.pt")
    with pytest.raises(ValueError, match="without 'ema' or 'model'"):
        convert_raenwm(tmp_path / "no_weights.pt")


def test_cli_convert_and_export(tmp_path, capsys):
    sd = cdit_state_dict(6, use_ddt_head=False)
    torch.save(_training_checkpoint(sd, sd, compiled=True), tmp_path / "ckpt.pth.tar")
    assert main(["convert", "raenwm", str(tmp_path / "ckpt.pth.tar"), str(tmp_path / "wm"), "--weights", "model"]) == 0
    assert main(["export", "raenwm", str(tmp_path / "wm"), str(tmp_path / "out.pt")]) == 0
    exported = torch.load(tmp_path / "out.pt", weights_only=True)
    assert set(exported) == set(sd) and all(torch.equal(exported[k], sd[k]) for k in sd if "feat_rope." not in k)
    assert main(["export", "raenwm", str(tmp_path / "nowhere"), str(tmp_path / "x.pt")]) == 2
    assert "no world model at" in capsys.readouterr().err


def test_export_from_training_checkpoint(tmp_path):
    import dataclasses

    import grain
    import optax

    from rae_nwm_jax.train.checkpoint import Checkpointer
    from rae_nwm_jax.train.state import create_train_state

    # Convert a reference file, then store it as a training state whose EMA and raw params differ.
    sd = cdit_state_dict(7)
    torch.save(sd, tmp_path / "src.pt")
    conv = convert_raenwm(tmp_path / "src.pt")
    state = create_train_state(conv.variables, optax.adamw(1e-4))
    state = state.replace(params=jax.tree.map(lambda a: a + 1.0, state.params))
    ckpt = Checkpointer(str(tmp_path / "work" / "checkpoints"), async_save=False)
    ckpt.save(5, state, iter(grain.MapDataset.range(4).to_iter_dataset()), {"model": dataclasses.asdict(conv.cfg)})
    ckpt.close()
    assert main(["export", "raenwm", str(tmp_path / "work"), str(tmp_path / "ema.pt")]) == 0
    assert main(["export", "raenwm", str(tmp_path / "work" / "checkpoints" / "5"), str(tmp_path / "raw.pt"),
                 "--weights", "model"]) == 0
    ema, raw = torch.load(tmp_path / "ema.pt"), torch.load(tmp_path / "raw.pt")
    key = "head_blocks.0.mlp.w3.weight"
    assert torch.equal(ema[key], sd[key]) and torch.equal(raw[key], sd[key] + 1.0)
    assert torch.equal(raw["pos_embed"], sd["pos_embed"])  # constants are not trained

    # A newer step whose arrays are truncated: every loader (here `export`, as eval/plan/navigate and
    # load_world_model) falls back to step 5 and says which step it used and why.
    import os

    ckpt = Checkpointer(str(tmp_path / "work" / "checkpoints"), async_save=False)
    ckpt.save(6, state.replace(step=state.step + 6), iter(grain.MapDataset.range(4).to_iter_dataset()),
              {"model": dataclasses.asdict(conv.cfg)})
    ckpt.close()
    for d, _, files in os.walk(tmp_path / "work" / "checkpoints" / "6" / "state"):
        for f in files:
            if os.path.basename(d) == "d":
                with open(os.path.join(d, f), "r+b") as fh:
                    fh.truncate(3)
    with pytest.warns(RuntimeWarning, match=r"checkpoints/6 is unreadable.*using checkpoint .*checkpoints/5"):
        assert main(["export", "raenwm", str(tmp_path / "work"), str(tmp_path / "fallback.pt")]) == 0
    assert torch.equal(torch.load(tmp_path / "fallback.pt")[key], sd[key])
    assert os.path.isdir(tmp_path / "work" / "checkpoints" / "6")  # a reader never moves anything


@pytest.mark.parametrize("conditioning", ["add", "mlp", "scheduled_gate"])
def test_ablation_models_round_trip(conditioning):
    from rae_nwm_jax.convert.torch_raenwm import convert_state_dict, export_state_dict, infer_config
    from rae_nwm_jax.model.world_model import abstract_variables

    cfg = WorldModelConfig(**{**TINY, "depth": 1}, conditioning=conditioning)
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: rng.standard_normal(s.shape).astype(np.float32), abstract_variables(cfg))
    sd = export_state_dict(cfg, variables)
    inferred, notes = infer_config(sd)
    assert inferred == cfg and any(conditioning in n for n in notes)
    jax.tree.map(np.testing.assert_array_equal, convert_state_dict(sd, cfg)[0], variables)


class _CreatesFile:
    """Unpickling this object calls ``open(path, "w")``: what a crafted checkpoint could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_crafted_checkpoint_is_refused_by_every_loading_path(tmp_path, capsys):
    """A pickle that would create a file when opened is refused before anything runs, by
    `convert raenwm`, `convert rae-decoder`, `load_world_model(file)` (so eval/plan/navigate/export)
    and the CLI (exit 2, naming --trust-checkpoint); the file is never created."""
    from rae_nwm_jax.api import load_world_model as api_load
    from rae_nwm_jax.torch_io import UntrustedCheckpointError
    from rae_nwm_jax.convert.torch_rae_decoder import convert_rae_decoder

    marker = tmp_path / "pwned"
    bad = tmp_path / "crafted.pth.tar"
    torch.save({"model": cdit_state_dict(), "args": _CreatesFile(marker)}, bad)
    for load in (lambda: convert_raenwm(bad), lambda: convert_rae_decoder(bad), lambda: api_load(bad)):
        with pytest.raises(UntrustedCheckpointError, match="--trust-checkpoint"):
            load()
    for cmd in (["convert", "raenwm"], ["convert", "rae-decoder"], ["export", "raenwm"]):
        assert main([*cmd, str(bad), str(tmp_path / "out")]) == 2
        assert "refused to open" in capsys.readouterr().err
    assert not marker.exists()
    # The opt-in path really is the full unpickler (it runs the payload) and says so.
    with pytest.warns(UserWarning, match="full unpickler"):
        try:
            convert_raenwm(bad, trust=True)
        except Exception:
            pass
    assert marker.exists()
