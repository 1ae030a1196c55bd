"""PyTorch NWM CDiT: a re-statement of facebookresearch/nwm ``models.py`` (``CDiT``, its blocks, embedders,
final layer, unpatchify and the ``CDiT-S/B/L/XL/2`` sizes), written from that file's computation without
timm, which NWM takes ``PatchEmbed``, ``Attention`` and ``Mlp`` from; here each is written out.

Channels-first like NWM: ``model(x [N,C,H,W], t [N], y [N,3], x_cond [N,context,C,H,W], rel_t [N])`` ->
``[N, out_channels, H, W]`` with ``out_channels = 2C`` under ``learn_sigma`` (noise prediction, then the
variance values). ``t`` is the diffusion step (0..999). Module names reproduce NWM's state-dict keys
exactly (``x_embedder.proj``, ``t_embedder.mlp.0``, ``y_embedder.x_emb.mlp.0``, ``blocks.0.attn.qkv``,
``blocks.0.cttn.in_proj_weight``, ``blocks.0.cttn.bias_k``, ``blocks.0.adaLN_modulation.1``,
``blocks.0.mlp.fc1``, ``final_layer.linear``, ``time_embedder``, ``pos_embed``), so
``load_state_dict(strict=True)`` takes NWM's checkpoints.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import nn

FREQUENCY_DIM = 256


def modulate(x, shift, scale):
    """``x [N, L, D]`` scaled and shifted by the per-sample ``shift, scale [N, D]``."""
    return x * (1 + scale[:, None]) + shift[:, None]


def sinusoidal_embedding(s: torch.Tensor, dim: int, max_period: float = 10000.0) -> torch.Tensor:
    """``[N] -> [N, dim]``: cosines then sines of ``s * f_i``, ``f_i = exp(-ln(max_period) i / (dim//2))``
    in float32; odd ``dim`` gets a trailing zero channel."""
    half = dim // 2
    freqs = torch.exp(-math.log(max_period) * torch.arange(half, dtype=torch.float32) / half).to(s.device)
    angles = s.float()[:, None] * freqs[None]
    out = torch.cat([angles.cos(), angles.sin()], dim=-1)
    return F.pad(out, (0, dim % 2))


class TimestepEmbedder(nn.Module):
    """Scalar -> sinusoidal features (256) -> Linear -> SiLU -> Linear."""

    def __init__(self, hidden: int, frequency_dim: int = FREQUENCY_DIM):
        super().__init__()
        self.frequency_dim = frequency_dim
        self.mlp = nn.Sequential(nn.Linear(frequency_dim, hidden), nn.SiLU(), nn.Linear(hidden, hidden))

    def forward(self, s):  # s [N]
        return self.mlp(sinusoidal_embedding(s, self.frequency_dim))


class ActionEmbedder(nn.Module):
    """(x, y, yaw) -> three timestep embedders of widths D//3, D//3 and the rest, concatenated."""

    def __init__(self, hidden: int, frequency_dim: int = FREQUENCY_DIM):
        super().__init__()
        third = hidden // 3
        self.x_emb = TimestepEmbedder(third, frequency_dim)
        self.y_emb = TimestepEmbedder(third, frequency_dim)
        self.angle_emb = TimestepEmbedder(hidden - 2 * third, frequency_dim)

    def forward(self, y):  # y [N, 3]
        return torch.cat([self.x_emb(y[:, 0]), self.y_emb(y[:, 1]), self.angle_emb(y[:, 2])], dim=-1)


class PatchEmbed(nn.Module):
    """A stride-p p x p convolution, then tokens row-major: [N, C, H, W] -> [N, (H/p)(W/p), D]."""

    def __init__(self, in_channels: int, hidden: int, patch: int):
        super().__init__()
        self.patch = patch
        self.proj = nn.Conv2d(in_channels, hidden, kernel_size=patch, stride=patch)

    def forward(self, x):
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    """Multi-head self-attention with a packed q;k;v projection (with bias) and an output projection."""

    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x):
        n, length, d = x.shape
        q, k, v = self.qkv(x).reshape(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        a = F.scaled_dot_product_attention(q, k, v)  # [N, H, L, hd]
        return self.proj(a.transpose(1, 2).reshape(n, length, d))


class Mlp(nn.Module):
    """fc1 -> GELU (tanh approximation) -> fc2."""

    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.fc1 = nn.Linear(dim, hidden)
        self.act = nn.GELU(approximate="tanh")
        self.fc2 = nn.Linear(hidden, dim)

    def forward(self, x):
        return self.fc2(self.act(self.fc1(x)))


def _plain_norm(dim: int) -> nn.LayerNorm:
    return nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)


class CDiTBlock(nn.Module):
    """adaLN-Zero block: self-attention, cross-attention to the (re-modulated) context, MLP; 11 chunks."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float = 4.0):
        super().__init__()
        self.norm1 = _plain_norm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = _plain_norm(dim)
        self.norm_cond = _plain_norm(dim)
        self.cttn = nn.MultiheadAttention(dim, heads, add_bias_kv=True, bias=True, batch_first=True)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 11 * dim))
        self.norm3 = _plain_norm(dim)
        self.mlp = Mlp(dim, int(dim * mlp_ratio))

    def forward(self, x, c, ctx_tokens):
        chunks = self.adaLN_modulation(c).chunk(11, dim=1)
        sh_msa, sc_msa, g_msa, sh_cx, sc_cx, sh_x, sc_x, g_x, sh_mlp, sc_mlp, g_mlp = chunks
        x = x + g_msa[:, None] * self.attn(modulate(self.norm1(x), sh_msa, sc_msa))
        ctx = modulate(self.norm_cond(ctx_tokens), sh_cx, sc_cx)
        q = modulate(self.norm2(x), sh_x, sc_x)
        x = x + g_x[:, None] * self.cttn(q, ctx, ctx, need_weights=False)[0]
        return x + g_mlp[:, None] * self.mlp(modulate(self.norm3(x), sh_mlp, sc_mlp))


class FinalLayer(nn.Module):
    """Modulated plain LayerNorm, then a linear to p*p*out_channels per token."""

    def __init__(self, dim: int, patch: int, out_channels: int):
        super().__init__()
        self.norm_final = _plain_norm(dim)
        self.linear = nn.Linear(dim, patch * patch * out_channels)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x, c):
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=1)
        return self.linear(modulate(self.norm_final(x), shift, scale))


class TorchNWMCDiT(nn.Module):
    """NWM's ``CDiT`` with its constructor arguments (``input_size`` is the latent side)."""

    def __init__(self, input_size: int = 32, context_size: int = 2, patch_size: int = 2, in_channels: int = 4,
                 hidden_size: int = 1152, depth: int = 28, num_heads: int = 16, mlp_ratio: float = 4.0,
                 learn_sigma: bool = True):
        super().__init__()
        self.context_size, self.patch_size, self.in_channels = context_size, patch_size, in_channels
        self.out_channels = 2 * in_channels if learn_sigma else in_channels
        self.x_embedder = PatchEmbed(in_channels, hidden_size, patch_size)
        self.t_embedder = TimestepEmbedder(hidden_size)
        self.y_embedder = ActionEmbedder(hidden_size)
        patches = (input_size // patch_size) ** 2
        self.pos_embed = nn.Parameter(torch.zeros(context_size + 1, patches, hidden_size))
        self.blocks = nn.ModuleList([CDiTBlock(hidden_size, num_heads, mlp_ratio) for _ in range(depth)])
        self.final_layer = FinalLayer(hidden_size, patch_size, self.out_channels)
        self.time_embedder = TimestepEmbedder(hidden_size)
        self.initialize_weights()

    @torch.no_grad()
    def initialize_weights(self):
        """NWM's init: xavier-uniform linears with zero bias (the patch conv as a [D, C p p] matrix),
        N(0, 0.02) for ``pos_embed`` and every embedder MLP weight, zero adaLN and final layers."""
        for module in self.modules():
            if isinstance(module, nn.Linear):
                nn.init.xavier_uniform_(module.weight)
                nn.init.zeros_(module.bias)
        nn.init.normal_(self.pos_embed, std=0.02)
        w = self.x_embedder.proj.weight
        nn.init.xavier_uniform_(w.view(w.shape[0], -1))
        nn.init.zeros_(self.x_embedder.proj.bias)
        embedders = [self.t_embedder, self.time_embedder, self.y_embedder.x_emb, self.y_embedder.y_emb,
                     self.y_embedder.angle_emb]
        for emb in embedders:
            nn.init.normal_(emb.mlp[0].weight, std=0.02)
            nn.init.normal_(emb.mlp[2].weight, std=0.02)
        zeroed = [b.adaLN_modulation[1] for b in self.blocks]
        zeroed += [self.final_layer.adaLN_modulation[1], self.final_layer.linear]
        for layer in zeroed:
            nn.init.zeros_(layer.weight)
            nn.init.zeros_(layer.bias)

    def unpatchify(self, x):
        """``[N, T, p*p*c]`` (per token (p, q, c)) -> ``[N, c, H, W]``."""
        p, c = self.patch_size, self.out_channels
        g = math.isqrt(x.shape[1])
        x = x.reshape(x.shape[0], g, g, p, p, c).permute(0, 5, 1, 3, 2, 4)  # n c h p w q
        return x.reshape(x.shape[0], c, g * p, g * p)

    def forward(self, x, t, y, x_cond, rel_t):
        n = x.shape[0]
        x = self.x_embedder(x) + self.pos_embed[self.context_size :]
        ctx = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (n, self.context_size))
        ctx = (ctx + self.pos_embed[: self.context_size]).flatten(1, 2)
        c = self.t_embedder(t) + self.time_embedder(rel_t) + self.y_embedder(y)
        for block in self.blocks:
            x = block(x, c, ctx)
        return self.unpatchify(self.final_layer(x, c))


# NWM's CDiT_models: name -> constructor keywords.
CDIT_SIZES = {
    "CDiT-XL/2": dict(depth=28, hidden_size=1152, patch_size=2, num_heads=16),
    "CDiT-L/2": dict(depth=24, hidden_size=1024, patch_size=2, num_heads=16),
    "CDiT-B/2": dict(depth=12, hidden_size=768, patch_size=2, num_heads=12),
    "CDiT-S/2": dict(depth=12, hidden_size=384, patch_size=2, num_heads=6),
}


def cdit_model(name: str, **kwargs) -> TorchNWMCDiT:
    """``CDiT_models[name](**kwargs)``, e.g. ``cdit_model("CDiT-XL/2", context_size=4, input_size=28)``."""
    return TorchNWMCDiT(**CDIT_SIZES[name], **kwargs)


def randomize_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Fill every parameter (the zero-initialised adaLN and final layers, ``bias_k/v`` and ``pos_embed``
    included) with random values: weights N(0, 1/fan_in) so activations keep unit scale, the rest
    N(0, 0.2^2). Works on a model built on the meta device after ``to_empty``."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            if p.dim() == 1 or name.endswith(("bias_k", "bias_v")) or name == "pos_embed":
                p.normal_(0.0, 0.2, generator=g)
            else:
                p.normal_(0.0, 1.0 / math.sqrt(p[0].numel()), generator=g)
    return model
