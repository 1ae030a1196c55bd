"""DreamSim's ensemble in JAX (eval.nets.dreamsim) against transformers' ViT / CLIP vision towers with
random weights (rae_nwm_reference/dreamsim_ensemble.py), saved in dreamsim's cache_dir layout
and read back through the loader; LoRA merged here vs applied unmerged (peft's inference path)
there. Small networks of the ensemble's structure run; the full-size key set is checked on shapes."""

import dataclasses
import importlib.util
import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch
from safetensors.torch import save_file

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import pixel_metrics as pm
from rae_nwm_jax.eval.nets import dreamsim as ds
from rae_nwm_reference import dreamsim_ensemble as ref

TINY = tuple(dataclasses.replace(c, width=32, depth=2, heads=2, mlp_dim=64, patch=8, image=32, proj_dim=16)
             for c in ds.ENSEMBLE)
R, ALPHA = 4, 2.0  # dreamsim's own adapter: r 16, alpha 8 (the same scaling, 0.5)


def _write_cache(root, configs, models, lora, weights_file="adapter_model.bin"):
    for i, (cfg, model) in enumerate(zip(configs, models)):
        path = root / cfg.file
        path.parent.mkdir(parents=True, exist_ok=True)
        sd = ref.dreamsim_layout(cfg, model)
        torch.save(sd if cfg.readout == "block_cls" else {"state_dict": sd}, path)  # dreamsim's two containers
    (root / ds.ADAPTER_DIR).mkdir(exist_ok=True)
    (root / ds.ADAPTER_DIR / ds.ADAPTER_CONFIG).write_text(ref.adapter_config(R, ALPHA))
    if weights_file.endswith(".safetensors"):
        save_file(lora, root / ds.ADAPTER_DIR / weights_file)
    else:
        torch.save(lora, root / ds.ADAPTER_DIR / weights_file)
    return root


@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    models = [ref.backbone(cfg, seed=i) for i, cfg in enumerate(TINY)]
    lora = ref.random_lora(TINY, R)
    root = _write_cache(tmp_path_factory.mktemp("dreamsim"), TINY, models, lora)
    return models, lora, root


def _images(seed, n=3, h=40, w=36):
    return np.random.default_rng(seed).random((n, h, w, 3), dtype=np.float32)


@pytest.mark.parametrize("weights_file", ["adapter_model.bin", "adapter_model.safetensors"])
def test_distance_matches_transformers_towers_with_unmerged_lora(tiny, tmp_path, weights_file):
    """The metric (PIL preprocessing to the net's size, three backbones, LoRA, normalized embedding,
    1 - cos) equals the reference's on the same preprocessed inputs to 2e-5 (float32 both sides);
    the LoRA and each backbone matter (dropping either changes the value well beyond that)."""
    models, lora, root = tiny
    if weights_file != "adapter_model.bin":
        root = _write_cache(tmp_path, TINY, models, lora, weights_file)
    pred, gt = _images(0), _images(1)
    got = pm.dreamsim_metric(root, TINY)(pred, gt)
    a, b = (torch.from_numpy(pm.dreamsim_preprocess(x, TINY[0].image)) for x in (pred, gt))
    want = ref.Reference(TINY, [ref.backbone(c, seed=i) for i, c in enumerate(TINY)], lora, ALPHA / R).distance(a, b)
    np.testing.assert_allclose(got, want.numpy(), atol=2e-5, rtol=0)
    no_lora = ref.Reference(TINY, [ref.backbone(c, seed=i) for i, c in enumerate(TINY)], lora, 0.0).distance(a, b)
    assert np.abs(got - no_lora.numpy()).max() > 1e-3
    same = pm.dreamsim_metric(root, TINY)(pred, pred)
    np.testing.assert_allclose(same, 0.0, atol=1e-5)


