"""LPIPS v0.1 with the AlexNet backbone, in JAX (the lpips package's ``LPIPS(net="alex")``, eval
mode), usable inside ``jit`` (the planner's LPIPS score and the open-loop metric).

For images ``a, b [B, H, W, 3]`` in [0, 1]:

1. ``x = 2 x - 1`` (lpips's ``normalize=True``; the authors' ``evaluate.py`` does the same by hand);
2. scaling layer: ``(x - shift) / scale`` with shift ``(-.030, -.088, -.188)``, scale
   ``(.458, .448, .450)``;
3. torchvision AlexNet ``features`` read after each of its five ReLUs (64, 192, 384, 256, 256
   channels): conv 11/4 pad 2 -> ReLU | maxpool 3/2, conv 5 pad 2 -> ReLU | maxpool 3/2, conv 3
   pad 1 -> ReLU | conv 3 -> ReLU | conv 3 -> ReLU;
4. per layer and position, features divided by their channel L2 norm plus ``1e-10``;
5. squared difference, a bias-free 1x1 conv to one channel (``lin{k}``, weights ``[C_k]``), mean
   over positions; the five layers summed -> ``[B]``.

Dropout in the ``lin`` layers is inactive in eval mode. Weights come from
``torch_weights.load_lpips`` (torchvision's AlexNet file + lpips's ``weights/v0.1/alex.pth``).
"""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

CHANNELS = (64, 192, 384, 256, 256)
SHIFT = (-0.030, -0.088, -0.188)  # lpips ScalingLayer buffers
SCALE = (0.458, 0.448, 0.450)
NORM_EPS = 1e-10  # lpips.normalize_tensor
_HI = jax.lax.Precision.HIGHEST


class AlexNetFeatures(nn.Module):
    """torchvision AlexNet ``features`` up to the last ReLU: ``x [B, H, W, 3]`` -> the five ReLU
    outputs ``[B, h_k, w_k, C_k]``. Conv names ``features_<i>`` are torchvision's ``features.<i>``."""

    @nn.compact
    def __call__(self, x):
        def conv(i, c, k, stride=1, pad=1):
            return nn.Conv(c, (k, k), strides=stride, padding=[(pad, pad)] * 2, precision=_HI, name=f"features_{i}")

        pool = lambda h: nn.max_pool(h, (3, 3), strides=(2, 2))  # noqa: E731
        r1 = nn.relu(conv(0, 64, 11, stride=4, pad=2)(x))
        r2 = nn.relu(conv(3, 192, 5, pad=2)(pool(r1)))
        r3 = nn.relu(conv(6, 384, 3)(pool(r2)))
        r4 = nn.relu(conv(8, 256, 3)(r3))
        r5 = nn.relu(conv(10, 256, 3)(r4))
        return r1, r2, r3, r4, r5


def _unit_channels(f):
    return f / (jnp.sqrt(jnp.sum(f * f, axis=-1, keepdims=True)) + NORM_EPS)


def lpips_features(params, images: jnp.ndarray):
    """The five unit-normalized AlexNet taps of ``images [B, H, W, 3]`` in [0, 1]."""
    x = (2 * images.astype(jnp.float32) - 1 - jnp.asarray(SHIFT)) / jnp.asarray(SCALE)
    return [_unit_channels(f) for f in AlexNetFeatures().apply({"params": params["alexnet"]}, x)]


def lpips_distance(params, a: jnp.ndarray, b: jnp.ndarray) -> jnp.ndarray:
    """LPIPS v0.1 (AlexNet) between ``a`` and ``b`` ``[B, H, W, 3]`` in [0, 1] -> ``[B]`` (lower =
    closer). ``params`` from ``torch_weights.load_lpips``; pure, so it can be jitted or called
    inside a jitted planner (pass ``params`` as an argument)."""
    fa, fb = lpips_features(params, a), lpips_features(params, b)
    total = 0.0
    for w, xa, xb in zip(params["lin"], fa, fb):
        d = jnp.einsum("bhwc,c->bhw", (xa - xb) ** 2, w, precision=_HI)
        total = total + jnp.mean(d, axis=(1, 2))
    return total
