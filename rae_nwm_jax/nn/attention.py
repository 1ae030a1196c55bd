"""Attention layers of CDiT-DH (docs/protocol.md#transition-model).

Tokens are ``[N, L, D]``, heads split D contiguously."""

from __future__ import annotations

import functools

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax import kernels as kernel_choice
from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.init import linear_init
from rae_nwm_jax.nn.policy import FLOAT32, NATIVE, Policy
from rae_nwm_jax.nn.rope import apply_rope


def scaled_dot_product(q: jax.Array, k: jax.Array, v: jax.Array, kernels: str | None = None,
                       policy: Policy = FLOAT32) -> jax.Array:
    """``softmax(q k^T / sqrt(hd)) v`` with q ``[N, Lq, H, hd]``, k, v ``[N, Lk, H, hd]`` -> ``[N, Lq, H, hd]``.

    XLA (the default, and wherever the opt-in does not apply): heads move next to the batch
    (``[N, H, L, hd]``) so both products are plain batched matmuls (:func:`_attend`). ``"cudnn"``
    (``rae_nwm_jax.kernels``): on a GPU for 16-bit inputs, per lowering platform,
    ``jax.nn.dot_product_attention(implementation="cudnn")`` (cuDNN's fused kernel needs bf16/f16).
    Under ``policy.autocast`` this is torch's ``scaled_dot_product_attention`` under bf16 autocast:
    bf16 operands and result, float32 logits, softmax and accumulation inside.
    """
    q, k, v = policy.attention_operands(q, k, v)
    einsum_attention = functools.partial(_einsum_attention, autocast=policy.autocast)
    choice = kernel_choice.resolve(kernels)
    if choice == "cudnn" and jnp.dtype(q.dtype).itemsize == 2 and _cudnn_present():
        fused = lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="cudnn")  # noqa: E731
        return jax.lax.platform_dependent(q, k, v, cuda=fused, default=einsum_attention)
    return einsum_attention(q, k, v)


def _cudnn_present() -> bool:
    """Whether this process can trace cuDNN attention at all (it has a GPU backend). Without one it
    cannot lower for cuda either, so the XLA attention is all that is needed."""
    try:
        return bool(jax.devices("gpu"))
    except RuntimeError:
        return False


def _attend(q: jax.Array, k: jax.Array, v: jax.Array, autocast: bool = False) -> jax.Array:
    """Attention over the last two axes, ``q [..., Lq, hd]``, ``k, v [..., Lk, hd]`` -> ``[..., Lq, hd]``.

    ``exp(l - max l) v / sum exp(l - max l)`` with float32 logits whatever the compute dtype, and the
    normalisation applied to the ``[Lq, hd]`` output rather than to the ``[Lq, Lk]`` probabilities,
    so the unnormalised ``exp`` is what meets ``v`` in its dtype. ``q`` is scaled before its product;
    with ``autocast`` (bf16 operands) the float32 logits are scaled instead, as torch's fused kernels
    do, so no scaled ``q`` is rounded to bf16 (measured on torch's CPU kernel: docs/protocol.md#precision).
    """
    scale = q.shape[-1] ** -0.5
    if autocast:
        logits = jnp.einsum("...qd,...kd->...qk", q, k, preferred_element_type=jnp.float32, precision=NATIVE) * scale
    else:
        q = (q.astype(jnp.float32) * scale).astype(q.dtype)
        logits = jnp.einsum("...qd,...kd->...qk", q, k, preferred_element_type=jnp.float32)
    e = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    out = jnp.einsum("...qk,...kd->...qd", e.astype(v.dtype), v, preferred_element_type=jnp.float32,
                     precision=NATIVE if autocast else None)
    return (out / jnp.sum(e, axis=-1, keepdims=True)).astype(v.dtype)


def _einsum_attention(q, k, v, autocast: bool = False):
    return jnp.swapaxes(_attend(*(jnp.swapaxes(a, 1, 2) for a in (q, k, v)), autocast=autocast), 1, 2)


