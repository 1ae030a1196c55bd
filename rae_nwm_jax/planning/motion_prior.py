"""The optional motion prior of the authors' CEM (``planning_eval.py``: ``--prior_mix``,
``--backtrack_allow``, ``--prior_beta``; docs/protocol.md#cem). Off by default.

When on, every candidate's interpolated steps ``dxy [H, 2]`` (normalized units, before the yaw is
derived from them) are blended with a version of themselves that does not back up:
``dxy <- (1 - mix) * dxy + mix * no_backtrack(dxy)``. ``no_backtrack`` walks the steps in order,
keeps a running travel direction (an exponential average, weight ``beta`` on the old direction, of
the directions of the already-corrected steps) and clamps each step's component along it to
``>= -backtrack_allow``; the sideways component is kept and the first step is left as it is.
The Gaussian is still refitted to the control points, so the prior shapes what is scored, not
what is sampled; the returned plan is expanded with it too.
"""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp

from rae_nwm_jax.errors import InvalidInputError

EPS = 1e-6  # the reference's guard on step and direction norms (normalized units)


@dataclasses.dataclass(frozen=True)
class MotionPrior:
    """``mix`` in [0, 1] (0: off, the reference default); ``backtrack_allow``: how far a step may go back
    along the travel direction, normalized units (a negative value demands that much progress);
    ``beta`` in [0, 1]: the memory of the direction.

    The reference reads ``--prior_beta`` as ``float(x or 0.8)``, so a 0 there silently becomes 0.8;
    here 0 means what it says (the direction is the previous step's)."""

    mix: float = 0.0
    backtrack_allow: float = 0.0
    beta: float = 0.8

    def __post_init__(self):
        if not (0.0 <= self.mix <= 1.0 and 0.0 <= self.beta <= 1.0 and math.isfinite(self.backtrack_allow)):
            raise InvalidInputError(f"motion prior: need 0 <= prior_mix <= 1, 0 <= prior_beta <= 1 and a finite "
                                    f"backtrack_allow; got mix={self.mix}, beta={self.beta}, "
                                    f"backtrack_allow={self.backtrack_allow}")

    @property
    def enabled(self) -> bool:
        return self.mix != 0.0


def _unit(v):
    """``v / (|v| + EPS)`` over the last axis, NaN/inf mapped to finite (as ``torch.nan_to_num``)."""
    return jnp.nan_to_num(v / (jnp.linalg.norm(v, axis=-1, keepdims=True) + EPS))


def no_backtrack(dxy, backtrack_allow: float, beta: float):
    """Steps ``dxy [H, 2]`` with each step's backward component along the running direction clamped.

    The direction starts as the first step's (the second's if the first is shorter than ``EPS``);
    before step ``i >= 1`` it becomes ``normalize(beta * dir + (1 - beta) * unit(out[i-1]))`` (kept
    when that sum vanishes). Step ``i`` then becomes ``perp + max(proj, -backtrack_allow) * dir``.
    """
    dxy = dxy.astype(jnp.float32)
    if dxy.shape[0] <= 1:
        return dxy
    n0 = jnp.linalg.norm(dxy[0], keepdims=True)
    dir0 = jnp.nan_to_num(jnp.where(n0 > EPS, dxy[0] / (n0 + EPS), _unit(dxy[1])))

    def step(carry, cur):
        direction, prev = carry
        mixed = beta * direction + (1.0 - beta) * _unit(prev)
        norm = jnp.linalg.norm(mixed, keepdims=True)
        direction = jnp.nan_to_num(jnp.where(norm > EPS, mixed / (norm + EPS), direction))
        along = jnp.dot(cur, direction)
        out = cur - along * direction + jnp.maximum(along, -backtrack_allow) * direction
        return (direction, out), out

    _, rest = jax.lax.scan(step, (dir0, dxy[0]), dxy[1:])
    return jnp.concatenate([dxy[:1], rest])


def apply_motion_prior(dxy, prior: MotionPrior | None):
    """``(1 - mix) * dxy + mix * no_backtrack(dxy)`` for steps ``dxy [H, 2]``; unchanged (the same
    array, no operation traced) when the prior is off."""
    if prior is None or not prior.enabled:
        return dxy
    fixed = no_backtrack(dxy, prior.backtrack_allow, prior.beta).astype(dxy.dtype)
    return (1.0 - prior.mix) * dxy + prior.mix * fixed
