"""The dense layers' matrix product under the runtime kernel choice (``rae_nwm_jax.kernels``).

Under ``"xla"`` and ``"cudnn"`` every product is XLA's dot (``None`` to ``nn.Dense``). Under
``"blas"``, float32 products of at least ``BLAS_MIN_MACS`` multiply-adds lowered for a CPU call the
BLAS FFI GEMM (``kernels.blas``), selected with ``jax.lax.platform_dependent`` so the same function
lowers for cuda and tpu with XLA's dot there. XLA's SPMD partitioner cannot split a custom call
(it gathers its operands), so the opt-in is meant for single-device CPU processes.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp

from rae_nwm_jax import kernels as kernel_choice

# "blas" keeps XLA's dot for products below this many multiply-adds: at the tiny size (e.g. CEM's
# 1936 x 64 x 192 products) XLA's dot was 1.6x faster than the FFI call (bench/RESULTS.md), while
# the paper-size layers (>= 256 x 768 x 768 = 1.5e8 at batch 1) are above it.
BLAS_MIN_MACS = 2**27


def use_blas(kernels: str | None, dtype) -> bool:
    """Whether the ``"blas"`` branch applies to float32 ``dtype`` for the choice ``kernels`` (None:
    the current one); ``"blas"`` whose kernels cannot be built raises RuntimeError naming the reason."""
    if kernel_choice.resolve(kernels) != "blas" or jnp.dtype(dtype) != jnp.float32:
        return False
    from rae_nwm_jax.kernels import blas

    reason = blas.unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"kernels='blas' but the BLAS kernels are unavailable: {reason}; use kernels='xla'")
    return True


def _platform_dot(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, **kwargs):
    from rae_nwm_jax.kernels import blas

    xla = functools.partial(jax.lax.dot_general, dimension_numbers=dimension_numbers, precision=precision,
                            preferred_element_type=preferred_element_type, **kwargs)  # fmt: skip
    fast = functools.partial(blas.dense_dot_general, dimension_numbers=dimension_numbers, precision=precision,
                             preferred_element_type=preferred_element_type, min_macs=BLAS_MIN_MACS, **kwargs)  # fmt: skip
    return jax.lax.platform_dependent(lhs, rhs, cpu=fast, default=xla)


def dense_dot_general(dtype, kernels: str | None = None):
    """``nn.Dense(dot_general=...)`` for compute ``dtype``: the platform-dependent BLAS dot under
    ``"blas"`` (see :func:`use_blas`), else None (Dense's default ``lax.dot_general``)."""
    return _platform_dot if use_blas(kernels, dtype) else None


def matmul(x: jax.Array, w: jax.Array, kernels: str | None = None) -> jax.Array:
    """``x [..., K] @ w [K, N]`` under ``kernels`` (for layers that hold their own kernel)."""
    dot = dense_dot_general(x.dtype, kernels)
    if dot is None:
        return x @ w
    return dot(x, w, (((x.ndim - 1,), (0,)), ((), ())))
