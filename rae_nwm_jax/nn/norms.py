"""Normalization layers (docs/protocol.md#transition-model): RMSNorm with a learned weight, affine-free LayerNorm.

Both compute in float32 whatever the input dtype and cast the result back, as the reference does
under bf16 autocast.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp


class RMSNorm(nn.Module):
    """``x / sqrt(mean(x^2) + eps) * weight`` over the last axis; ``x`` is ``[..., D]``.

    The weight (torch key ``<name>.weight``) is float32 and starts at one.
    """

    eps: float = 1e-6

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return (normed * weight).astype(x.dtype)


def layer_norm_no_affine(x: jax.Array, eps: float = 1e-6) -> jax.Array:
    """Plain LayerNorm over the last axis of ``[..., D]`` (``elementwise_affine=False``), in float32."""
    x32 = x.astype(jnp.float32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    return ((x32 - mean) * jax.lax.rsqrt(var + eps)).astype(x.dtype)
