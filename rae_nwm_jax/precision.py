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

from rae_nwm_jax.runtime_choice import RuntimeChoice

PRECISIONS = ("float32", "bf16_autocast", "bf16_autocast_cpu")
ENV = "RAE_NWM_JAX_PRECISION"

_CHOICE = RuntimeChoice("precision", PRECISIONS, ENV, "--precision")
check, current, resolve = _CHOICE.check, _CHOICE.current, _CHOICE.resolve
use = _CHOICE.use  # ``with precision.use("bf16_autocast"): wm.predict(...)`` builds and encodes in bf16
