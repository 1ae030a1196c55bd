"""The BLAS FFI GEMM and attention (kernels.blas, MKL or OpenBLAS) and the opt-in kernel choice (rae_nwm_jax.kernels).

Values are compared with numpy's float64 product (tolerance 1e-5 relative to the output's scale, the
float32 rounding of a K <= 64 sum), gradients with XLA's dot through the same function.
"""

import dataclasses
import functools
import os
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.kernels import blas
from rae_nwm_jax.model.world_model import CDiTDH, WorldModelConfig, init_world_model
from rae_nwm_jax.nn import matmul as matmul_lib

pytestmark = pytest.mark.skipif(not blas.available(), reason=f"BLAS kernels unavailable: {blas.unavailable_reason()}")


def _rand(*shape, seed=0):
    return np.random.default_rng(seed).standard_normal(shape).astype(np.float32)


def _close(got, want):
    want = np.asarray(want, np.float64)
    np.testing.assert_allclose(np.asarray(got, np.float64), want, rtol=0, atol=1e-5 * (np.abs(want).max() + 1))


@pytest.mark.parametrize("trans_a,trans_b", [(False, False), (True, False), (False, True), (True, True)])
def test_gemm_matches_numpy_for_every_transpose(trans_a, trans_b):
    a, b = _rand(37, 19), _rand(19, 23, seed=1)
    aa, bb = (a.T.copy() if trans_a else a), (b.T.copy() if trans_b else b)
    _close(jax.jit(blas.gemm, static_argnums=(2, 3))(aa, bb, trans_a, trans_b), a.astype(np.float64) @ b)


def test_matmul_batches_under_vmap_with_either_operand_batched():
    x, w = _rand(3, 5, 7, 16), _rand(16, 9, seed=1)
    xs, ws = _rand(4, 6, 16, seed=2), _rand(4, 16, 9, seed=3)
    _close(jax.jit(blas.matmul)(x, w), x @ w)  # leading dims fold into rows
    _close(jax.vmap(blas.matmul, (0, None))(xs, w), xs @ w)
    _close(jax.vmap(blas.matmul, (None, 0))(xs[0], ws), xs[0] @ ws)
    _close(jax.vmap(blas.matmul)(xs, ws), xs @ ws)
    _close(jax.vmap(jax.vmap(blas.matmul, (0, None)), (None, 0))(xs, ws), np.einsum("ilk,jkn->jiln", xs, ws))


def test_matmul_gradients_match_xla_including_per_example_grads():
    x, w, g = _rand(4, 6, 16), _rand(16, 9, seed=1), _rand(4, 6, 9, seed=2)

    def loss(mm, x, w):
        return jnp.sum(jnp.tanh(mm(x, w)) * g)

    for got, want in zip(jax.grad(lambda x, w: loss(blas.matmul, x, w), (0, 1))(x, w),
                         jax.grad(lambda x, w: loss(jnp.matmul, x, w), (0, 1))(x, w)):  # fmt: skip
        _close(got, want)
    dx, dw = _rand(4, 6, 16, seed=3), _rand(16, 9, seed=4)
    _close(jax.jvp(blas.matmul, (x, w), (dx, dw))[1], dx @ w + x @ dw)  # forward mode
    per_example = jax.vmap(jax.grad(lambda x, w: loss(blas.matmul, x[None], w), 1), (0, None))(x, w)
    want = jax.vmap(jax.grad(lambda x, w: loss(jnp.matmul, x[None], w), 1), (0, None))(x, w)
    _close(per_example, want)


def test_gemm_refuses_bad_input_with_its_shapes():
    with pytest.raises(ValueError, match="op\\(a\\) is 4x5 but op\\(b\\) is 6x3"):
        blas.gemm(jnp.zeros((4, 5)), jnp.zeros((6, 3)))
    with pytest.raises(ValueError, match="float32"):
        blas.gemm(jnp.zeros((4, 5), jnp.bfloat16), jnp.zeros((5, 3), jnp.bfloat16))


