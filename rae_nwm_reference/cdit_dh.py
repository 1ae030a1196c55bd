"""PyTorch CDiT-DH (reference ``CDiT-B/2`` + DDT head), written from docs/protocol.md#transition-model,
docs/protocol.md#ddt-head, docs/protocol.md#dynamics-conditioning and docs/conversion.md#state-dict-keys.

Channels-first call ``f(x_t [N,D,h,w], t [N], y [N,3], x_cond [N,C,D,h,w], rel_t [N]) -> v [N,D,h,w]``.
Module names reproduce the reference state-dict keys exactly (``x_embedder.proj`` is a 1x1 conv,
``cttn`` an ``nn.MultiheadAttention(add_bias_kv=True)``, ``adaLN_modulation.1``, ``dyn_fuse.1/.3``...).
Only the learned-gate conditioning of the reference code is implemented.

Run under ``torch.autocast(device, torch.bfloat16)`` it also gives the authors' bf16 numerics
(docs/protocol.md#precision): self-attention is ``F.scaled_dot_product_attention``, as the authors'
``NormAttention``, and the token embedders' ``flatten(2).transpose(1, 2)`` leaves the residual
streams as strided views, as timm's ``PatchEmbed`` in their model does, which decides how torch's
``at::linear`` rounds the bias of the layers that read them.
"""

from __future__ import annotations

import math
import re

import numpy as np
import torch
import torch.nn.functional as F
from torch import nn


