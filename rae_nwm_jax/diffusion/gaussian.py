"""The Gaussian diffusion's reverse process and its samplers (NWM's ``diffusion/gaussian_diffusion.py``).

Tokens are channels-last: ``x [N, L, C]``. A model function is ``model_fn(x [N, L, C], t [N]) ->
[N, L, 2C]``, ``t`` float32 ORIGINAL timesteps in [0, train_steps) (NWM's ``SpacedDiffusion`` wraps
the model so that it sees ``timestep_map[i]``, never the respaced index ``i``); the first C channels
are the epsilon prediction, the last C the learned-range variance values ``v`` (nominally in
[-1, 1]). With ``learn_sigma=False`` it returns ``[N, L, C]`` epsilon only.

* ``q_sample``: DDPM (Ho et al. 2020) Eq. 4, ``x_t = sqrt(abar) x_0 + sqrt(1 - abar) eps``.
* ``predict_xstart_from_eps``: Eq. 4 solved for x_0, ``sqrt(1/abar) x_t - sqrt(1/abar - 1) eps``.
* ``q_posterior_mean_variance``: DDPM Eqs. 6-7 (the posterior ``q(x_{t-1} | x_t, x_0)``).
* ``p_mean_variance``: the model's ``p(x_{t-1} | x_t)``: its mean is the posterior mean at the
  predicted x_0 (DDPM Eq. 11 in the epsilon form); its log-variance is IDDPM's learned range
  (Nichol & Dhariwal 2021, Eq. 15) ``frac log beta + (1 - frac) log beta~``, ``frac = (v + 1) / 2``,
  with ``log beta~`` clipped at i = 0; or the fixed-large ``beta`` without ``learn_sigma``.
* ``p_sample_step``: ancestral sampling, DDPM Algorithm 2 line 4: ``mean + exp(log_var / 2) z``,
  with no noise at i = 0 (NWM's ``p_sample``).
* ``ddim_step``: DDIM (Song et al. 2021) Eq. 12 with ``sigma`` of Eq. 16 scaled by ``eta``:
  ``sigma = eta sqrt((1 - abar_prev) / (1 - abar)) sqrt(1 - abar / abar_prev)``,
  ``x_prev = sqrt(abar_prev) x_0 + sqrt(1 - abar_prev - sigma^2) eps + sigma z``, epsilon re-derived
  from the (possibly clipped) x_0 (NWM's ``ddim_sample``).
* ``sample`` / ``sample_with_noises``: NWM's ``p_sample_loop`` / ``ddim_sample_loop`` as one
  ``lax.scan`` from i = S - 1 down to 0, so the model is traced once and the loop runs inside
  ``jit``/``vmap``. NWM samples with ``clip_denoised=False`` (``isolated_nwm_infer.py``).

Each schedule value is cast to float32 before use and every formula on it runs in float32, as NWM's
``_extract_into_tensor`` does (DDIM's ``sigma`` too: it is computed from the float32 ``abar``).
Build the model closure inside the jitted function from variables passed as arguments (a captured
array would be baked into the program), e.g. ``jax.jit(lambda v, x, k: sample(partial(apply, v), x, k, cfg))``.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.diffusion.schedule import DiffusionConfig, Schedule, schedule
from rae_nwm_jax.errors import InvalidInputError

ModelFn = Callable[[jax.Array, jax.Array], jax.Array]


def extract(table: np.ndarray, i, x) -> jax.Array:
    """``table[i]`` cast to float32, shaped ``[N, 1, ...]`` to broadcast against ``x [N, ...]``.

    ``i``: a step index (Python int or traced scalar) or ``[N]`` int indices.
    """
    values = jnp.asarray(np.asarray(table, np.float32))[i]
    return jnp.broadcast_to(values, (x.shape[0],)).reshape((x.shape[0],) + (1,) * (x.ndim - 1))


def model_time(sched: Schedule, i, n: int) -> jax.Array:
    """The ORIGINAL timesteps ``[n]`` float32 the network sees at step ``i`` (scalar or ``[n]``)."""
    return jnp.broadcast_to(jnp.asarray(sched.timestep_map.astype(np.float32))[i], (n,))


def q_sample(sched: Schedule, x_start, i, noise):
    """DDPM Eq. 4: ``x_i = sqrt(abar_i) x_start + sqrt(1 - abar_i) noise``; ``[N, L, C]``, ``i [N]``."""
    return (extract(sched.sqrt_alphas_cumprod, i, x_start) * x_start
            + extract(sched.sqrt_one_minus_alphas_cumprod, i, x_start) * noise)


def predict_xstart_from_eps(sched: Schedule, x_t, i, eps):
    """x_0 from epsilon (Eq. 4 inverted): ``sqrt(1/abar) x_t - sqrt(1/abar - 1) eps``; ``[N, L, C]``."""
    return (extract(sched.sqrt_recip_alphas_cumprod, i, x_t) * x_t
            - extract(sched.sqrt_recipm1_alphas_cumprod, i, x_t) * eps)


def predict_eps_from_xstart(sched: Schedule, x_t, i, x_start):
    """Epsilon from x_0, the inverse of ``predict_xstart_from_eps``; ``[N, L, C]``."""
    return ((extract(sched.sqrt_recip_alphas_cumprod, i, x_t) * x_t - x_start)
            / extract(sched.sqrt_recipm1_alphas_cumprod, i, x_t))


def q_posterior_mean_variance(sched: Schedule, x_start, x_t, i):
    """DDPM Eqs. 6-7, ``q(x_{i-1} | x_i, x_0)``: ``(mean, variance, clipped log-variance)``, each
    ``[N, L, C]``-broadcastable (the variances ``[N, 1, 1]``)."""
    mean = extract(sched.posterior_mean_coef1, i, x_t) * x_start + extract(sched.posterior_mean_coef2, i, x_t) * x_t
    return mean, extract(sched.posterior_variance, i, x_t), extract(sched.posterior_log_variance_clipped, i, x_t)


def split_output(output, x, learn_sigma: bool):
    """``(eps [N, L, C], v [N, L, C] or None)`` from a model output, checking its shape."""
    want = x.shape[:-1] + ((2 if learn_sigma else 1) * x.shape[-1],)
    if output.shape != want:
        raise InvalidInputError(f"the diffusion model must return {want} for x {x.shape} with learn_sigma="
                                f"{learn_sigma} (epsilon{', then the variance values' if learn_sigma else ''}), "
                                f"got {output.shape}")
    if not learn_sigma:
        return output, None
    return jnp.split(output, 2, axis=-1)


def learned_range_log_variance(sched: Schedule, i, v):
    """IDDPM Eq. 15: ``frac log beta_i + (1 - frac) log beta~_i`` with ``frac = (v + 1) / 2``; ``[N, L, C]``."""
    min_log = extract(sched.posterior_log_variance_clipped, i, v)
    max_log = extract(sched.log_betas, i, v)
    frac = (v + 1) / 2
    return frac * max_log + (1 - frac) * min_log


def mean_variance_from_output(sched: Schedule, x, i, output, *, learn_sigma: bool = True,
                              clip_denoised: bool = False) -> dict:
    """``p(x_{i-1} | x_i)`` from a given model output (``p_mean_variance`` without the call).

    Returns ``mean``, ``variance``, ``log_variance`` and ``pred_xstart``, each ``[N, L, C]``.
    """
    eps, v = split_output(output, x, learn_sigma)
    if learn_sigma:
        log_variance = learned_range_log_variance(sched, i, v)
        variance = jnp.exp(log_variance)
    else:
        log_variance = jnp.broadcast_to(extract(sched.large_log_variance, i, x), x.shape)
        variance = jnp.broadcast_to(extract(sched.large_variance, i, x), x.shape)
    pred_xstart = predict_xstart_from_eps(sched, x, i, eps)
    if clip_denoised:
        pred_xstart = jnp.clip(pred_xstart, -1.0, 1.0)
    mean, _, _ = q_posterior_mean_variance(sched, pred_xstart, x, i)
    return {"mean": mean, "variance": variance, "log_variance": log_variance, "pred_xstart": pred_xstart}


def p_mean_variance(model_fn: ModelFn, sched: Schedule, x, i, *, learn_sigma: bool = True,
                    clip_denoised: bool = False) -> dict:
    """Call the model at step ``i`` (it sees ``timestep_map[i]``) and return ``p(x_{i-1} | x_i)``.

    ``x [N, L, C]``; ``i`` a step index of ``sched`` (scalar or ``[N]``). Returns ``mean``,
    ``variance``, ``log_variance``, ``pred_xstart``, each ``[N, L, C]``.
    """
    output = model_fn(x, model_time(sched, i, x.shape[0]))
    return mean_variance_from_output(sched, x, i, output, learn_sigma=learn_sigma, clip_denoised=clip_denoised)


def nonzero_mask(i, x):
    """``[N, 1, 1]`` float32: 0 at step 0 (no noise on the last step), 1 elsewhere."""
    return jnp.broadcast_to(jnp.asarray(i) != 0, (x.shape[0],)).astype(jnp.float32).reshape(
        (x.shape[0],) + (1,) * (x.ndim - 1))


def p_sample_step(model_fn: ModelFn, sched: Schedule, x, i, noise, config: DiffusionConfig):
    """One DDPM ancestral step ``x_i -> x_{i-1}`` (Algorithm 2): ``mean + exp(log_var / 2) noise``,
    no noise at i = 0. ``x, noise [N, L, C]``; returns ``[N, L, C]``."""
    out = p_mean_variance(model_fn, sched, x, i, learn_sigma=config.learn_sigma, clip_denoised=config.clip_denoised)
    return (out["mean"] + nonzero_mask(i, x) * jnp.exp(0.5 * out["log_variance"]) * noise).astype(x.dtype)


def ddim_step(model_fn: ModelFn, sched: Schedule, x, i, noise, config: DiffusionConfig):
    """One DDIM step (Eq. 12, ``sigma`` = ``config.eta`` times Eq. 16's); ``x, noise [N, L, C]``."""
    out = p_mean_variance(model_fn, sched, x, i, learn_sigma=config.learn_sigma, clip_denoised=config.clip_denoised)
    eps = predict_eps_from_xstart(sched, x, i, out["pred_xstart"])
    abar = extract(sched.alphas_cumprod, i, x)
    abar_prev = extract(sched.alphas_cumprod_prev, i, x)
    sigma = config.eta * jnp.sqrt((1 - abar_prev) / (1 - abar)) * jnp.sqrt(1 - abar / abar_prev)
    mean = out["pred_xstart"] * jnp.sqrt(abar_prev) + jnp.sqrt(1 - abar_prev - sigma**2) * eps
    return (mean + nonzero_mask(i, x) * sigma * noise).astype(x.dtype)


STEPS = {"ddpm": p_sample_step, "ddim": ddim_step}


def _check_start(x_T):
    if x_T.ndim != 3:
        raise InvalidInputError(f"diffusion sampling needs x_T [N, L, C] tokens, got shape {x_T.shape}")


def sample_with_noises(model_fn: ModelFn, x_T, noises, config: DiffusionConfig):
    """Run the S-step reverse process from ``x_T [N, L, C]`` with given per-step noises.

    ``noises [S, N, L, C]``: ``noises[i]`` is the noise of the step from index ``i`` (``noises[0]``
    is unused by DDPM, which adds none at i = 0). Steps ``i = S - 1 .. 0`` in one ``lax.scan``;
    DDPM or DDIM per ``config.method``. Returns x_0 ``[N, L, C]``.
    """
    _check_start(x_T)
    sched = schedule(config)
    if noises.shape != (sched.num_steps,) + x_T.shape:
        raise InvalidInputError(f"noises must be [S, N, L, C] = {(sched.num_steps,) + x_T.shape}, got {noises.shape}")
    step = STEPS[config.method]

    def body(x, inputs):
        i, noise = inputs
        return step(model_fn, sched, x, i, noise, config), None

    steps = jnp.arange(sched.num_steps - 1, -1, -1)
    x, _ = jax.lax.scan(body, x_T, (steps, noises[::-1]))
    return x


def sample(model_fn: ModelFn, x_T, key, config: DiffusionConfig):
    """Sample x_0 ``[N, L, C]`` from noise ``x_T [N, L, C]``: NWM's ``p_sample_loop`` (or DDIM's).

    The noise of step ``i`` is ``jax.random.normal(jax.random.fold_in(key, i), x_T.shape)``, so this
    equals ``sample_with_noises`` with those noises stacked; deterministic DDIM (eta = 0) draws none.
    """
    _check_start(x_T)
    sched = schedule(config)
    step = STEPS[config.method]
    draws = not (config.method == "ddim" and config.eta == 0)

    def body(x, i):
        noise = jax.random.normal(jax.random.fold_in(key, i), x.shape, x.dtype) if draws else jnp.zeros_like(x)
        return step(model_fn, sched, x, i, noise, config), None

    x, _ = jax.lax.scan(body, x_T, jnp.arange(sched.num_steps - 1, -1, -1))
    return x
