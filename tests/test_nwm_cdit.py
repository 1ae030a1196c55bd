"""NWM's CDiT (model/nwm_cdit.py) and its converter (convert/torch_nwm.py) against the independent PyTorch
re-statement rae_nwm_reference/nwm_cdit.py, whose state-dict keys and shapes are pinned to the list read
off facebookresearch/nwm models.py (``nwm_keys`` below).

Parity: every tensor random (NWM zero-initialises the adaLN and final layers; ``randomize_`` fills them,
``bias_k/v`` and ``pos_embed`` too), float32 at the highest matmul precision (conftest), NWM's own output
brought to the token layout. Tolerance: max |out_jax - out_torch| <= 1e-4 * max |out_torch|. Measured
max-abs differences: 6.7e-6 at output scale 3.5 (small: hidden 96, depth 2, grid 8, context 2, batch 3),
8.6e-6 at 5.1 (XL width, 2 blocks, batch 1), 1.3e-5 at 3.7 (the full CDiT-XL/2, opt-in).
"""

import argparse
import dataclasses
import gc
import math
import os
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from rae_nwm_jax.convert.torch_nwm import convert_nwm, convert_nwm_state_dict, expected_torch_shapes, infer_nwm_config
from rae_nwm_jax.errors import InvalidInputError, UnknownKeyError
from rae_nwm_jax.model.nwm_cdit import (
    NWM_SIZES,
    NWMCDiT,
    NWMConfig,
    count_nwm_parameters,
    init_nwm,
    nwm_config_from_dict,
)
from rae_nwm_jax.model.world_model import dummy_inputs
from rae_nwm_jax.torch_io import UntrustedCheckpointError
from rae_nwm_reference.nwm_cdit import CDIT_SIZES, TorchNWMCDiT, randomize_

SMALL = dict(input_size=8, context_size=2, patch_size=2, in_channels=4, hidden_size=96, depth=2, num_heads=4)
XL_WIDTH = dict(CDIT_SIZES["CDiT-XL/2"], input_size=28, context_size=4, in_channels=4)
TOL = 1e-4  # of the output's max-abs


