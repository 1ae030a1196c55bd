"""The Stable Diffusion VAE (encoders/sd_vae.py, convert/diffusers_vae.py) against diffusers' AutoencoderKL.

Parity at the sd-vae-ft-ema architecture and 224 px; the token convention of ``SDVAE``; conversion of
legacy and ``.bin`` folders; the errors a bad folder gives; the converted folder; lowering for GPU/TPU.
"""

import json
import os
import re

import einops
import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
from diffusers import AutoencoderKL as TorchAutoencoderKL
from safetensors.torch import save_file

from rae_nwm_jax.convert.diffusers_vae import convert_sd_vae, load_diffusers_vae
from rae_nwm_jax.encoders.sd_vae import (
    SD_VAE_FT_EMA,
    SDVAE,
    SDVAEConfig,
    decode_latents,
    decode_tokens,
    encode_moments,
    encode_tokens,
    load_sd_vae,
    param_shapes,
)
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError
from rae_nwm_jax.folders import read_marker

FULL = dict(block_out_channels=(128, 256, 512, 512), layers_per_block=2, norm_num_groups=32)  # sd-vae-ft-ema
# sd-vae-ft-ema's key layout (4 levels, 2 resnets each, the width changing at the same levels, so the
# same conv_shortcut and attention keys) at a quarter of its width: the suite's 224 px parity.
LAYOUT = dict(block_out_channels=(32, 64, 128, 128), layers_per_block=2, norm_num_groups=32)
TINY = dict(block_out_channels=(32, 32), layers_per_block=1, norm_num_groups=8)  # downsample 2
TINY8 = dict(block_out_channels=(16, 16, 32, 32), layers_per_block=1, norm_num_groups=8)  # downsample 8 as released


def make_torch_vae(folder, arch, seed=0, safe_serialization=True):
    """A diffusers AutoencoderKL of ``arch`` whose every tensor is perturbed (conv/linear weights scaled by
    1 + 0.1 N(0, 1) per entry, biases 0.1 N(0, 1), GroupNorm scales 1 + 0.2 N(0, 1)), saved to ``folder``."""
    n = len(arch["block_out_channels"])
    model = TorchAutoencoderKL(down_block_types=("DownEncoderBlock2D",) * n, up_block_types=("UpDecoderBlock2D",) * n,
                               latent_channels=4, scaling_factor=0.18215, **arch).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if name.endswith("bias"):
                p.copy_(0.1 * noise)
            elif p.ndim == 1:
                p.copy_(1 + 0.2 * noise)
            else:
                p.mul_(1 + 0.1 * noise)
    model.save_pretrained(folder, safe_serialization=safe_serialization)
    return model


def make_key_set(arch) -> set[str]:
    """The state-dict keys of a diffusers AutoencoderKL of ``arch`` (built on the meta device: free)."""
    n = len(arch["block_out_channels"])
    with torch.device("meta"):
        model = TorchAutoencoderKL(down_block_types=("DownEncoderBlock2D",) * n,
                                   up_block_types=("UpDecoderBlock2D",) * n, latent_channels=4, **arch)
    return set(model.state_dict())


def nhwc(t):
    return t.permute(0, 2, 3, 1).numpy()


def _vae(tmp_path_factory, arch):
    """(torch model, converted cfg, variables) of ``arch``."""
    folder = tmp_path_factory.mktemp("sd_vae")
    model = make_torch_vae(folder, arch)
    cfg, variables = load_diffusers_vae(folder)
    return model, cfg, variables


FULL_VAE = os.environ.get("RAE_NWM_FULL_VAE") == "1"


@pytest.fixture(scope="module")
def tiny_folder(tmp_path_factory):
    folder = tmp_path_factory.mktemp("sd_vae_tiny")
    return folder, make_torch_vae(folder, TINY, seed=3)


