"""ODE samplers for the flow model (docs/protocol.md#sampling, docs/protocol.md#time-grid): Euler (the
reference's), Heun, and two
multistep methods that reuse past evaluations, so they cost one evaluation per step like Euler:

* ``ab2``: variable-step Adams-Bashforth of order 2 in ``t`` (the first step is Euler's).
* ``dpm2m``: the exponential integrator of DPM-Solver++(2M) adapted to the linear path
  ``x_t = (1 - t) x + t eps`` (``alpha_t = 1 - t``, ``sigma_t = t``): the network's velocity gives
  the data prediction ``D = x_t - t v``, and each step solves the linear part exactly,
  ``x_next = (t_next / t) x + (alpha_next - t_next alpha / t) D``, with ``D`` extrapolated
  linearly in ``lambda = log(alpha / sigma)`` from the last two. Its first-order form is Euler;
  at ``t = 1`` (``lambda = -inf``) the second step is first order too, and so is the last.

A velocity function is ``velocity(x [N, L, D], t [N]) -> [N, L, D]``; sampling integrates
``dx/dt = v`` from ``t = 1`` (noise) down the shifted time grid. Every sampler is a ``lax.scan``
loop, so it traces the velocity once and can run inside ``jit``/``vmap``; build the velocity
closure inside the jitted function from variables passed as arguments (see ``rollout.predict``).
"""

from __future__ import annotations

import dataclasses
from typing import Callable

import jax
import jax.numpy as jnp

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.flow.path import T_MAX, shift_factor, shift_time

VelocityFn = Callable[[jax.Array, jax.Array], jax.Array]

