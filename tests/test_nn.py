"""Layers of rae_nwm_jax.nn against independent numpy constructions and torch modules."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

from rae_nwm_jax.nn.attention import CrossAttention, SelfAttention
from rae_nwm_jax.nn.embeddings import GaussianFourierEmbedder, sincos_2d_table
from rae_nwm_jax.nn.norms import RMSNorm, layer_norm_no_affine
from rae_nwm_jax.nn.policy import Policy
from rae_nwm_jax.nn.rope import apply_rope, rope_2d_tables
from rae_nwm_jax.nn.swiglu import SwiGLU, swiglu_hidden


def _randomize(params, key, scale=0.3):
    """Replace every leaf by N(0, scale) so zero/one inits cannot hide a wiring mistake."""
    # numpy noise: one jax.random call per leaf shape would compile a program per shape.
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    return jax.tree.map(lambda x: (scale * rng.normal(size=x.shape)).astype(x.dtype), params)


def _rope_numpy(x, grid, theta=1e4):
    """Per element, from the formula: pair p of the first half turns by row*f_p, of the second half
    by col*f_p, with f_p = theta^(-2p/half); a pair (a, b) is the complex number a + ib."""
    n, length, heads, hd = x.shape
    half = hd // 2
    out = np.empty_like(x)
    for l in range(length):
        row, col = divmod(l, grid)
        for p in range(hd // 2):
            in_first = p < half // 2
            q = p if in_first else p - half // 2
            angle = (row if in_first else col) * theta ** (-(2 * q) / half)
            z = (x[:, l, :, 2 * p] + 1j * x[:, l, :, 2 * p + 1]) * np.exp(1j * angle)
            out[:, l, :, 2 * p], out[:, l, :, 2 * p + 1] = z.real, z.imag
    return out


@pytest.mark.parametrize("grid,hd", [(4, 16), (3, 8), (16, 64)])
def test_rope_matches_complex_formula(grid, hd):
    x = np.random.default_rng(0).normal(size=(2, grid * grid, 2, hd)).astype(np.float32)
    cos, sin = rope_2d_tables(grid, hd)
    got = np.asarray(apply_rope(jnp.asarray(x), jnp.asarray(cos), jnp.asarray(sin)))
    np.testing.assert_allclose(got, _rope_numpy(x.astype(np.float64), grid), atol=2e-5)  # float32 tables


def test_rope_rejects_bad_head_dim():
    with pytest.raises(ValueError, match="divisible by 4"):
        rope_2d_tables(4, 18)


def test_sincos_table_matches_loop_construction():
    dim, grid = 32, 5
    quarter = dim // 4
    want = np.zeros((grid * grid, dim))
    for h in range(grid):
        for w in range(grid):
            for i in range(quarter):
                omega = 1.0 / 10000 ** (i / quarter)
                # MAE: [sin(w), cos(w) | sin(h), cos(h)], channels [0, dim/2) from the column index
                want[h * grid + w, i] = math.sin(w * omega)
                want[h * grid + w, quarter + i] = math.cos(w * omega)
                want[h * grid + w, 2 * quarter + i] = math.sin(h * omega)
                want[h * grid + w, 3 * quarter + i] = math.cos(h * omega)
    np.testing.assert_allclose(sincos_2d_table(dim, grid), want, atol=1e-6)


def test_rmsnorm_float32_and_bf16():
    x = np.random.default_rng(1).normal(size=(3, 7, 64)).astype(np.float32) * 5
    norm = RMSNorm()
    variables = {"params": {"weight": jnp.linspace(0.5, 1.5, 64)}}
    w = np.asarray(variables["params"]["weight"], np.float64)
    want = x / np.sqrt(np.mean(np.float64(x) ** 2, -1, keepdims=True) + 1e-6) * w
    np.testing.assert_allclose(norm.apply(variables, jnp.asarray(x)), want, rtol=1e-5)

    # bf16 in, bf16 out, with every intermediate in float32: equal to the float32 result rounded once.
    xb = jnp.asarray(x, jnp.bfloat16)
    got = norm.apply(variables, xb)
    assert got.dtype == jnp.bfloat16
    x32 = np.asarray(xb, np.float32)
    ref = x32 / np.sqrt(np.mean(x32**2, -1, keepdims=True) + 1e-6) * np.float32(w)
    np.testing.assert_array_equal(np.asarray(got, np.float32), np.asarray(jnp.asarray(ref).astype(jnp.bfloat16), np.float32))
    # the check has teeth: the same formula evaluated in bf16 misses on ~40% of these elements
    wb = variables["params"]["weight"].astype(jnp.bfloat16)
    naive = xb * jax.lax.rsqrt(jnp.mean(xb * xb, -1, keepdims=True) + jnp.bfloat16(1e-6)) * wb
    assert np.mean(np.asarray(naive != got)) > 0.1


def test_layer_norm_no_affine_matches_torch():
    x = np.random.default_rng(2).normal(size=(2, 5, 48)).astype(np.float32) * 3 + 1
    want = torch.nn.functional.layer_norm(torch.from_numpy(x), (48,), eps=1e-6).numpy()
    np.testing.assert_allclose(layer_norm_no_affine(jnp.asarray(x)), want, atol=1e-5)


def test_swiglu_hidden_widths_and_formula():
    assert swiglu_hidden(768, 4.0) == 2048 and swiglu_hidden(2048, 4.0) == 5461  # docs/conversion.md#state-dict-keys
    mlp = SwiGLU(hidden=12)
    x = jax.random.normal(jax.random.key(0), (2, 3, 8))
    params = mlp.init(jax.random.key(1), x)["params"]
    assert params["w12"]["kernel"].shape == (8, 24) and params["w3"]["kernel"].shape == (12, 8)
    params = _randomize(params, jax.random.key(2))
    p = jax.tree_util.tree_map(np.asarray, params)
    ab = np.asarray(x) @ p["w12"]["kernel"] + p["w12"]["bias"]
    a, b = ab[..., :12], ab[..., 12:]
    want = (a / (1 + np.exp(-a)) * b) @ p["w3"]["kernel"] + p["w3"]["bias"]
    np.testing.assert_allclose(mlp.apply({"params": params}, x), want, atol=1e-5)


def test_cross_attention_matches_torch_mha_add_bias_kv():
    """Against torch.nn.MultiheadAttention(add_bias_kv=True) with the same weights; atol 1e-5 (float32)."""
    dim, heads, lq, lk = 32, 4, 6, 10
    rng = np.random.default_rng(3)
    x, ctx = rng.normal(size=(2, lq, dim)).astype(np.float32), rng.normal(size=(2, lk, dim)).astype(np.float32)
    attn = CrossAttention(heads)
    params = attn.init(jax.random.key(0), x, ctx)["params"]
    assert params["in_proj"]["kernel"].shape == (dim, 3 * dim) and params["bias_k"].shape == (1, 1, dim)
    params = _randomize(params, jax.random.key(1))
    got = attn.apply({"params": params}, x, ctx)

    mha = torch.nn.MultiheadAttention(dim, heads, bias=True, add_bias_kv=True, batch_first=True)
    p = jax.tree_util.tree_map(lambda a: torch.from_numpy(np.array(a)), params)
    with torch.no_grad():
        mha.in_proj_weight.copy_(p["in_proj"]["kernel"].T)
        mha.in_proj_bias.copy_(p["in_proj"]["bias"])
        mha.bias_k.copy_(p["bias_k"])
        mha.bias_v.copy_(p["bias_v"])
        mha.out_proj.weight.copy_(p["out_proj"]["kernel"].T)
        mha.out_proj.bias.copy_(p["out_proj"]["bias"])
        want, _ = mha(torch.from_numpy(x), torch.from_numpy(ctx), torch.from_numpy(ctx), need_weights=False)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)


def _torch_rope_self_attention(x, p, heads, grid):
    """The reference's attention written the torch way: qkv reshape/permute, EVA rope, SDPA."""
    n, length, dim = x.shape
    hd = dim // heads
    qkv = torch.nn.functional.linear(x, p["qkv"]["kernel"].T, p["qkv"]["bias"])
    q, k, v = qkv.reshape(n, length, 3, heads, hd).permute(2, 0, 3, 1, 4)
    half = hd // 2
    freqs = 1.0 / (1e4 ** (torch.arange(0, half, 2)[: half // 2].float() / half))
    f = torch.einsum("i,f->if", torch.arange(grid).float(), freqs).repeat_interleave(2, dim=-1)
    f = torch.cat([f[:, None, :].expand(grid, grid, half), f[None, :, :].expand(grid, grid, half)], dim=-1)
    cos, sin = f.reshape(length, hd).cos(), f.reshape(length, hd).sin()

    def rotate_half(t):
        t = t.reshape(*t.shape[:-1], -1, 2)
        return torch.stack([-t[..., 1], t[..., 0]], dim=-1).flatten(-2)

    q, k = q * cos + rotate_half(q) * sin, k * cos + rotate_half(k) * sin
    out = torch.nn.functional.scaled_dot_product_attention(q, k, v).transpose(1, 2).reshape(n, length, dim)
    return torch.nn.functional.linear(out, p["proj"]["kernel"].T, p["proj"]["bias"])


def test_self_attention_with_rope_matches_torch():
    """Against a torch transcription of the reference attention (EVA rope + SDPA); atol 1e-5."""
    dim, heads, grid = 32, 2, 4
    x = np.random.default_rng(4).normal(size=(2, grid * grid, dim)).astype(np.float32)
    attn = SelfAttention(heads)
    rope = rope_2d_tables(grid, dim // heads)
    params = _randomize(attn.init(jax.random.key(0), x, rope)["params"], jax.random.key(1))
    got = attn.apply({"params": params}, x, rope)
    p = jax.tree_util.tree_map(lambda a: torch.from_numpy(np.array(a)), params)
    with torch.no_grad():
        want = _torch_rope_self_attention(torch.from_numpy(x), p, heads, grid)
    np.testing.assert_allclose(got, want.numpy(), atol=1e-5)


def test_gaussian_fourier_embedder():
    emb = GaussianFourierEmbedder(hidden=24, fourier_dim=8)
    s = jnp.array([0.0, 0.3, -1.2])
    variables = emb.init(jax.random.key(0), s)
    assert set(variables) == {"params", "constants"}
    assert "W" not in variables["params"] and variables["constants"]["W"].shape == (8,)
    assert variables["params"]["mlp_0"]["kernel"].shape == (16, 24)
    w = np.asarray(variables["constants"]["W"], np.float64)
    p = jax.tree_util.tree_map(lambda a: np.asarray(a, np.float64), variables["params"])
    proj = 2 * np.pi * np.asarray(s, np.float64)[:, None] * w[None]
    feats = np.concatenate([np.sin(proj), np.cos(proj)], -1)  # sin first
    h = feats @ p["mlp_0"]["kernel"] + p["mlp_0"]["bias"]
    want = (h / (1 + np.exp(-h))) @ p["mlp_2"]["kernel"] + p["mlp_2"]["bias"]
    np.testing.assert_allclose(emb.apply(variables, s), want, atol=1e-6)


def test_bf16_attention_runs_in_bf16_with_float32_softmax():
    attn = SelfAttention(2, Policy("bfloat16"))
    x = jax.random.normal(jax.random.key(0), (1, 16, 32))
    rope = rope_2d_tables(4, 16)
    variables = attn.init(jax.random.key(1), x, rope)
    assert jax.tree_util.tree_leaves(variables)[0].dtype == jnp.float32  # params stay float32
    out32 = SelfAttention(2).apply(variables, x, rope)
    out16 = attn.apply(variables, x, rope)
    assert out16.dtype == jnp.bfloat16
    np.testing.assert_allclose(np.asarray(out16, np.float32), out32, atol=5e-2, rtol=5e-2)


def test_attention_kernels_agree_and_unknown_kernel_is_refused():
    # The model's XLA attention ([N, H, L, d] einsum, also the default under every kernel choice
    # where no opt-in applies) against jax.nn.dot_product_attention (XLA), float32, with a key/value
    # length different from the query length (the cross-attention case); values and gradients (the
    # training path) within 1e-5. "cudnn" on a CPU and for float32 is the same program.
    from rae_nwm_jax import kernels
    from rae_nwm_jax.nn.attention import scaled_dot_product

    k = jax.random.split(jax.random.key(0), 4)
    q = jax.random.normal(k[0], (2, 5, 3, 8))
    kk = jax.random.normal(k[1], (2, 7, 3, 8))
    v = jax.random.normal(k[2], (2, 7, 3, 8))
    w = jax.random.normal(k[3], (2, 5, 3, 8))

    def ref(q, kk, v):
        return jax.nn.dot_product_attention(q, kk, v, implementation="xla")

    for fn in (lambda *a: scaled_dot_product(*a, "xla"), lambda *a: scaled_dot_product(*a, "cudnn"), ref):
        assert fn(q, kk, v).shape == (2, 5, 3, 8)
    got = scaled_dot_product(q, kk, v, "xla")
    assert float(jnp.abs(got - ref(q, kk, v)).max()) < 1e-5
    grads = [jax.grad(lambda *a: jnp.sum(w * f(*a)), argnums=(0, 1, 2))(q, kk, v)
             for f in (lambda *a: scaled_dot_product(*a, "xla"), ref)]  # fmt: skip
    for g, g_ref in zip(*grads):
        assert float(jnp.abs(g - g_ref).max()) < 1e-5
    text = jax.jit(lambda *a: scaled_dot_product(*a, "cudnn")).lower(q, kk, v).as_text()
    assert "custom_call" not in text  # float32 on a CPU: no fused kernel
    with pytest.raises(ValueError, match="choose one of"):
        scaled_dot_product(q, kk, v, "flash3")
    with pytest.raises(ValueError, match="RAE_NWM_JAX_KERNELS"):
        kernels.check("headloop")
