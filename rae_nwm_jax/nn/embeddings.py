"""Fixed embeddings: the MAE 2D sin-cos table (docs/protocol.md#transition-model) and the Gaussian
Fourier embedding (docs/protocol.md#dynamics-conditioning)."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.init import embedder_init
from rae_nwm_jax.nn.policy import FLOAT32, Policy


def sincos_1d(dim: int, pos: np.ndarray) -> np.ndarray:
    """``[M] -> [M, dim]``: ``concat(sin(pos*omega), cos(pos*omega))``, ``omega_i = 1/10000^(2i/dim)``."""
    if dim % 2:
        raise ValueError(f"sin-cos embedding width must be even, got {dim}")
    omega = 1.0 / 10000 ** (np.arange(dim // 2, dtype=np.float64) / (dim / 2.0))
    out = np.outer(pos.reshape(-1).astype(np.float64), omega)
    return np.concatenate([np.sin(out), np.cos(out)], axis=1)


def sincos_2d_table(dim: int, grid: int) -> np.ndarray:
    """MAE's 2D sin-cos table, float32 ``[grid*grid, dim]`` for row-major (h, w) tokens.

    As in MAE's ``get_2d_sincos_pos_embed`` (``meshgrid(w, h)``): channels ``[0, dim/2)`` encode the
    column ``w``, channels ``[dim/2, dim)`` the row ``h``.
    """
    if dim % 4:
        raise ValueError(f"2D sin-cos embedding width must be divisible by 4, got {dim}")
    grid_w, grid_h = np.meshgrid(np.arange(grid), np.arange(grid))  # each [h, w]
    emb = np.concatenate([sincos_1d(dim // 2, grid_w), sincos_1d(dim // 2, grid_h)], axis=1)
    return emb.astype(np.float32)


def gaussian_fourier_features(s: jax.Array, w: jax.Array) -> jax.Array:
    """``[N] x [F] -> [N, 2F]``: ``[sin(2 pi s W), cos(2 pi s W)]`` (sin first), in float32."""
    proj = 2 * jnp.pi * s.astype(jnp.float32)[:, None] * w[None, :]
    return jnp.concatenate([jnp.sin(proj), jnp.cos(proj)], axis=-1)


class GaussianFourierEmbedder(nn.Module):
    """Scalar ``[N] -> [N, hidden]``: Gaussian Fourier features -> Linear -> SiLU -> Linear.

    ``W`` ~ N(0, 1) of width ``fourier_dim`` lives in the ``constants`` collection (torch key
    ``<name>.W``), so an optimizer over ``params`` never sees it. The MLP is ``mlp_0``, ``mlp_2``
    (torch ``mlp.0``, ``mlp.2``), initialized N(0, 0.02).
    """

    hidden: int
    fourier_dim: int = 256
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, s: jax.Array) -> jax.Array:
        w = self.variable(
            "constants", "W", lambda: jax.random.normal(self.make_rng("params"), (self.fourier_dim,), jnp.float32)
        ).value
        h = Dense(self.hidden, self.policy, name="mlp_0", **embedder_init())(gaussian_fourier_features(s, w))
        return Dense(self.hidden, self.policy, name="mlp_2", **embedder_init())(self.policy.act(nn.silu, h))
