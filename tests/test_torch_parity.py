"""CDiT-DH velocity parity: JAX (converted weights) vs the independent PyTorch reference in rae_nwm_reference/.

Every tensor (zero-initialised adaLN / final layers, MHA ``bias_k/v``, Fourier ``W``, ``pos_embed``
included) holds random values, float32. Tolerance: max |v_jax - v_torch| <= 1e-4 * max |v_torch|.
"""

import functools

import jax
import jax.numpy as jnp
import pytest
import torch

from rae_nwm_jax.convert.torch_raenwm import convert_state_dict, infer_config
from rae_nwm_jax.model.world_model import CDiTDH
from rae_nwm_reference.cdit_dh import TorchCDiTDH, randomize_

TINY = dict(in_dim=32, grid=4, hidden=48, depth=2, heads=3, context=2, head_hidden=64, head_depth=2, head_heads=4)


@functools.partial(jax.jit, static_argnums=0)
def _velocity(cfg, variables, x_t, t, y, x_cond, rel_t):
    return CDiTDH(cfg).apply(variables, x_t, t, y, x_cond, rel_t)


def _inputs(n, in_dim, grid, context, seed=1):
    g = torch.Generator().manual_seed(seed)
    return (
        torch.randn(n, in_dim, grid, grid, generator=g),
        torch.rand(n, generator=g),
        torch.randn(n, 3, generator=g),
        torch.randn(n, context, in_dim, grid, grid, generator=g),
        torch.rand(n, generator=g),
    )


def _tokens(a: torch.Tensor) -> jnp.ndarray:
    """torch channels-first ``[..., D, h, w]`` -> tokens ``[..., h*w, D]``."""
    return jnp.asarray(a.flatten(-2).transpose(-1, -2).numpy())


def _check(sizes, n, seed=0):
    torch_model = randomize_(TorchCDiTDH(**sizes), seed).eval()
    sd = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    cfg, _ = infer_config(sd)
    variables, _ = convert_state_dict(sd, cfg)
    x_t, t, y, x_cond, rel_t = _inputs(n, cfg.in_dim, cfg.grid, cfg.context)
    with torch.no_grad():
        ref = _tokens(torch_model(x_t, t, y, x_cond, rel_t))
    got = _velocity(cfg, variables, _tokens(x_t), jnp.asarray(t.numpy()), jnp.asarray(y.numpy()), _tokens(x_cond), jnp.asarray(rel_t.numpy()))
    scale = float(jnp.abs(ref).max())
    assert scale > 0.5, "random weights should give an O(1) velocity"
    err = float(jnp.abs(got - ref).max())
    assert err <= 1e-4 * scale, f"max abs diff {err:.3g} vs output scale {scale:.3g}"
    return cfg


@pytest.mark.parametrize(
    "sizes",
    [
        TINY,
        {**TINY, "use_ddt_head": False},
        {**TINY, "grid": 2, "context": 4, "heads": 2, "hidden": 32, "head_heads": 2, "depth": 1, "mlp_ratio": 2.0},
    ],
    ids=["ddt_head", "no_ddt_head", "context4_grid2"],
)
def test_tiny_parity(sizes):
    cfg = _check(sizes, n=3)
    assert (cfg.heads, cfg.context, cfg.use_ddt_head) == (sizes["heads"], sizes["context"], sizes.get("use_ddt_head", True))


def test_each_reference_tensor_matters():
    # Guards the parity test itself: zeroing the learned kv token, one RoPE-rotated qkv row or a
    # head adaLN chunk changes the reference output, so the random-weight parity above covers them.
    torch_model = randomize_(TorchCDiTDH(**TINY)).eval()
    inputs = _inputs(2, TINY["in_dim"], TINY["grid"], TINY["context"])
    with torch.no_grad():
        base = torch_model(*inputs)
        for name in ("blocks.1.cttn.bias_k", "blocks.0.attn.qkv.bias", "head_blocks.1.adaLN_modulation.1.bias"):
            p = dict(torch_model.named_parameters())[name]
            saved = p.clone()
            p.zero_()
            assert (torch_model(*inputs) - base).abs().max() > 1e-3, name
            p.copy_(saved)


@pytest.mark.slow
def test_full_width_cdit_b2_ddt_parity():
    # CDiT-B/2 + DDT head at full width (768 / 2048, 12 / 16 heads, 16x16 tokens, context 4) with
    # 2 backbone blocks and 1 head block instead of 12 and 2: every block is the same code on
    # the same shapes, so depth adds run time, not coverage (the depth-12 program is lowered in
    # test_model.py and test_train_step.py).
    cfg = _check({"depth": 2, "head_depth": 1}, n=1)
    assert (cfg.depth, cfg.hidden, cfg.heads, cfg.head_hidden, cfg.head_heads, cfg.context) == (2, 768, 12, 2048, 16, 4)
