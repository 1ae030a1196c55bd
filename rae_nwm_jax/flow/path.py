"""Flow matching (paper Eq. 5, docs/protocol.md#flow-matching) and the DINO-Reg objective (supplement C).

Tokens are channels-last: targets ``x [N, L, D]``, context ``x_cond [N, C, L, D]``, actions
``y [N, 3]``, horizons ``rel_t [N]``. Flow time ``t`` runs from 0 (data) to 1 (noise).

The network is an abstract ``apply_fn(variables, x_t, t, y, x_cond, rel_t) -> [N, L, D]`` (e.g.
``CDiTDH(cfg).apply``), so the losses work with any model or stub of that signature.
"""

from __future__ import annotations

import math
from typing import Callable

import jax
import jax.numpy as jnp

ApplyFn = Callable[..., jax.Array]

# Training times are drawn from [0, T_MAX) so the path never reaches pure noise (reference code).
T_MAX = 0.999
# The shift is 1 for a 4096-dimensional latent (e.g. 16x16x16 SD-VAE); docs/protocol.md#time-grid.
SHIFT_BASE_DIM = 4096


def interpolate(x, eps, t):
    """Eq. 5 path: ``x_t = (1 - t) x + t eps``; ``x, eps [N, L, D]``, ``t [N]``."""
    t = t.reshape(t.shape + (1,) * (x.ndim - 1))
    return (1.0 - t) * x + t * eps


def target_velocity(x, eps):
    """Eq. 5 regression target ``u = d x_t / dt = eps - x``; ``[N, L, D]``."""
    return eps - x


def mse(pred, target):
    """Plain MSE: mean over each sample's token tensor, then over the batch (docs/protocol.md#flow-matching)."""
    per_sample = jnp.mean(jnp.square(pred - target), axis=tuple(range(1, pred.ndim)))
    return jnp.mean(per_sample)


def shift_factor(num_tokens: int, dim: int) -> float:
    """Dimension-dependent shift ``s = sqrt(L * D / 4096)`` (sqrt(48) for 256 tokens x 768)."""
    return math.sqrt(num_tokens * dim / SHIFT_BASE_DIM)


def shift_time(u, shift):
    """Time shift ``t = s u / (1 + (s - 1) u)``: monotone on [0, 1], fixes 0 and 1, s > 1 moves
    mass toward noise (docs/protocol.md#time-grid)."""
    return shift * u / (1.0 + (shift - 1.0) * u)


def sample_time(key, n: int, shift: float, method: str = "uniform", loc: float = 0.0, scale: float = 1.0):
    """Training flow times ``t [n]``: ``u`` then ``shift_time(u)`` (docs/protocol.md#flow-matching).

    ``method="uniform"``: ``u ~ U[0, 0.999)`` (reference code). ``method="logit_normal"``:
    ``u = sigmoid(z)``, ``z ~ N(loc, scale^2)`` truncated so that ``u`` lies in ``[0, 0.999]`` (the
    authors' ``truncated_logitnormal_sample``: inverse-CDF sampling of the truncated normal).
    """
    if method == "uniform":
        u = jax.random.uniform(key, (n,), maxval=T_MAX)
    elif method == "logit_normal":
        from jax.scipy.special import logit, ndtr, ndtri

        top = ndtr((logit(T_MAX) - loc) / scale)  # the lower bound 0 is logit -inf, CDF 0
        z = loc + scale * ndtri(top * jax.random.uniform(key, (n,)))
        u = jnp.clip(jax.nn.sigmoid(z), 0.0, T_MAX)
    else:
        raise ValueError(f"time sampling method must be 'uniform' or 'logit_normal', got {method!r}")
    return shift_time(u, shift)


def _check_batch(x, x_cond, y, rel_t):
    n, l, d = x.shape
    if x_cond.ndim != 4 or x_cond.shape[0] != n or x_cond.shape[2:] != (l, d):
        raise ValueError(f"context x_cond must be [N, C, L, D] = [{n}, C, {l}, {d}], got {x_cond.shape}")
    if y.shape != (n, 3):
        raise ValueError(f"actions y must be [N, 3] = [{n}, 3], got {y.shape}")
    if rel_t.shape != (n,):
        raise ValueError(f"rel_t must be [N] = [{n}], got {rel_t.shape}")


def flow_matching_loss(
    apply_fn: ApplyFn,
    variables,
    key,
    x,
    x_cond,
    y,
    rel_t,
    *,
    shift: float | None = None,
    time_sampling: str = "uniform",
):
    """Eq. 5 flow-matching loss ``E ||v_theta(x_t, t | ctx, a, k) - (eps - x)||^2`` (plain MSE).

    Args:
      apply_fn: ``apply_fn(variables, x_t, t, y, x_cond, rel_t) -> v [N, L, D]``.
      key: PRNG key for the noise and the flow times.
      x: future tokens ``[N, L, D]``; x_cond: context ``[N, C, L, D]``; y: actions ``[N, 3]``;
        rel_t: horizons ``[N]`` (frames / 128).
      shift: time shift ``s``; ``None`` uses ``shift_factor(L, D)``.
      time_sampling: ``"uniform"`` or ``"logit_normal"`` (see ``sample_time``).
    Returns: scalar loss.
    """
    _check_batch(x, x_cond, y, rel_t)
    n, l, d = x.shape
    shift = shift_factor(l, d) if shift is None else shift
    k_eps, k_t = jax.random.split(key)
    eps = jax.random.normal(k_eps, x.shape, x.dtype)
    t = sample_time(k_t, n, shift, time_sampling)
    v = apply_fn(variables, interpolate(x, eps, t), t, y, x_cond, rel_t)
    return mse(v, target_velocity(x, eps))


# What DINO-Reg's network sees in place of the noisy target; recorded by the demo's stage key.
DINO_REG_INPUT = "last_context"


def dino_reg_inputs(x_cond):
    """The fixed ``(x_t, t)`` the DINO-Reg network sees: the **last context frame** ``x_cond[:, -1]``
    ``[N, L, D]`` at ``t = 1 [N]``.

    Supplement C writes the regressor as ``Pred(z_cond, a, k)``: no noisy input and no flow time.
    The network is the flow model's, so those two inputs are held fixed, deterministically. Not at
    ``x_t = 0``: with a zero input the DDT head's stream is exactly zero (zero-initialised embedding
    bias and adaLN gates) and the final layer's zero-initialised shift and kernel sit at a saddle with
    exactly zero gradient, so only the final bias ever trains and the "prediction" is the per-channel
    token mean whatever the context, action or horizon. The current frame is non-zero, is what the
    target most resembles, and needs no noise.
    """
    n = x_cond.shape[0]
    return x_cond[:, -1], jnp.ones((n,), x_cond.dtype)


def dino_reg_predict(apply_fn: ApplyFn, variables, x_cond, y, rel_t):
    """DINO-Reg prediction of the future tokens ``[N, L, D]`` in one network evaluation."""
    x_t, t = dino_reg_inputs(x_cond)
    return apply_fn(variables, x_t, t, y, x_cond, rel_t)


def dino_reg_loss(apply_fn: ApplyFn, variables, x, x_cond, y, rel_t):
    """Supplement C: ``||Pred(z_cond, a, k) - z_{i+k}||^2`` as plain MSE (same reduction as Eq. 5)."""
    _check_batch(x, x_cond, y, rel_t)
    return mse(dino_reg_predict(apply_fn, variables, x_cond, y, rel_t), x)
