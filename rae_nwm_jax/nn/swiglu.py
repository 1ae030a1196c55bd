"""SwiGLU feed-forward (docs/protocol.md#transition-model): ``w3(silu(a) * b)`` with ``[a, b] = w12(x)``."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.init import linear_init


def swiglu_hidden(dim: int, mlp_ratio: float) -> int:
    """Hidden width ``int(2 * int(dim * mlp_ratio) / 3)``: 2048 for 768 x 4, 5461 for 2048 x 4."""
    return int(2 * int(dim * mlp_ratio) / 3)


class SwiGLU(nn.Module):
    """``[..., D] -> [..., D]``; params ``w12`` (D -> 2H) and ``w3`` (H -> D), both with bias."""

    hidden: int
    dtype: jnp.dtype = jnp.float32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        a, b = jnp.split(nn.Dense(2 * self.hidden, dtype=self.dtype, name="w12", **linear_init())(x), 2, axis=-1)
        return nn.Dense(x.shape[-1], dtype=self.dtype, name="w3", **linear_init())(nn.silu(a) * b)
