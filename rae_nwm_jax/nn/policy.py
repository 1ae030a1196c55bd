"""The dtype rules the layers compute by (docs/protocol.md#precision): one small object that the world
model's and the encoder's layers ask for every op whose dtype torch's autocast decides, so float32,
a config's bf16 compute and bf16 autocast are one code path.

``Policy(compute)``, no autocast: this project's rules. Linear layers compute in ``compute``
(``"float32"``; a config's ``model.dtype="bfloat16"`` gives bf16 operands, product and bias, as
``flax.linen.Dense(dtype=jnp.bfloat16)``); norms compute in float32 and return their input's dtype;
the DDT head's residual stream is float32; activations run as JAX runs them.

``Policy("bfloat16", autocast=True, device=...)``: ``torch.autocast(device, torch.bfloat16)``,
``device="cuda"`` (what the authors' GPUs ran) or ``"cpu"``:

- matmul, linear, convolution, ``scaled_dot_product_attention``: bf16 operands (float32 parameters
  cast where they are used), float32 accumulation, a bf16 result. The bias joins the float32 sum
  (one rounding) except where torch adds it to the rounded product (two roundings): ``at::linear``
  of a non-contiguous input, which the authors' residual streams are (transposed views of their
  1x1 convolution's output; ``"strided_linear"``), and on CUDA every convolution (cuDNN's has no bias;
  CPU's oneDNN convolution adds it inside);
- ``layer_norm``: a float32 result on CUDA, the input's dtype on CPU (CPU's autocast lists no
  normalization; the difference shows at the DDT head's final norm, whose input is bf16);
- every other op (gelu, silu, sigmoid, add, mul, concatenation, the RMSNorm module's own steps)
  runs in its inputs' dtype, bf16 meeting float32 promoting to float32 as in torch; torch computes
  an elementwise op of a bf16 tensor in float32 and rounds once, and so does :meth:`Policy.act`.
  (CUDA also lists softmax, exp, log, pow and sums for float32; these networks apply them to
  float32 tensors or inside the attention kernel only.)
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

import jax
import jax.numpy as jnp

from rae_nwm_jax import precision as precision_choice

F32 = jnp.float32
TORCH_LAYERS = ("linear", "strided_linear", "conv")
# Autocast's bf16 operands run at their native precision whatever jax.default_matmul_precision says
# (the encoder's "highest" is for its float32 resizes, which torch computes in float32).
NATIVE = jax.lax.Precision.DEFAULT


@dataclasses.dataclass(frozen=True)
class Policy:
    """``compute``: the linear layers' operand dtype (``"float32"`` or ``"bfloat16"``; bf16 under
    autocast); ``autocast``: torch's bf16 autocast rules instead of this project's; ``device``: whose
    autocast, ``"cuda"`` or ``"cpu"`` (module docstring)."""

    compute: str = "float32"
    autocast: bool = False
    device: str = "cuda"

    @property
    def dtype(self) -> jnp.dtype:
        return jnp.dtype(self.compute)

    def linear(self, x: jax.Array, kernel: jax.Array, bias: jax.Array | None = None,
               torch_layer: str = "linear") -> jax.Array:
        """``torch.nn.functional.linear`` with ``kernel [in, out]``: ``x [..., in] -> [..., out]``.

        Autocast: bf16 operands, float32 products and sum, then the bf16 bias, where ``torch_layer``
        (``TORCH_LAYERS``) says torch adds it: ``"linear"``, to the float32 sum, rounding once (addmm);
        ``"strided_linear"``, to the product rounded to bf16 (``at::linear`` of a non-contiguous input
        runs matmul, then add); ``"conv"``, a 1x1 convolution, as :meth:`conv`.
        Otherwise ``flax.linen.Dense(dtype=compute)``: operands, product and bias in ``compute``.
        """
        dims = (((x.ndim - 1,), (0,)), ((), ()))
        c = self.dtype
        if self.autocast:
            y = jax.lax.dot_general(x.astype(c), kernel.astype(c), dims, precision=NATIVE, preferred_element_type=F32)
            separate = torch_layer == "strided_linear" or (torch_layer == "conv" and self.device == "cuda")
            return y.astype(c) if bias is None else self._add_bias(y, bias, separate)
        y = jax.lax.dot_general(x.astype(c), kernel.astype(c), dims)
        return y if bias is None else y + bias.astype(c)

    def conv(self, x: jax.Array, kernel: jax.Array, bias: jax.Array, strides: tuple[int, int]) -> jax.Array:
        """``torch.nn.functional.conv2d`` without padding on channels-last ``x [B, H, W, C]``, ``kernel
        [kh, kw, C, out]`` -> ``[B, H', W', out]``. Autocast: bf16 operands, a float32 sum, the bias
        added after rounding on CUDA (cuDNN), before on CPU (oneDNN). Otherwise
        ``flax.linen.Conv(padding="VALID", dtype=compute)``."""
        dn = jax.lax.conv_dimension_numbers(x.shape, kernel.shape, ("NHWC", "HWIO", "NHWC"))
        c = self.dtype
        conv = lambda x, k, **kw: jax.lax.conv_general_dilated(  # noqa: E731
            x, k, strides, "VALID", lhs_dilation=(1, 1), rhs_dilation=(1, 1), dimension_numbers=dn, **kw)
        if self.autocast:
            y = conv(x.astype(c), kernel.astype(c), precision=NATIVE, preferred_element_type=F32)
            return self._add_bias(y, bias, self.device == "cuda")
        return conv(x.astype(c), kernel.astype(c)) + bias.astype(c)

    def _add_bias(self, y32: jax.Array, bias: jax.Array, separate: bool) -> jax.Array:
        """Autocast's bf16 result of a float32 product ``y32`` plus ``bias``: rounded once, or with
        ``separate`` the product rounded to bf16 first. The sum is written in float32 either way:
        a bf16 add would let XLA skip the first rounding (excess precision)."""
        c = self.dtype
        y = y32.astype(c).astype(F32) if separate else y32
        return (y + bias.astype(c).astype(F32)).astype(c)

    def attention_operands(self, *xs: jax.Array) -> tuple[jax.Array, ...]:
        """The operands ``scaled_dot_product_attention`` sees: cast to bf16 under autocast, else as given."""
        return tuple(a.astype(self.dtype) for a in xs) if self.autocast else xs

    def act(self, fn: Callable[[jax.Array], jax.Array], x: jax.Array) -> jax.Array:
        """An elementwise activation (silu, gelu, sigmoid) in ``x``'s dtype; under autocast computed in
        float32 and rounded once, as torch's kernels compute a bf16 tensor."""
        return fn(x.astype(F32)).astype(x.dtype) if self.autocast else fn(x)

    def layer_norm_result(self, y32: jax.Array, x: jax.Array) -> jax.Array:
        """A layer norm of ``x`` computed in float32 as ``y32``: float32 under CUDA's autocast (which
        lists ``layer_norm`` for float32), else in ``x``'s dtype (torch computes it in float32 and
        rounds once)."""
        return y32 if self.autocast and self.device == "cuda" else y32.astype(x.dtype)

    def rms_norm_result(self, normed32: jax.Array, x: jax.Array, weight: jax.Array) -> jax.Array:
        """The reference RMSNorm's last step on ``normed32 = x / rms(x)`` (float32) and its float32
        ``weight``: under autocast torch's ``normed.type_as(x) * weight`` (a bf16 ``x`` rounds, then
        the product promotes to float32), else the product in float32, returned in ``x``'s dtype."""
        return normed32.astype(x.dtype) * weight if self.autocast else (normed32 * weight).astype(x.dtype)

    def residual(self, x: jax.Array) -> jax.Array:
        """A residual stream that starts as a linear layer's output (the DDT head's ``h``): float32
        without autocast (this project's choice), under autocast the linear's bf16 (torch adds no cast)."""
        return x if self.autocast else x.astype(F32)


FLOAT32 = Policy()


AUTOCAST_DEVICES = {"bf16_autocast": "cuda", "bf16_autocast_cpu": "cpu"}


def policy_for(choice: str | None, compute: str = "float32") -> Policy:
    """The policy of a ``rae_nwm_jax.precision`` choice (None: the current one) for a model whose
    config computes in ``compute``: bf16 autocast as on CUDA or on a CPU, or the config's own rules."""
    choice = precision_choice.resolve(choice)
    if choice in AUTOCAST_DEVICES:
        return Policy("bfloat16", autocast=True, device=AUTOCAST_DEVICES[choice])
    return Policy(compute)
