"""Which kernels compute the model's attention: a runtime choice, never a config field.

``"xla"`` (the default): XLA's own kernels and the einsum attention (``nn.attention``), on every
platform. ``"cudnn"``: on a GPU, cuDNN's fused attention for 16-bit inputs, chosen per lowering
platform with ``jax.lax.platform_dependent``, so one function still lowers for cpu, cuda and tpu
(elsewhere, and for float32, it is the XLA attention). A CPU runs XLA's kernels under either choice
(hand-written CPU kernels were measured and are not offered: docs/results.md#removed-measurements).

The choice is, from strongest to weakest: an explicit ``CDiTDH(cfg, kernels=...)``, the innermost
``with kernels.use("cudnn"):`` block, ``$RAE_NWM_JAX_KERNELS``, ``"xla"``. It is read when a model is
built (``api.apply_fn_for``), so a compiled function keeps the kernels it was traced with. The
choice never changes parameters, checkpoints or saved configs; the numbers agree to float rounding.
"""

from __future__ import annotations

import contextlib
import os

from rae_nwm_jax.errors import ConfigError

KERNELS = ("xla", "cudnn")
ENV = "RAE_NWM_JAX_KERNELS"

_stack: list[str] = []


def check(choice: str) -> str:
    if choice not in KERNELS:
        raise ConfigError(f"kernels {choice!r}; choose one of {KERNELS} (--kernels, ${ENV} or kernels.use)")
    return choice


def current() -> str:
    """The kernels in effect here (see the module docstring)."""
    if _stack:
        return _stack[-1]
    return check(os.environ.get(ENV, "xla") or "xla")


def resolve(choice: str | None) -> str:
    """``choice`` checked, or :func:`current` for None."""
    return current() if choice is None else check(choice)


@contextlib.contextmanager
def use(choice: str):
    """Build models with ``choice`` inside the block: ``with kernels.use("cudnn"): wm.predict(...)``."""
    _stack.append(check(choice))
    try:
        yield
    finally:
        _stack.pop()
