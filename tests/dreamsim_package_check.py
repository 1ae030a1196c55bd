"""Our JAX DreamSim against the dreamsim package itself, full size, random weights.

Run by tests/test_dreamsim.py::test_matches_the_dreamsim_package in a subprocess when ``dreamsim``
and ``peft`` import (they are not test extras: dreamsim's requirements pull torchvision, which does
not import beside the CPU torch wheel). To run it here:

    pip install --target /tmp/dspkgs --no-deps dreamsim==0.2.1 peft accelerate
    PYTHONPATH=/tmp/dspkgs python tests/dreamsim_package_check.py /tmp/dreamsim_cache

torchvision and open_clip are stubbed: on the ensemble's scoring path dreamsim only imports them,
and calls ``transforms.Normalize`` (given here as ``(x - mean) / std``). torch.hub's
``facebookresearch/dino`` entry is replaced by a hubconf that builds dreamsim's own copy of DINO's
``vit_base(patch_size=16)`` and loads ``<hub dir>/checkpoints/dino_vitbase16_pretrain.pth``, as
DINO's does. The adapter is peft's own ``save_pretrained`` of a randomized LoRA on dreamsim's
``PerceptualModel``. Prints one JSON line: the package's distances, ours, and the package's without
the LoRA.
"""

import importlib.machinery
import json
import shutil
import sys
import types
from pathlib import Path

import numpy as np
import torch
from peft import LoraConfig, get_peft_model  # before the stubs: transformers probes for torchvision
from transformers import ViTMAEModel  # noqa: F401  (dreamsim imports it; same reason)

HUBCONF = '''
import torch
from dreamsim.feature_extraction.vision_transformer import vit_base
dependencies = ["torch"]
def dino_vitb16(pretrained=True, **kwargs):
    model = vit_base(patch_size=16, num_classes=0, **kwargs)
    path = torch.hub.get_dir() + "/checkpoints/dino_vitbase16_pretrain.pth"
    model.load_state_dict(torch.load(path, map_location="cpu", weights_only=True), strict=True)
    return model
'''
ENSEMBLE = dict(feat_type="cls,embedding,embedding", model_type="dino_vitb16,clip_vitb16,open_clip_vitb16",
                stride="16,16,16", lora=True, device="cpu", normalize_embeds=True)


def _stub(name, **attrs):
    m = types.ModuleType(name)
    m.__spec__ = importlib.machinery.ModuleSpec(name, None)
    m.__dict__.update(attrs)
    sys.modules[name] = m
    return m


class _Normalize:
    def __init__(self, mean, std):
        self.mean, self.std = torch.tensor(mean)[:, None, None], torch.tensor(std)[:, None, None]

    def __call__(self, x):
        return (x - self.mean) / self.std


class _Unused:
    def __init__(self, *args, **kwargs):
        pass


def main(cache: Path):
    tv = _stub("torchvision")
    tv.transforms = _stub("torchvision.transforms", Normalize=_Normalize, Compose=_Unused, Resize=_Unused,
                          ToTensor=_Unused, InterpolationMode=types.SimpleNamespace(BICUBIC=3))
    _stub("open_clip")
    from dreamsim import PerceptualModel, dreamsim
    from dreamsim.feature_extraction.vision_transformer import vit_base

    from rae_nwm_jax.eval import pixel_metrics as pm

    shutil.rmtree(cache, ignore_errors=True)
    (cache / "checkpoints").mkdir(parents=True)
    (cache / "facebookresearch_dino_main").mkdir()
    (cache / "facebookresearch_dino_main" / "hubconf.py").write_text(HUBCONF)
    g = torch.Generator().manual_seed(0)

    def noise(shape, around=0.0, scale=0.05):
        return around + scale * torch.randn(shape, generator=g)

    def random_vit():
        model = vit_base(patch_size=16)
        with torch.no_grad():
            for name, p in model.named_parameters():
                ln_scale = p.ndim == 1 and "norm" in name and name.endswith("weight")
                p.copy_(noise(p.shape, 1.0, 0.1) if ln_scale else noise(p.shape))
        return model.state_dict()

    torch.save(random_vit(), cache / "checkpoints" / "dino_vitbase16_pretrain.pth")
    for name in ("clip_vitb16", "open_clip_vitb16"):
        sd = random_vit()
        sd["pos_drop.weight"], sd["pos_drop.bias"] = noise(768, 1.0, 0.1), noise(768)  # CLIP's ln_pre
        sd["proj"] = noise((768, 512))
        torch.save({"state_dict": sd}, cache / f"{name}_pretrain.pth.tar")
    head = {"mlp.0.weight": (2048, 768), "mlp.0.bias": (2048,), "mlp.2.weight": (2048, 2048), "mlp.2.bias": (2048,),
            "mlp.4.weight": (256, 2048), "mlp.4.bias": (256,), "last_layer.weight": (2048, 256)}
    torch.save({"student": {f"module.head.{k}": torch.zeros(s) for k, s in head.items()}},
               cache / "dino_vitb16_pretrain.pth")  # dreamsim reads it for a head the ensemble never uses

    lora = get_peft_model(PerceptualModel(**ENSEMBLE, load_dir=str(cache)),
                          LoraConfig(r=16, lora_alpha=8, lora_dropout=0.3, bias="none", target_modules=["qkv"]))
    with torch.no_grad():
        for name, p in lora.named_parameters():
            if "lora_" in name:
                p.copy_(noise(p.shape))
    lora.save_pretrained(str(cache / "ensemble_lora"))

    rng = np.random.default_rng(0)
    pred = rng.random((4, 160, 192, 3), dtype=np.float32)
    gt = np.clip(pred + 0.3 * rng.standard_normal(pred.shape, dtype=np.float32), 0, 1)
    gt[2:] = rng.random((2, 160, 192, 3), dtype=np.float32)
    a, b = (torch.from_numpy(pm.dreamsim_preprocess(x)) for x in (pred, gt))
    model, _ = dreamsim(pretrained=True, device="cpu", cache_dir=str(cache))
    plain = PerceptualModel(**ENSEMBLE, load_dir=str(cache)).eval()
    with torch.no_grad():
        theirs, no_lora = model(a, b).reshape(-1).numpy(), plain(a, b).reshape(-1).numpy()
    ours = pm.dreamsim_metric(cache)(pred, gt)
    print(json.dumps({"dreamsim": theirs.tolist(), "ours": ours.tolist(), "dreamsim_without_lora": no_lora.tolist()}))


if __name__ == "__main__":
    main(Path(sys.argv[1]))
