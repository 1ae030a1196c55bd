"""Linear and patch-convolution layers that compute as a ``Policy`` says (``nn.policy``,
docs/protocol.md#precision).

Their parameters are ``flax.linen.Dense``'s and ``flax.linen.Conv``'s (float32 ``kernel`` then
``bias``, created in that order, so the same names and the same initial values), which is why
checkpoints and converters do not see the policy.
"""

from __future__ import annotations

from collections.abc import Callable

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.policy import FLOAT32, Policy


class Dense(nn.Module):
    """``[..., in] -> [..., features]``: ``policy.linear`` with params ``kernel [in, features]``, ``bias``.

    ``torch_layer``: how the authors' torch computes this layer (``nn.policy.TORCH_LAYERS``: a linear
    layer, one reading a non-contiguous input, a 1x1 convolution), which decides where autocast
    rounds its bias (``Policy.linear``).
    """

    features: int
    policy: Policy = FLOAT32
    use_bias: bool = True
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros
    torch_layer: str = "linear"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        kernel = self.param("kernel", self.kernel_init, (x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", self.bias_init, (self.features,), jnp.float32) if self.use_bias else None
        return self.policy.linear(x, kernel, bias, self.torch_layer)


class PatchConv(nn.Module):
    """Non-overlapping ``patch x patch`` convolution (stride = kernel size, no padding) on ``[B, H, W, C]``
    -> ``[B, H/patch, W/patch, features]``: ``policy.conv`` with params ``kernel [p, p, C, features]``, ``bias``."""

    features: int
    patch: int
    policy: Policy = FLOAT32
    kernel_init: Callable = nn.initializers.lecun_normal()
    bias_init: Callable = nn.initializers.zeros

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.patch
        kernel = self.param("kernel", self.kernel_init, (p, p, x.shape[-1], self.features), jnp.float32)
        bias = self.param("bias", self.bias_init, (self.features,), jnp.float32)
        return self.policy.conv(x, kernel, bias, (p, p))
