"""Prediction and rollouts with the world model (docs/protocol.md#rollouts).

Tokens are channels-last: context ``[N, C, L, D]`` (oldest frame first), predictions ``[N, L, D]``,
rollouts ``[N, T, L, D]``. Actions are in the model's (normalized) units, ``(dx, dy, dyaw)``.

The network is ``apply_fn(variables, x_t, t, y, x_cond, rel_t)``: CDiT-DH's velocity ``[N, L, D]``
with a ``SamplerConfig``, or NWM's noise and variance values ``[N, L, 2D]`` with a ``DiffusionConfig``
(``rae_nwm_jax.diffusion``). Entry points are
jitted with ``apply_fn`` and the ``SamplerConfig`` static and the variables passed as arguments, so
weights are never baked into the compiled program; pass the same ``apply_fn`` object (e.g. one
``model.apply``) every call to reuse the compilation. All of them are ``vmap``-able over a leading
axis of candidates (e.g. CEM samples) on top of the batch axis N.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rae_nwm_jax import diffusion, geometry
from rae_nwm_jax.diffusion import DiffusionConfig
from rae_nwm_jax.flow.path import ApplyFn, dino_reg_predict
from rae_nwm_jax.flow.samplers import SamplerConfig, sample

# A prediction's sampler: a flow ODE sampler (or DINO-Reg's one evaluation) for CDiT-DH, a diffusion
# sampler for NWM (docs/protocol.md#nwm-baseline); both hashable, so static under jit.
Sampler = SamplerConfig | DiffusionConfig

# rel_t = frames / 128 (docs/protocol.md#rollouts): the reference's horizon normalization.
FRAMES_PER_UNIT_REL_T = 128.0


def rel_time(frames):
    """Horizon encoding ``rel_t = frames / 128`` for a prediction ``frames`` frames ahead."""
    return jnp.asarray(frames, jnp.float32) / FRAMES_PER_UNIT_REL_T


def _static(fn):
    return functools.partial(jax.jit, static_argnames=("apply_fn", "sampler"))(fn)


def _check(context, actions, what):
    if context.ndim != 4:
        raise ValueError(f"context must be [N, C, L, D] tokens, got shape {context.shape}")
    if actions.shape[0] != context.shape[0] or actions.shape[-1] != 3:
        raise ValueError(
            f"{what} must be [N, ..., 3] with N = {context.shape[0]} (the context's batch), got {actions.shape}"
        )


def conditional_velocity(apply_fn: ApplyFn, variables, context, action, rel_t):
    """The sampler's ``velocity(x [N, L, D], t [N])`` with context, action and horizon fixed."""

    def velocity(x, t):
        return apply_fn(variables, x, t, action, context, rel_t)

    return velocity


@_static
def predict(apply_fn: ApplyFn, variables, key, context, action, rel_t, sampler: Sampler = SamplerConfig()):
    """One prediction of the frame ``rel_t * 128`` frames ahead: ``[N, L, D]``.

    Args:
      key: PRNG key for the starting noise (unused by ``dino_reg``); a diffusion sampler draws its
        per-step noise from ``fold_in(key, 1)`` (``diffusion.sample``).
      context: ``[N, C, L, D]`` tokens; action: ``[N, 3]``; rel_t: ``[N]`` or a scalar.
      sampler: ``SamplerConfig`` (Euler on the 49-step reference grid by default) or, for NWM,
        ``DiffusionConfig`` (NWM's DDPM on 250 respaced steps, ``p_sample_loop`` from noise).
    """
    _check(context, action, "action")
    n, _, l, d = context.shape
    rel_t = jnp.broadcast_to(jnp.asarray(rel_t, context.dtype), (n,))
    if isinstance(sampler, DiffusionConfig):
        noise = jax.random.normal(key, (n, l, d), context.dtype)
        model = conditional_velocity(apply_fn, variables, context, action, rel_t)
        return diffusion.sample(model, noise, jax.random.fold_in(key, 1), sampler)
    if sampler.method == "dino_reg":
        return dino_reg_predict(apply_fn, variables, context, action, rel_t)
    noise = jax.random.normal(key, (n, l, d), context.dtype)
    return sample(conditional_velocity(apply_fn, variables, context, action, rel_t), noise, sampler)


@_static
def predict_direct(
    apply_fn: ApplyFn,
    variables,
    key,
    context,
    step_actions,
    frames_per_step=1,
    sampler: Sampler = SamplerConfig(),
):
    """Direct ("time") prediction ``k`` steps ahead in one generation (docs/protocol.md#rollouts).

    The per-step actions ``[N, k, 3]`` (each in the previous step's frame) are composed in SE(2)
    into one action; ``rel_t = k * frames_per_step / 128``. Composing normalized actions is exact
    because the normalization is a uniform scale of ``(dx, dy)`` (see ``rae_nwm_jax.geometry``).
    Returns ``[N, L, D]``.
    """
    _check(context, step_actions, "step_actions")
    action = geometry.compose_steps(step_actions)
    rel_t = rel_time(step_actions.shape[1] * frames_per_step)
    return predict(apply_fn, variables, key, context, action, rel_t, sampler)


@_static
def rollout(
    apply_fn: ApplyFn,
    variables,
    key,
    context,
    actions,
    frames_per_step=1,
    sampler: Sampler = SamplerConfig(),
):
    """Sequential rollout: one prediction per action, fed back as context (docs/protocol.md#rollouts).

    Step i predicts ``frames_per_step`` frames ahead from the current ``C``-frame context with
    ``actions[:, i]`` and key ``fold_in(key, i)``; the predicted tokens are appended to the context
    and its oldest frame dropped (no decode/encode). One ``lax.scan`` over the T steps.

    Args: context ``[N, C, L, D]``, actions ``[N, T, 3]``.
    Returns: the predicted frames ``[N, T, L, D]``.
    """
    _check(context, actions, "actions")
    rel_t = rel_time(frames_per_step)

    def step(ctx, inputs):
        i, action = inputs
        frame = predict(apply_fn, variables, jax.random.fold_in(key, i), ctx, action, rel_t, sampler)
        return jnp.concatenate([ctx[:, 1:], frame[:, None]], axis=1), frame

    steps = (jnp.arange(actions.shape[1]), jnp.swapaxes(actions, 0, 1))
    _, frames = jax.lax.scan(step, context, steps)
    return jnp.swapaxes(frames, 0, 1)
