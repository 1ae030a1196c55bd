"""Bicubic resampling exactly as torch ``F.interpolate(mode="bicubic", align_corners=False)``,
with and without antialias: for images (the encoder's 224 px input) and for the ViT's position
embeddings at other grid sizes. Separable: one ``[out, in]`` weight matrix per axis."""

from __future__ import annotations

import functools

import einops
import jax
import jax.numpy as jnp
import numpy as np

def _keys_cubic(x: np.ndarray, a: float) -> np.ndarray:
    """Keys' cubic convolution kernel with parameter ``a`` (torch: -0.75 plain, -0.5 with antialias)."""
    x = np.abs(x)
    near = ((a + 2) * x - (a + 3)) * x * x + 1
    far = ((a * x - 5 * a) * x + 8 * a) * x - 4 * a
    return np.where(x <= 1, near, np.where(x < 2, far, 0.0))


@functools.lru_cache(maxsize=64)
def bicubic_matrix(in_size: int, out_size: int, step: float | None = None) -> np.ndarray:
    """``[out, in]`` weights of torch bicubic resizing without antialias.

    Half-pixel centres (``src = (i + 0.5) * step - 0.5``), four taps, Keys a=-0.75, indices
    clamped at the borders. ``step`` is ``in / out`` when torch is given an output size; when it is
    given a ``scale_factor`` instead, torch samples at ``step = 1 / scale_factor`` (which differs
    from ``in / out`` when the factor is not exactly ``out / in``, e.g. torch.hub DINOv2's
    ``(16 + 0.1) / 37``).
    """
    # Positions as torch's CPU kernel gets them (float32 step, one fused multiply-add): other
    # roundings move weights by ~1e-5 at a few hundred pixels.
    scale = np.float32(in_size / out_size if step is None else step)
    src = (np.float64(scale) * (np.arange(out_size) + 0.5) - 0.5).astype(np.float32)
    base = np.floor(src)
    t = src - base
    m = np.zeros((out_size, in_size), np.float32)
    rows = np.arange(out_size)
    for tap in range(-1, 3):
        idx = np.clip(base + tap, 0, in_size - 1).astype(int)
        np.add.at(m, (rows, idx), _keys_cubic(t - np.float32(tap), np.float32(-0.75)))
    return m


@functools.lru_cache(maxsize=64)
def bicubic_antialias_matrix(in_size: int, out_size: int) -> np.ndarray:
    """``[out, in]`` weights of torch bicubic resizing with ``antialias=True``.

    PIL-style: Keys a=-0.5 stretched by the downscale factor, window cut at the borders and the
    weights of each output renormalized to sum to one.
    """
    f = np.float32  # torch's arithmetic; float64 moves weights by ~1e-5 at a few hundred pixels
    scale = f(in_size / out_size)
    support = f(2) * scale if scale >= 1 else f(2)
    inv = f(1) / scale if scale >= 1 else f(1)
    m = np.zeros((out_size, in_size), np.float32)
    for i in range(out_size):
        centre = scale * (f(i) + f(0.5))
        lo = max(int(centre - support + f(0.5)), 0)
        hi = min(int(centre + support + f(0.5)), in_size)
        w = _keys_cubic((np.arange(lo, hi, dtype=f) - centre + f(0.5)) * inv, f(-0.5)).astype(f)
        m[i, lo:hi] = w / w.sum() if w.sum() != 0 else w
    return m


def resize_bicubic(x: jnp.ndarray, size: tuple[int, int], antialias: bool = False) -> jnp.ndarray:
    """Resize ``x [B, H, W, C]`` to ``[B, h, w, C]`` exactly as torch bicubic (align_corners=False)."""
    _, H, W, _ = x.shape
    matrix = bicubic_antialias_matrix if antialias else bicubic_matrix
    mh, mw = jnp.asarray(matrix(H, size[0])), jnp.asarray(matrix(W, size[1]))
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,bhwc->bowc", mh, x, precision=hi)
    return jnp.einsum("pw,bowc->bopc", mw, x, precision=hi)


def resample_position_embeddings(
    pos: jnp.ndarray, grid: tuple[int, int], antialias: bool, offset: float | None = None
) -> jnp.ndarray:
    """Position table ``[1, 1+g*g, D]`` -> ``[1, 1+h*w, D]`` for a ``grid = (h, w)`` patch grid.

    The CLS row is kept, the patch rows are resized bicubically in float32, and the table is used as
    is when ``(h, w) == (g, g)``. ``offset=None``: as transformers' DINOv2 (torch ``interpolate`` to
    the grid's size, with ``antialias``). ``offset=0.1``: as facebookresearch/dinov2's
    ``interpolate_pos_encoding`` (the ``torch.hub`` models): torch is given the scale factor
    ``(h + offset) / g`` (per axis) instead of a size, so it samples every ``g / (h + offset)``
    rows (up to ~0.2 cells from transformers' at the last row for 37 -> 16), without antialias
    (docs/protocol.md#image-dino).
    """
    g = int(round((pos.shape[1] - 1) ** 0.5))
    if tuple(grid) == (g, g):
        return pos
    patch = einops.rearrange(pos[:, 1:].astype(jnp.float32), "1 (h w) d -> 1 h w d", h=g, w=g)
    if offset is None:
        patch = resize_bicubic(patch, grid, antialias=antialias)
    else:  # torch computes 1 / scale_factor in double and samples with it in float32
        mh, mw = (jnp.asarray(bicubic_matrix(g, n, 1.0 / ((n + offset) / g))) for n in grid)
        hi = jax.lax.Precision.HIGHEST
        patch = jnp.einsum("pw,bowc->bopc", mw, jnp.einsum("oh,bhwc->bowc", mh, patch, precision=hi), precision=hi)
    patch = patch.astype(pos.dtype)
    return jnp.concatenate([pos[:, :1], einops.rearrange(patch, "1 h w d -> 1 (h w) d")], axis=1)
