"""float32 matrix products and attention on XLA:CPU through a CBLAS library (MKL or OpenBLAS), as
XLA FFI custom calls.

XLA:CPU's own float32 dots (YNNPACK or Eigen) run 1.1-1.6x slower than an optimised BLAS at the
model's dense-layer shapes (``bench/bench_kernels.py``, ``bench/RESULTS.md`` section 1b), and the
dense layers are ~87 % of a forward. jaxlib itself calls an external LAPACK for ``jnp.linalg`` on
CPU; this module does the same for GEMM: ``blas_kernels.cc`` holds XLA FFI handlers that call a
``cblas_sgemm``: a GEMM, and an attention that takes one (batch, head) pair at a time so its logits
stay in cache (XLA:CPU writes the whole ``[N, H, Lq, Lk]`` logits to memory; torch's CPU SDPA was 2x
faster at the cross-attention's shape, ``bench/bench_kernels.py``).

The library (:func:`library`) is ``$RAE_NWM_JAX_BLAS``: ``"mkl"`` (Intel MKL from the ``mkl`` wheel,
``pip install 'rae-nwm-jax[mkl]'``: the sgemm PyTorch's CPU build uses, ~1.1x OpenBLAS's speed on
the model's shapes), ``"openblas"`` (``scipy-openblas32``, a dependency) or ``"auto"`` (the default:
MKL when it is installed, else OpenBLAS). MKL runs on its sequential layer and the handlers split each
GEMM over XLA's intra-op thread pool, so no second thread pool (and no OpenMP runtime) competes with
XLA's; OpenBLAS threads its own calls.

The handlers are compiled on first use with the system C++ compiler (``$CXX``, else ``c++``) against
jaxlib's FFI headers (no BLAS is linked: the library's entry points are handed over at load time),
cached under ``$RAE_NWM_JAX_CACHE`` (default ``~/.cache/rae_nwm_jax``) keyed by the source and the
jaxlib version, and registered for the CPU platform. When it cannot be built or the library cannot be
loaded, :func:`available` is False and :func:`unavailable_reason` says why, and choosing
``"blas"`` raises with that reason.

:func:`matmul` ``x [..., K] @ w [K, N]`` has a custom JVP whose tangents are XLA dots (so forward
and reverse mode both work) and batches under ``vmap`` (``vmap_method="expand_dims"``; the handler
broadcasts batch dims, and folds a batched ``x`` against an unbatched ``w`` into one GEMM). XLA's
SPMD partitioner cannot split the custom call (it gathers the operands), so the kernels are for
single-device CPU processes. :func:`attention_forward` has no derivative rule of its own;
``nn.attention`` gives it the JVP of its XLA formulation. Nothing here runs unless the kernel
choice (``rae_nwm_jax.kernels``) is ``"blas"``.
"""

from __future__ import annotations

import ctypes
import functools
import hashlib
import importlib.metadata
import os
import shutil
import subprocess
import sys
import tempfile
import warnings
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

TARGET = "rae_nwm_blas_gemm"
ATTENTION_TARGET = "rae_nwm_blas_attention"
SOURCE = Path(__file__).with_name("blas_kernels.cc")
CXXFLAGS = ("-O3", "-fopenmp-simd", "-std=c++17", "-shared", "-fPIC", "-w")


def cache_dir() -> Path:
    """Where compiled handlers live: ``$RAE_NWM_JAX_CACHE``, else ``$XDG_CACHE_HOME/rae_nwm_jax``, else ``~/.cache/rae_nwm_jax``."""
    if os.environ.get("RAE_NWM_JAX_CACHE"):
        return Path(os.environ["RAE_NWM_JAX_CACHE"])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "rae_nwm_jax"


BLAS_ENV = "RAE_NWM_JAX_BLAS"
LIBRARIES = ("auto", "mkl", "openblas")
_MKL_THREADING_SEQUENTIAL = 1  # MKL_Set_Threading_Layer's MKL_THREADING_SEQUENTIAL


def _compile(out: Path) -> None:
    """Compile ``SOURCE`` into the shared library ``out`` (atomically: a temp file, then a rename)."""
    cxx = os.environ.get("CXX") or "c++"
    if shutil.which(cxx) is None:
        raise RuntimeError(f"no C++ compiler {cxx!r} on PATH (set $CXX) to build {SOURCE.name}")
    out.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(suffix=".so", dir=out.parent)
    os.close(fd)
    cmd = [cxx, *CXXFLAGS, f"-I{jax.ffi.include_dir()}", str(SOURCE), "-o", tmp]
    try:
        proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600)
        if proc.returncode:
            raise RuntimeError(f"compiling {SOURCE} failed ({' '.join(cmd)}):\n{proc.stderr[-2000:]}")
        os.replace(tmp, out)
    finally:
        if os.path.exists(tmp):
            os.unlink(tmp)


