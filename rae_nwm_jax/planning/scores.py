"""Token-space scores shared by the planner and the evaluation (docs/protocol.md#token-dino-distance)."""

from __future__ import annotations

import jax.numpy as jnp

from rae_nwm_jax.errors import InvalidInputError

_NORM_EPS = 1e-12  # as torch.nn.functional.normalize: divide by max(|z|, eps)


def dino_distance(pred, goal):
    """DINO distance ``mean_l (1 - <z1_l, z2_l>)`` with tokens L2-normalized over channels.

    Args:
      pred, goal: tokens ``[..., L, D]`` (channels-last), broadcastable against each other.
    Returns:
      ``[...]``: per-frame distance in [0, 2]; 0 when every position points the same way.
    """
    if pred.shape[-2:] != goal.shape[-2:]:
        raise InvalidInputError(f"dino_distance: token shapes differ, pred {pred.shape} vs goal {goal.shape} "
                         "(expected [..., L, D] for both)")
    pred = pred.astype(jnp.float32)
    goal = goal.astype(jnp.float32)
    pred = pred / jnp.maximum(jnp.linalg.norm(pred, axis=-1, keepdims=True), _NORM_EPS)
    goal = goal / jnp.maximum(jnp.linalg.norm(goal, axis=-1, keepdims=True), _NORM_EPS)
    return jnp.mean(1.0 - jnp.sum(pred * goal, axis=-1), axis=-1)


def dino_score(score_variables, final, goal, score_input):
    """The CEM score (the default ``score_fn`` of ``planning.cem.cem_plan``): :func:`dino_distance`
    of the final predicted tokens ``final [M, L, D]`` to the goal tokens ``goal [L, D]`` -> ``[M]``.

    Every CEM score has this signature: ``score_variables`` (a pytree passed into the jitted planner
    as an argument, e.g. a decoder's and LPIPS's weights; None here) and ``score_input`` (this
    problem's slice of ``cem_plan(score_inputs=...)``, e.g. the goal image; None here) are unused.
    """
    del score_variables, score_input
    return dino_distance(final, goal)
