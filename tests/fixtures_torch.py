"""Torch-built inputs the conversion tests share (imported as ``fixtures_torch``; pytest puts tests/ on
the path): random-weight transformers DINOv2 folders, reference CDiT-DH state dicts and reference
RAE decoder files. Needs torch and transformers (the ``test`` extra).
"""

import json

import numpy as np
import torch
import transformers

from rae_nwm_reference.cdit_dh import TorchCDiTDH
from rae_nwm_reference.cdit_dh import randomize_ as randomize_cdit_
from rae_nwm_reference.rae_decoder import TorchRAEDecoder
from rae_nwm_reference.rae_decoder import randomize_ as randomize_decoder_

# The tiny reference CDiT-DH of the conversion tests.
CDIT_TINY = dict(in_dim=32, grid=4, hidden=48, depth=2, heads=3, context=2, head_hidden=64, head_depth=1, head_heads=4)
# The tiny reference RAE decoder of the decoder tests.
DECODER_TINY = dict(in_dim=32, hidden=64, depth=2, heads=4, mlp_dim=96, patch=4, grid=4)


def make_hf_model(folder, registers: bool, *, hidden=32, layers=1, heads=2, image_size=518, seed=0, **extra):
    """A randomized transformers DINOv2 model saved to ``folder``; returns the (eval-mode) torch model."""
    kind = transformers.Dinov2WithRegistersConfig if registers else transformers.Dinov2Config
    config = kind(hidden_size=hidden, num_hidden_layers=layers, num_attention_heads=heads,
                  image_size=image_size, patch_size=14, **extra)
    model = (transformers.Dinov2WithRegistersModel if registers else transformers.Dinov2Model)(config).eval()
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            noise = torch.randn(p.shape, generator=g)
            if "lambda1" in name:
                p.copy_(0.5 + noise.abs())
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.2 * noise)
            elif name.endswith("bias"):
                p.copy_(0.1 * noise)
            elif name.split(".")[-1] in ("cls_token", "mask_token", "register_tokens", "position_embeddings"):
                p.copy_(noise)
            else:
                p.copy_(noise / np.sqrt(np.prod(p.shape[1:])))  # weights: unit-gain activations
    model.save_pretrained(folder)
    return model


def cdit_state_dict(seed=0, **over):
    """The state dict of a random-weight (``randomize_``: every tensor) reference CDiT-DH of
    ``CDIT_TINY`` sizes with ``over`` replaced."""
    return randomize_cdit_(TorchCDiTDH(**{**CDIT_TINY, **over}), seed).state_dict()


def save_torch_decoder(tmp_path, tiny=DECODER_TINY, seed=0, with_stats=True):
    """A random-weight reference RAE decoder of sizes ``tiny`` saved in ``tmp_path`` as the released
    decoder ships: ``model.pt`` (its keys), ``decoder_config.json`` (the heads) and, with ``with_stats``,
    ``stat.pt`` (random mean / var ``[D, grid, grid]``). Returns ``(torch decoder, stats)``."""
    torch_dec = randomize_decoder_(TorchRAEDecoder(**tiny, ln_eps=1e-12), seed).eval()
    torch.save(torch_dec.reference_state_dict(), tmp_path / "model.pt")
    # Heads cannot be read off the shapes: the released decoder ships them in decoder_config.json.
    (tmp_path / "decoder_config.json").write_text(json.dumps({"decoder_num_attention_heads": tiny["heads"]}))
    g = torch.Generator().manual_seed(seed + 1)
    d, n = tiny["in_dim"], tiny["grid"]
    stats = {"mean": torch.randn(d, n, n, generator=g), "var": torch.rand(d, n, n, generator=g) * 2}
    if with_stats:
        torch.save(stats, tmp_path / "stat.pt")
    return torch_dec, stats
