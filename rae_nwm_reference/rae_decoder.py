"""PyTorch RAE decoder (docs/protocol.md#rae-decoder) assembled from transformers' ``ViTMAELayer``.

Everything outside the transformer layers (embed, CLS, sin-cos table, norm, pred, unpatchify,
ImageNet un-normalisation, clamp) is written here from the spec, channels-first like the authors'
code. :meth:`TorchRAEDecoder.reference_state_dict` renames transformers-5 layer keys to the names the
released ``model.pt`` uses (``attention.attention.query``, ``intermediate.dense``, ...).
"""

from __future__ import annotations

import math

import numpy as np
import torch
from torch import nn
from transformers import ViTMAEConfig
from transformers.models.vit_mae.modeling_vit_mae import ViTMAELayer

_V5_TO_RELEASED = {
    "attention.q_proj": "attention.attention.query",
    "attention.k_proj": "attention.attention.key",
    "attention.v_proj": "attention.attention.value",
    "attention.o_proj": "attention.output.dense",
    "mlp.fc1": "intermediate.dense",
    "mlp.fc2": "output.dense",
}


def mae_pos_embed(dim: int, grid: int) -> np.ndarray:
    """Original MAE ``get_2d_sincos_pos_embed(cls_token=True)``: meshgrid(w, h), w-half first."""
    gw, gh = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64))
    omega = 1.0 / 10000 ** (np.arange(dim // 4, dtype=np.float64) / (dim / 4.0))

    def emb1d(pos):
        out = np.einsum("m,d->md", pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    table = np.concatenate([emb1d(gw), emb1d(gh)], axis=1)
    return np.concatenate([np.zeros([1, dim]), table], axis=0).astype(np.float32)


class TorchRAEDecoder(nn.Module):
    def __init__(self, in_dim=768, hidden=1152, depth=28, heads=16, mlp_dim=4096, patch=16, grid=16, ln_eps=1e-12):
        super().__init__()
        self.patch, self.grid = patch, grid
        cfg = ViTMAEConfig(
            hidden_size=hidden, num_attention_heads=heads, intermediate_size=mlp_dim, hidden_act="gelu",
            layer_norm_eps=ln_eps, hidden_dropout_prob=0.0, attention_probs_dropout_prob=0.0,
        )
        cfg._attn_implementation = "eager"
        self.decoder_embed = nn.Linear(in_dim, hidden)
        self.trainable_cls_token = nn.Parameter(torch.zeros(1, 1, hidden))
        self.decoder_pos_embed = nn.Parameter(torch.from_numpy(mae_pos_embed(hidden, grid))[None], requires_grad=False)
        self.decoder_layers = nn.ModuleList([ViTMAELayer(cfg) for _ in range(depth)])
        self.decoder_norm = nn.LayerNorm(hidden, eps=ln_eps)
        self.decoder_pred = nn.Linear(hidden, patch * patch * 3)
        self.mask_token = nn.Parameter(torch.zeros(1, 1, hidden))  # in the released file, unused

    def forward(self, z, var=None, mean=None, clamp=True):
        """z [B, D, h, w] normalised latents (stats [D, h, w]; none: z used as is) -> [B, 3, H, W]."""
        if var is not None:
            z = z * torch.sqrt(var + 1e-5) + (0 if mean is None else mean)
        x = self.decoder_embed(z.flatten(2).transpose(1, 2))
        x = torch.cat([self.trainable_cls_token.expand(x.shape[0], -1, -1), x], dim=1) + self.decoder_pos_embed
        for layer in self.decoder_layers:
            x = layer(x)
        logits = self.decoder_pred(self.decoder_norm(x))[:, 1:]
        b, p, g = logits.shape[0], self.patch, self.grid
        img = torch.einsum("nhwpqc->nchpwq", logits.reshape(b, g, g, p, p, 3)).reshape(b, 3, g * p, g * p)
        mean = torch.tensor([0.485, 0.456, 0.406]).view(1, 3, 1, 1)
        std = torch.tensor([0.229, 0.224, 0.225]).view(1, 3, 1, 1)
        img = img * std + mean
        return img.clamp(0, 1) if clamp else img

    def reference_state_dict(self) -> dict[str, torch.Tensor]:
        out = {}
        for k, v in self.state_dict().items():
            for new, old in _V5_TO_RELEASED.items():
                k = k.replace(f".{new}.", f".{old}.")
            out[k] = v.clone()
        return out


def randomize_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Random values in every parameter: weights N(0, 1/fan_in), biases 0.2 N, LN weights 1 + 0.2 N."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name == "decoder_pos_embed":
                continue
            if p.dim() >= 2 and name not in ("trainable_cls_token", "mask_token"):
                p.copy_(r / math.sqrt(p.shape[-1]))
            elif "norm" in name and name.endswith("weight"):
                p.copy_(1 + 0.2 * r)
            else:
                p.copy_(0.2 * r)
    return model