@pytest.mark.slow
@pytest.mark.parametrize("arch", [
    pytest.param(LAYOUT, id="layout"),
    pytest.param(FULL, id="sd-vae-ft-ema", marks=pytest.mark.skipif(
        not FULL_VAE, reason="opt-in: RAE_NWM_FULL_VAE=1 (the released width: ~15 s; measured mean 1.5e-6, logvar 1.8e-6, decode 7.0e-6)")),
])
def test_parity_with_diffusers_at_224_px(tmp_path_factory, arch):
    """A random 224x224 image in [-1, 1] through diffusers' ``AutoencoderKL.encode(x).latent_dist``
    (``.mean``, ``.logvar``) and our ``encode_moments``; a random N(0, 1) latent [1, 4, 28, 28] through
    ``.decode(z).sample`` and ``decode_latents``, in sd-vae-ft-ema's key layout (``layout``: a quarter of
    its width, in the suite; ``sd-vae-ft-ema``: the released size, opt-in with RAE_NWM_FULL_VAE=1). Both
    float32 (torch CPU; JAX at matmul precision "highest"). Tolerances, max-abs: 1e-4 on mean and logvar
    (values up to ~1), 5e-4 on the decoded, unclamped pixels (values up to ~2.5)."""
    model, cfg, variables = _vae(tmp_path_factory, arch)
    assert cfg == SDVAEConfig(**arch, sample_size=32) and cfg.downsample == 8 and cfg.scaling_factor == 0.18215
    full = make_key_set(FULL)
    assert set(model.state_dict()) == full  # the released key layout, whatever the width
    g = torch.Generator().manual_seed(1)
    x = torch.rand(1, 3, 224, 224, generator=g) * 2 - 1
    z = torch.randn(1, 4, 28, 28, generator=g)
    with torch.no_grad():
        dist = model.encode(x).latent_dist
        ref_mean, ref_logvar, ref_img = nhwc(dist.mean), nhwc(dist.logvar), nhwc(model.decode(z).sample)
    with jax.default_matmul_precision("highest"):
        mean, logvar = encode_moments(cfg, variables, jnp.asarray(nhwc(x)))
        img = decode_latents(cfg, variables, jnp.asarray(nhwc(z)))
    assert mean.shape == logvar.shape == (1, 28, 28, 4) and img.shape == (1, 224, 224, 3)
    diffs = {"mean": np.abs(np.asarray(mean) - ref_mean).max(), "logvar": np.abs(np.asarray(logvar) - ref_logvar).max(),
             "decode": np.abs(np.asarray(img) - ref_img).max()}
    print(f"max abs differences vs diffusers at 224 px: {diffs}")
    assert diffs["mean"] < 1e-4 and diffs["logvar"] < 1e-4 and diffs["decode"] < 5e-4, diffs
    assert ref_mean.std() > 0.05 and ref_img.std() > 0.1 and np.abs(ref_img).max() > 1  # nothing degenerate


def test_sd_vae_ft_ema_config_reads_as_released():
    """The released sd-vae-ft-ema config.json (diffusers 0.4.2: no scaling_factor key, so diffusers' 0.18215)."""
    released = {"_class_name": "AutoencoderKL", "_diffusers_version": "0.4.2", "act_fn": "silu",
                "block_out_channels": [128, 256, 512, 512], "down_block_types": ["DownEncoderBlock2D"] * 4,
                "in_channels": 3, "latent_channels": 4, "layers_per_block": 2, "norm_num_groups": 32,
                "out_channels": 3, "sample_size": 256, "up_block_types": ["UpDecoderBlock2D"] * 4}
    assert SDVAEConfig.from_dict(released) == SD_VAE_FT_EMA
    assert SD_VAE_FT_EMA.scaling_factor == 0.18215 and SD_VAE_FT_EMA.downsample == 8
    assert SDVAEConfig.from_dict(json.loads(SD_VAE_FT_EMA.to_json())) == SD_VAE_FT_EMA


@pytest.mark.parametrize("key, value, message", [
    ("act_fn", "relu", "act_fn"),
    ("mid_block_add_attention", False, "mid_block_add_attention"),
    ("use_quant_conv", False, "use_quant_conv"),
    ("shift_factor", 0.1159, "shift_factor"),
    ("down_block_types", ["AttnDownEncoderBlock2D", "DownEncoderBlock2D"], "down_block_types"),
    ("up_block_types", ["UpDecoderBlock2D"], "up_block_types"),  # one entry for two blocks
    ("_class_name", "AutoencoderTiny", "_class_name"),
    ("block_out_channels", [32, 20], "norm_num_groups"),
])
def test_unsupported_config_settings_are_named(key, value, message):
    d = {**TINY, "block_out_channels": [32, 32], key: value}
    with pytest.raises(InvalidInputError, match=message):
        SDVAEConfig.from_dict(d, "cfg.json")


