"""The planner a server keeps warm: encoder + world model + CEM, batched over sessions.

Camera frames (uint8 ``[B, H, W, 3]``, any size) are prepared as the token cache's frames were:
NWM's 4:3 centre crop and PIL's bilinear resize to ``frame_size`` (:mod:`rae_nwm_jax.data.frames`,
the function ``cache-tokens`` runs), scaled to [0, 1] as the cache does (``nwm_format``'s model
range and back), then the encoder resizes them to its own input (:meth:`Planner.encode_frames`).

A planning decision is one CEM call (``planning.cem.cem_plan``) for a batch of problems, each with
its own PRNG key. Batches of problems (and of frames to encode) are padded, repeating the last row,
to a few fixed sizes (powers of two up to ``max_batch``), so the server compiles a handful of
programs once, at start (:meth:`Planner.warm_up`).

What holds exactly. A session's answer depends on its own context, goal and key, never on the
other problems of its batch, up to float32 rounding: a batch of 2 and a batch of 1 are different
XLA programs, which may round differently on some CPUs (seen on an AMD EPYC: scores 6e-8 apart,
equal actions; ``tests/test_serve.py`` allows 1e-5). Bit for bit, a server answer equals
:meth:`Planner.plan` called with the same problems in the same rows (the step's ``batch_size``
and ``batch_index``), their frames encoded as the server did (:meth:`Planner.encode_frames` of
the batch's views in one call, of each goal alone): then both run the very same compiled
programs on the same inputs.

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

from rae_nwm_jax.data import frames as frames_lib
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.actions import action_to_metric
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
from rae_nwm_jax.planning.trajectory_samplers import ControlPointPrior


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
    grid and its width the model's ``in_dim`` (checked here). ``frame_size``: the side, in pixels,
    of the frames the world model's token cache was encoded from (``cache-tokens --image-size``;
    NWM's 224 by default): camera frames are prepared at this size, then resized by the encoder.
    """

    def __init__(self, world_model, encoder, cem: CEMConfig, prior: ControlPointPrior, spacing: float,
                 default: PlanSettings | None = None, max_batch: int = 8, sampler: str = "euler",
                 shift: float | None = None, frame_size: int = nwm_format.IMAGE_SIZE):
        cfg = world_model.cfg
        if encoder.image_size is None or encoder.image_size // encoder.patch_size != cfg.grid \
                or encoder.hidden_size != cfg.in_dim:
            raise InvalidInputError(
                f"the encoder gives {encoder.hidden_size}-channel tokens on a grid of "
                f"{None if encoder.image_size is None else encoder.image_size // encoder.patch_size}; the world "
                f"model needs {cfg.in_dim} channels on a {cfg.grid}x{cfg.grid} grid (encoder image size "
                f"{cfg.grid * encoder.patch_size})")  # fmt: skip
        if not (isinstance(frame_size, int) and frame_size >= 1):
            raise InvalidInputError(f"frame_size must be an integer >= 1 (pixels), got {frame_size!r}")
        self.world_model, self.encoder, self.cem, self.prior, self.spacing = world_model, encoder, cem, prior, spacing
        self.sampler = sampler  # the ODE method; the step count is a session setting
        self.shift = shift  # the time-grid shift (None: from the token shape)
        self.frame_size = frame_size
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
        """The encoder's input side (pixels)."""
        return self.encoder.image_size

    def cem_config(self, s: PlanSettings) -> CEMConfig:
        return dataclasses.replace(self.cem, num_samples=s.num_samples, opt_steps=s.opt_steps)

    def rollout_fn(self, sampler_steps: int) -> WorldModelRollout:
        """Equal for equal steps, so each setting compiles once."""
        # The model's family's sampler (NWM's: diffusion), with this server's method and shift.
        return WorldModelRollout(self.world_model.apply_fn,
                                 self.world_model.sampler_for(self.sampler, sampler_steps, self.shift))

    def _pad(self, a: np.ndarray) -> np.ndarray:
        """``a [b, ...]`` (``1 <= b <= max_batch``) padded to the next bucket by repeating its last row."""
        size = next(n for n in self.buckets if n >= len(a))
        return np.concatenate([a, np.repeat(a[-1:], size - len(a), axis=0)]) if size > len(a) else a

    def encode(self, images) -> np.ndarray:
        """Images ``[B, H, W, 3]`` float in [0, 1] (resized by the encoder) -> tokens ``[B, L, D]``,
        one encoder call per ``max_batch`` images, each padded to a bucket."""
        images = np.asarray(images, np.float32)
        return np.concatenate([np.asarray(self.encoder.encode(self._pad(images[i:i + self.max_batch])))
                               [:len(images[i:i + self.max_batch])] for i in range(0, len(images), self.max_batch)])

    def prepare_frames(self, frames) -> np.ndarray:
        """Camera frames uint8 ``[B, H, W, 3]`` (any size) -> uint8 ``[B, S, S, 3]``, ``S = frame_size``:
        the token cache's crop and resize (:func:`rae_nwm_jax.data.frames.prepare_frames`)."""
        frames = np.asarray(frames)
        if frames.ndim != 4:
            raise InvalidInputError(f"camera frames must be uint8 [B, H, W, 3], got {frames.dtype} {frames.shape}")
        return frames_lib.prepare_frames(frames, self.frame_size)

    def encode_prepared(self, prepared) -> np.ndarray:
        """Prepared frames uint8 ``[B, S, S, 3]`` (:meth:`prepare_frames`) -> tokens ``[B, L, D]``,
        scaled to [0, 1] as the token cache does (``to_encoder_range(to_model_range(u8))``)."""
        return self.encode(nwm_format.to_encoder_range(nwm_format.to_model_range(np.asarray(prepared, np.uint8))))

    def encode_frames(self, frames) -> np.ndarray:
        """Camera frames uint8 ``[B, H, W, 3]`` of any size -> tokens ``[B, L, D]``: prepared as the
        token cache's frames, then encoded (module docstring)."""
        return self.encode_prepared(self.prepare_frames(frames))

    def plan(self, context, goal, keys, settings: PlanSettings | None = None) -> Plan:
        """Plan ``B <= max_batch`` problems: context ``[B, C, L, D]``, goal ``[B, L, D]`` tokens,
        raw keys ``uint32 [B, 2]`` (:func:`step_key`)."""
        s = settings or self.default
        context, goal, keys = np.asarray(context, np.float32), np.asarray(goal, np.float32), np.asarray(keys, np.uint32)
        b = len(context)
        if not 1 <= b <= self.max_batch or len(goal) != b or keys.shape != (b, 2):
            raise InvalidInputError(f"plan: {b} contexts, {len(goal)} goals and keys {keys.shape} for a planner "
                                    f"of max_batch {self.max_batch}")  # fmt: skip
        res = cem_plan(self.world_model.variables, self._pad(context), self._pad(goal), self.mu, self.sigma,
                       self._pad(keys), rollout_fn=self.rollout_fn(s.sampler_steps), cfg=self.cem_config(s))
        normalized = np.asarray(res.actions)[:b]
        return Plan(np.asarray(action_to_metric(normalized, self.spacing)), normalized, np.asarray(res.score)[:b])

    def plan_images(self, context_frames, goal_frame, keys, settings: PlanSettings | None = None) -> Plan:
        """:meth:`plan` from uint8 camera frames of any size (:meth:`encode_frames`): context
        ``[B, C, H, W, 3]`` (oldest first), goal ``[B, H, W, 3]``."""
        ctx = np.asarray(context_frames)
        if ctx.ndim != 5:
            raise InvalidInputError(f"context frames must be uint8 [B, C, H, W, 3], got {ctx.dtype} {ctx.shape}")
        b, c = ctx.shape[:2]
        tokens = self.encode_frames(ctx.reshape(b * c, *ctx.shape[2:]))
        return self.plan(tokens.reshape(b, c, *tokens.shape[1:]), self.encode_frames(goal_frame), keys, settings)

    def warm_up(self, settings: PlanSettings | None = None) -> list[int]:
        """Compile the encoder and the planner for every padded batch size (``settings``); returns the sizes."""
        cfg = self.world_model.cfg
        prepared = np.zeros((1, self.frame_size, self.frame_size, 3), np.uint8)
        for n in self.buckets:
            view = self.encode_prepared(np.repeat(prepared, n, axis=0))[:1]
            ctx = np.broadcast_to(view[:, None], (n, cfg.context, *view.shape[1:]))
            self.plan(ctx, np.repeat(view, n, axis=0), np.stack([step_key(0, i) for i in range(n)]), settings)
        return list(self.buckets)