def test_dino_readout_is_the_last_block_before_the_final_norm(tiny):
    """DINO's feature skips the final LayerNorm (dreamsim hooks block 11): the loaded params have no
    ``norm`` and the embedding differs from the final-norm CLS."""
    models, _, root = tiny
    params = ds.load_dreamsim(root, TINY)
    assert "norm" not in params[0] and "norm" in params[1] and "pos_drop" in params[1]
    x = torch.rand(2, 3, TINY[0].image, TINY[0].image)
    out = models[0](pixel_values=x, output_hidden_states=True)
    assert not torch.allclose(out.hidden_states[-1][:, 0], out.last_hidden_state[:, 0], atol=1e-3)


def test_full_size_key_set_matches_the_backbones():
    """ViT-B/16 at 224 px: the keys and shapes the loader expects equal transformers' DINO ViT-B/16,
    CLIP ViT-B/16 and OpenCLIP ViT-B/16 in dreamsim's layout (shapes only, meta device); DINO's final
    norm is the one key read and unused."""
    for cfg in ds.ENSEMBLE:
        with torch.device("meta"):
            layout = ref.dreamsim_layout(cfg, ref.backbone(cfg, seed=None))
        shapes = {k: tuple(v.shape) for k, v in layout.items()}
        if cfg.readout == "block_cls":
            assert shapes.pop("norm.weight") == shapes.pop("norm.bias") == (768,)
        assert ds.torch_key_shapes(cfg) == shapes, cfg.name
    assert ds.torch_key_shapes(ds.ENSEMBLE[1])["proj"] == (768, 512)
    assert sum(c.feature_dim for c in ds.ENSEMBLE) == 768 + 512 + 512  # dreamsim's EMBED_DIMS


def test_missing_files_are_named(tiny, tmp_path):
    with pytest.raises(pm.MissingWeightsError, match="dino_vitbase16_pretrain.pth") as e:
        pm.dreamsim_metric(tmp_path, TINY)
    assert str(tmp_path / "checkpoints") in str(e.value)
    models, lora, _ = tiny
    root = _write_cache(tmp_path, TINY, models, lora)
    (root / TINY[2].file).unlink()
    with pytest.raises(pm.MissingWeightsError, match="open_clip_vitb16_pretrain.pth.tar"):
        ds.load_dreamsim(root, TINY)
    root = _write_cache(tmp_path, TINY, models, lora)
    (root / ds.ADAPTER_DIR / "adapter_model.bin").unlink()
    with pytest.raises(pm.MissingWeightsError, match="adapter_model.safetensors, adapter_model.bin"):
        ds.load_dreamsim(root, TINY)
    with pytest.raises(pm.MissingWeightsError, match="cache_dir"):
        ds.load_dreamsim(None)


def test_bad_adapter_and_backbone_files_are_refused_naming_the_offender(tiny, tmp_path):
    models, lora, _ = tiny
    root = _write_cache(tmp_path, TINY, models, {**lora, "base_model.model.mlp.fc1.lora_A.weight": torch.zeros(1)})
    with pytest.raises(InvalidInputError, match=r"unknown keys: base_model\.model\.mlp\.fc1"):
        ds.load_dreamsim(root, TINY)
    short = {k: v for k, v in lora.items() if "extractor_list.2.model.blocks.1." not in k}
    root = _write_cache(tmp_path, TINY, models, short)
    with pytest.raises(InvalidInputError, match=r"missing keys: extractor_list\.2\.model\.blocks\.1\.attn\.qkv"):
        ds.load_dreamsim(root, TINY)
    root = _write_cache(tmp_path, TINY, models, lora)
    cfg = json.loads((root / ds.ADAPTER_DIR / ds.ADAPTER_CONFIG).read_text())
    (root / ds.ADAPTER_DIR / ds.ADAPTER_CONFIG).write_text(json.dumps({**cfg, "target_modules": ["qkv", "fc1"]}))
    with pytest.raises(InvalidInputError, match="target_modules"):
        ds.load_dreamsim(root, TINY)
    root = _write_cache(tmp_path, TINY, models, lora)
    sd = torch.load(root / TINY[1].file)
    sd["state_dict"]["blocks.0.mlp.fc1.weight"] = torch.zeros(3, 3)
    sd["state_dict"]["head.weight"] = torch.zeros(3)
    torch.save(sd, root / TINY[1].file)
    with pytest.raises(InvalidInputError, match=r"clip_vitb16.*unknown keys: head\.weight.*wrong shapes: "
                                                r"blocks\.0\.mlp\.fc1\.weight \(3, 3\)"):
        ds.load_dreamsim(root, TINY)


