"""AdaLN modulation (DiT's adaLN-Zero, docs/protocol.md#transition-model)."""

from __future__ import annotations

import jax


def modulate(x: jax.Array, shift: jax.Array, scale: jax.Array) -> jax.Array:
    """``x * (1 + scale) + shift``.

    ``x`` is ``[N, L, D]``; ``shift``/``scale`` are per-token ``[N, L, D]`` (DDT head) or a global
    ``[N, 1, D]`` (backbone: the caller adds the token axis so the broadcast is explicit).
    """
    return x * (1 + scale) + shift
