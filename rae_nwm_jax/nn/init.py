"""Initializers of the reference (docs/protocol.md#transition-model).

Every linear layer is xavier-uniform with a zero bias; the timestep/action embedder MLPs are
N(0, 0.02); adaLN output layers and the final linear are zero so the untrained model gives v = 0.
Returned as ``nn.Dense`` keyword arguments.
"""

from __future__ import annotations

import flax.linen as nn


def linear_init() -> dict:
    """Xavier-uniform kernel, zero bias (the reference's ``_basic_init``)."""
    return {"kernel_init": nn.initializers.xavier_uniform(), "bias_init": nn.initializers.zeros}


def embedder_init() -> dict:
    """N(0, 0.02) kernel, zero bias (timestep and action embedder MLPs)."""
    return {"kernel_init": nn.initializers.normal(0.02), "bias_init": nn.initializers.zeros}


def zero_init() -> dict:
    """Zero kernel and bias (adaLN-Zero outputs, final linear)."""
    return {"kernel_init": nn.initializers.zeros, "bias_init": nn.initializers.zeros}
