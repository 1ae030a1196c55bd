"""ODE samplers for the flow model: Euler (the reference's) and Heun (REFERENCE.md section 5).

A velocity function is ``velocity(x [N, L, D], t [N]) -> [N, L, D]``; sampling integrates
``dx/dt = v`` from ``t = 1`` (noise) down the shifted time grid. Both samplers are ``lax.scan``
loops, so they trace the velocity once and can run inside ``jit``/``vmap``; build the velocity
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

METHODS = ("euler", "heun", "dino_reg")


@dataclasses.dataclass(frozen=True)
class SamplerConfig:
    """How to turn the network into a prediction (hashable: pass it as a static jit argument).

    method: ``"euler"`` (reference), ``"heun"`` (2nd order, 2 evaluations per step) or
      ``"dino_reg"`` (one evaluation of a regression-trained network, supplement C).
    num_steps: grid intervals S; the grid has S + 1 points. 49 is the reference (49 evaluations).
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
        return {"euler": self.num_steps, "heun": 2 * self.num_steps, "dino_reg": 1}[self.method]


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


def sample(velocity: VelocityFn, x1, config: SamplerConfig):
    """Integrate ``velocity`` from noise ``x1 [N, L, D]`` with ``config`` (euler or heun)."""
    if config.method == "dino_reg":
        raise InvalidInputError("SamplerConfig(method='dino_reg') has no ODE to integrate; use rollout.predict")
    _, l, d = x1.shape
    shift = config.shift if config.shift is not None else shift_factor(l, d)
    grid = time_grid(config.num_steps, shift)
    return (euler_sample if config.method == "euler" else heun_sample)(velocity, x1, grid)
