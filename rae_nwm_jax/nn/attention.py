"""Attention layers of CDiT-DH (REFERENCE section 3). Tokens are ``[N, L, D]``, heads split D contiguously."""

from __future__ import annotations

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.init import linear_init
from rae_nwm_jax.nn.matmul import dot_general_for, matmul, use_blas
from rae_nwm_jax.nn.rope import apply_rope


ATTENTION_IMPLS = ("auto", "blas", "einsum", "headloop", "xla", "cudnn")


# On a CPU, "auto" loops over heads once the full logits tensor reaches this size (bench/RESULTS.md:
# the paper-size cross-attention at batch 8, 100 MB, is 1.33x faster per head; the 25-33 MB
# self-attentions and everything at the tiny size, e.g. CEM's many small calls, are faster in one piece).
HEADLOOP_MIN_LOGITS_BYTES = 64 * 2**20


def resolve_attention(impl: str, dtype, logits_bytes: int | None = None) -> str:
    """The attention kernel for ``impl`` on the default backend.

    ``"auto"`` on a CPU: ``"blas"`` (the BLAS FFI kernel, one (batch, head) pair at a time) for
    float32 in a single-device process (``nn.matmul.use_blas``); otherwise ``"headloop"`` (one head
    at a time, so each head's logits stay in cache) when the float32 logits ``[N, H, Lq, Lk]`` take
    ``logits_bytes >= HEADLOOP_MIN_LOGITS_BYTES``, else ``"einsum"`` (the ``[N, H, L, hd]`` batched
    products); on a GPU ``"cudnn"`` (fused flash attention) for 16-bit inputs and ``"xla"`` otherwise
    (cuDNN's fused kernel needs bf16/f16); ``"xla"`` elsewhere. An explicit ``"blas"`` falls back to
    ``"einsum"`` where it does not apply (bf16, other backends).
    """
    if impl not in ATTENTION_IMPLS:
        raise ValueError(f"attention implementation {impl!r}; choose one of {ATTENTION_IMPLS}")
    if impl in ("auto", "blas") and use_blas(impl, dtype, "attention"):
        return "blas"
    if impl == "blas":
        return "einsum"
    if impl != "auto":
        return impl
    backend = jax.default_backend()
    if backend == "cpu":
        big = logits_bytes is not None and logits_bytes >= HEADLOOP_MIN_LOGITS_BYTES
        return "headloop" if big else "einsum"
    return "cudnn" if backend == "gpu" and jnp.dtype(dtype).itemsize == 2 else "xla"


def scaled_dot_product(q: jax.Array, k: jax.Array, v: jax.Array, impl: str = "einsum") -> jax.Array:
    """``softmax(q k^T / sqrt(hd)) v`` with q ``[N, Lq, H, hd]``, k, v ``[N, Lk, H, hd]`` -> ``[N, Lq, H, hd]``.

    ``impl`` (see :func:`resolve_attention`): ``"einsum"`` moves heads next to the batch
    (``[N, H, L, hd]``) so both products are plain batched matmuls; ``"headloop"`` computes the same
    one head at a time (``lax.map`` over heads, the whole batch per head): XLA:CPU otherwise writes
    the whole ``[N, H, Lq, Lk]`` logits tensor to memory between the two products (100 MB per
    cross-attention at batch 8), one head's logits stay cache-sized, and a batch sharded over
    devices stays sharded. Both use :func:`_attend`. ``"blas"``: :func:`_blas_attention`.
    ``"xla"`` / ``"cudnn"`` call ``jax.nn.dot_product_attention``.
    """
    n, lq, heads, _ = q.shape
    impl = resolve_attention(impl, q.dtype, logits_bytes=4 * n * heads * lq * k.shape[1])
    if impl == "blas":
        return _blas_attention(q, k, v)
    if impl == "einsum":
        return _einsum_attention(q, k, v)
    if impl == "headloop":
        return jnp.moveaxis(jax.lax.map(lambda qkv: _attend(*qkv), tuple(jnp.moveaxis(a, 2, 0) for a in (q, k, v))), 0, 2)
    return jax.nn.dot_product_attention(q, k, v, implementation=impl)