def test_dense_dot_general_routes_only_the_dense_contraction():
    x, w = jnp.asarray(_rand(3, 8)), jnp.asarray(_rand(8, 5, seed=1))
    dn = (((1,), (0,)), ((), ()))
    assert "rae_nwm_blas_gemm" in jax.jit(lambda x, w: blas.dense_dot_general(x, w, dn)).lower(x, w).as_text()
    other = (((0,), (0,)), ((), ()))  # x^T-style contraction: XLA's dot
    text = jax.jit(lambda x, w: blas.dense_dot_general(x, x, other)).lower(x, w).as_text()
    assert "rae_nwm_blas_gemm" not in text and "dot_general" in text
    bf = x.astype(jnp.bfloat16), w.astype(jnp.bfloat16)
    assert "rae_nwm_blas_gemm" not in jax.jit(lambda x, w: blas.dense_dot_general(x, w, dn)).lower(*bf).as_text()


def test_kernel_choice_rules(monkeypatch):
    """XLA by default; "blas" from $RAE_NWM_JAX_KERNELS or kernels.use (innermost wins), float32 only;
    an unknown name is refused naming the switches."""
    from rae_nwm_jax import kernels

    monkeypatch.delenv(kernels.ENV, raising=False)
    assert kernels.current() == "xla" and not matmul_lib.use_blas(None, jnp.float32)
    monkeypatch.setenv(kernels.ENV, "blas")
    assert kernels.current() == "blas" and matmul_lib.use_blas(None, jnp.float32)
    assert not matmul_lib.use_blas(None, jnp.bfloat16)  # no bf16 kernel: XLA's dot
    with kernels.use("xla"):
        assert not matmul_lib.use_blas(None, jnp.float32)
        with kernels.use("blas"):
            assert matmul_lib.use_blas(None, jnp.float32)
        assert kernels.current() == "xla"
    monkeypatch.setenv(kernels.ENV, "mkl")
    with pytest.raises(ValueError, match="RAE_NWM_JAX_KERNELS"):
        kernels.current()
    with pytest.raises(ValueError, match="choose one of"):
        kernels.use("mkl").__enter__()


_NO_COMPILER = """
import jax, jax.numpy as jnp
from rae_nwm_jax.kernels import blas
from rae_nwm_jax.nn.matmul import use_blas
assert not use_blas(None, jnp.float32)  # the default needs no kernel and builds none
assert not blas.available(), "built without a compiler?"
print("REASON", blas.unavailable_reason())
try:
    use_blas("blas", jnp.float32)
except RuntimeError as e:
    print("RAISED", e)
"""


