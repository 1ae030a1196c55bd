"""Which library computes the dense layers' matrix products (``WorldModelConfig.matmul``).

``"xla"``: XLA's dot on every backend. ``"blas"``: float32 products on a CPU through the OpenBLAS FFI
kernel (``kernels.blas``; bf16 and other backends keep XLA's dot). ``"auto"``: ``"blas"`` for float32
on a CPU-only process with one device and a kernel that builds, else ``"xla"``. The exception is
sharding: XLA cannot partition a custom call, so with several CPU devices (a mesh over fake devices,
or CPU multi-host) ``"auto"`` keeps XLA's dot, which the partitioner splits.
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp

MATMUL_IMPLS = ("auto", "xla", "blas")

_warned: set[str] = set()


def resolve_matmul(impl: str, dtype) -> str:
    """``"xla"`` or ``"blas"`` for ``impl`` at compute ``dtype`` on the default backend (see module doc).

    An explicit ``"blas"`` whose kernel cannot be built raises RuntimeError with the reason; ``"auto"``
    then warns once and uses ``"xla"``.
    """
    if impl not in MATMUL_IMPLS:
        raise ValueError(f"matmul implementation {impl!r}; choose one of {MATMUL_IMPLS}")
    if impl == "xla" or jax.default_backend() != "cpu" or jnp.dtype(dtype) != jnp.float32:
        return "xla"
    if impl == "auto" and jax.local_device_count() > 1:
        return "xla"
    from rae_nwm_jax.kernels import blas

    reason = blas.unavailable_reason()
    if reason is None:
        return "blas"
    if impl == "blas":
        raise RuntimeError(f"matmul='blas' but the OpenBLAS GEMM kernel is unavailable: {reason}")
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(f"matmul='auto' keeps XLA's CPU dot (slower): the OpenBLAS GEMM kernel is unavailable: {reason}",
                      RuntimeWarning, stacklevel=2)  # fmt: skip
    return "xla"


def dot_general_for(impl: str, dtype):
    """``nn.Dense(dot_general=...)`` for ``impl``: the OpenBLAS dot or None (Dense's default ``lax.dot_general``)."""
    if resolve_matmul(impl, dtype) == "xla":
        return None
    from rae_nwm_jax.kernels import blas

    return blas.dense_dot_general


def matmul(x: jax.Array, w: jax.Array, impl: str = "auto") -> jax.Array:
    """``x [..., K] @ w [K, N]`` with the library ``impl`` picks (for layers that hold their own kernel)."""
    if resolve_matmul(impl, x.dtype) == "blas" and w.dtype == jnp.float32 and w.ndim == 2:
        from rae_nwm_jax.kernels import blas

        return blas.matmul(x, w)
    return x @ w
