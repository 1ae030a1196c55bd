"""Token-space scores shared by the planner and the evaluation (docs/protocol.md#token-dino-distance)."""

from __future__ import annotations

import dataclasses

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


@dataclasses.dataclass(frozen=True)
class LpipsScore:
    """The authors' ``--score_type lpips`` (``planning_eval.py``): decode the final predicted tokens
    with the RAE decoder, ``nan_to_num``, resize to the goal image (torch bicubic, no antialias),
    clamp to [0, 1], and take LPIPS (AlexNet) to the **logged goal image** (not a decoded goal).

    ``score_variables = {"decoder": RAE decoder variables, "lpips": eval.nets.lpips params}``;
    ``score_input = {"goal_image": [S, S, 3] in [0, 1]}`` per problem (``goal_images``). Hashable
    (frozen), so equal instances share the compiled planner.
    """

    decoder: object  # encoders.rae_decoder.RAEDecoderConfig

    def __call__(self, score_variables, final, goal, score_input):
        del goal  # the tokens' goal; LPIPS compares with the goal image
        from rae_nwm_jax.encoders.rae_decoder import decode_unclamped
        from rae_nwm_jax.encoders.resize import resize_bicubic
        from rae_nwm_jax.eval.nets.lpips import lpips_distance

        images = jnp.nan_to_num(decode_unclamped(self.decoder, score_variables["decoder"], final))
        target = score_input["goal_image"]
        if images.shape[1:3] != target.shape[:2]:
            images = resize_bicubic(images, target.shape[:2])
        images = jnp.clip(images, 0.0, 1.0)
        return lpips_distance(score_variables["lpips"], images, jnp.broadcast_to(target, images.shape))
