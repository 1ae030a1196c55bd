"""Optimizer and EMA (reference recipe, docs/protocol.md#training-recipe).

Reference code: AdamW lr 1e-4 -> 1e-6 linear decay, no warmup, betas (0.9, 0.95), wd 0,
grad-norm clip 1.0, EMA 0.9999 every step. Paper text: 2e-4 -> 2e-6 (``configs/paper_recipe.py``).
"""

from __future__ import annotations

import jax
import optax

from rae_nwm_jax.errors import InvalidInputError


def learning_rate_schedule(train_cfg: dict) -> optax.Schedule:
    """Linear decay ``lr -> end_lr`` over ``decay_steps`` (after optional linear warmup), then constant."""
    lr, end_lr = float(train_cfg["lr"]), float(train_cfg["end_lr"])
    warmup = int(train_cfg["warmup_steps"])
    decay_steps = int(train_cfg["decay_steps"] or train_cfg["num_steps"])
    if decay_steps <= warmup:
        raise InvalidInputError(f"train.decay_steps={decay_steps} must exceed train.warmup_steps={warmup}")
    decay = optax.linear_schedule(lr, end_lr, decay_steps - warmup)
    if warmup == 0:
        return decay
    return optax.join_schedules([optax.linear_schedule(0.0, lr, warmup), decay], [warmup])


def make_optimizer(train_cfg: dict) -> optax.GradientTransformation:
    """Global-norm clipping then AdamW; the optimizer only ever sees the ``params`` collection."""
    return optax.chain(
        optax.clip_by_global_norm(float(train_cfg["grad_clip"])),
        optax.adamw(
            learning_rate_schedule(train_cfg),
            b1=float(train_cfg["b1"]),
            b2=float(train_cfg["b2"]),
            eps=float(train_cfg["eps"]),
            weight_decay=float(train_cfg["weight_decay"]),
        ),
    )


def ema_update(ema_params, params, decay: float):
    """``ema <- decay * ema + (1 - decay) * params`` (the reference updates it after every step)."""
    return jax.tree.map(lambda e, p: decay * e + (1.0 - decay) * p, ema_params, params)
