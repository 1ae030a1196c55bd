"""SwiGLU feed-forward (docs/protocol.md#transition-model): ``w3(silu(a) * b)`` with ``[a, b] = w12(x)``."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.init import linear_init
from rae_nwm_jax.nn.policy import FLOAT32, Policy


def swiglu_hidden(dim: int, mlp_ratio: float) -> int:
    """Hidden width ``int(2 * int(dim * mlp_ratio) / 3)``: 2048 for 768 x 4, 5461 for 2048 x 4."""
    return int(2 * int(dim * mlp_ratio) / 3)


class SwiGLU(nn.Module):
    """``[..., D] -> [..., D]``; params ``w12`` (D -> 2H) and ``w3`` (H -> D), both with bias.

    ``w12`` reads a residual stream, which the authors' torch holds as a strided view, ``w3`` a fresh
    product: torch rounds their bias additions differently under autocast (``Policy.linear``).
    """

    hidden: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        w12 = Dense(2 * self.hidden, self.policy, name="w12", torch_layer="strided_linear", **linear_init())
        a, b = jnp.split(w12(x), 2, axis=-1)
        return Dense(x.shape[-1], self.policy, name="w3", **linear_init())(self.policy.act(nn.silu, a) * b)
