"""Which library computes the dense layers' matrix products (``WorldModelConfig.matmul``).

``"xla"``: XLA's dot on every backend. ``"blas"``: float32 products on a CPU through the OpenBLAS FFI
kernel (``kernels.blas``; bf16 and other backends keep XLA's dot). ``"auto"``: ``"blas"`` for float32
on a CPU process with one device and kernels that build, else ``"xla"``. The exception is sharding:
XLA cannot partition a custom call, so with several CPU devices (a mesh over fake devices, or CPU
multi-host) ``"auto"`` keeps XLA's dot, which the partitioner splits. ``nn.attention``'s ``"blas"``
kernel follows the same rule (:func:`use_blas`).
"""

from __future__ import annotations

import warnings

import jax
import jax.numpy as jnp

MATMUL_IMPLS = ("auto", "xla", "blas")

_warned: set[str] = set()


def use_blas(impl: str, dtype, option: str) -> bool:
    """Whether ``impl`` (``"auto"`` or ``"blas"``; anything else is False) runs the OpenBLAS kernels for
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
        raise RuntimeError(f"{option}='blas' but the OpenBLAS kernels are unavailable: {reason}")
    if reason not in _warned:
        _warned.add(reason)
        warnings.warn(f"'auto' keeps XLA's CPU kernels (slower): the OpenBLAS kernels are unavailable: {reason}",
                      RuntimeWarning, stacklevel=3)  # fmt: skip
    return False


def resolve_matmul(impl: str, dtype) -> str:
    """``"xla"`` or ``"blas"`` for ``impl`` at compute ``dtype`` on the default backend (see module doc
    and :func:`use_blas`)."""
    if impl not in MATMUL_IMPLS:
        raise ValueError(f"matmul implementation {impl!r}; choose one of {MATMUL_IMPLS}")
    return "blas" if use_blas(impl, dtype, "matmul") else "xla"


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
