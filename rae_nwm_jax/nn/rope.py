"""2D rotary position embedding (docs/protocol.md#transition-model; EVA ``VisionRotaryEmbeddingFast``, "lang" freqs).

For a head of width ``hd`` on a ``grid x grid`` token grid (row-major, positions 0..grid-1):
with ``half = hd // 2`` the frequencies are ``1 / theta^(arange(0, half, 2) / half)``, each repeated
twice (interleaved); channels ``[0, half)`` rotate with the token's row ``h``, channels
``[half, hd)`` with its column ``w``; adjacent pairs rotate as
``(x0, x1) -> (x0 cos - x1 sin, x1 cos + x0 sin)``.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np


def rope_2d_tables(grid: int, head_dim: int, theta: float = 1e4) -> tuple[np.ndarray, np.ndarray]:
    """``(cos, sin)``, each float32 ``[grid*grid, head_dim]`` (the reference's ``freqs_cos/sin`` buffers)."""
    if head_dim % 4:
        raise ValueError(f"2D RoPE needs a head dim divisible by 4 (two axes x pairs), got {head_dim}")
    half = head_dim // 2
    freqs = 1.0 / theta ** (np.arange(0, half, 2, dtype=np.float64) / half)  # [half/2]
    pos = np.arange(grid, dtype=np.float64)
    ang_1d = np.repeat(np.outer(pos, freqs), 2, axis=-1)  # [grid, half], interleaved pairs
    ang_h = np.broadcast_to(ang_1d[:, None, :], (grid, grid, half))
    ang_w = np.broadcast_to(ang_1d[None, :, :], (grid, grid, half))
    ang = np.concatenate([ang_h, ang_w], axis=-1).reshape(grid * grid, head_dim)
    return np.cos(ang).astype(np.float32), np.sin(ang).astype(np.float32)


def rotate_adjacent_pairs(x: jax.Array) -> jax.Array:
    """``(x0, x1, x2, x3, ...) -> (-x1, x0, -x3, x2, ...)`` over the last axis."""
    pairs = x.reshape(*x.shape[:-1], -1, 2)
    return jnp.stack([-pairs[..., 1], pairs[..., 0]], axis=-1).reshape(x.shape)


def apply_rope(x: jax.Array, cos: jax.Array, sin: jax.Array) -> jax.Array:
    """Rotate ``x`` ``[N, L, H, hd]`` by the ``[L, hd]`` tables; computed in float32, cast back."""
    x32 = x.astype(jnp.float32)
    cos, sin = cos[:, None, :], sin[:, None, :]
    return (x32 * cos + rotate_adjacent_pairs(x32) * sin).astype(x.dtype)
