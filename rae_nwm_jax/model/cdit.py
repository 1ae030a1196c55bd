"""CDiT backbone pieces (docs/protocol.md#transition-model): the per-token embedder and the conditioned block."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.adaln import modulate
from rae_nwm_jax.nn.attention import CrossAttention, SelfAttention
from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.init import linear_init, zero_init
from rae_nwm_jax.nn.norms import RMSNorm
from rae_nwm_jax.nn.policy import FLOAT32, Policy
from rae_nwm_jax.nn.swiglu import SwiGLU

# Order of the backbone's 11 adaLN chunks (torch ``adaLN_modulation(c).chunk(11, dim=1)``).
BLOCK_CHUNKS = (
    "shift_msa", "scale_msa", "gate_msa",
    "shift_ca_xcond", "scale_ca_xcond",
    "shift_ca_x", "scale_ca_x", "gate_ca_x",
    "shift_mlp", "scale_mlp", "gate_mlp",
)  # fmt: skip


class TokenEmbedder(nn.Module):
    """Per-token linear ``[..., D_in] -> [..., features]`` (torch: a 1x1 conv ``<name>.proj``)."""

    features: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        return Dense(self.features, self.policy, name="proj", torch_layer="conv", **linear_init())(x)


class CDiTBlock(nn.Module):
    """One backbone block: adaLN-Zero self-attention, cross-attention to the context, SwiGLU.

    ``x [N, L, D]`` target tokens, ``c [N, D]`` global condition, ``ctx [N, C*L, D]`` embedded context
    tokens (the same raw input for every block), ``rope`` tables ``[L, D/heads]`` -> ``[N, L, D]``.
    """

    heads: int
    mlp_hidden: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, c: jax.Array, ctx: jax.Array, rope: tuple[jax.Array, jax.Array]) -> jax.Array:
        dim, p = x.shape[-1], self.policy
        mod = Dense(len(BLOCK_CHUNKS) * dim, p, name="adaLN_modulation_1", **zero_init())(p.act(nn.silu, c))
        m = dict(zip(BLOCK_CHUNKS, jnp.split(mod[:, None, :], len(BLOCK_CHUNKS), axis=-1)))

        h = modulate(RMSNorm(policy=p, name="norm1")(x), m["shift_msa"], m["scale_msa"])
        x = x + m["gate_msa"] * SelfAttention(self.heads, p, self.kernels, name="attn")(h, rope)

        ctx = modulate(RMSNorm(policy=p, name="norm_cond")(ctx), m["shift_ca_xcond"], m["scale_ca_xcond"])
        h = modulate(RMSNorm(policy=p, name="norm2")(x), m["shift_ca_x"], m["scale_ca_x"])
        x = x + m["gate_ca_x"] * CrossAttention(self.heads, p, self.kernels, name="cttn")(h, ctx)

        h = modulate(RMSNorm(policy=p, name="norm3")(x), m["shift_mlp"], m["scale_mlp"])
        return x + m["gate_mlp"] * SwiGLU(self.mlp_hidden, p, name="mlp")(h)
