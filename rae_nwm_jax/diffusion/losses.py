"""NWM's diffusion training objective (``diffusion/gaussian_diffusion.py``'s ``training_losses`` with
``create_diffusion("")``'s defaults: epsilon prediction, learned-range variance, MSE loss type).

Per sample ``n`` at an original timestep ``t_n`` drawn uniformly from [0, T) (``train.py``:
``torch.randint(0, num_timesteps)``), with ``x_t = q_sample(x_0, t, noise)``:

* ``mse``: DDPM's simplified objective (Ho et al. 2020, Eq. 14), ``mean ||noise - eps_theta||^2``
  over all but the batch axis;
* ``vb``: one term of IDDPM's ``L_vlb`` (Nichol & Dhariwal 2021, Eqs. 4-7) in bits per
  dimension, from the variance output and a STOP-GRADIENT copy of the epsilon output (NWM's
  ``frozen_out``), so the variational bound trains the variance only: the KL
  ``KL(q(x_{t-1} | x_t, x_0) || p(x_{t-1} | x_t))`` for ``t > 0``, the discretized-Gaussian
  decoder NLL ``-log p(x_0 | x_1)`` (DDPM Eq. 13, bins of width 2/255, edge bins open) at ``t = 0``;
* ``loss = mse + vb``: IDDPM's ``L_hybrid`` (Eq. 16); one sampled term with weight 1 is
  ``lambda = 1 / T`` of the whole bound, IDDPM's 0.001 at T = 1000 (NWM's MSE loss type does not
  rescale vb).

Tokens are channels-last ``[N, L, C]``; the model contract is ``gaussian.py``'s.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp

from rae_nwm_jax.diffusion.gaussian import (
    ModelFn,
    mean_variance_from_output,
    q_posterior_mean_variance,
    q_sample,
    split_output,
)
from rae_nwm_jax.diffusion.schedule import DiffusionConfig, Schedule, training_schedule
from rae_nwm_jax.errors import InvalidInputError

LOG2 = math.log(2.0)


def mean_flat(x):
    """Mean over every axis but the batch axis: ``[N, ...] -> [N]``."""
    return jnp.mean(x, axis=tuple(range(1, x.ndim)))


def normal_kl(mean1, logvar1, mean2, logvar2):
    """Elementwise ``KL(N(mean1, e^logvar1) || N(mean2, e^logvar2))`` in nats (broadcasting)."""
    return 0.5 * (-1.0 + logvar2 - logvar1 + jnp.exp(logvar1 - logvar2) + jnp.square(mean1 - mean2) * jnp.exp(-logvar2))


def approx_standard_normal_cdf(x):
    """The tanh approximation of the standard normal CDF the DDPM code uses (not ``erf``)."""
    return 0.5 * (1.0 + jnp.tanh(math.sqrt(2.0 / math.pi) * (x + 0.044715 * x**3)))


def discretized_gaussian_log_likelihood(x, means, log_scales):
    """Log-probability (nats, elementwise) of ``x`` under ``N(means, e^{2 log_scales})`` integrated
    over the 2/255-wide bin around it; the two edge bins (``x < -0.999``, ``x > 0.999``) extend to
    -inf and +inf (DDPM section 3.3). Probabilities are floored at 1e-12 before the log."""
    centered = x - means
    inv_std = jnp.exp(-log_scales)
    cdf_plus = approx_standard_normal_cdf(inv_std * (centered + 1.0 / 255.0))
    cdf_min = approx_standard_normal_cdf(inv_std * (centered - 1.0 / 255.0))
    log_cdf_plus = jnp.log(jnp.maximum(cdf_plus, 1e-12))
    log_one_minus_cdf_min = jnp.log(jnp.maximum(1.0 - cdf_min, 1e-12))
    log_delta = jnp.log(jnp.maximum(cdf_plus - cdf_min, 1e-12))
    return jnp.where(x < -0.999, log_cdf_plus, jnp.where(x > 0.999, log_one_minus_cdf_min, log_delta))


def vb_terms_bpd(sched: Schedule, x_start, x_t, t, output, *, learn_sigma: bool = True):
    """The VLB term ``[N]`` in bits per dimension at steps ``t [N]`` from a model ``output``.

    KL between the true posterior and the model's ``p(x_{t-1} | x_t)`` for ``t > 0``, the decoder NLL
    of ``x_start`` at ``t = 0`` (``clip_denoised=False``, as in NWM's training).
    """
    true_mean, _, true_log_var = q_posterior_mean_variance(sched, x_start, x_t, t)
    out = mean_variance_from_output(sched, x_t, t, output, learn_sigma=learn_sigma, clip_denoised=False)
    kl = mean_flat(normal_kl(true_mean, true_log_var, out["mean"], out["log_variance"])) / LOG2
    nll = -discretized_gaussian_log_likelihood(x_start, out["mean"], 0.5 * out["log_variance"])
    return jnp.where(t == 0, mean_flat(nll) / LOG2, kl)


def training_losses(model_fn: ModelFn, x_start, t, noise, config: DiffusionConfig) -> dict:
    """NWM's per-sample training losses on the full ``config.train_steps`` process (module docstring).

    Args:
      model_fn: ``model_fn(x_t [N, L, C], t [N] float32) -> [N, L, 2C]`` (``[N, L, C]`` without
        ``learn_sigma``); here ``t`` is the original timestep itself.
      x_start: clean tokens ``[N, L, C]``; t: ``[N]`` int32 steps in [0, train_steps);
      noise: ``[N, L, C]`` standard normal.
    Returns: ``{"loss", "mse", "vb"}``, each ``[N]`` (``vb`` is 0 without ``learn_sigma``).
    """
    if x_start.ndim != 3 or noise.shape != x_start.shape or t.shape != x_start.shape[:1]:
        raise InvalidInputError(f"training_losses needs x_start and noise [N, L, C] and t [N]; got x_start "
                                f"{x_start.shape}, noise {noise.shape}, t {t.shape}")
    sched = training_schedule(config)
    x_t = q_sample(sched, x_start, t, noise)
    output = model_fn(x_t, t.astype(jnp.float32))
    eps, v = split_output(output, x_t, config.learn_sigma)
    mse = mean_flat(jnp.square(noise - eps))
    if not config.learn_sigma:
        return {"loss": mse, "mse": mse, "vb": jnp.zeros_like(mse)}
    frozen = jnp.concatenate([jax.lax.stop_gradient(eps), v], axis=-1)
    vb = vb_terms_bpd(sched, x_start, x_t, t, frozen, learn_sigma=True)
    return {"loss": mse + vb, "mse": mse, "vb": vb}


def sample_timesteps(key, n: int, config: DiffusionConfig):
    """Training timesteps ``[n]`` int32, uniform over [0, train_steps) (NWM's uniform sampler)."""
    return jax.random.randint(key, (n,), 0, config.train_steps, dtype=jnp.int32)