def test_without_a_compiler_the_default_works_and_blas_raises(tmp_path):
    env = {**os.environ, "CXX": "no-such-compiler-xyz", "RAE_NWM_JAX_CACHE": str(tmp_path), "XLA_FLAGS": ""}
    out = subprocess.run([sys.executable, "-c", _NO_COMPILER], env=env, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    assert "REASON RuntimeError: no C++ compiler 'no-such-compiler-xyz'" in out.stdout
    assert "RAISED kernels='blas' but the BLAS kernels are unavailable: RuntimeError: no C++ compiler" in out.stdout
    assert not list(tmp_path.glob("*.so"))


def test_kernel_is_built_once_into_the_cache(tmp_path):
    code = "from rae_nwm_jax.kernels import blas; assert blas.available(), blas.unavailable_reason()"
    env = {**os.environ, "RAE_NWM_JAX_CACHE": str(tmp_path), "XLA_FLAGS": ""}
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    (lib,) = tmp_path.glob("blas_kernels-*.so")
    mtime = lib.stat().st_mtime_ns
    subprocess.run([sys.executable, "-c", code], env=env, check=True, timeout=300)
    assert [p.name for p in tmp_path.iterdir()] == [lib.name] and lib.stat().st_mtime_ns == mtime


def test_world_model_blas_matches_xla_values_and_gradients():
    """The tiny CDiT-DH built with kernels="blas" vs "xla": outputs within 1e-5 of their scale and
    gradients of a squared loss within 1e-4 of each leaf's scale (reverse mode through the kernels'
    JVPs); the blas program holds the custom calls, the default one none. Forward mode (jax.jvp) is
    checked per kernel below."""
    cfg = WorldModelConfig(in_dim=16, grid=4, hidden=32, depth=1, heads=2, context=2, head_hidden=48, head_depth=1,
                           head_heads=2, fourier_dim=8)  # fmt: skip
    variables = init_world_model(cfg, jax.random.key(0))
    # the reference init zeroes the adaLN and final layers (v = 0): perturb every tensor
    leaves, tree = jax.tree.flatten(variables)
    keys = jax.random.split(jax.random.key(1), len(leaves))
    variables = jax.tree.unflatten(tree, [a + 0.05 * jax.random.normal(k, a.shape) for a, k in zip(leaves, keys)])
    inputs = (jnp.asarray(_rand(3, 16, 16)), jnp.full((3,), 0.3), jnp.ones((3, 3)), jnp.asarray(_rand(3, 2, 16, 16, seed=1)),
              jnp.ones((3,)))  # fmt: skip

    def forward(impl, params, x_t=inputs[0]):
        model = CDiTDH(cfg, kernels=impl)
        return model.apply({"params": params, "constants": variables["constants"]}, x_t, *inputs[1:])

    fwd = jax.jit(forward, static_argnums=0)
    assert "rae_nwm_blas_attention" in fwd.lower("blas", variables["params"]).as_text()
    assert "custom_call" not in fwd.lower("xla", variables["params"]).as_text()
    _close(fwd("blas", variables["params"]), fwd("xla", variables["params"]))
    grad = jax.jit(jax.grad(lambda p, impl: jnp.sum(forward(impl, p) ** 2)), static_argnums=1)
    grads = {impl: grad(variables["params"], impl) for impl in ("xla", "blas")}
    for (path, got), want in zip(jax.tree_util.tree_leaves_with_path(grads["blas"]), jax.tree.leaves(grads["xla"])):
        want = np.asarray(want)
        np.testing.assert_allclose(np.asarray(got), want, atol=1e-4 * (np.abs(want).max() + 1e-6), err_msg=str(path))


def test_blas_attention_matches_xla_values_gradients_and_vmap():
    """The BLAS attention kernel vs jax.nn.dot_product_attention (XLA), float32, Lk != Lq and a
    large logit scale (the softmax's exp runs over a wide range); values within 2e-6 of the output
    scale (the kernel's exp is a polynomial, ~2 ulp), gradients (the einsum VJP) within 1e-5."""
    from rae_nwm_jax.nn.attention import scaled_dot_product

    k = jax.random.split(jax.random.key(0), 4)
    q = 3 * jax.random.normal(k[0], (3, 9, 4, 16))
    kk = 3 * jax.random.normal(k[1], (3, 13, 4, 16))
    v = jax.random.normal(k[2], (3, 13, 4, 16))
    w = jax.random.normal(k[3], (3, 9, 4, 16))
    got = jax.jit(lambda *a: scaled_dot_product(*a, "blas"))(q, kk, v)
    want = jax.nn.dot_product_attention(q, kk, v, implementation="xla")
    assert "rae_nwm_blas_attention" in jax.jit(lambda *a: scaled_dot_product(*a, "blas")).lower(q, kk, v).as_text()
    np.testing.assert_allclose(np.asarray(got), np.asarray(want), rtol=0, atol=2e-6 * float(jnp.abs(want).max()))

    def loss(impl, *a):
        return jnp.sum(w * scaled_dot_product(*a, impl))

    g_blas = jax.jit(jax.grad(lambda *a: loss("blas", *a), argnums=(0, 1, 2)))(q, kk, v)
    g_xla = jax.grad(lambda *a: loss("xla", *a), argnums=(0, 1, 2))(q, kk, v)
    for g, g_ref in zip(g_blas, g_xla):
        np.testing.assert_allclose(np.asarray(g), np.asarray(g_ref), rtol=0, atol=1e-5 * float(jnp.abs(g_ref).max()))
    # forward mode (jax.jvp) through the kernel: the XLA formulation's tangent
    tangents = (w, 0.5 * v, v)
    t_blas = jax.jvp(lambda *a: scaled_dot_product(*a, "blas"), (q, kk, v), tangents)[1]
    t_xla = jax.jvp(lambda *a: scaled_dot_product(*a, "xla"), (q, kk, v), tangents)[1]
    np.testing.assert_allclose(np.asarray(t_blas), np.asarray(t_xla), rtol=0, atol=1e-5 * float(jnp.abs(t_xla).max()))
    # vmap over an extra leading axis (CEM-style batching), k and v shared across it
    qs = jnp.stack([q, 0.5 * q])
    vm = jax.vmap(lambda q: scaled_dot_product(q, kk, v, "blas"))(qs)
    np.testing.assert_allclose(np.asarray(vm[1]), np.asarray(jax.nn.dot_product_attention(qs[1], kk, v)), atol=2e-6 * 4)
    # bf16 has no blas kernel: the XLA formulation
    bf = [a.astype(jnp.bfloat16) for a in (q, kk, v)]
    assert "custom_call" not in jax.jit(lambda *a: scaled_dot_product(*a, "blas")).lower(*bf).as_text()


def test_blas_attention_refuses_bad_shapes():
    q = jnp.zeros((2, 5, 3, 8))
    with pytest.raises(ValueError, match=r"q \[N, Lq, H, d\] and k, v \[N, Lk, H, d\]"):
        blas.attention_forward(q, jnp.zeros((2, 7, 4, 8)), jnp.zeros((2, 7, 4, 8)))
    with pytest.raises(ValueError, match="float32"):
        blas.attention_forward(q.astype(jnp.bfloat16), jnp.zeros((2, 7, 3, 8), jnp.bfloat16), jnp.zeros((2, 7, 3, 8), jnp.bfloat16))


def test_blas_dense_dot_keeps_xla_for_small_products():
    x, w = jnp.zeros((4, 8), jnp.float32), jnp.zeros((8, 5), jnp.float32)
    dn = (((1,), (0,)), ((), ()))
    small = functools.partial(blas.dense_dot_general, min_macs=matmul_lib.BLAS_MIN_MACS)
    assert "rae_nwm_blas_gemm" not in jax.jit(lambda x, w: small(x, w, dn)).lower(x, w).as_text()
    big = jax.ShapeDtypeStruct((2048, 768), jnp.float32), jax.ShapeDtypeStruct((768, 768), jnp.float32)
    assert "rae_nwm_blas_gemm" in jax.jit(lambda x, w: small(x, w, dn)).lower(*big).as_text()


_LIBRARY_CHECK = r"""
import sys
import numpy as np, jax, jax.numpy as jnp
from rae_nwm_jax.kernels import blas
assert blas.library() == sys.argv[1], (blas.library(), blas.unavailable_reason())
rng = np.random.default_rng(0)
def rand(*shape):
    return rng.standard_normal(shape).astype(np.float32)
def close(got, want, what):
    want = np.asarray(want, np.float64)
    err = np.abs(np.asarray(got, np.float64) - want).max() / (np.abs(want).max() + 1)
    assert err < 2e-6, (what, err)
gemm = jax.jit(blas.gemm, static_argnums=(2, 3))
# unsplit; split by rows with a ragged last block; split by columns (few rows)
for m, k, n in [(20, 16, 24), (300, 64, 200), (8, 512, 1024)]:
    a, b = rand(m, k), rand(k, n)
    for ta in (False, True):
        for tb in (False, True):
            got = gemm(a.T.copy() if ta else a, b.T.copy() if tb else b, ta, tb)
            close(got, a.astype(np.float64) @ b, (m, k, n, ta, tb))
xs, ws = rand(3, 64, 128), rand(3, 128, 300)
close(jax.vmap(blas.matmul)(xs, ws), xs.astype(np.float64) @ ws, "vmap, one GEMM per task")
close(jax.vmap(blas.matmul, (0, None))(xs, ws[0]), xs.astype(np.float64) @ ws[0], "vmap, folded rows")
g = rand(3, 64, 300)
per_example = jax.vmap(jax.grad(lambda x, w, g: jnp.sum(blas.matmul(x, w) * g), (0, 1)))(xs, ws, g)
close(per_example[0], np.einsum("bmn,bkn->bmk", g, ws), "per-example dx")
close(per_example[1], np.einsum("bmk,bmn->bkn", xs, g), "per-example dw (a^T b, batched)")
q, k, v = 3 * rand(2, 40, 3, 16), 3 * rand(2, 70, 3, 16), rand(2, 70, 3, 16)
close(jax.jit(blas.attention_forward)(q, k, v), jax.nn.dot_product_attention(q, k, v, implementation="xla"), "attention")
print("OK", blas.library_version())
"""


@pytest.mark.parametrize("library", ["openblas", "mkl"])
def test_each_library_matches_numpy_on_split_and_batched_gemms(library):
    """Run in a fresh process per library ($RAE_NWM_JAX_BLAS): GEMMs large enough to be split over
    XLA's pool (MKL: by rows with a ragged last block, by columns when there are few rows, one whole
    GEMM per task under vmap), per-example gradients and attention, vs numpy float64 (2e-6 of scale)."""
    if library == "mkl" and blas._mkl_path() is None:
        pytest.skip("the mkl package is not installed (pip install 'rae-nwm-jax[mkl]')")
    env = {**os.environ, "RAE_NWM_JAX_BLAS": library, "XLA_FLAGS": ""}
    out = subprocess.run([sys.executable, "-c", _LIBRARY_CHECK, library], env=env, capture_output=True, text=True,
                         timeout=300)  # fmt: skip
    assert out.returncode == 0, out.stderr[-3000:]
    assert out.stdout.startswith("OK ") and ("Math Kernel Library" if library == "mkl" else "OpenBLAS") in out.stdout


def test_library_choice_auto_prefers_mkl_and_bad_choices_say_why(monkeypatch, tmp_path):
    assert blas.library() == ("mkl" if blas._mkl_path() is not None else "openblas")
    with pytest.raises(RuntimeError, match=r"RAE_NWM_JAX_BLAS='bogus'; choose one of \('auto', 'mkl', 'openblas'\)"):
        blas._open_library("bogus")
    monkeypatch.setattr(blas, "_mkl_path", lambda: None)
    with pytest.raises(RuntimeError, match=r"mkl package is not installed \(pip install 'rae-nwm-jax\[mkl\]'\)"):
        blas._open_library("mkl")
    assert blas._open_library("auto")[0] == "openblas"
    broken = tmp_path / "libmkl_rt.so.3"
    broken.write_bytes(b"not a shared library")
    monkeypatch.setattr(blas, "_mkl_path", lambda: broken)
    with pytest.raises(RuntimeError, match=r"RAE_NWM_JAX_BLAS=mkl but .*libmkl_rt.so.3 does not open"):
        blas._open_library("mkl")
    with pytest.warns(RuntimeWarning, match=r"the CPU kernels use OpenBLAS: the installed MKL .* does not open"):
        assert blas._open_library("auto")[0] == "openblas"
