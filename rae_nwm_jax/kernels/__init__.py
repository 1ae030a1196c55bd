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

from rae_nwm_jax.runtime_choice import RuntimeChoice

KERNELS = ("xla", "cudnn")
ENV = "RAE_NWM_JAX_KERNELS"

_CHOICE = RuntimeChoice("kernels", KERNELS, ENV, "--kernels")
check, current, resolve = _CHOICE.check, _CHOICE.current, _CHOICE.resolve
use = _CHOICE.use  # ``with kernels.use("cudnn"): wm.predict(...)`` builds models with cuDNN's attention
