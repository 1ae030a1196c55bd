"""Train state: one pytree holding everything a resume needs (except the data iterator, kept as JSON).

``params`` are the trainable float32 master weights; ``constants`` (Gaussian-Fourier ``W``s, the frozen
``pos_embed``) travel with the state so a checkpoint is self-contained, but never reach the optimizer.
"""

from __future__ import annotations

from typing import Any

import flax.struct
import jax
import jax.numpy as jnp
import optax


@flax.struct.dataclass
class TrainState:
    step: jax.Array  # int32 scalar: number of optimizer updates applied
    params: Any
    constants: Any
    opt_state: Any
    ema_params: Any


def create_train_state(variables: dict, optimizer: optax.GradientTransformation) -> TrainState:
    """``variables = {"params": ..., "constants": ...}`` (``constants`` optional) -> a fresh state."""
    if "params" not in variables:
        raise KeyError(f"model variables need a 'params' collection; got collections {sorted(variables)}")
    params = variables["params"]
    return TrainState(
        step=jnp.zeros((), jnp.int32),
        params=params,
        constants=variables.get("constants", {}),
        opt_state=optimizer.init(params),
        ema_params=jax.tree.map(jnp.array, params),
    )