def split_heads(x: jax.Array, heads: int) -> jax.Array:
    """``[N, L, D] -> [N, L, H, D/H]`` (heads are contiguous channel blocks, as in torch)."""
    return x.reshape(*x.shape[:2], heads, x.shape[-1] // heads)


class SelfAttention(nn.Module):
    """Self-attention with a fused ``qkv`` projection (with bias) and 2D RoPE on q and k.

    ``x [N, L, D]``, ``rope = (cos, sin)`` each ``[L, D/heads]`` -> ``[N, L, D]``. Params ``qkv``
    (D -> 3D, packed q;k;v then heads, as torch's ``reshape(N, L, 3, H, hd)``) and ``proj``. Under
    autocast it is the authors' ``NormAttention`` (RAE's, ``fused_attn=True``): ``qkv`` reads the strided
    residual stream (a ``"strided_linear"``, ``Policy.linear``), the product is ``scaled_dot_product_attention``.
    """

    heads: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, rope: tuple[jax.Array, jax.Array]) -> jax.Array:
        n, length, dim = x.shape
        qkv = Dense(3 * dim, self.policy, name="qkv", torch_layer="strided_linear", **linear_init())(x)
        q, k, v = jnp.moveaxis(qkv.reshape(n, length, 3, self.heads, dim // self.heads), 2, 0)
        # RoPE returns qkv's dtype; torch's promotes to float32, which the attention casts straight
        # back to bf16 under autocast, so the values it sees are the same.
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        out = scaled_dot_product(q, k, v, self.kernels, self.policy).reshape(n, length, dim)
        return Dense(dim, self.policy, name="proj", **linear_init())(out)


class PackedInProjection(nn.Module):
    """torch MHA's packed input projection: ``kernel [D, 3D]`` (q;k;v columns), ``bias [3D]``.

    ``x [N, Lq, D]``, ``ctx [N, Lk, D]`` -> ``q [N, Lq, D]``, ``k, v [N, Lk, D]``.
    """

    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        dim = x.shape[-1]
        # torch: xavier_uniform_ over the whole [3D, D] weight (fan_in D, fan_out 3D), zero bias
        kernel = self.param("kernel", nn.initializers.xavier_uniform(), (dim, 3 * dim), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (3 * dim,), jnp.float32)
        # torch's batch-first MHA projects ``x.transpose(0, 1)``: always strided for the query stream,
        # and strided for the (contiguous) context exactly when N > 1, which decides how torch rounds
        # the bias under autocast (Policy.linear).
        q = self.policy.linear(x, kernel[:, :dim], bias[:dim], "strided_linear")
        ctx_layer = "strided_linear" if ctx.shape[0] > 1 else "linear"
        k = self.policy.linear(ctx, kernel[:, dim : 2 * dim], bias[dim : 2 * dim], ctx_layer)
        v = self.policy.linear(ctx, kernel[:, 2 * dim :], bias[2 * dim :], ctx_layer)
        return q, k, v


class CrossAttention(nn.Module):
    """``torch.nn.MultiheadAttention(D, heads, bias=True, add_bias_kv=True)`` with its parameter packing.

    ``x [N, Lq, D]`` attends to ``ctx [N, Lk, D]`` plus one learned key/value token appended after the
    projection (``bias_k``, ``bias_v`` ``[1, 1, D]``), so ``Lk + 1`` keys; no RoPE, no mask.
    Params: ``in_proj/kernel [D, 3D]`` (= ``in_proj_weight.T``), ``in_proj/bias [3D]``, ``bias_k``,
    ``bias_v``, ``out_proj``.
    """

    heads: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array) -> jax.Array:
        n, lq, dim = x.shape
        # torch initializes bias_k/bias_v with xavier_normal_ on [1, 1, D]: fan_in = fan_out = D
        kv_init = nn.initializers.normal(dim**-0.5)
        bias_k = self.param("bias_k", kv_init, (1, 1, dim), jnp.float32)
        bias_v = self.param("bias_v", kv_init, (1, 1, dim), jnp.float32)
        q, k, v = PackedInProjection(self.policy, name="in_proj")(x, ctx)
        # torch's cat promotes the bf16 keys to float32 under autocast; the attention rounds them back,
        # so casting the learned token to the keys' dtype gives the values torch's attention sees.
        k = jnp.concatenate([k, jnp.broadcast_to(bias_k, (n, 1, dim)).astype(k.dtype)], axis=1)
        v = jnp.concatenate([v, jnp.broadcast_to(bias_v, (n, 1, dim)).astype(v.dtype)], axis=1)
        q, k, v = (split_heads(a, self.heads) for a in (q, k, v))
        out = scaled_dot_product(q, k, v, self.kernels, self.policy).reshape(n, lq, dim)
        return Dense(dim, self.policy, name="out_proj", **linear_init())(out)
