"""Token-space scores shared by the planner and the evaluation (REFERENCE.md sections 6 and 10)."""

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