def test_unknown_config_key_is_named():
    with pytest.raises(UnknownKeyError, match="cfg.json.*'use_magic'"):
        SDVAEConfig.from_dict({"use_magic": True, "_use_default_values": []}, "cfg.json")


def test_token_convention_and_round_trip_at_224():
    """SDVAE tokens at 224 px are [N, 784, 4]: the moments' mean, row-major (h, w), times scaling_factor
    (max-abs 1e-6 against ``encode_moments``, another program); decode gives [N, 224, 224, 3] in [0, 1]
    equal (1e-5) to ``decode_latents`` of tokens / scaling_factor, clipped and mapped to [0, 1]."""
    cfg = SDVAEConfig(**TINY8, scaling_factor=0.5)
    variables = jax.tree.map(lambda s: np.random.default_rng(0).normal(0, 0.2, s.shape).astype(np.float32),
                             {"params": param_shapes(cfg)})
    vae = SDVAE(cfg, variables)
    assert vae.latent_channels == 4 and vae.downsample == 8 and vae.grid_for(224) == (28, 28)
    assert vae.grid_for((224, 160)) == (28, 20)
    images = np.random.default_rng(1).uniform(0, 1, (1, 224, 224, 3)).astype(np.float32)
    tokens = vae.encode(images)
    assert tokens.shape == (1, 784, 4) and tokens.dtype == jnp.float32
    mean, _ = encode_moments(cfg, variables, jnp.asarray(images * 2 - 1))
    want = einops.rearrange(np.asarray(mean), "n h w c -> n (h w) c") * 0.5
    np.testing.assert_allclose(tokens, want, atol=1e-6, rtol=0)
    out = vae.decode(tokens)
    assert out.shape == (1, 224, 224, 3) and float(out.min()) >= 0 and float(out.max()) <= 1
    ref = decode_latents(cfg, variables, jnp.asarray(mean))
    np.testing.assert_allclose(out, (np.clip(np.asarray(ref), -1, 1) + 1) / 2, atol=1e-5, rtol=0)
    assert vae.decode(tokens[:, :560], grid=(28, 20)).shape == (1, 224, 160, 3)
    with pytest.raises(InvalidInputError, match="not a square"):
        vae.decode(tokens[:, :700])
    with pytest.raises(InvalidInputError, match="multiple of 8"):
        vae.encode(images[:, :220])


def test_sample_mode_is_mean_plus_std_times_the_keys_noise(tiny_folder):
    """``mode="sample"`` = (mean + exp(logvar / 2) * eps) * scaling_factor, eps = normal(key, [N, h, w, C]);
    1e-5 max-abs (another program); two keys differ; no key is an error naming the fix."""
    folder, _ = tiny_folder
    cfg, variables = load_diffusers_vae(folder)
    vae = SDVAE(cfg, variables)
    images = np.random.default_rng(2).uniform(0, 1, (2, 16, 16, 3)).astype(np.float32)
    key = jax.random.key(5)
    got = vae.encode(images, mode="sample", key=key)
    mean, logvar = encode_moments(cfg, variables, jnp.asarray(images * 2 - 1))
    z = (mean + jnp.exp(logvar / 2) * jax.random.normal(key, mean.shape)) * cfg.scaling_factor
    np.testing.assert_allclose(got, einops.rearrange(np.asarray(z), "n h w c -> n (h w) c"), atol=1e-5, rtol=0)
    assert np.abs(np.asarray(got) - np.asarray(vae.encode(images, mode="sample", key=jax.random.key(6)))).max() > 1e-3
    with pytest.raises(InvalidInputError, match="pass a key"):
        vae.encode(images, mode="sample")
    with pytest.raises(InvalidInputError, match="mode"):
        vae.encode(images, mode="mode")


def _write_folder(folder, state, config):
    folder.mkdir()
    (folder / "config.json").write_text(json.dumps(config))
    save_file({k: v.contiguous() for k, v in state.items()}, folder / "diffusion_pytorch_model.safetensors")


