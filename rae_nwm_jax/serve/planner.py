"""The planner a server keeps warm: encoder + world model + CEM, batched over sessions.

A planning decision is one CEM call (``planning.cem.cem_plan``) for a batch of problems, each with
its own PRNG key, so a session's answer depends only on its own context, goal and key, never on
the sessions it was batched with. Batches are padded (repeating the last row) to a few fixed sizes
(powers of two up to ``max_batch``), so the server compiles a handful of programs once, at start.

Keys: session ``seed`` gives ``jax.random.key(seed)``; its decision ``k`` (0, 1, ...) uses
``fold_in(that key, k)`` (:func:`step_key`), which is what a caller passes to :meth:`Planner.plan`
to reproduce a server answer.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data.actions import action_to_metric
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
from rae_nwm_jax.planning.trajectory_samplers import Prior


@dataclasses.dataclass(frozen=True)
class PlanSettings:
    """What a session may choose (within :class:`Limits`); the rest of CEM is the server's."""

    num_samples: int = 120
    opt_steps: int = 1
    sampler_steps: int = 49


@dataclasses.dataclass(frozen=True)
class Limits:
    """Upper bounds on what a request may ask for."""

    max_samples: int = 256
    max_opt_steps: int = 8
    max_sampler_steps: int = 64

    def check(self, s: PlanSettings, num_elites: int) -> PlanSettings:
        for name, value, low, high in (("num_samples", s.num_samples, num_elites, self.max_samples),
                                       ("opt_steps", s.opt_steps, 1, self.max_opt_steps),
                                       ("sampler_steps", s.sampler_steps, 1, self.max_sampler_steps)):
            if not isinstance(value, int) or isinstance(value, bool) or not low <= value <= high:
                raise InvalidInputError(f"settings.{name}={value!r} is out of range: this server allows "
                                        f"integers in [{low}, {high}]")
        return s


class Plan(NamedTuple):
    """Planner output for ``B`` problems, ``H`` steps (host arrays)."""

    actions: np.ndarray  # [B, H, 3] per-step (dx, dy) metres and dyaw radians, in the agent's frame
    actions_normalized: np.ndarray  # [B, H, 3] the same in the model's units
    score: np.ndarray  # [B] predicted DINO distance of the plan's final frame to the goal


def step_key(seed: int, step: int) -> np.ndarray:
    """Raw ``uint32 [2]`` key of a session's decision ``step``: ``fold_in(key(seed), step)``."""
    return np.asarray(jax.random.key_data(jax.random.fold_in(jax.random.key(seed), step)))


def buckets(max_batch: int) -> tuple[int, ...]:
    """The padded batch sizes: powers of two below ``max_batch``, and ``max_batch``."""
    if max_batch < 1:
        raise InvalidInputError(f"max_batch must be >= 1, got {max_batch}")
    return tuple(sorted({2**i for i in range(int(math.log2(max_batch)) + 1)} | {max_batch}))