def sincos_pos_embed_2d(dim: int, grid: int) -> np.ndarray:
    """MAE 2D sin-cos table [grid*grid, dim]: first half of channels from the w coordinate."""
    gw, gh = np.meshgrid(np.arange(grid, dtype=np.float64), np.arange(grid, dtype=np.float64))
    omega = 1.0 / 10000 ** (np.arange(dim // 4, dtype=np.float64) / (dim / 4))

    def emb1d(pos):
        out = np.outer(pos.reshape(-1), omega)
        return np.concatenate([np.sin(out), np.cos(out)], axis=1)

    return np.concatenate([emb1d(gw), emb1d(gh)], axis=1).astype(np.float32)


def rope_tables(head_dim: int, grid: int, theta: float = 1e4) -> tuple[torch.Tensor, torch.Tensor]:
    """EVA ``VisionRotaryEmbeddingFast`` cos/sin tables [grid*grid, head_dim] (rows h, then w)."""
    half = head_dim // 2
    freqs = 1.0 / theta ** (torch.arange(0, half, 2)[: half // 2].float() / half)
    f = torch.arange(grid).float()[:, None] * freqs[None]  # [grid, half/2]
    f = f.repeat_interleave(2, dim=-1)  # [grid, half], interleaved pairs
    f = torch.cat([f[:, None, :].expand(grid, grid, half), f[None, :, :].expand(grid, grid, half)], -1)
    f = f.reshape(grid * grid, head_dim)
    return f.cos(), f.sin()


def rotate_half(x: torch.Tensor) -> torch.Tensor:
    x = x.unflatten(-1, (-1, 2))
    return torch.stack([-x[..., 1], x[..., 0]], dim=-1).flatten(-2)


class VisionRope(nn.Module):
    def __init__(self, head_dim: int, grid: int):
        super().__init__()
        cos, sin = rope_tables(head_dim, grid)
        self.register_buffer("freqs_cos", cos)
        self.register_buffer("freqs_sin", sin)

    def forward(self, t):  # t [N, H, L, hd]
        return t * self.freqs_cos + rotate_half(t) * self.freqs_sin


class RMSNorm(nn.Module):
    def __init__(self, dim: int, eps: float = 1e-6):
        super().__init__()
        self.eps = eps
        self.weight = nn.Parameter(torch.ones(dim))

    def forward(self, x):
        xf = x.float()
        return (xf * torch.rsqrt(xf.pow(2).mean(-1, keepdim=True) + self.eps)).type_as(x) * self.weight


def modulate(x, shift, scale):
    return x * (1 + scale) + shift


class GaussianFourierEmbedder(nn.Module):
    """[sin(2 pi s W), cos(2 pi s W)] -> Linear -> SiLU -> Linear."""

    def __init__(self, out: int, fourier_dim: int = 256):
        super().__init__()
        self.W = nn.Parameter(torch.randn(fourier_dim), requires_grad=False)
        self.mlp = nn.Sequential(nn.Linear(2 * fourier_dim, out), nn.SiLU(), nn.Linear(out, out))

    def forward(self, s):  # s [N]
        proj = 2 * math.pi * s[:, None].float() * self.W[None]
        return self.mlp(torch.cat([proj.sin(), proj.cos()], dim=-1))


class ActionEmbedder(nn.Module):
    def __init__(self, hidden: int, fourier_dim: int = 256):
        super().__init__()
        third = hidden // 3
        self.x_emb = GaussianFourierEmbedder(third, fourier_dim)
        self.y_emb = GaussianFourierEmbedder(third, fourier_dim)
        self.angle_emb = GaussianFourierEmbedder(hidden - 2 * third, fourier_dim)

    def forward(self, y):  # y [N, 3]
        return torch.cat([self.x_emb(y[:, 0]), self.y_emb(y[:, 1]), self.angle_emb(y[:, 2])], dim=-1)


class PatchEmbed1x1(nn.Module):
    def __init__(self, cin: int, cout: int):
        super().__init__()
        self.proj = nn.Conv2d(cin, cout, kernel_size=1)

    def forward(self, x):  # [N, D, h, w] -> [N, h*w, cout]
        return self.proj(x).flatten(2).transpose(1, 2)


class Attention(nn.Module):
    def __init__(self, dim: int, heads: int):
        super().__init__()
        self.heads = heads
        self.qkv = nn.Linear(dim, 3 * dim)
        self.proj = nn.Linear(dim, dim)

    def forward(self, x, rope: VisionRope):
        n, length, d = x.shape
        q, k, v = self.qkv(x).reshape(n, length, 3, self.heads, d // self.heads).permute(2, 0, 3, 1, 4)
        q, k = rope(q), rope(k)
        # The fused path of RAE's NormAttention (fused_attn=True), which the authors' blocks use: under
        # autocast RoPE's float32 tables promote q and k, so they are cast back to v's dtype, and the
        # fused kernel keeps the logits in float32 (an explicit softmax would get bf16 logits).
        a = F.scaled_dot_product_attention(q.to(v.dtype), k.to(v.dtype), v)
        return self.proj(a.transpose(1, 2).reshape(n, length, d))


class SwiGLU(nn.Module):
    def __init__(self, dim: int, hidden: int):
        super().__init__()
        self.w12 = nn.Linear(dim, 2 * hidden)
        self.w3 = nn.Linear(hidden, dim)

    def forward(self, x):
        a, b = self.w12(x).chunk(2, dim=-1)
        return self.w3(F.silu(a) * b)


class CDiTBlock(nn.Module):
    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm_cond = RMSNorm(dim)
        self.norm2 = RMSNorm(dim)
        self.cttn = nn.MultiheadAttention(dim, heads, add_bias_kv=True, bias=True, batch_first=True)
        self.norm3 = RMSNorm(dim)
        self.mlp = SwiGLU(dim, int(2 * int(dim * mlp_ratio) / 3))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 11 * dim))

    def forward(self, x, c, ctx_tokens, rope):
        (sh_msa, sc_msa, g_msa, sh_cx, sc_cx, sh_x, sc_x, g_x, sh_mlp, sc_mlp, g_mlp) = (
            m[:, None] for m in self.adaLN_modulation(c).chunk(11, dim=-1)
        )
        x = x + g_msa * self.attn(modulate(self.norm1(x), sh_msa, sc_msa), rope)
        ctx = modulate(self.norm_cond(ctx_tokens), sh_cx, sc_cx)
        q = modulate(self.norm2(x), sh_x, sc_x)
        x = x + g_x * self.cttn(q, ctx, ctx, need_weights=False)[0]
        return x + g_mlp * self.mlp(modulate(self.norm3(x), sh_mlp, sc_mlp))


class HeadBlock(nn.Module):
    """DDT head block: per-token (spatial) AdaLN from z_head, no cross-attention."""

    def __init__(self, dim: int, heads: int, mlp_ratio: float):
        super().__init__()
        self.norm1 = RMSNorm(dim)
        self.attn = Attention(dim, heads)
        self.norm2 = RMSNorm(dim)
        self.mlp = SwiGLU(dim, int(2 * int(dim * mlp_ratio) / 3))
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 6 * dim))

    def forward(self, h, z, rope):
        sh_msa, sc_msa, g_msa, sh_mlp, sc_mlp, g_mlp = self.adaLN_modulation(z).chunk(6, dim=-1)
        h = h + g_msa * self.attn(modulate(self.norm1(h), sh_msa, sc_msa), rope)
        return h + g_mlp * self.mlp(modulate(self.norm2(h), sh_mlp, sc_mlp))


class FinalLayer(nn.Module):
    def __init__(self, dim: int, out: int):
        super().__init__()
        self.norm_final = nn.LayerNorm(dim, elementwise_affine=False, eps=1e-6)
        self.linear = nn.Linear(dim, out)
        self.adaLN_modulation = nn.Sequential(nn.SiLU(), nn.Linear(dim, 2 * dim))

    def forward(self, x, c):  # c [N, dim] (global) or [N, L, dim] (spatial)
        shift, scale = self.adaLN_modulation(c).chunk(2, dim=-1)
        if c.dim() == 2:
            shift, scale = shift[:, None], scale[:, None]
        return self.linear(modulate(self.norm_final(x), shift, scale))


class TorchCDiTDH(nn.Module):
    def __init__(
        self,
        in_dim: int = 768,
        grid: int = 16,
        hidden: int = 768,
        depth: int = 12,
        heads: int = 12,
        mlp_ratio: float = 4.0,
        context: int = 4,
        head_hidden: int = 2048,
        head_depth: int = 2,
        head_heads: int = 16,
        use_ddt_head: bool = True,
        fourier_dim: int = 256,
    ):
        super().__init__()
        self.in_dim, self.grid, self.context, self.use_ddt_head = in_dim, grid, context, use_ddt_head
        self.x_embedder = PatchEmbed1x1(in_dim, hidden)
        self.t_embedder = GaussianFourierEmbedder(hidden, fourier_dim)
        self.y_embedder = ActionEmbedder(hidden, fourier_dim)
        self.time_embedder = GaussianFourierEmbedder(hidden, fourier_dim)
        self.dyn_fuse = nn.Sequential(nn.SiLU(), nn.Linear(2 * hidden, hidden), nn.SiLU(), nn.Linear(hidden, hidden))
        self.dyn_gate = nn.Sequential(nn.SiLU(), nn.Linear(hidden, hidden))
        pe = np.broadcast_to(sincos_pos_embed_2d(hidden, grid), (context + 1, grid * grid, hidden))
        self.pos_embed = nn.Parameter(torch.from_numpy(pe.copy()), requires_grad=False)
        self.blocks = nn.ModuleList([CDiTBlock(hidden, heads, mlp_ratio) for _ in range(depth)])
        self.feat_rope = VisionRope(hidden // heads, grid)
        if use_ddt_head:
            self.x_embedder_head = PatchEmbed1x1(in_dim, head_hidden)
            self.head_projector = nn.Linear(hidden, head_hidden)
            self.head_cond_projector = nn.Linear(hidden, head_hidden)  # unused in forward
            self.final_cond_proj = nn.Linear(hidden, head_hidden)  # unused in forward
            self.head_blocks = nn.ModuleList([HeadBlock(head_hidden, head_heads, mlp_ratio) for _ in range(head_depth)])
            self.head_feat_rope = VisionRope(head_hidden // head_heads, grid)
            self.final_layer = FinalLayer(head_hidden, in_dim)
        else:
            self.final_layer = FinalLayer(hidden, in_dim)

    def condition(self, t, y, rel_t):
        """Learned gate (Eq. 3): c = t_emb + sigmoid(dyn_gate(t_emb)) * dyn_fuse([y_emb, span_emb])."""
        t_emb = self.t_embedder(t)
        c_dyn = self.dyn_fuse(torch.cat([self.y_embedder(y), self.time_embedder(rel_t)], dim=-1))
        return t_emb + torch.sigmoid(self.dyn_gate(t_emb)) * c_dyn, t_emb

    def forward(self, x_t, t, y, x_cond, rel_t):
        n = x_t.shape[0]
        x = self.x_embedder(x_t) + self.pos_embed[self.context]
        ctx = self.x_embedder(x_cond.flatten(0, 1)).unflatten(0, (n, self.context))
        ctx = (ctx + self.pos_embed[: self.context][None]).flatten(1, 2)
        c, t_emb = self.condition(t, y, rel_t)
        for block in self.blocks:
            x = block(x, c, ctx, self.feat_rope)
        if self.use_ddt_head:
            z = self.head_projector(F.silu(x + t_emb[:, None]))
            h = self.x_embedder_head(x_t)
            for block in self.head_blocks:
                h = block(h, z, self.head_feat_rope)
            out = self.final_layer(h, z)
        else:
            out = self.final_layer(x, c)
        return out.transpose(1, 2).reshape(n, self.in_dim, self.grid, self.grid)


def randomize_(model: nn.Module, seed: int = 0) -> nn.Module:
    """Fill every parameter (zero-initialised ones, ``W`` and ``pos_embed`` included) with random values.

    Weights get N(0, 1/fan_in) so activations keep unit scale; 1-D tensors (biases, norm weights,
    Fourier ``W``) and the MHA ``bias_k/v`` get their own ranges. RoPE buffers stay as computed.
    """
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for name, p in model.named_parameters():
            r = torch.randn(p.shape, generator=g)
            if name.endswith(".W"):
                p.copy_(r)
            elif re.search(r"norm\w*\.weight$", name):
                p.copy_(1 + 0.2 * r)
            elif p.dim() == 1 or name.endswith(("bias_k", "bias_v")) or name == "pos_embed":
                p.copy_(0.2 * r)
            else:
                fan_in = p[0].numel()
                p.copy_(r / math.sqrt(fan_in))
    return model