def _mkl_path() -> Path | None:
    """``libmkl_rt`` of the installed ``mkl`` wheel, or None."""
    try:
        files = importlib.metadata.distribution("mkl").files or ()
    except importlib.metadata.PackageNotFoundError:
        return None
    for f in files:
        if f.name.startswith("libmkl_rt."):
            path = Path(f.locate()).resolve()
            if path.exists():
                return path
    return None


def _fn(lib, name: str) -> int:
    return ctypes.cast(getattr(lib, name), ctypes.c_void_p).value


def _open_mkl(path: Path):
    lib = ctypes.CDLL(str(path))
    # Sequential: the handlers split GEMMs over XLA's pool. If MKL was already in use in this process
    # under another layer this cannot change it, and the per-thread count (set to 1 around every call)
    # keeps the calls single-threaded all the same.
    lib.MKL_Set_Threading_Layer.restype = ctypes.c_int
    lib.MKL_Set_Threading_Layer(_MKL_THREADING_SEQUENTIAL)
    buf = ctypes.create_string_buffer(256)
    lib.MKL_Get_Version_String(buf, len(buf))
    version = buf.value.decode(errors="replace").strip()
    return "mkl", version, (_fn(lib, "cblas_sgemm"), None, None, _fn(lib, "MKL_Set_Num_Threads_Local"), 1)


def _open_library(choice: str):
    """``(name, version, init arguments)`` for ``choice`` (see :func:`library`); raises RuntimeError.
    ``auto`` falls back to OpenBLAS, with a warning, when an installed MKL does not open."""
    if choice not in LIBRARIES:
        raise RuntimeError(f"${BLAS_ENV}={choice!r}; choose one of {LIBRARIES}")
    mkl = _mkl_path() if choice in ("auto", "mkl") else None
    if choice == "mkl" and mkl is None:
        raise RuntimeError(f"${BLAS_ENV}=mkl but the mkl package is not installed (pip install 'rae-nwm-jax[mkl]')")
    if mkl is not None:
        try:
            return _open_mkl(mkl)
        except (OSError, AttributeError) as e:
            if choice == "mkl":
                raise RuntimeError(f"${BLAS_ENV}=mkl but {mkl} does not open: {e}") from e
            warnings.warn(f"the CPU kernels use OpenBLAS: the installed MKL ({mkl}) does not open: {e}", RuntimeWarning,
                          stacklevel=2)  # fmt: skip
    # OpenBLAS's worker threads busy-wait ~2^28 cycles (~0.1 s) after every call by default, which
    # takes a core from the XLA ops that run between the GEMMs; 2^4 cycles lets them sleep at once.
    # Read when the library loads, i.e. at the import below.
    os.environ.setdefault("OPENBLAS_THREAD_TIMEOUT", "4")
    try:
        import scipy_openblas32 as openblas
    except ImportError as e:
        raise RuntimeError(f"scipy_openblas32 is not installed ({e}); `pip install scipy-openblas32`") from e
    lib = ctypes.CDLL(str(Path(openblas.get_lib_dir()) / f"lib{openblas.get_library()}.so"))
    return "openblas", openblas.get_openblas_config().strip(), (
        _fn(lib, "scipy_cblas_sgemm"), _fn(lib, "scipy_openblas_get_num_threads"),
        _fn(lib, "scipy_openblas_set_num_threads"), None, 0)  # fmt: skip


@functools.cache
def _load() -> tuple[str | None, str | None, str | None]:
    """Build (once per cache key), load and register the handlers and open the library:
    ``(library, its version, None)`` on success, else ``(None, None, the reason)``."""
    try:
        import jaxlib

        name, version, init = _open_library(os.environ.get(BLAS_ENV, "auto").strip().lower() or "auto")
        key = hashlib.sha256(
            b"\0".join(
                s.encode()
                for s in (SOURCE.read_text(), jaxlib.__version__, sys.platform, os.environ.get("CXX") or "c++",
                          " ".join(CXXFLAGS))
            )
        ).hexdigest()[:16]  # fmt: skip
        path = cache_dir() / f"blas_kernels-{key}.so"
        if not path.exists():
            _compile(path)
        lib = ctypes.cdll.LoadLibrary(str(path))
        lib.RaeNwmBlasInit.argtypes = [ctypes.c_void_p] * 4 + [ctypes.c_int]
        lib.RaeNwmBlasInit(*init)
        jax.ffi.register_ffi_target(TARGET, jax.ffi.pycapsule(lib.RaeNwmBlasGemm), platform="cpu")
        jax.ffi.register_ffi_target(ATTENTION_TARGET, jax.ffi.pycapsule(lib.RaeNwmBlasAttention), platform="cpu")
    except (OSError, RuntimeError, AttributeError, subprocess.SubprocessError) as e:
        return None, None, f"{type(e).__name__}: {e}"
    return name, version, None


def library() -> str | None:
    """The CBLAS library the handlers call (``"mkl"`` or ``"openblas"``; None when unavailable):
    ``$RAE_NWM_JAX_BLAS`` (``auto`` | ``mkl`` | ``openblas``), ``auto`` = MKL if installed."""
    return _load()[0]