class Planner:
    """Encoder, world model, CEM settings and prior, with batched, padded, per-key planning.

    ``encoder`` must give the world model's tokens: its ``image_size // patch_size`` is the model's
    grid and its width the model's ``in_dim`` (checked here).
    """

    def __init__(self, world_model, encoder, cem: CEMConfig, prior: Prior, spacing: float,
                 default: PlanSettings | None = None, max_batch: int = 8, sampler: str = "euler",
                 shift: float | None = None):
        cfg = world_model.cfg
        if encoder.image_size is None or encoder.image_size // encoder.patch_size != cfg.grid \
                or encoder.hidden_size != cfg.in_dim:
            raise InvalidInputError(
                f"the encoder gives {encoder.hidden_size}-channel tokens on a grid of "
                f"{None if encoder.image_size is None else encoder.image_size // encoder.patch_size}; the world "
                f"model needs {cfg.in_dim} channels on a {cfg.grid}x{cfg.grid} grid (encoder image size "
                f"{cfg.grid * encoder.patch_size})")  # fmt: skip
        self.world_model, self.encoder, self.cem, self.prior, self.spacing = world_model, encoder, cem, prior, spacing
        self.sampler = sampler  # the ODE method; the step count is a session setting
        self.shift = shift  # the time-grid shift (None: from the token shape)
        self.default = default or PlanSettings(cem.num_samples, cem.opt_steps, 49)
        self.buckets = buckets(max_batch)
        self.mu, self.sigma = (jnp.asarray(a) for a in prior.arrays(cem.num_control_points))

    @property
    def max_batch(self) -> int:
        return self.buckets[-1]

    @property
    def context(self) -> int:
        return self.world_model.cfg.context

    @property
    def image_size(self) -> int:
        return self.encoder.image_size

    def cem_config(self, s: PlanSettings) -> CEMConfig:
        return dataclasses.replace(self.cem, num_samples=s.num_samples, opt_steps=s.opt_steps)

    def rollout_fn(self, sampler_steps: int) -> WorldModelRollout:
        """Equal for equal steps, so each setting compiles once."""
        return WorldModelRollout(self.world_model.apply_fn, SamplerConfig(self.sampler, sampler_steps, self.shift))

    def encode(self, images) -> np.ndarray:
        """Images ``[B, H, W, 3]`` float in [0, 1] (resized by the encoder) -> tokens ``[B, L, D]``."""
        return np.asarray(self.encoder.encode(np.asarray(images, np.float32)))

    def plan(self, context, goal, keys, settings: PlanSettings | None = None) -> Plan:
        """Plan ``B <= max_batch`` problems: context ``[B, C, L, D]``, goal ``[B, L, D]`` tokens,
        raw keys ``uint32 [B, 2]`` (:func:`step_key`)."""
        s = settings or self.default
        context, goal, keys = np.asarray(context, np.float32), np.asarray(goal, np.float32), np.asarray(keys, np.uint32)
        b = len(context)
        if not 1 <= b <= self.max_batch or len(goal) != b or keys.shape != (b, 2):
            raise InvalidInputError(f"plan: {b} contexts, {len(goal)} goals and keys {keys.shape} for a planner "
                                    f"of max_batch {self.max_batch}")  # fmt: skip
        size = next(n for n in self.buckets if n >= b)

        def pad(a):
            return np.concatenate([a, np.repeat(a[-1:], size - b, axis=0)]) if size > b else a

        res = cem_plan(self.world_model.variables, pad(context), pad(goal), self.mu, self.sigma, pad(keys),
                       rollout_fn=self.rollout_fn(s.sampler_steps), cfg=self.cem_config(s))
        normalized = np.asarray(res.actions)[:b]
        return Plan(np.asarray(action_to_metric(normalized, self.spacing)), normalized, np.asarray(res.score)[:b])

    def plan_images(self, context_images, goal_image, keys, settings: PlanSettings | None = None) -> Plan:
        """:meth:`plan` from ``uint8`` images: context ``[B, C, H, W, 3]``, goal ``[B, H, W, 3]``."""
        ctx = np.asarray(context_images, np.float32) / 255.0
        b, c = ctx.shape[:2]
        tokens = self.encode(ctx.reshape(b * c, *ctx.shape[2:]))
        goal = self.encode(np.asarray(goal_image, np.float32) / 255.0)
        return self.plan(tokens.reshape(b, c, *tokens.shape[1:]), goal, keys, settings)

    def warm_up(self, settings: PlanSettings | None = None) -> list[int]:
        """Compile the encoder and every padded batch size for ``settings``; returns the sizes."""
        cfg = self.world_model.cfg
        view = self.encode(np.zeros((1, self.image_size, self.image_size, 3), np.float32))
        for n in self.buckets:
            ctx = np.broadcast_to(view[:, None], (n, cfg.context, *view.shape[1:]))
            self.plan(ctx, np.repeat(view, n, axis=0), np.stack([step_key(0, i) for i in range(n)]), settings)
        return list(self.buckets)
