"""Reflow distillation toward a few-step student (Liu et al. 2022; docs/training.md#distillation).

The teacher's ODE solve gives the data end of each straight path, so this objective sits above the
sampler and the rollout's conditional velocity: ``path`` -> ``samplers`` -> ``rollout`` -> ``reflow``.
Tokens are channels-last: context ``x_cond [N, C, L, D]``, actions ``y [N, 3]``, horizons ``rel_t [N]``.
"""

from __future__ import annotations

import jax

from rae_nwm_jax.flow.path import ApplyFn, interpolate, mse, shift_factor, target_velocity
from rae_nwm_jax.flow.rollout import conditional_velocity
from rae_nwm_jax.flow.samplers import sample, time_grid


def reflow_loss(apply_fn: ApplyFn, variables, teacher_variables, key, x_cond, y, rel_t, *, teacher_sampler,
                student_steps: int, shift: float | None = None):
    """Reflow distillation (Liu et al. 2022) toward a few-step student, one batch.

    The teacher's ODE (``teacher_sampler``, from noise ``eps``) gives ``x0``; the student regresses the
    straight path between the coupled pair, ``v = eps - x0`` at ``x_t = (1 - t) x0 + t eps``, at the
    times the student will be sampled at (the ``student_steps``-step Euler grid, each point equally
    likely), so ``student_steps`` Euler steps of the student follow the teacher's coupling. The data
    frame is not used: the teacher stands in for it. Returns the scalar loss.
    """
    n, _, l, d = x_cond.shape
    k_eps, k_t = jax.random.split(key)
    eps = jax.random.normal(k_eps, (n, l, d), x_cond.dtype)
    x0 = jax.lax.stop_gradient(sample(conditional_velocity(apply_fn, teacher_variables, x_cond, y, rel_t), eps,
                                      teacher_sampler))
    grid = time_grid(student_steps, shift_factor(l, d) if shift is None else shift)
    t = grid[jax.random.randint(k_t, (n,), 0, student_steps)]
    v = apply_fn(variables, interpolate(x0, eps, t), t, y, x_cond, rel_t)
    return mse(v, target_velocity(x0, eps))