def _attend(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """Attention over the last two axes, ``q [..., Lq, hd]``, ``k, v [..., Lk, hd]`` -> ``[..., Lq, hd]``.

    ``exp(l - max l) v / sum exp(l - max l)`` with float32 logits whatever the compute dtype, ``q``
    scaled before its product, and the normalisation applied to the ``[Lq, hd]`` output rather than
    to the ``[Lq, Lk]`` probabilities.
    """
    q = (q.astype(jnp.float32) * q.shape[-1] ** -0.5).astype(q.dtype)
    logits = jnp.einsum("...qd,...kd->...qk", q, k, preferred_element_type=jnp.float32)
    e = jnp.exp(logits - jnp.max(logits, axis=-1, keepdims=True))
    out = jnp.einsum("...qk,...kd->...qd", e.astype(v.dtype), v, preferred_element_type=jnp.float32)
    return (out / jnp.sum(e, axis=-1, keepdims=True)).astype(v.dtype)


@jax.custom_vjp
def _blas_attention(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """``kernels.blas.attention_forward`` (``[N, L, H, hd]`` in and out) with the gradient of the
    ``"einsum"`` formulation, recomputed from q, k, v in the backward pass."""
    from rae_nwm_jax.kernels import blas

    return blas.attention_forward(q, k, v)


def _einsum_attention(q, k, v):
    return jnp.swapaxes(_attend(*(jnp.swapaxes(a, 1, 2) for a in (q, k, v))), 1, 2)


def _blas_attention_fwd(q, k, v):
    return _blas_attention(q, k, v), (q, k, v)


def _blas_attention_bwd(res, g):
    return jax.vjp(_einsum_attention, *res)[1](g)


_blas_attention.defvjp(_blas_attention_fwd, _blas_attention_bwd)


def split_heads(x: jax.Array, heads: int) -> jax.Array:
    """``[N, L, D] -> [N, L, H, D/H]`` (heads are contiguous channel blocks, as in torch)."""
    return x.reshape(*x.shape[:2], heads, x.shape[-1] // heads)


class SelfAttention(nn.Module):
    """Self-attention with a fused ``qkv`` projection (with bias) and 2D RoPE on q and k.

    ``x [N, L, D]``, ``rope = (cos, sin)`` each ``[L, D/heads]`` -> ``[N, L, D]``. Params ``qkv``
    (D -> 3D, packed q;k;v then heads, as torch's ``reshape(N, L, 3, H, hd)``) and ``proj``.
    """

    heads: int
    dtype: jnp.dtype = jnp.float32
    attention: str = "auto"
    matmul: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, rope: tuple[jax.Array, jax.Array]) -> jax.Array:
        n, length, dim = x.shape
        dot = dot_general_for(self.matmul, self.dtype)
        qkv = nn.Dense(3 * dim, dtype=self.dtype, dot_general=dot, name="qkv", **linear_init())(x)
        q, k, v = jnp.moveaxis(qkv.reshape(n, length, 3, self.heads, dim // self.heads), 2, 0)
        q, k = apply_rope(q, *rope), apply_rope(k, *rope)
        out = scaled_dot_product(q, k, v, self.attention).reshape(n, length, dim)
        return nn.Dense(dim, dtype=self.dtype, dot_general=dot, name="proj", **linear_init())(out)


class PackedInProjection(nn.Module):
    """torch MHA's packed input projection: ``kernel [D, 3D]`` (q;k;v columns), ``bias [3D]``.

    ``x [N, Lq, D]``, ``ctx [N, Lk, D]`` -> ``q [N, Lq, D]``, ``k, v [N, Lk, D]``.
    """

    dtype: jnp.dtype = jnp.float32
    matmul: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
        dim = x.shape[-1]
        # torch: xavier_uniform_ over the whole [3D, D] weight (fan_in D, fan_out 3D), zero bias
        kernel = self.param("kernel", nn.initializers.xavier_uniform(), (dim, 3 * dim), jnp.float32)
        bias = self.param("bias", nn.initializers.zeros, (3 * dim,), jnp.float32)
        kernel, bias = kernel.astype(self.dtype), bias.astype(self.dtype)
        x, ctx = x.astype(self.dtype), ctx.astype(self.dtype)
        q = matmul(x, kernel[:, :dim], self.matmul) + bias[:dim]
        k = matmul(ctx, kernel[:, dim : 2 * dim], self.matmul) + bias[dim : 2 * dim]
        v = matmul(ctx, kernel[:, 2 * dim :], self.matmul) + bias[2 * dim :]
        return q, k, v


class CrossAttention(nn.Module):
    """``torch.nn.MultiheadAttention(D, heads, bias=True, add_bias_kv=True)`` with its parameter packing.

    ``x [N, Lq, D]`` attends to ``ctx [N, Lk, D]`` plus one learned key/value token appended after the
    projection (``bias_k``, ``bias_v`` ``[1, 1, D]``), so ``Lk + 1`` keys; no RoPE, no mask.
    Params: ``in_proj/kernel [D, 3D]`` (= ``in_proj_weight.T``), ``in_proj/bias [3D]``, ``bias_k``,
    ``bias_v``, ``out_proj``.
    """

    heads: int
    dtype: jnp.dtype = jnp.float32
    attention: str = "auto"
    matmul: str = "auto"

    @nn.compact
    def __call__(self, x: jax.Array, ctx: jax.Array) -> jax.Array:
        n, lq, dim = x.shape
        # torch initializes bias_k/bias_v with xavier_normal_ on [1, 1, D]: fan_in = fan_out = D
        kv_init = nn.initializers.normal(dim**-0.5)
        bias_k = self.param("bias_k", kv_init, (1, 1, dim), jnp.float32)
        bias_v = self.param("bias_v", kv_init, (1, 1, dim), jnp.float32)
        q, k, v = PackedInProjection(self.dtype, self.matmul, name="in_proj")(x, ctx)
        k = jnp.concatenate([k, jnp.broadcast_to(bias_k, (n, 1, dim)).astype(k.dtype)], axis=1)
        v = jnp.concatenate([v, jnp.broadcast_to(bias_v, (n, 1, dim)).astype(v.dtype)], axis=1)
        q, k, v = (split_heads(a, self.heads) for a in (q, k, v))
        out = scaled_dot_product(q, k, v, self.attention).reshape(n, lq, dim)
        dot = dot_general_for(self.matmul, self.dtype)
        return nn.Dense(dim, dtype=self.dtype, dot_general=dot, name="out_proj", **linear_init())(out)
