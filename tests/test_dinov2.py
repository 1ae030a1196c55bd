"""DINOv2 feature interface vs transformers' PyTorch models (random weights, float32).

Every parity case builds a transformers model from a config, randomizes *all* of its parameters
(so swapped or mis-transposed weights show), saves it with ``save_pretrained``, converts it with the
``rae-nwm convert dinov2`` CLI function and compares ``Encoder`` outputs with the torch model.
"""

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rae_nwm_jax import cli
from rae_nwm_jax.encoders import dinov2, latent_stats, resize
from rae_nwm_jax.api import load_encoder
from rae_nwm_jax.encoders.encoder import Encoder
from fixtures_torch import make_hf_model

TOL = 1e-4  # max abs difference, float32, the bar for last_hidden_state and RAE tokens
MEAN = np.array(dinov2.IMAGENET_MEAN, np.float32)
STD = np.array(dinov2.IMAGENET_STD, np.float32)


def converted_encoder(tmp_path, model_dir, **kw) -> Encoder:
    out = tmp_path / "converted"
    assert cli.main(["convert", "dinov2", str(model_dir), str(out)]) == 0
    return load_encoder(out, **kw)


def torch_outputs(model, images: np.ndarray):
    """HF ``last_hidden_state`` and, computed independently, RAE tokens: a LayerNorm without affine
    on the input of the model's final LayerNorm, CLS and registers dropped."""
    pixels = torch.from_numpy(((images - MEAN) / STD).transpose(0, 3, 1, 2).copy())
    captured = {}
    hook = model.layernorm.register_forward_pre_hook(lambda m, inp: captured.update(pre=inp[0]))  # returns None
    with torch.no_grad():
        out = model(pixel_values=pixels)
    hook.remove()
    skip = 1 + getattr(model.config, "num_register_tokens", 0)
    pre = captured["pre"]
    rae = F.layer_norm(pre, (pre.shape[-1],), eps=model.config.layer_norm_eps)[:, skip:]
    return out.last_hidden_state.numpy(), rae.numpy(), out.pooler_output.numpy()


def random_images(n, h, w, seed=0):
    return np.random.default_rng(seed).uniform(0, 1, (n, h, w, 3)).astype(np.float32)


# --- resampling matches torch F.interpolate --------------------------------------------------


@pytest.mark.parametrize("antialias", [False, True])
@pytest.mark.parametrize("sizes", [(37, 16), (37, 8), (37, 32), (16, 37), (5, 12), (300, 224), (160, 224)])
def test_resize_matrices_match_torch(sizes, antialias):
    # The matrix applied to the identity is torch's response to each unit impulse; float32 rounding ~5e-7.
    n_in, n_out = sizes
    eye = torch.eye(n_in).reshape(1, 1, n_in, n_in)
    ref = F.interpolate(eye, size=(n_out, n_in), mode="bicubic", align_corners=False, antialias=antialias)[0, 0]
    mine = (resize.bicubic_antialias_matrix if antialias else resize.bicubic_matrix)(n_in, n_out)
    np.testing.assert_allclose(mine, ref.numpy(), atol=2e-6, rtol=0)


@pytest.mark.parametrize("antialias", [False, True])
def test_resize_bicubic_2d_matches_torch(antialias):
    # A non-square image resized in both axes at once, vs torch; tolerance: float32 accumulation.
    x = random_images(2, 50, 71)
    ref = F.interpolate(torch.from_numpy(x.transpose(0, 3, 1, 2)), size=(40, 23), mode="bicubic",
                        align_corners=False, antialias=antialias).numpy().transpose(0, 2, 3, 1)
    np.testing.assert_allclose(np.asarray(resize.resize_bicubic(x, (40, 23), antialias)), ref, atol=5e-6)


def test_resize_keeps_constants():
    # Both kernels are partitions of unity, clamped or renormalized at the borders.
    for fn in (resize.bicubic_matrix, resize.bicubic_antialias_matrix):
        for n_in, n_out in [(37, 16), (16, 37), (7, 3)]:
            np.testing.assert_allclose(fn(n_in, n_out).sum(1), 1.0, atol=1e-6)


# --- parity of the whole encoder ---------------------------------------------------------------


