"""DDT head (docs/protocol.md#ddt-head): spatial (per-token) adaLN blocks and the final layer.

The head re-embeds the raw noisy input and is conditioned per token by
``z_head = head_projector(silu(backbone_out + t_emb))``; it has no cross-attention.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.adaln import modulate
from rae_nwm_jax.nn.attention import SelfAttention
from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.init import zero_init
from rae_nwm_jax.nn.norms import RMSNorm, layer_norm_no_affine
from rae_nwm_jax.nn.policy import FLOAT32, Policy
from rae_nwm_jax.nn.swiglu import SwiGLU


class HeadBlock(nn.Module):
    """``h [N, L, Dh]`` conditioned per token by ``z [N, L, Dh]``; 6 adaLN chunks
    (shift, scale, gate for attention, then for the MLP) -> ``[N, L, Dh]``."""

    heads: int
    mlp_hidden: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, h: jax.Array, z: jax.Array, rope: tuple[jax.Array, jax.Array]) -> jax.Array:
        dim, p = h.shape[-1], self.policy
        mod = Dense(6 * dim, p, name="adaLN_modulation_1", **zero_init())(p.act(nn.silu, z))
        shift_msa, scale_msa, gate_msa, shift_mlp, scale_mlp, gate_mlp = jnp.split(mod, 6, axis=-1)
        a = modulate(RMSNorm(policy=p, name="norm1")(h), shift_msa, scale_msa)
        h = h + gate_msa * SelfAttention(self.heads, p, self.kernels, name="attn")(a, rope)
        a = modulate(RMSNorm(policy=p, name="norm2")(h), shift_mlp, scale_mlp)
        return h + gate_mlp * SwiGLU(self.mlp_hidden, p, name="mlp")(a)


class FinalLayer(nn.Module):
    """``linear(modulate(LN(h), shift, scale))`` with ``shift, scale = adaLN_modulation_1(silu(cond))``.

    ``h [N, L, Dh]``; ``cond`` is per token ``[N, L, Dh]`` (DDT head) or global ``[N, 1, Dh]``
    (no-head ablation) -> ``[N, L, out_dim]``. Both linears start at zero.
    """

    out_dim: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, h: jax.Array, cond: jax.Array) -> jax.Array:
        p = self.policy
        mod = Dense(2 * h.shape[-1], p, name="adaLN_modulation_1", **zero_init())(p.act(nn.silu, cond))
        shift, scale = jnp.split(mod, 2, axis=-1)
        h = modulate(layer_norm_no_affine(h, 1e-6, p), shift, scale)
        return Dense(self.out_dim, p, name="linear", **zero_init())(h)
