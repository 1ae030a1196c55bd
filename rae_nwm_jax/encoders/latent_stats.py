"""RAE latent normalization statistics (docs/protocol.md#latent-normalization).

The authors ship ``stat.pt = {"mean": [D, h, w], "var": [D, h, w]}`` (channels-first, ``mean`` may be
absent and then means 0). Files in this module keep that on-disk layout; ``to_token_layout`` turns a
statistic into the channels-last token layout ``[L, D]`` (``L = h*w`` row-major) or ``[1, D]`` for a
per-channel statistic, so it broadcasts against tokens ``[B, L, D]``.
"""

from __future__ import annotations

import re
from pathlib import Path

import einops
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

RAE_EPS = 1e-5


def load_stats(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """Read ``(mean, var)`` in the authors' layout from a ``stat.pt``-style torch file or an ``.npz``.

    A missing ``mean`` is returned as zeros shaped like ``var``. Leading singleton axes (``[1, D, h, w]``)
    are dropped.
    """
    path = Path(path)
    if not path.is_file():
        raise InputFileNotFoundError(f"latent statistics file {path} does not exist")
    if path.suffix == ".npz":
        with np.load(path) as f:
            stats = {k: np.asarray(f[k]) for k in f.files}
    else:
        stats = _load_torch_stats(path)
    if "var" not in stats:
        raise InvalidInputError(f"latent statistics file {path} has no 'var' entry (found: {sorted(stats)})")
    var = _squeeze_leading(np.asarray(stats["var"], np.float32))
    mean = stats.get("mean")
    mean = np.zeros_like(var) if mean is None else _squeeze_leading(np.asarray(mean, np.float32))
    if mean.shape != var.shape:
        raise InvalidInputError(f"latent statistics file {path}: mean {mean.shape} and var {var.shape} differ in shape")
    if np.any(var < 0) or not np.all(np.isfinite(var)):
        raise InvalidInputError(f"latent statistics file {path}: var must be finite and non-negative")
    return mean, var


def save_stats(path: str | Path, mean: np.ndarray, var: np.ndarray) -> None:
    """Write ``(mean, var)`` (authors' layout, e.g. ``[D, h, w]``) to an ``.npz`` that ``load_stats`` reads."""
    np.savez(Path(path), mean=np.asarray(mean, np.float32), var=np.asarray(var, np.float32))


def to_token_layout(stat: np.ndarray, grid: tuple[int, int], dim: int) -> np.ndarray:
    """Authors' layout ``[D, h, w]`` (or per-channel ``[D]`` / ``[D, 1, 1]``) -> ``[L, D]`` (or ``[1, D]``)."""
    h, w = grid
    if stat.shape in ((dim,), (dim, 1, 1)):
        return stat.reshape(1, dim)
    if stat.shape != (dim, h, w):
        raise InvalidInputError(
            f"latent statistics have shape {stat.shape}, but the encoder gives a {h}x{w} grid of {dim} channels: "
            f"expected ({dim}, {h}, {w}) or ({dim},). Encode at the image size the statistics were computed at, "
            "or recompute them with compute_stats."
        )
    return einops.rearrange(stat, "d h w -> (h w) d")


def normalize(z: jnp.ndarray, mean: jnp.ndarray, var: jnp.ndarray, eps: float = RAE_EPS) -> jnp.ndarray:
    """RAE latent normalization ``z' = (z - mean) / sqrt(var + eps)``; z ``[B, L, D]``, mean/var ``[L|1, D]``."""
    return (z - mean) / jnp.sqrt(var + eps)


def denormalize(z: jnp.ndarray, mean: jnp.ndarray, var: jnp.ndarray, eps: float = RAE_EPS) -> jnp.ndarray:
    """Inverse of ``normalize``: ``z = z' * sqrt(var + eps) + mean``."""
    return z * jnp.sqrt(var + eps) + mean


def compute_stats(token_batches, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per-element mean and (population) variance of tokens, returned in the authors' ``[D, h, w]`` layout.

    ``token_batches`` yields un-normalized tokens ``[B, L, D]`` with ``L = h*w``; sums are kept in
    float64 so the result does not depend on how the data was batched.
    """
    count, total, total_sq = 0, None, None
    for z in token_batches:
        z = np.asarray(z, np.float64)
        if z.ndim != 3 or z.shape[1] != grid[0] * grid[1]:
            raise InvalidInputError(f"compute_stats: expected tokens [B, {grid[0] * grid[1]}, D], got {z.shape}")
        total = z.sum(0) if total is None else total + z.sum(0)
        total_sq = (z * z).sum(0) if total_sq is None else total_sq + (z * z).sum(0)
        count += z.shape[0]
    if count == 0:
        raise InvalidInputError("compute_stats: no tokens were given")
    mean = total / count
    var = np.maximum(total_sq / count - mean * mean, 0.0)
    as_authors = lambda a: einops.rearrange(a, "(h w) d -> d h w", h=grid[0], w=grid[1]).astype(np.float32)
    return as_authors(mean), as_authors(var)


def _squeeze_leading(a: np.ndarray) -> np.ndarray:
    while a.ndim > 1 and a.shape[0] == 1:
        a = a[0]
    return a


def _load_torch_stats(path: Path) -> dict:
    """A ``stat.pt`` read with torch's weights-only unpickler (tensors and plain containers): a file that
    needs more (numpy arrays, other classes) is refused, as unpickling it could run code."""
    try:
        import torch  # noqa: F401
    except ImportError as e:
        raise InvalidInputError(
            f"reading {path} needs torch (pip install torch), or save the statistics as .npz with keys mean, var"
        ) from e
    from rae_nwm_jax.torch_io import UntrustedCheckpointError, load_torch_file

    try:
        stats = load_torch_file(path, "latent statistics")
    except UntrustedCheckpointError as e:
        needs = re.search(r"GLOBAL ([\w.]+)", e.reason)
        raise InvalidInputError(
            f"latent statistics {path}: refused to open it: it holds Python objects beyond tensors and plain "
            f"containers{f' ({needs.group(1)})' if needs else ''}, and unpickling those can run code. The statistics "
            "must be a stat.pt of tensors ({'mean': tensor, 'var': tensor}, as the authors ship it) or an .npz with "
            "arrays mean and var: re-save this file as one of those from Python you trust, e.g. with "
            "rae_nwm_jax.encoders.latent_stats.save_stats"
        ) from None
    if not isinstance(stats, dict):
        raise InvalidInputError(f"latent statistics {path} hold a {type(stats).__name__}, expected a dict with mean, var")
    return {k: v.float().numpy() for k, v in stats.items() if v is not None and hasattr(v, "numpy")}