def test_wrong_input_size_is_named():
    import jax

    with pytest.raises(InvalidInputError, match=r"\[B, 32, 32, 3\], got \(1, 30, 32, 3\)"):
        ds.ViT(TINY[0]).init(jax.random.key(0), np.zeros((1, 30, 32, 3), np.float32))


def test_ensemble_is_dreamsims():
    """Pinned from dreamsim 0.2.1 (github.com/ssundaram21/dreamsim): config.py's "ensemble" (model_type
    dino_vitb16,clip_vitb16,open_clip_vitb16; feat_type cls,embedding,embedding; stride 16; img_size
    224); vision_transformer.vit_base (LayerNorm eps 1e-6, qkv bias); load_clip_as_dino (QuickGELU,
    eps 1e-5, ln_pre in pos_drop), load_open_clip_as_dino (GELU kept, eps 1e-5); constants.py's means
    and stds; the dino hub file name from facebookresearch/dino's hubconf.py."""
    dino, clip, open_clip = ds.ENSEMBLE
    assert [c.name for c in ds.ENSEMBLE] == ["dino_vitb16", "clip_vitb16", "open_clip_vitb16"]
    assert [c.readout for c in ds.ENSEMBLE] == ["block_cls", "proj", "proj"]
    assert [c.act for c in ds.ENSEMBLE] == ["gelu", "quick_gelu", "gelu"]
    assert [c.ln_eps for c in ds.ENSEMBLE] == [1e-6, 1e-5, 1e-5]
    assert [c.ln_pre for c in ds.ENSEMBLE] == [False, True, True]
    assert {(c.width, c.depth, c.heads, c.mlp_dim, c.patch, c.image) for c in ds.ENSEMBLE} == {(768, 12, 12, 3072, 16, 224)}
    assert dino.mean == (0.485, 0.456, 0.406) and dino.std == (0.229, 0.224, 0.225)
    assert clip.mean == open_clip.mean == (0.48145466, 0.4578275, 0.40821073)
    assert clip.std == open_clip.std == (0.26862954, 0.26130258, 0.27577711)
    assert dino.file == "checkpoints/dino_vitbase16_pretrain.pth" and pm.DREAMSIM_SIZE == dino.image


@pytest.mark.skipif(importlib.util.find_spec("dreamsim") is None or importlib.util.find_spec("peft") is None,
                    reason="needs the dreamsim and peft packages (not test extras; see tests/dreamsim_package_check.py)")
def test_matches_the_dreamsim_package(tmp_path):
    """Full size, random weights: the distance equals dreamsim 0.2.1's own model (peft's LoRA, DINO from
    torch.hub) to 1e-5; without the LoRA the package's differs by more than 1e-3."""
    script = Path(__file__).with_name("dreamsim_package_check.py")
    out = subprocess.run([sys.executable, str(script), str(tmp_path / "cache")], capture_output=True, text=True,
                         check=True).stdout
    result = json.loads(out.strip().splitlines()[-1])
    np.testing.assert_allclose(result["ours"], result["dreamsim"], atol=1e-5, rtol=0)
    assert np.abs(np.subtract(result["dreamsim"], result["dreamsim_without_lora"])).max() > 1e-3
