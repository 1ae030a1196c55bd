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
            "or compute them for this size with `rae-nwm stats --image-size`."
        )
    return einops.rearrange(stat, "d h w -> (h w) d")


def normalize(z: jnp.ndarray, mean: jnp.ndarray, var: jnp.ndarray, eps: float = RAE_EPS) -> jnp.ndarray:
    """RAE latent normalization ``z' = (z - mean) / sqrt(var + eps)``; z ``[B, L, D]``, mean/var ``[L|1, D]``."""
    return (z - mean) / jnp.sqrt(var + eps)


def denormalize(z: jnp.ndarray, mean: jnp.ndarray, var: jnp.ndarray, eps: float = RAE_EPS) -> jnp.ndarray:
    """Inverse of ``normalize``: ``z = z' * sqrt(var + eps) + mean``."""
    return z * jnp.sqrt(var + eps) + mean


class StatsAccumulator:
    """Per-element (token position x channel) mean and population variance of un-normalized tokens
    ``[B, L, D]``, in one streaming pass over batches, in float64.

    Welford's update merged batch by batch (Chan, Golub and LeVeque's pairwise formula): a batch of
    ``n_b`` tokens with mean ``m_b`` and sum of squared deviations ``M2_b`` (both taken within the
    batch, float64) joins the running ``(n_a, m_a, M2_a)`` as

        n = n_a + n_b,   d = m_b - m_a,   m = m_a + d n_b / n,   M2 = M2_a + M2_b + d^2 n_a n_b / n,

    and ``var = M2 / n`` (ddof 0, as numpy's ``var`` and the authors' ``stat.pt``). Not running sums of
    ``x`` and ``x^2``: their ``E[x^2] - E[x]^2`` subtracts two numbers of size ``mean^2`` and so loses
    ``(mean / std)^2`` of float64's precision on a channel whose mean is large next to its spread, which
    the merge never forms; and, unlike a second pass, each token is seen once, so the frames are encoded
    once and never stored. The result depends on the batching only at float64 rounding.
    """

    def __init__(self):
        self.count = 0
        self.mean: np.ndarray | None = None
        self.m2: np.ndarray | None = None

    def update(self, tokens) -> None:
        """Add tokens ``[B, L, D]`` (B may be 0); every batch must have the first one's ``[L, D]``."""
        z = np.asarray(tokens, np.float64)
        if z.ndim != 3 or (self.mean is not None and z.shape[1:] != self.mean.shape):
            want = "[B, L, D]" if self.mean is None else f"[B, {self.mean.shape[0]}, {self.mean.shape[1]}]"
            raise InvalidInputError(f"latent statistics: expected tokens {want}, got {z.shape}")
        n_b = z.shape[0]
        if n_b == 0:
            return
        mean_b = z.mean(0)
        m2_b = np.square(z - mean_b).sum(0)
        if self.mean is None:
            self.count, self.mean, self.m2 = n_b, mean_b, m2_b
            return
        n = self.count + n_b
        delta = mean_b - self.mean
        self.mean = self.mean + delta * (n_b / n)
        self.m2 = self.m2 + m2_b + np.square(delta) * (self.count * n_b / n)
        self.count = n

    def result(self, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
        """``(mean, var)`` float32 in the authors' ``[D, h, w]`` layout (``L = h*w`` row-major)."""
        if self.count == 0:
            raise InvalidInputError("latent statistics: no tokens were given")
        if self.mean.shape[0] != grid[0] * grid[1]:
            raise InvalidInputError(f"latent statistics: {self.mean.shape[0]} tokens per frame are not a "
                                    f"{grid[0]}x{grid[1]} grid")
        as_authors = lambda a: einops.rearrange(a, "(h w) d -> d h w", h=grid[0], w=grid[1]).astype(np.float32)
        return as_authors(self.mean), as_authors(self.m2 / self.count)


def compute_stats(token_batches, grid: tuple[int, int]) -> tuple[np.ndarray, np.ndarray]:
    """Per-element mean and (population) variance of tokens, returned in the authors' ``[D, h, w]`` layout.

    ``token_batches`` yields un-normalized tokens ``[B, L, D]`` with ``L = h*w``, accumulated by
    :class:`StatsAccumulator` (float64, one pass). ``rae-nwm stats`` computes them from an encoder and a
    data root's frames (``runners.data.run_stats``).
    """
    acc = StatsAccumulator()
    for z in token_batches:
        z = np.asarray(z)
        if z.ndim != 3 or z.shape[1] != grid[0] * grid[1]:
            raise InvalidInputError(f"compute_stats: expected tokens [B, {grid[0] * grid[1]}, D], got {z.shape}")
        acc.update(z)
    if acc.count == 0:
        raise InvalidInputError("compute_stats: no tokens were given")
    return acc.result(grid)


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
