"""Normalization layers (docs/protocol.md#transition-model): RMSNorm with a learned weight, affine-free LayerNorm.

Both compute in float32 whatever the input dtype; the dtype of the result is the policy's
(``nn.policy``, docs/protocol.md#precision): the input's without autocast, torch's under bf16 autocast.
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.policy import FLOAT32, Policy


class RMSNorm(nn.Module):
    """``x / sqrt(mean(x^2) + eps) * weight`` over the last axis; ``x`` is ``[..., D]``.

    The weight (torch key ``<name>.weight``) is float32 and starts at one.
    """

    eps: float = 1e-6
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        weight = self.param("weight", nn.initializers.ones, (x.shape[-1],), jnp.float32)
        x32 = x.astype(jnp.float32)
        normed = x32 * jax.lax.rsqrt(jnp.mean(x32 * x32, axis=-1, keepdims=True) + self.eps)
        return self.policy.rms_norm_result(normed, x, weight)


def layer_norm_no_affine(x: jax.Array, eps: float = 1e-6, policy: Policy = FLOAT32) -> jax.Array:
    """Plain LayerNorm over the last axis of ``[..., D]`` (``elementwise_affine=False``), in float32."""
    x32 = x.astype(jnp.float32)
    mean = jnp.mean(x32, axis=-1, keepdims=True)
    var = jnp.mean(jnp.square(x32 - mean), axis=-1, keepdims=True)
    return policy.layer_norm_result((x32 - mean) * jax.lax.rsqrt(var + eps), x)