def nwm_keys(hidden, depth, patch, in_channels, context, input_size, learn_sigma=True, mlp_ratio=4.0, freq=256):
    """NWM's ``CDiT`` state dict, key -> shape, as read off models.py (with timm's PatchEmbed, Attention
    and Mlp keys: ``proj``, ``qkv``/``proj``, ``fc1``/``fc2``; its LayerNorms have no parameters)."""
    d, mlp, third = hidden, int(hidden * mlp_ratio), hidden // 3
    out = (2 if learn_sigma else 1) * in_channels
    embedder = lambda name, w: {f"{name}.mlp.0.weight": (w, freq), f"{name}.mlp.0.bias": (w,),  # noqa: E731
                                f"{name}.mlp.2.weight": (w, w), f"{name}.mlp.2.bias": (w,)}  # fmt: skip
    keys = {"x_embedder.proj.weight": (d, in_channels, patch, patch), "x_embedder.proj.bias": (d,),
            "pos_embed": (context + 1, (input_size // patch) ** 2, d),
            **embedder("t_embedder", d), **embedder("time_embedder", d), **embedder("y_embedder.x_emb", third),
            **embedder("y_embedder.y_emb", third), **embedder("y_embedder.angle_emb", d - 2 * third),
            "final_layer.linear.weight": (patch * patch * out, d), "final_layer.linear.bias": (patch * patch * out,),
            "final_layer.adaLN_modulation.1.weight": (2 * d, d),
            "final_layer.adaLN_modulation.1.bias": (2 * d,)}  # fmt: skip
    for i in range(depth):
        b = f"blocks.{i}."
        keys |= {b + "attn.qkv.weight": (3 * d, d), b + "attn.qkv.bias": (3 * d,), b + "attn.proj.weight": (d, d),
                 b + "attn.proj.bias": (d,), b + "cttn.in_proj_weight": (3 * d, d), b + "cttn.in_proj_bias": (3 * d,),
                 b + "cttn.bias_k": (1, 1, d), b + "cttn.bias_v": (1, 1, d), b + "cttn.out_proj.weight": (d, d),
                 b + "cttn.out_proj.bias": (d,), b + "adaLN_modulation.1.weight": (11 * d, d),
                 b + "adaLN_modulation.1.bias": (11 * d,), b + "mlp.fc1.weight": (mlp, d), b + "mlp.fc1.bias": (mlp,),
                 b + "mlp.fc2.weight": (d, mlp), b + "mlp.fc2.bias": (d,)}  # fmt: skip
    return keys


def _ref_keys(sizes):
    return nwm_keys(sizes["hidden_size"], sizes["depth"], sizes["patch_size"], sizes["in_channels"],
                    sizes["context_size"], sizes["input_size"])  # fmt: skip


def _torch_model(sizes, seed=0):
    """A random-weight reference built cheaply: on the meta device, then filled in place."""
    with torch.device("meta"):
        model = TorchNWMCDiT(**sizes)
    return randomize_(model.to_empty(device="cpu"), seed).eval()


def _inputs(n, sizes, seed=1):
    g = torch.Generator().manual_seed(seed)
    c, s, k = sizes["in_channels"], sizes["input_size"], sizes["context_size"]
    return (
        torch.randn(n, c, s, s, generator=g),
        torch.randint(0, 1000, (n,), generator=g).float(),  # diffusion steps
        torch.randn(n, 3, generator=g),
        torch.randn(n, k, c, s, s, generator=g),
        torch.rand(n, generator=g) * 4,
    )


def _tokens(a: torch.Tensor) -> jnp.ndarray:
    """NCHW ``[..., C, H, W]`` -> the token layout ``[..., H*W, C]``."""
    return jnp.asarray(a.movedim(-3, -1).flatten(-3, -2).numpy())


def _max_diff(model, cfg, variables, n=2):
    """``(max |jax - torch|, max |torch|)`` on random inputs; the reference output goes first so the
    caller can free the torch model before JAX holds its copy."""
    sizes = {"in_channels": cfg.in_dim, "input_size": cfg.grid, "context_size": cfg.context}
    x, t, y, x_cond, rel_t = _inputs(n, sizes)
    with torch.no_grad():
        ref = _tokens(model(x, t, y, x_cond, rel_t))
    got = jax.jit(NWMCDiT(cfg).apply)(variables, _tokens(x), jnp.asarray(t.numpy()), jnp.asarray(y.numpy()),
                                      _tokens(x_cond), jnp.asarray(rel_t.numpy()))  # fmt: skip
    assert got.shape == ref.shape == (n, cfg.tokens, cfg.out_dim) and got.dtype == jnp.float32
    return float(jnp.abs(got - ref).max()), float(jnp.abs(ref).max())


def _checkpoint(model_sd, ema_sd, args):
    """NWM's train.py checkpoint: ``model`` from the compiled module (``_orig_mod.`` keys), ``ema`` plain."""
    return {"model": {"_orig_mod." + k: v for k, v in model_sd.items()}, "ema": ema_sd,
            "opt": {"state": {}, "param_groups": [{"lr": 1e-4}]}, "args": args,
            "epoch": 2, "train_steps": 4000}  # fmt: skip


# ------------------------------------------------------------------------------------ the reference


@pytest.mark.parametrize("sizes", [SMALL, XL_WIDTH | {"depth": 28}], ids=["small", "CDiT-XL/2"])
def test_reference_and_converter_keys_are_nwms(sizes):
    with torch.device("meta"):
        sd = TorchNWMCDiT(**sizes).state_dict()
    expected = _ref_keys(sizes)
    assert {k: tuple(v.shape) for k, v in sd.items()} == expected
    cfg = NWMConfig(in_dim=sizes["in_channels"], grid=sizes["input_size"], patch=sizes["patch_size"],
                    hidden=sizes["hidden_size"], depth=sizes["depth"], heads=sizes["num_heads"],
                    context=sizes["context_size"])  # fmt: skip
    assert {k: shape for k, (_, shape) in expected_torch_shapes(cfg).items()} == expected


@pytest.mark.parametrize("name", list(NWM_SIZES))
def test_parameter_count_equals_the_reference(name):
    with torch.device("meta"):
        ref = TorchNWMCDiT(**CDIT_SIZES[name], input_size=28, context_size=4)
    counts = count_nwm_parameters(NWMConfig(**NWM_SIZES[name]))
    assert sum(counts.values()) == sum(p.numel() for p in ref.parameters())
    if name == "CDiT-XL/2":  # NWM's "1B": 1,011,959,456 at 224 px (28 x 28 latents) and context 4
        assert sum(counts.values()) == 1_011_959_456 and counts["blocks"] == 28 * 35_861_760


def test_each_reference_tensor_matters():
    # Guards the parity tests: zeroing a tensor NWM zero-initialises (or the learned kv token, or the
    # learned positions) changes the reference output, so random-weight parity covers each of them.
    model = _torch_model(SMALL)
    inputs = _inputs(2, SMALL)
    params = dict(model.named_parameters())
    with torch.no_grad():
        base = model(*inputs)
        for name in ("blocks.1.adaLN_modulation.1.weight", "final_layer.adaLN_modulation.1.bias",
                     "blocks.0.cttn.bias_k", "blocks.1.cttn.bias_v", "pos_embed", "y_embedder.angle_emb.mlp.2.bias"):
            saved = params[name].clone()
            params[name].zero_()
            assert (model(*inputs) - base).abs().max() > 1e-3, name
            params[name].copy_(saved)


# --------------------------------------------------------------------------------------- parity


def test_small_parity_from_nwm_training_checkpoint(tmp_path):
    model, ema = _torch_model(SMALL, seed=0), _torch_model(SMALL, seed=1)
    args = argparse.Namespace(config="config/nwm_cdit_small.yaml", num_heads=SMALL["num_heads"], bfloat16=1)
    path = tmp_path / "latest.pth.tar"
    torch.save(_checkpoint(model.state_dict(), ema.state_dict(), args), path)

    cfg, variables = convert_nwm(path)  # ema by default
    assert cfg == NWMConfig(in_dim=4, grid=8, patch=2, hidden=96, depth=2, heads=4, context=2)
    assert all(isinstance(a, np.ndarray) and a.dtype == np.float32 for a in jax.tree.leaves(variables))
    err, scale = _max_diff(ema, cfg, variables, n=3)
    assert scale > 0.5, "random weights should give an O(1) output"
    assert err <= TOL * scale, f"max abs diff {err:.3g} vs output scale {scale:.3g}"

    _, from_model = convert_nwm(path, weights="model")  # the _orig_mod. keys
    qkv = model.state_dict()["blocks.1.attn.qkv.weight"].numpy()
    np.testing.assert_array_equal(from_model["params"]["blocks_1"]["attn"]["qkv"]["kernel"], qkv.T)
    conv = ema.state_dict()["x_embedder.proj.weight"].numpy()
    np.testing.assert_array_equal(variables["params"]["x_embedder"]["proj"]["kernel"], conv.transpose(2, 3, 1, 0))


@pytest.mark.slow
def test_xl_width_parity():
    # CDiT-XL/2 at full width (1152, 16 heads, 28 x 28 latents, patch 2, context 4) with 2 of its 28
    # blocks: every block is the same code on the same shapes. Heads from NWM's sizes by width.
    sizes = XL_WIDTH | {"depth": 2}
    model = _torch_model(sizes)
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    cfg, notes = infer_nwm_config(sd)
    assert (cfg.hidden, cfg.heads, cfg.grid, cfg.patch, cfg.context, cfg.depth) == (1152, 16, 28, 2, 4, 2)
    assert "CDiT-XL/2" in notes[0]
    err, scale = _max_diff(model, cfg, convert_nwm_state_dict(sd, cfg), n=1)
    assert scale > 0.5 and err <= TOL * scale, f"max abs diff {err:.3g} vs output scale {scale:.3g}"


@pytest.mark.skipif(os.environ.get("RAE_NWM_FULL_XL") != "1", reason="opt-in: RAE_NWM_FULL_XL=1 (see docstring)")
def test_full_cdit_xl2_parity():
    """The whole CDiT-XL/2 (28 blocks, 1.01B parameters) at 224 px, context 4, batch 1.

    Opt-in (``RAE_NWM_FULL_XL=1``): measured 35-49 s for the test and 8.8-9.2 GB peak resident memory
    (whole pytest process) on two CPU cores shared with other jobs, over the suite's ~25 s budget; the
    XL-width test above runs every shape of it. Max-abs difference measured 1.3e-5 at output scale 3.7.
    """
    model = _torch_model(XL_WIDTH | {"depth": 28})
    x, t, y, x_cond, rel_t = _inputs(1, XL_WIDTH)
    with torch.no_grad():
        ref = _tokens(model(x, t, y, x_cond, rel_t))
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    cfg, _ = infer_nwm_config(sd)
    variables = convert_nwm_state_dict(sd, cfg)
    del model, sd
    gc.collect()
    assert (cfg.depth, cfg.hidden, cfg.heads) == (28, 1152, 16)
    got = jax.jit(NWMCDiT(cfg).apply)(variables, _tokens(x), jnp.asarray(t.numpy()), jnp.asarray(y.numpy()),
                                      _tokens(x_cond), jnp.asarray(rel_t.numpy()))  # fmt: skip
    err, scale = float(jnp.abs(got - ref).max()), float(jnp.abs(ref).max())
    print(f"full CDiT-XL/2: max abs diff {err:.3g}, output scale {scale:.3g}")
    assert scale > 0.5 and err <= TOL * scale, f"max abs diff {err:.3g} vs output scale {scale:.3g}"


def test_bf16_compute_autocast_and_remat_run_on_the_converted_weights():
    # Not parity (only float32 is pinned): the bf16 programs trace and stay near float32 on random
    # weights (measured 1.0 % of the output scale for dtype="bfloat16", 0.8 % under bf16 autocast),
    # and remat gives the same forward numbers.
    model = _torch_model(SMALL, seed=1)
    sd = {k: v.numpy() for k, v in model.state_dict().items()}
    cfg, _ = infer_nwm_config(sd, heads=SMALL["num_heads"])
    variables = convert_nwm_state_dict(sd, cfg)
    inputs = [jax.random.normal(jax.random.key(i), a.shape) for i, a in enumerate(dummy_inputs(cfg, 2))]
    inputs[1] = jnp.array([3.0, 871.0])  # diffusion steps
    ref = jax.jit(NWMCDiT(cfg).apply)(variables, *inputs)
    scale = float(jnp.abs(ref).max())
    for module in (NWMCDiT(dataclasses.replace(cfg, dtype="bfloat16")), NWMCDiT(cfg, precision="bf16_autocast")):
        out = jax.jit(module.apply)(variables, *inputs)
        assert out.dtype == jnp.float32 and float(jnp.abs(out - ref).max()) <= 5e-2 * scale
    out = jax.jit(NWMCDiT(dataclasses.replace(cfg, remat=True)).apply)(variables, *inputs)
    np.testing.assert_allclose(out, ref, atol=1e-5 * scale, rtol=0)


# ---------------------------------------------------------------------------------- init, config


def test_init_is_nwms_and_outputs_zero():
    cfg = NWMConfig(in_dim=4, grid=8, patch=2, hidden=96, depth=2, heads=4, context=2)
    variables = init_nwm(cfg, jax.random.key(0))
    assert set(variables) == {"params"}
    p = variables["params"]
    n = 2
    inputs = [jax.random.normal(jax.random.key(i), a.shape) for i, a in enumerate(dummy_inputs(cfg, n))]
    out = jax.jit(NWMCDiT(cfg).apply)(variables, *inputs)
    assert out.shape == (n, cfg.tokens, 2 * cfg.in_dim)
    assert not np.asarray(out).any()  # the final linear starts at zero
    for leaf in (p["blocks_0"]["adaLN_modulation_1"]["kernel"], p["final_layer"]["adaLN_modulation_1"]["bias"]):
        assert not np.asarray(leaf).any()
    # NWM's xavier of the patch conv as a [hidden, C p p] matrix: bound sqrt(6 / (C p p + hidden)).
    conv = np.asarray(p["x_embedder"]["proj"]["kernel"])
    bound = math.sqrt(6 / (4 * 2 * 2 + 96))
    assert bound * 0.9 < np.abs(conv).max() <= bound
    for leaf in (p["pos_embed"], p["t_embedder"]["mlp_0"]["kernel"], p["y_embedder"]["angle_emb"]["mlp_2"]["kernel"]):
        assert abs(float(np.std(leaf)) - 0.02) < 0.003
    assert not np.asarray(p["y_embedder"]["x_emb"]["mlp_0"]["bias"]).any()


def test_config_validation_and_from_dict():
    cfg = NWMConfig()
    assert (cfg.tokens, cfg.out_dim, cfg.patches, cfg.hidden, cfg.depth) == (784, 8, 196, 1152, 28)
    assert NWMConfig(learn_sigma=False).out_dim == 4
    with pytest.raises(InvalidInputError, match="grid=27 is not divisible by patch=2"):
        NWMConfig(grid=27)
    with pytest.raises(InvalidInputError, match="dtype"):
        NWMConfig(dtype="float16")
    small = nwm_config_from_dict({"hidden": 384, "depth": 12, "heads": 6}, "x.json")
    assert small == NWMConfig(**NWM_SIZES["CDiT-S/2"])
    with pytest.raises(UnknownKeyError, match=r"x\.json: unknown NWM model fields \['conditioning', 'hiden'\]"):
        nwm_config_from_dict({"hiden": 384, "conditioning": "add"}, "x.json")


# ------------------------------------------------------------------------------------- errors


def test_converter_errors_name_the_key_and_the_file(tmp_path):
    sd = _torch_model(SMALL).state_dict()

    def convert(state, name, **kw):
        torch.save(state, tmp_path / name)
        return convert_nwm(tmp_path / name, **kw)

    bad = dict(sd, **{"blocks.0.cttn.extra_token": torch.zeros(3)})
    with pytest.raises(InvalidInputError, match=r"(?s)bad_unknown\.pt.*unknown keys \(1\): \['blocks\.0\.cttn\.extra"):
        convert(bad, "bad_unknown.pt", heads=4)
    bad = {k: v for k, v in sd.items() if k != "blocks.1.cttn.bias_v"}
    with pytest.raises(InvalidInputError, match=r"(?s)bad_missing\.pt.*missing keys \(1\): \['blocks\.1\.cttn\.bias_v"):
        convert(bad, "bad_missing.pt", heads=4)
    bad = dict(sd, **{"blocks.0.attn.proj.weight": torch.zeros(96, 95)})
    with pytest.raises(InvalidInputError, match=re.escape("blocks.0.attn.proj.weight: (96, 95), expected (96, 96)")):
        convert(bad, "bad_shape.pt", heads=4)
    with pytest.raises(InvalidInputError, match=r"bare\.pt: cannot tell the attention heads.*pass --heads N \(heads=N in Python\)"):
        convert(sd, "bare.pt")  # width 96 is none of NWM's sizes, and a bare state dict has no args
    with pytest.raises(InvalidInputError, match="has no 'model' weights; it holds \\['ema'\\]"):
        convert({"ema": sd, "args": argparse.Namespace(num_heads=4)}, "ema_only.pt", weights="model")
    with pytest.raises(InvalidInputError, match="not an NWM CDiT checkpoint"):
        convert({k: v for k, v in sd.items() if k != "pos_embed"}, "no_pos.pt")


class _CreatesFile:
    """Unpickling this object calls ``open(path, "w")``: what a crafted checkpoint could do."""

    def __init__(self, path):
        self.path = str(path)

    def __reduce__(self):
        return (open, (self.path, "w"))


def test_crafted_checkpoint_is_refused_unless_trusted(tmp_path):
    marker, bad = tmp_path / "pwned", tmp_path / "crafted.pth.tar"
    torch.save({"ema": _torch_model(SMALL).state_dict(), "args": _CreatesFile(marker)}, bad)
    with pytest.raises(UntrustedCheckpointError, match="trust"):
        convert_nwm(bad, heads=4)
    assert not marker.exists()
    with pytest.warns(UserWarning, match="full unpickler"):
        cfg, _ = convert_nwm(bad, trust=True, heads=4)  # the payload runs: the full unpickler, as asked
    assert marker.exists() and cfg.hidden == SMALL["hidden_size"]


# ------------------------------------------------------------------------------------- export


def test_export_lowers_for_cuda_and_tpu():
    cfg = NWMConfig(in_dim=4, grid=8, patch=2, hidden=48, depth=1, heads=2, context=2)
    spec = lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype)  # noqa: E731
    variables = jax.tree.map(spec, jax.eval_shape(lambda k: init_nwm(cfg, k), jax.random.key(0)))
    exported = jax.export.export(jax.jit(NWMCDiT(cfg).apply), platforms=["cuda", "tpu"])(
        variables, *map(spec, dummy_inputs(cfg, 2)))  # fmt: skip
    assert exported.platforms == ("cuda", "tpu")
    assert exported.out_avals[0].shape == (2, cfg.tokens, cfg.out_dim)
    assert not re.findall(r"custom_call\s*@(\w+)", exported.mlir_module())