METHODS = ("euler", "heun", "ab2", "dpm2m", "dino_reg")
ODE_METHODS = METHODS[:-1]  # the ones that integrate the flow ODE
# NWM's diffusion samplers (rae_nwm_jax.diffusion), and what a runner's --sampler may name: each world
# model takes its own family's (api.WorldModel.sampler_for).
DIFFUSION_METHODS = ("ddpm", "ddim")
SAMPLER_METHODS = METHODS + DIFFUSION_METHODS


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How to turn the network into a prediction (hashable: pass it as a static jit argument).

    method: ``"euler"`` (reference), ``"heun"`` (2nd order, 2 evaluations per step), ``"ab2"`` /
      ``"dpm2m"`` (2nd-order multistep, 1 evaluation per step; module docstring) or ``"dino_reg"``
      (one evaluation of a regression-trained network, supplement C).
    num_steps: grid intervals S; the grid has S + 1 points. 49 is the reference (49 evaluations).
      The same number is ``sampler_steps`` in a job and ``--sampler-steps`` on the command line;
      here, inside the sampler's own config (and a config's ``sampler`` section, a checkpoint's
      recorded sampler), it needs no prefix.
    shift: time shift s; ``None`` uses ``sqrt(L * D / 4096)`` from the token shape.
    """

    method: str = "euler"
    num_steps: int = 49
    shift: float | None = None

    def __post_init__(self):
        if self.method not in METHODS:
            raise InvalidInputError(f"sampler method must be one of {METHODS}, got {self.method!r}")
        if self.num_steps < 1:
            raise InvalidInputError(f"sampler num_steps must be >= 1, got {self.num_steps}")

    @property
    def num_evaluations(self) -> int:
        """Velocity evaluations per prediction."""
        return {"heun": 2 * self.num_steps, "dino_reg": 1}.get(self.method, self.num_steps)


def time_grid(num_steps: int, shift: float):
    """The reference's shifted sampling grid ``t_i = shift(1 - 0.999 i / S)``, i = 0..S.

    ``[S + 1]`` float32 times decreasing from exactly 1 to ``shift(0.001)`` (~0.0069 for
    s = sqrt(48)); sampling stops there, with no final jump to t = 0.
    """
    frac = jnp.arange(num_steps + 1, dtype=jnp.float32) / num_steps
    # Same as 1 - 0.999 * frac without float32 cancellation near u = 0.001.
    u = (1.0 - frac) + (1.0 - T_MAX) * frac
    return shift_time(u, shift)


def _full(x, t):
    return jnp.full((x.shape[0],), t, x.dtype)


def euler_step(velocity: VelocityFn, x, t, t_next):
    """One Euler step ``x + (t_next - t) v(x, t)``."""
    return x + (t_next - t) * velocity(x, _full(x, t))


def heun_step(velocity: VelocityFn, x, t, t_next):
    """One Heun (explicit trapezoid) step: Euler predictor, then the mean of both slopes."""
    h = t_next - t
    d0 = velocity(x, _full(x, t))
    d1 = velocity(x + h * d0, _full(x, t_next))
    return x + 0.5 * h * (d0 + d1)


def integrate(step, velocity: VelocityFn, x1, grid):
    """Apply ``step`` over consecutive grid pairs with ``lax.scan``; returns the final state.

    Args: ``x1 [N, L, D]`` the state at ``grid[0]``, ``grid [S + 1]``.
    """

    def body(x, ts):
        return step(velocity, x, ts[0], ts[1]), None

    x, _ = jax.lax.scan(body, x1, jnp.stack([grid[:-1], grid[1:]], axis=1))
    return x


def euler_sample(velocity: VelocityFn, x1, grid):
    """Euler from ``x1 [N, L, D]`` (noise at t = grid[0]) to t = grid[-1]: S evaluations."""
    return integrate(euler_step, velocity, x1, grid)


def heun_sample(velocity: VelocityFn, x1, grid):
    """Heun on the same grid: 2 S evaluations, error O(h^2) instead of Euler's O(h).

    Every step, the last included, is a Heun step: the grid ends at t ~ 0.007 > 0, where the
    velocity is finite, so the Euler-only final step that EDM uses at t = 0 is not needed.
    """
    return integrate(heun_step, velocity, x1, grid)


def ab2_sample(velocity: VelocityFn, x1, grid):
    """Variable-step Adams-Bashforth 2: ``x + h (1 + h / 2h') v - h (h / 2h') v'`` with the previous
    step ``h'`` and velocity ``v'``; Euler for the first step. S evaluations, error O(h^2)."""

    def body(carry, ts):
        x, v_prev, h_prev = carry
        t, t_next = ts[0], ts[1]
        h = t_next - t
        v = velocity(x, _full(x, t))
        w = jnp.where(h_prev == 0, 0.0, h / (2 * jnp.where(h_prev == 0, 1.0, h_prev)))
        return (x + h * ((1 + w) * v - w * v_prev), v, h), None

    init = (x1, jnp.zeros_like(x1), jnp.zeros((), grid.dtype))
    (x, _, _), _ = jax.lax.scan(body, init, jnp.stack([grid[:-1], grid[1:]], axis=1))
    return x


def dpm2m_sample(velocity: VelocityFn, x1, grid):
    """DPM-Solver++(2M) on the linear path (module docstring): S evaluations, error O(h^2) in lambda."""

    def lam(t):  # log(alpha / sigma); -inf at t = 1
        return jnp.log1p(-t) - jnp.log(t)

    def body(carry, ts):
        x, d_prev, h_prev = carry
        t, t_next, last = ts[0], ts[1], ts[2]
        d = x - t * velocity(x, _full(x, t))  # data prediction
        h = lam(t_next) - lam(t)
        # r = h_prev / h; the correction 1 / (2 r) vanishes after the infinite first lambda step, and
        # the last step is first order ("lower order final"): it is far longer in lambda than the one
        # before it (t_end ~ 0.007), where a linear extrapolation of D is unstable.
        finite = jnp.isfinite(h_prev) & (h_prev > 0) & (last == 0)
        c = jnp.where(finite, h / (2 * jnp.where(finite, h_prev, 1.0)), 0.0)
        d_hat = (1 + c) * d - c * d_prev
        x_next = (t_next / t) * x + ((1 - t_next) - t_next * (1 - t) / t) * d_hat
        return (x_next, d, h), None

    init = (x1, jnp.zeros_like(x1), jnp.zeros((), grid.dtype))
    last = jnp.zeros_like(grid[1:]).at[-1].set(1)
    (x, _, _), _ = jax.lax.scan(body, init, jnp.stack([grid[:-1], grid[1:], last], axis=1))
    return x


SAMPLERS = {"euler": euler_sample, "heun": heun_sample, "ab2": ab2_sample, "dpm2m": dpm2m_sample}


def sample(velocity: VelocityFn, x1, config: SamplerConfig):
    """Integrate ``velocity`` from noise ``x1 [N, L, D]`` with ``config`` (any ODE method)."""
    if config.method == "dino_reg":
        raise InvalidInputError("SamplerConfig(method='dino_reg') has no ODE to integrate; use rollout.predict")
    _, l, d = x1.shape
    shift = config.shift if config.shift is not None else shift_factor(l, d)
    grid = time_grid(config.num_steps, shift)
    return SAMPLERS[config.method](velocity, x1, grid)
