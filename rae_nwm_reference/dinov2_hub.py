"""facebookresearch/dinov2's position-table resampling (``DinoVisionTransformer.interpolate_pos_encoding``
of its public source, as the ``torch.hub`` models ``dinov2_vitb14`` etc. run it), re-stated in PyTorch.

The hub models are built with ``interpolate_offset=0.1`` and ``interpolate_antialias=False``: the
patch rows of the ``[1, 1 + M*M, D]`` table are resized by ``F.interpolate(mode="bicubic")`` given a
*scale factor* ``(n + offset) / M`` per axis (``n`` patches of the input), not an output size; the
output has ``floor(M * factor) = n`` rows, but torch places its samples at ``1 / factor`` steps.
transformers' DINOv2 passes the size instead (``rae_nwm_jax`` follows that one for the world model's
encoder). Square inputs only (the authors' metric runs at 224 x 224).
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F


def interpolate_pos_encoding(pos_embed: torch.Tensor, n_patches: int, offset: float = 0.1,
                             antialias: bool = False) -> torch.Tensor:
    """``[1, 1 + M*M, D]`` -> ``[1, 1 + n*n, D]`` for an ``n x n`` patch grid, float32 inside,
    returned in ``pos_embed``'s dtype; the table itself when ``n == M``."""
    m = int(math.sqrt(pos_embed.shape[1] - 1))
    if n_patches == m:
        return pos_embed
    table = pos_embed.float()
    cls, patches = table[:, :1], table[:, 1:]
    factor = float(n_patches + offset) / m
    grid = patches.reshape(1, m, m, -1).permute(0, 3, 1, 2)
    out = F.interpolate(grid, scale_factor=(factor, factor), mode="bicubic", antialias=antialias)
    if out.shape[-2:] != (n_patches, n_patches):
        raise ValueError(f"the scale factor {factor} gives {tuple(out.shape[-2:])} rows, not {n_patches}")
    out = out.permute(0, 2, 3, 1).reshape(1, n_patches * n_patches, -1)
    return torch.cat([cls, out], dim=1).to(pos_embed.dtype)