@pytest.mark.parametrize("registers", [False, True], ids=["dinov2", "registers"])
@pytest.mark.parametrize("size", [224, 112])
def test_parity_vs_transformers(tmp_path, registers, size):
    # Position table trained at 518 px (37x37) resampled to 16x16 / 8x8, each variant its own way.
    model = make_hf_model(tmp_path / "hf", registers, layers=2)
    enc = converted_encoder(tmp_path, tmp_path / "hf", image_size=None)
    images = random_images(2, size, size)
    hf_ref, rae_ref, cls_ref = torch_outputs(model, images)
    hf = np.asarray(enc.encode(images, mode="hf"))
    rae = np.asarray(enc.encode(images, mode="rae"))
    assert hf.shape == (2, 1 + (4 if registers else 0) + (size // 14) ** 2, 32)
    assert rae.shape == (2, (size // 14) ** 2, 32)
    np.testing.assert_allclose(hf, hf_ref, atol=TOL, rtol=0)
    np.testing.assert_allclose(rae, rae_ref, atol=TOL, rtol=0)


def test_parity_at_the_pretraining_grid_and_non_square(tmp_path):
    # 518 px uses the table as is (checked with the CLS output, HF's pooler_output); a non-square
    # 224x308 input resamples it to 16x22.
    model = make_hf_model(tmp_path / "hf", True, image_size=518)
    enc = converted_encoder(tmp_path, tmp_path / "hf", image_size=None)
    images = random_images(1, 518, 518)
    _, _, cls_ref = torch_outputs(model, images)
    np.testing.assert_allclose(np.asarray(enc.encode(images, mode="cls")), cls_ref, atol=TOL, rtol=0)
    images = random_images(1, 224, 308)
    hf_ref, rae_ref, _ = torch_outputs(model, images)
    np.testing.assert_allclose(np.asarray(enc.encode(images, mode="hf")), hf_ref, atol=TOL, rtol=0)
    np.testing.assert_allclose(np.asarray(enc.encode(images)), rae_ref, atol=TOL, rtol=0)


def test_parity_swiglu_qkv_without_bias_and_tanh_gelu(tmp_path):
    model = make_hf_model(tmp_path / "hf", True, use_swiglu_ffn=True, qkv_bias=False, num_register_tokens=2,
                          image_size=98, heads=4)
    enc = converted_encoder(tmp_path, tmp_path / "hf", image_size=None)
    images = random_images(2, 56, 56)
    hf_ref, rae_ref, _ = torch_outputs(model, images)
    np.testing.assert_allclose(np.asarray(enc.encode(images, mode="hf")), hf_ref, atol=TOL, rtol=0)
    np.testing.assert_allclose(np.asarray(enc.encode(images)), rae_ref, atol=TOL, rtol=0)
    model = make_hf_model(tmp_path / "hf2", False, hidden_act="gelu_pytorch_tanh", image_size=56)
    enc = load_encoder(tmp_path / "hf2", image_size=None)
    hf_ref, _, _ = torch_outputs(model, images)
    np.testing.assert_allclose(np.asarray(enc.encode(images, mode="hf")), hf_ref, atol=TOL, rtol=0)


def test_preprocessing_resizes_like_torch_to_224(tmp_path):
    # The RAE path: torch F.interpolate(bicubic, align_corners=False) to 224, ImageNet mean/std, ViT.
    model = make_hf_model(tmp_path / "hf", True)
    enc = converted_encoder(tmp_path, tmp_path / "hf")  # image_size=224
    images = random_images(2, 150, 200)
    resized = F.interpolate(torch.from_numpy(images.transpose(0, 3, 1, 2)), size=(224, 224), mode="bicubic",
                            align_corners=False).numpy().transpose(0, 2, 3, 1)
    _, rae_ref, _ = torch_outputs(model, resized)
    np.testing.assert_allclose(np.asarray(enc.encode(images)), rae_ref, atol=TOL, rtol=0)


@pytest.mark.slow
def test_parity_full_vit_b_width(tmp_path):
    # ViT-B/14 width (768, 12 heads, MLP 3072), 2 of its 12 layers, 518-px table, at 224 (RAE's use).
    model = make_hf_model(tmp_path / "hf", True, hidden=768, heads=12, layers=2)
    enc = converted_encoder(tmp_path, tmp_path / "hf")
    images = random_images(2, 224, 224)
    hf_ref, rae_ref, _ = torch_outputs(model, images)
    assert enc.encode(images).shape == (2, 256, 768)
    np.testing.assert_allclose(np.asarray(enc.encode(images, mode="hf")), hf_ref, atol=TOL, rtol=0)
    np.testing.assert_allclose(np.asarray(enc.encode(images)), rae_ref, atol=TOL, rtol=0)


# --- RAE latent normalization ----------------------------------------------------------------


def test_rae_stats_from_stat_pt_in_authors_layout(tmp_path):
    # Reference: the authors' layout z [B, D, h, w], (z - mean) / sqrt(var + 1e-5) with [D, h, w] stats.
    model = make_hf_model(tmp_path / "hf", True)
    rng = np.random.default_rng(1)
    mean = rng.normal(size=(32, 8, 8)).astype(np.float32)
    var = rng.uniform(0.5, 2, (32, 8, 8)).astype(np.float32)
    torch.save({"mean": torch.from_numpy(mean), "var": torch.from_numpy(var)}, tmp_path / "stat.pt")
    torch.save({"var": torch.from_numpy(var)}, tmp_path / "var_only.pt")
    images = random_images(2, 112, 112)
    _, rae_ref, _ = torch_outputs(model, images)
    z = torch.from_numpy(rae_ref).transpose(1, 2).reshape(2, 32, 8, 8)
    for stat_file, m in [("stat.pt", mean), ("var_only.pt", 0.0)]:
        ref = ((z - torch.as_tensor(m)) / torch.sqrt(torch.from_numpy(var) + 1e-5)).reshape(2, 32, 64).transpose(1, 2)
        enc = load_encoder(tmp_path / "hf", stats=tmp_path / stat_file, image_size=None)
        np.testing.assert_allclose(np.asarray(enc.encode(images)), ref.numpy(), atol=TOL, rtol=0)
    with pytest.raises(ValueError, match=r"expected \(32, 16, 16\)"):
        load_encoder(tmp_path / "hf", stats=tmp_path / "stat.pt").encode(random_images(1, 224, 224))


def test_stats_round_trip_and_recompute(tmp_path):
    rng = np.random.default_rng(0)
    z = rng.normal(3.0, 2.0, (64, 4, 5)).astype(np.float32)  # 64 samples of [L=4, D=5], grid 2x2
    mean, var = latent_stats.compute_stats([z[:10], z[10:]], grid=(2, 2))
    assert mean.shape == var.shape == (5, 2, 2)
    np.testing.assert_allclose(latent_stats.to_token_layout(mean, (2, 2), 5), z.mean(0), atol=1e-5)
    np.testing.assert_allclose(latent_stats.to_token_layout(var, (2, 2), 5), z.var(0), atol=1e-4)
    latent_stats.save_stats(tmp_path / "s.npz", mean, var)
    m2, v2 = latent_stats.load_stats(tmp_path / "s.npz")
    np.testing.assert_array_equal(m2, mean)
    mt, vt = (latent_stats.to_token_layout(s, (2, 2), 5) for s in (mean, var))
    normed = latent_stats.normalize(z, mt, vt)
    np.testing.assert_allclose(np.asarray(normed).mean(0), 0, atol=1e-4)
    np.testing.assert_allclose(np.asarray(latent_stats.denormalize(normed, mt, vt)), z, atol=1e-4)


# --- bad input -------------------------------------------------------------------------------


def test_bad_images_give_clear_errors(tmp_path):
    make_hf_model(tmp_path / "hf", False, image_size=56)
    enc = load_encoder(tmp_path / "hf", image_size=None)
    with pytest.raises(ValueError, match="not a multiple of the patch size 14"):
        enc.encode(random_images(1, 100, 100))
    with pytest.raises(ValueError, match=r"RGB \[B, H, W, 3\]"):
        enc.encode(np.zeros((1, 56, 56, 4), np.float32))
    with pytest.raises(ValueError, match="divide uint8"):
        enc.encode(np.zeros((1, 56, 56, 3), np.uint8))
    with pytest.raises(ValueError, match="mode 'tokens'"):
        enc.encode(random_images(1, 56, 56), mode="tokens")


@pytest.mark.parametrize("n", [16, 8, 37])
def test_position_table_resampled_as_torch_hub_dinov2_for_the_authors_metric(n):
    """The authors' image DINO metric and probe CLS encoder are torch.hub's dinov2_vitb14, which
    resamples its 518 px (37x37) table with scale factor (n + 0.1) / 37 and no antialias
    (facebookresearch/dinov2's interpolate_pos_encoding, re-stated in rae_nwm_reference.dinov2_hub);
    torch_hub_config gives the same table to float32 rounding (its weights to 2e-6, as the size-based
    matrices above; the table of N(0, 1) rows to 1e-5: torch sums the 4x4 taps at once, this resamples
    rows then columns), and a table unlike transformers' (size n), which the world model's encoder keeps."""
    import jax.numpy as jnp
    import torch

    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.resize import resample_position_embeddings
    from rae_nwm_reference.dinov2_hub import interpolate_pos_encoding

    table = np.random.default_rng(n).standard_normal((1, 1 + 37 * 37, 24)).astype(np.float32)
    cfg = dinov2.torch_hub_config(dinov2.DinoV2Config(model_type="dinov2"))
    assert cfg.pos_interpolation_offset == 0.1 and not cfg.antialias_pos_embed
    hub = np.asarray(resample_position_embeddings(jnp.asarray(table), (n, n), cfg.antialias_pos_embed,
                                                  cfg.pos_interpolation_offset))
    want = interpolate_pos_encoding(torch.from_numpy(table), n).numpy()
    np.testing.assert_allclose(hub, want, atol=1e-5, rtol=0)
    if n != 37:  # the sampling positions themselves: torch's response to each unit impulse
        eye = torch.eye(37).reshape(1, 1, 37, 37)
        ref = torch.nn.functional.interpolate(eye, scale_factor=((n + 0.1) / 37, 1.0), mode="bicubic")[0, 0]
        np.testing.assert_allclose(resize.bicubic_matrix(37, n, 1.0 / ((n + 0.1) / 37)), ref.numpy(), atol=2e-6)
    hf = np.asarray(resample_position_embeddings(jnp.asarray(table), (n, n), False))
    if n != 37:
        assert np.abs(hub - hf).max() > 1e-2  # the two resamplings are not the same table
    registers = dinov2.DinoV2Config(model_type="dinov2_with_registers")
    assert registers.antialias_pos_embed and not dinov2.torch_hub_config(registers).antialias_pos_embed