def test_legacy_attention_names_and_bin_files_convert_to_the_same_numbers(tiny_folder, tmp_path):
    """A folder with the old ``query/key/value/proj_attn`` names and LDM's 1x1-conv attention weights
    [C, C, 1, 1], and one saved as ``.bin``, convert to exactly the arrays of the current-name folder
    (the same numpy values, no computation). A pipeline folder is read through its ``vae/``."""
    folder, model = tiny_folder
    cfg, variables = load_diffusers_vae(folder)
    legacy = {}
    for k, v in model.state_dict().items():
        for new, old in (("to_q", "query"), ("to_k", "key"), ("to_v", "value"), ("to_out.0", "proj_attn")):
            if f".attentions.0.{new}." in k:
                k = k.replace(f".{new}.", f".{old}.")
                v = v[:, :, None, None] if v.ndim == 2 else v
        legacy[k] = v
    assert "encoder.mid_block.attentions.0.proj_attn.weight" in legacy
    _write_folder(tmp_path / "legacy", legacy, json.loads((folder / "config.json").read_text()))
    model.save_pretrained(tmp_path / "pipe" / "vae", safe_serialization=False)
    (tmp_path / "pipe" / "model_index.json").write_text("{}")
    assert (tmp_path / "pipe" / "vae" / "diffusion_pytorch_model.bin").is_file()
    for other in (tmp_path / "legacy", tmp_path / "pipe"):
        cfg2, variables2 = load_diffusers_vae(other)
        assert cfg2 == cfg
        jax.tree.map(np.testing.assert_array_equal, variables2, variables)


@pytest.fixture
def tiny_state(tiny_folder):
    folder, model = tiny_folder
    return model.state_dict(), json.loads((folder / "config.json").read_text())


def test_an_unknown_key_is_named_with_the_file(tiny_state, tmp_path):
    state, config = tiny_state
    _write_folder(tmp_path / "f", {**state, "encoder.mid_block.attentions.0.rel_pos.weight": torch.zeros(3)}, config)
    extra = r"encoder\.mid_block\.attentions\.0\.rel_pos\.weight"
    with pytest.raises(UnknownKeyError, match=r"diffusion_pytorch_model\.safetensors.*" + extra):
        load_diffusers_vae(tmp_path / "f")


def test_a_missing_key_is_named_with_the_file(tiny_state, tmp_path):
    state, config = tiny_state
    gone = "decoder.up_blocks.1.resnets.0.norm2.bias"
    _write_folder(tmp_path / "f", {k: v for k, v in state.items() if k != gone}, config)
    with pytest.raises(InvalidInputError, match=r"safetensors.*missing keys: " + re.escape(gone)):
        load_diffusers_vae(tmp_path / "f")


def test_a_wrong_shape_names_key_and_both_shapes(tiny_state, tmp_path):
    state, config = tiny_state
    _write_folder(tmp_path / "f", {**state, "quant_conv.weight": torch.zeros(8, 8, 3, 3)}, config)
    shapes = "quant_conv.weight: file (8, 8, 3, 3), expected (8, 8, 1, 1)"
    with pytest.raises(InvalidInputError, match=re.escape(shapes)):
        load_diffusers_vae(tmp_path / "f")
    _write_folder(tmp_path / "g", state, {**config, "layers_per_block": 2})  # a config that is not the weights'
    with pytest.raises(InvalidInputError, match=r"missing keys: decoder\.up_blocks\.0\.resnets\.2\.conv1\.bias"):
        load_diffusers_vae(tmp_path / "g")
    with pytest.raises(InputFileNotFoundError, match="no config.json"):
        load_diffusers_vae(tmp_path)


def test_converted_folder_round_trip(tiny_folder, tmp_path):
    """``convert_sd_vae`` writes kind ``sd_vae`` with provenance and a model card; ``SDVAE.load`` reads the
    same arrays back; loading it as another kind, or another kind as it, fails naming both."""
    folder, _ = tiny_folder
    cfg, variables = load_diffusers_vae(folder)
    out = convert_sd_vae(folder, tmp_path / "out")
    marker = read_marker(out)
    assert marker["kind"] == "sd_vae"
    assert set(marker["source"]["files"]) == {"config.json", "diffusion_pytorch_model.safetensors"}
    assert "SDVAE.load" in (out / "README.md").read_text()
    vae = SDVAE.load(out)
    assert vae.cfg == cfg
    jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, vae.variables), variables)
    with pytest.raises(InvalidInputError, match="not a converted SD VAE folder"):
        load_sd_vae(folder)