def library_version() -> str | None:
    """The library's own version string (MKL's, or OpenBLAS's build config), None when unavailable."""
    return _load()[1]


def available() -> bool:
    """Whether the BLAS handlers are built, registered and their library open (builds them on the first call)."""
    return _load()[2] is None


def unavailable_reason() -> str | None:
    """Why :func:`available` is False (None when it is True)."""
    return _load()[2]


def _require() -> None:
    reason = unavailable_reason()
    if reason is not None:
        raise RuntimeError(f"the BLAS kernels are unavailable: {reason}")


def attention_forward(q: jax.Array, k: jax.Array, v: jax.Array) -> jax.Array:
    """``softmax(q k^T / sqrt(d)) v`` per head: ``q [N, Lq, H, d]``, ``k, v [N, Lk, H, d]`` float32
    -> ``[N, Lq, H, d]`` (no mask). Forward only (see ``nn.attention`` for the differentiable one)."""
    _require()
    if q.ndim != 4 or k.shape != v.shape or k.ndim != 4 or (q.shape[0], q.shape[2], q.shape[3]) != (k.shape[0], k.shape[2], k.shape[3]):
        raise ValueError(f"blas.attention_forward takes q [N, Lq, H, d] and k, v [N, Lk, H, d]; got "
                         f"{list(q.shape)}, {list(k.shape)}, {list(v.shape)}")  # fmt: skip
    if not q.dtype == k.dtype == v.dtype == jnp.float32:
        raise ValueError(f"blas.attention_forward takes float32, got {q.dtype}, {k.dtype}, {v.dtype}")
    call = jax.ffi.ffi_call(ATTENTION_TARGET, jax.ShapeDtypeStruct(q.shape, jnp.float32), vmap_method="broadcast_all")
    return call(q, k, v)


def gemm(a: jax.Array, b: jax.Array, trans_a: bool = False, trans_b: bool = False) -> jax.Array:
    """``op(a) @ op(b)`` over the last two axes (``op(x) = x^T`` when ``trans_x``), float32, rank-2 inputs
    (more leading axes appear only under ``vmap``). Raises RuntimeError when the handler is unavailable."""
    _require()
    if a.ndim != 2 or b.ndim != 2 or a.dtype != jnp.float32 or b.dtype != jnp.float32:
        raise ValueError(f"blas.gemm takes two float32 matrices, got {a.dtype}{list(a.shape)} and {b.dtype}{list(b.shape)}")
    (m, k), (k2, n) = (a.shape[::-1] if trans_a else a.shape), (b.shape[::-1] if trans_b else b.shape)
    if k != k2:
        raise ValueError(f"blas.gemm: op(a) is {m}x{k} but op(b) is {k2}x{n}")
    call = jax.ffi.ffi_call(TARGET, jax.ShapeDtypeStruct((m, n), jnp.float32), vmap_method="expand_dims")
    return call(a, b, trans_a=bool(trans_a), trans_b=bool(trans_b))


@jax.custom_jvp
def matmul(x: jax.Array, w: jax.Array) -> jax.Array:
    """``x [..., K] @ w [K, N] -> [..., N]`` in float32 through the BLAS library (:func:`library`)."""
    return gemm(x.reshape(-1, x.shape[-1]), w).reshape(*x.shape[:-1], w.shape[-1])


@matmul.defjvp
def _matmul_jvp(primals, tangents):
    # Tangents through XLA's dot: linear, so JAX transposes them for reverse mode too (the backward
    # products are XLA's; the kernels speed up the forward, which planning runs).
    (x, w), (dx, dw) = primals, tangents
    return matmul(x, w), dx @ w + x @ dw


def dense_dot_general(lhs, rhs, dimension_numbers, precision=None, preferred_element_type=None, min_macs: int = 0,
                      **kwargs):  # fmt: skip
    """``jax.lax.dot_general`` for ``flax.linen.Dense``: its ``x [..., K] . kernel [K, N]`` contraction
    in float32 with at least ``min_macs`` multiply-adds (as traced; under ``vmap`` per example) goes to
    :func:`matmul`; any other contraction, dtype or a smaller product goes to ``lax.dot_general``."""
    (lc, rc), (lb, rb) = dimension_numbers
    plain = (
        tuple(lc) == (lhs.ndim - 1,) and tuple(rc) == (0,) and not lb and not rb and rhs.ndim == 2
        and lhs.dtype == rhs.dtype == jnp.float32 and preferred_element_type in (None, jnp.float32, np.float32)
        and not kwargs and lhs.size * rhs.shape[1] >= min_macs
    )  # fmt: skip
    if not plain:
        return jax.lax.dot_general(lhs, rhs, dimension_numbers, precision=precision,
                                   preferred_element_type=preferred_element_type, **kwargs)  # fmt: skip
    return matmul(lhs, rhs)
