"""Which precision the encoder and the world model compute in: a runtime choice, never a config field
(docs/protocol.md#precision).

``"float32"`` (the default): no autocast. A model computes as its config says: float32 for a
converted checkpoint and every preset but the paper recipe's training (``model.dtype="bfloat16"``
keeps its bf16 linear layers); the encoder in float32 at ``Encoder.matmul_precision``.
``"bf16_autocast"``: the rules of ``torch.autocast("cuda", torch.bfloat16)``, which the authors ran
their encoder and world model under: matmuls, linear layers, convolutions and attention take bf16
operands and give bf16 results (float32 accumulation), layer norm gives float32, every other op
keeps its inputs' dtype with torch's promotion; parameters stay float32. ``"bf16_autocast_cpu"``:
the same with torch's CPU autocast, which differs in two ops (its layer norm keeps a bf16 input
bf16, its convolution rounds once): to compare with torch run on a CPU, as the parity tests do.
The rules themselves are ``rae_nwm_jax.nn.policy.Policy``.

The choice is, from strongest to weakest: an explicit ``CDiTDH(cfg, precision=...)``, the innermost
``with precision.use("bf16_autocast"):`` block, ``$RAE_NWM_JAX_PRECISION``, ``"float32"``. It is
read when a model's apply function is built (``api.apply_fn_for``) and when ``Encoder.encode`` is
called, and is part of the jit cache key, so a compiled function keeps the precision it was traced
with. It never changes parameters, checkpoints or saved configs. This module imports no JAX (the
command line reads ``PRECISIONS``).
"""

from __future__ import annotations

import contextlib
import os

from rae_nwm_jax.errors import ConfigError

PRECISIONS = ("float32", "bf16_autocast", "bf16_autocast_cpu")
ENV = "RAE_NWM_JAX_PRECISION"

_stack: list[str] = []


def check(choice: str) -> str:
    if choice not in PRECISIONS:
        raise ConfigError(f"precision {choice!r}; choose one of {PRECISIONS} (--precision, ${ENV} or precision.use)")
    return choice


def current() -> str:
    """The precision in effect here (see the module docstring)."""
    if _stack:
        return _stack[-1]
    return check(os.environ.get(ENV, "float32") or "float32")


def resolve(choice: str | None) -> str:
    """``choice`` checked, or :func:`current` for None."""
    return current() if choice is None else check(choice)


@contextlib.contextmanager
def use(choice: str):
    """Build models and encode with ``choice`` inside the block:
    ``with precision.use("bf16_autocast"): wm.predict(...)``."""
    _stack.append(check(choice))
    try:
        yield
    finally:
        _stack.pop()