def test_encode_and_decode_lower_for_accelerators():
    """The default path exports for GPU and TPU from this CPU host, with the variables as arguments
    (never constants) and no custom call in the module."""
    cfg = SDVAEConfig(**TINY)
    spec = lambda *s: jax.ShapeDtypeStruct(s, jnp.float32)  # noqa: E731
    variables = {"params": param_shapes(cfg)}
    enc = jax.jit(lambda v, x, k: encode_tokens(v, x, k, cfg=cfg, mode="sample"))
    dec = jax.jit(lambda v, t: decode_tokens(v, t, cfg=cfg, grid=(8, 8)))
    key = jax.eval_shape(lambda: jax.random.key(0))
    for fn, args in ((enc, (variables, spec(2, 16, 16, 3), key)), (dec, (variables, spec(2, 64, 4)))):
        exported = jax.export.export(fn, platforms=["cuda", "tpu"])(*args)
        assert exported.platforms == ("cuda", "tpu")
        assert not re.findall(r"custom_call\s*@(\w+)", exported.mlir_module())
        assert len(exported.in_avals) == len(jax.tree.leaves(args))


def test_cli_convert_sd_vae_and_a_diffusers_folder_read_directly_give_the_same_tokens(tmp_path, capsys):
    """``rae-nwm convert sd-vae`` writes the folder; ``load_encoder`` takes either it or the diffusers folder
    itself (converted in memory) as the SD-VAE token encoder: the same tokens, bit for bit (one program,
    the same arrays). RAE statistics for it are refused, naming the folder."""
    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.cli import main

    make_torch_vae(tmp_path / "hf", TINY8, seed=5)
    assert main(["convert", "sd-vae", str(tmp_path / "hf"), str(tmp_path / "vae"), "--license", "mit"]) == 0
    assert "SD-VAE converted" in capsys.readouterr().out
    images = np.random.default_rng(0).uniform(size=(2, 32, 32, 3)).astype(np.float32)
    a = load_encoder(tmp_path / "vae", image_size=32)
    b = load_encoder(tmp_path / "hf", image_size=32)
    assert (a.patch_size, a.hidden_size, a.raw_stats) == (8, 4, None)
    np.testing.assert_array_equal(np.asarray(a.encode(images)), np.asarray(b.encode(images)))
    assert np.asarray(a.encode(images)).shape == (2, 16, 4)
    with pytest.raises(InvalidInputError, match="statistics"):
        load_encoder(tmp_path / "vae", stats=tmp_path / "stats.npz")
    assert main(["convert", "sd-vae", str(tmp_path / "nowhere"), str(tmp_path / "v2")]) == 2


def test_convert_sd_vae_reads_a_hub_repo_from_the_local_cache(tmp_path, monkeypatch):
    """A repo id (``org/sd-vae``, as ``stabilityai/sd-vae-ft-ema``) and a pipeline's ``hf://org/pipe/vae``
    resolve through huggingface_hub's cache with no network (HF_HUB_OFFLINE=1), to the arrays of the
    local folder."""
    from helpers import cache_hub_repo

    make_torch_vae(tmp_path / "hf", TINY, seed=7)
    cache_hub_repo(tmp_path / "cache", "org/sd-vae", {"": tmp_path / "hf"})
    cache_hub_repo(tmp_path / "cache", "org/pipe", {"vae": tmp_path / "hf", "model_index.json": tmp_path / "hf" / "config.json"})
    monkeypatch.setenv("HF_HUB_CACHE", str(tmp_path / "cache"))
    monkeypatch.setenv("HF_HUB_OFFLINE", "1")
    _, want = load_diffusers_vae(tmp_path / "hf")
    for src in ("org/sd-vae", "hf://org/pipe/vae"):
        out = convert_sd_vae(src, tmp_path / src.replace("/", "_").replace(":", ""))
        jax.tree.map(np.testing.assert_array_equal, jax.tree.map(np.asarray, SDVAE.load(out).variables), want)
