"""Which library computes the dense layers' matrix products (``WorldModelConfig.matmul``).

``"xla"``: XLA's dot on every backend. ``"blas"``: float32 products on a CPU through the BLAS FFI
kernel (``kernels.blas``; bf16 and other backends keep XLA's dot). ``"auto"``: ``"blas"`` for float32
on a CPU process with one device and kernels that build, for products of at least ``BLAS_MIN_MACS``
multiply-adds, else ``"xla"``. The exception is sharding: XLA cannot partition a custom call, so with
several CPU devices (a mesh over fake devices, or CPU multi-host) ``"auto"`` keeps XLA's dot, which
the partitioner splits. ``nn.attention``'s ``"blas"`` kernel follows the same rule (:func:`use_blas`).
"""

from __future__ import annotations

import functools
import warnings

import jax
import jax.numpy as jnp

MATMUL_IMPLS = ("auto", "xla", "blas")

# "auto" keeps XLA's dot for products below this many multiply-adds: at the tiny size (e.g. CEM's
# 1936 x 64 x 192 products) XLA's dot was 1.6x faster than the FFI call (bench/RESULTS.md), while
# the paper-size layers (>= 256 x 768 x 768 = 1.5e8 at batch 1) are above it.
BLAS_MIN_MACS = 2**27

_warned: set[str] = set()


def use_blas(impl: str, dtype, option: str) -> bool:
    """Whether ``impl`` (``"auto"`` or ``"blas"``; anything else is False) runs the BLAS kernels for
    float32 on the default backend: only on a CPU; ``"auto"`` only with one local device and a kernel
    that builds (else one warning per reason, and False); an explicit ``"blas"`` whose kernels cannot
    be built raises RuntimeError naming ``option`` and the reason."""
    if impl not in ("auto", "blas") or jax.default_backend() != "cpu" or jnp.dtype(dtype) != jnp.float32:
        return False
    if impl == "auto" and jax.local_device_count() > 1:
        return False
    from rae_nwm_jax.kernels import blas

    reason = blas.unavailable_reason()
    if reason is None:
        return True
    if impl == "blas":
        raise RuntimeError(f"{option}='blas' but the BLAS kernels are unavailable: {reason}")
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(f"'auto' keeps XLA's CPU kernels (slower): the BLAS kernels are unavailable: {reason}",
                      RuntimeWarning, stacklevel=3)  # fmt: skip
    return False


def resolve_matmul(impl: str, dtype) -> str:
    """``"xla"`` or ``"blas"`` for ``impl`` at compute ``dtype`` on the default backend (see module doc
    and :func:`use_blas`)."""
    if impl not in MATMUL_IMPLS:
        raise ValueError(f"matmul implementation {impl!r}; choose one of {MATMUL_IMPLS}")
    return "blas" if use_blas(impl, dtype, "matmul") else "xla"


def dot_general_for(impl: str, dtype):
    """``nn.Dense(dot_general=...)`` for ``impl``: the BLAS dot (for ``"auto"`` only from
    ``BLAS_MIN_MACS`` on) or None (Dense's default ``lax.dot_general``)."""
    if resolve_matmul(impl, dtype) == "xla":
        return None
    from rae_nwm_jax.kernels import blas

    return functools.partial(blas.dense_dot_general, min_macs=BLAS_MIN_MACS if impl == "auto" else 0)


def matmul(x: jax.Array, w: jax.Array, impl: str = "auto") -> jax.Array:
    """``x [..., K] @ w [K, N]`` with the library ``impl`` picks (for layers that hold their own kernel)."""
    dot = dot_general_for(impl, x.dtype)
    if dot is None:
        return x @ w
    return dot(x, w, (((x.ndim - 1,), (0,)), ((), ())))
