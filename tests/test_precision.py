"""bf16 autocast as torch runs it: the runtime choice (rae_nwm_jax.precision), its rules
(rae_nwm_jax.nn.policy) and the networks under it (docs/protocol.md#precision).

The choice is a runtime setting that keys the compilation, and float32 stays the default. Each
autocast rule is pinned against torch's own op under ``torch.autocast("cpu", torch.bfloat16)``
(torch 2.13, CPU wheel); the two CUDA-only rules (a convolution's bias added after rounding, a bf16
layer norm returning float32) are stated in the policy and docs, as no CUDA torch runs here. The
whole networks are compared with torch at full size: the world model with the independent
reference (rae_nwm_reference/cdit_dh.py, random weights), the encoder with transformers'
``Dinov2WithRegistersModel``. The measure there is the error autocast itself makes: the JAX bf16
output must be no farther from torch's autocast output than torch's own float32 output is.
"""

import dataclasses
import json
import types

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch
import torch.nn.functional as F

from rae_nwm_jax import api, cli, precision
from rae_nwm_jax.api import apply_fn_for
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.errors import ConfigError
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.model.store import save_world_model
from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict
from rae_nwm_jax.nn.attention import PackedInProjection, scaled_dot_product
from rae_nwm_jax.nn.norms import RMSNorm, layer_norm_no_affine
from rae_nwm_jax.nn.policy import policy_for
from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
from rae_nwm_jax.planning.trajectory_samplers import get_prior

from helpers import random_variables

CFG = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
CUDA, CPU = policy_for("bf16_autocast"), policy_for("bf16_autocast_cpu")
BF16 = jnp.bfloat16


def _np(a) -> np.ndarray:
    """A JAX array, torch tensor or numpy value as float32 numpy."""
    if isinstance(a, torch.Tensor):
        return a.detach().float().numpy()
    return np.asarray(jnp.asarray(a).astype(jnp.float32))


def _equal_fraction(a, b) -> float:
    return float(np.mean(_np(a) == _np(b)))


def _ulp(values) -> np.ndarray:
    """The spacing of bf16 numbers at each of ``values`` (8 significant bits)."""
    return 2.0 ** (np.floor(np.log2(np.abs(_np(values)) + 1e-38)) - 7)


def _rms(a) -> float:
    return float(np.sqrt(np.mean(np.square(a))))


# --- the choice --------------------------------------------------------------------------------


def test_precision_is_a_runtime_choice_that_keys_the_compilation(monkeypatch, tmp_path):
    assert precision.current() == "float32"
    monkeypatch.setenv(precision.ENV, "bf16_autocast")
    assert precision.current() == "bf16_autocast"
    with precision.use("bf16_autocast_cpu"):
        assert precision.current() == "bf16_autocast_cpu"
        with precision.use("float32"):
            assert precision.current() == "float32"
    monkeypatch.setenv(precision.ENV, "fp16")
    with pytest.raises(ConfigError, match="bf16_autocast"):
        precision.current()
    monkeypatch.delenv(precision.ENV)

    wm = api.WorldModel(CFG, random_variables(CFG, scale=0.3))
    default = wm.apply_fn
    assert default is apply_fn_for(CFG, precision="float32")
    with precision.use("bf16_autocast"):
        assert wm.apply_fn is apply_fn_for(CFG, precision="bf16_autocast") is not default
        save_world_model(tmp_path / "wm", CFG, wm.variables)
    assert wm.apply_fn is default
    saved = json.loads((tmp_path / "wm" / "config.json").read_text())
    assert saved["model"] == dataclasses.asdict(CFG)  # no precision in a checkpoint's config


def test_the_precision_flag_holds_for_the_whole_command(monkeypatch):
    from rae_nwm_jax.runners import convert

    seen = []
    monkeypatch.setattr(convert, "run_params", lambda job: seen.append(precision.current()) or types.SimpleNamespace(text=""))
    assert cli.main(["--precision", "bf16_autocast", "params", "--config", "tiny_cpu"]) == 0
    monkeypatch.setenv(precision.ENV, "bf16_autocast_cpu")
    assert cli.main(["params", "--config", "tiny_cpu"]) == 0
    assert seen == ["bf16_autocast", "bf16_autocast_cpu"]
    with pytest.raises(SystemExit):
        cli.main(["--precision", "fp16", "params"])


# --- the rules, op by op, against torch's CPU autocast -----------------------------------------


def test_linear_and_convolution_round_their_bias_where_torch_does():
    """torch's addmm rounds once; ``at::linear`` of a non-contiguous input adds the bias to the rounded
    matmul; CPU's convolution rounds once. Each JAX rule gives torch's bf16 result on >= 99.9 % of the
    elements (the rest: float32 sums in another order), the other rule on < 80 %."""
    g = torch.Generator().manual_seed(0)
    x, w, b = torch.randn(2, 64, 96, generator=g), torch.randn(80, 96, generator=g) / 10, torch.randn(80, generator=g) / 5
    strided = torch.randn(2, 96, 64, generator=g).transpose(1, 2)
    kernel, bias = jnp.asarray(w.T.numpy()), jnp.asarray(b.numpy())
    with torch.autocast("cpu", torch.bfloat16):
        want = {"linear": F.linear(x, w, b), "strided_linear": F.linear(strided, w, b)}
    assert not strided.is_contiguous()
    for layer, inp in (("linear", x), ("strided_linear", strided)):
        got = CUDA.linear(jnp.asarray(inp.numpy()), kernel, bias, layer)
        other = CUDA.linear(jnp.asarray(inp.numpy()), kernel, bias, "linear" if layer != "linear" else "strided_linear")
        assert got.dtype == BF16 and want[layer].dtype == torch.bfloat16
        assert _equal_fraction(got, want[layer]) >= 0.999, layer
        assert _equal_fraction(other, want[layer]) < 0.8, layer

    img = torch.randn(2, 3, 28, 28, generator=g)
    cw, cb = torch.randn(16, 3, 14, 14, generator=g) / 24, torch.randn(16, generator=g) / 5
    with torch.autocast("cpu", torch.bfloat16):
        want = F.conv2d(img, cw, cb, stride=14).permute(0, 2, 3, 1)
    args = (jnp.asarray(img.permute(0, 2, 3, 1).numpy()), jnp.asarray(cw.permute(2, 3, 1, 0).numpy()), jnp.asarray(cb.numpy()))
    assert _equal_fraction(CPU.conv(*args, (14, 14)), want) >= 0.999
    assert _equal_fraction(CUDA.conv(*args, (14, 14)), want) < 0.8  # CUDA's bias after rounding differs


def test_cross_attention_projects_as_torch_mha_for_one_and_many_samples(monkeypatch):
    """torch's batch-first MultiheadAttention projects ``x.transpose(0, 1)``: the query stream (strided,
    as the reference's residual stream) always, the context exactly when N > 1, rounds its bias
    separately. Each of torch's three bf16 projections is matched on >= 99.9 % of its elements."""
    mha = torch.nn.MultiheadAttention(48, 3, add_bias_kv=True, bias=True, batch_first=True).eval()
    with torch.no_grad():
        mha.in_proj_bias.normal_(0, 0.2)
    params = {"kernel": jnp.asarray(mha.in_proj_weight.detach().numpy().T), "bias": jnp.asarray(mha.in_proj_bias.detach().numpy())}
    projections = []
    linear = F.linear
    monkeypatch.setattr(F, "linear", lambda *a: projections.append(linear(*a)) or projections[-1])
    g = torch.Generator().manual_seed(1)
    for n in (1, 2):
        x = torch.randn(n, 48, 16, generator=g).transpose(1, 2)  # [n, 16, 48], laid out as the reference's stream
        ctx = torch.randn(n, 32, 48, generator=g)
        projections.clear()
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16):
            mha(x, ctx, ctx, need_weights=False)
        q_t, kv_t = projections[0].transpose(0, 1), projections[1].transpose(0, 1)
        q, k, v = PackedInProjection(CUDA).apply({"params": params}, jnp.asarray(x.numpy()), jnp.asarray(ctx.numpy()))
        assert _equal_fraction(q, q_t) >= 0.999 and _equal_fraction(k, kv_t[..., :48]) >= 0.999, n
        assert _equal_fraction(v, kv_t[..., 48:]) >= 0.999, n


def test_activations_norms_and_attention_follow_torch():
    """Elementwise activations of bf16 round once (silu, sigmoid: bitwise torch's; gelu within an ulp
    plus the 1e-6 its float32 erf differs by); the reference RMSNorm returns
    float32 for a bf16 input (``type_as`` then the float32 weight: torch's values to float32
    rounding, 1e-6); the affine-free layer norm keeps bf16 on CPU (bitwise), gives float32 under
    CUDA's lists; attention (bf16 operands) gives bf16 equal to torch's fused CPU kernel on >= 80 %
    of the elements, and its RMS distance to torch's is under 60 % of torch's own error against the
    float32 attention of the same operands (measured 50 %: the kernel's exp is a polynomial of its
    own, the rounding points are the same)."""
    from rae_nwm_reference.cdit_dh import RMSNorm as TorchRMSNorm

    g = torch.Generator().manual_seed(2)
    xb = (torch.randn(4, 16, 64, generator=g) * 3).bfloat16()
    xj = jnp.asarray(xb.float().numpy()).astype(BF16)
    for fn, tfn in ((jax.nn.silu, F.silu), (jax.nn.sigmoid, torch.sigmoid)):
        got = CUDA.act(fn, xj)
        assert got.dtype == BF16 and _equal_fraction(got, tfn(xb)) == 1.0
    got, want = CUDA.act(lambda a: jax.nn.gelu(a, approximate=False), xj), F.gelu(xb)
    # XLA's erf and torch's differ by up to 1e-6 in float32 where gelu's negative tail cancels
    assert got.dtype == BF16 and np.all(np.abs(_np(got) - _np(want)) <= _ulp(want) + 1e-6)
    assert _equal_fraction(got, want) >= 0.9

    norm = TorchRMSNorm(64)
    with torch.no_grad():
        norm.weight.normal_(1, 0.2)
    with torch.autocast("cpu", torch.bfloat16):
        want = norm(xb)
    got = RMSNorm(policy=CUDA).apply({"params": {"weight": jnp.asarray(norm.weight.detach().numpy())}}, xj)
    assert got.dtype == jnp.float32 and want.dtype == torch.float32
    np.testing.assert_allclose(_np(got), _np(want), rtol=1e-6, atol=1e-6)

    with torch.autocast("cpu", torch.bfloat16):
        want = F.layer_norm(xb, (64,), eps=1e-6)
    assert layer_norm_no_affine(xj, 1e-6, CPU).dtype == BF16
    assert _equal_fraction(layer_norm_no_affine(xj, 1e-6, CPU), want) == 1.0
    assert layer_norm_no_affine(xj, 1e-6, CUDA).dtype == jnp.float32

    q, k, v = (torch.randn(2, 4, 256, 64, generator=g) for _ in range(3))
    with torch.autocast("cpu", torch.bfloat16):
        want = F.scaled_dot_product_attention(q, k, v).transpose(1, 2)  # torch casts the float32 operands
    exact = F.scaled_dot_product_attention(*(a.bfloat16().float() for a in (q, k, v))).transpose(1, 2)
    got = scaled_dot_product(*(jnp.asarray(a.transpose(1, 2).numpy()) for a in (q, k, v)), "xla", CUDA)
    assert got.dtype == BF16 and want.dtype == torch.bfloat16
    assert _equal_fraction(got, want) >= 0.8
    assert _rms(_np(got) - _np(want)) <= 0.6 * _rms(_np(want) - _np(exact))


# --- the networks ------------------------------------------------------------------------------


def _inputs(cfg, n=2, seed=0):
    rng = np.random.default_rng(seed)
    return (rng.normal(size=(n, cfg.tokens, cfg.in_dim)).astype(np.float32), rng.random(n).astype(np.float32),
            rng.normal(size=(n, 3)).astype(np.float32),
            rng.normal(size=(n, cfg.context, cfg.tokens, cfg.in_dim)).astype(np.float32), rng.random(n).astype(np.float32))


def test_tiny_world_model_under_autocast_errs_as_much_as_torch():
    """The tiny reference model (random weights, batch 3): float32 is unchanged by the policy code
    (the default apply is bitwise the explicit float32 one), the autocast velocity is float32, and its
    distance to torch's float32 output is torch autocast's own to 30 % in RMS (measured: 0.93-1.04x
    over three seeds), under both device lists. At this size a bitwise-different attention kernel
    decorrelates the two bf16 runs, so the paper-size tests below compare them to each other."""
    from rae_nwm_jax.convert.torch_raenwm import convert_state_dict, infer_config
    from rae_nwm_reference.cdit_dh import TorchCDiTDH, randomize_

    sizes = dict(in_dim=32, grid=4, hidden=48, depth=2, heads=3, context=2, head_hidden=64, head_depth=2, head_heads=4)
    torch_model = randomize_(TorchCDiTDH(**sizes), 0).eval()
    sd = {k: t.numpy() for k, t in torch_model.state_dict().items()}
    cfg, _ = infer_config(sd)
    variables, _ = convert_state_dict(sd, cfg)
    args = _inputs(cfg, n=3)
    to_torch = lambda a: torch.from_numpy(a).unflatten(-2, (cfg.grid, cfg.grid)).movedim(-1, -3)  # noqa: E731
    t_args = (to_torch(args[0]), torch.from_numpy(args[1]), torch.from_numpy(args[2]), to_torch(args[3]), torch.from_numpy(args[4]))
    ref = {}
    for autocast in (False, True):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=autocast):
            ref[autocast] = torch_model(*t_args).float().flatten(-2).transpose(-1, -2).numpy()
    torch_error = _rms(ref[True] - ref[False])
    assert np.array_equal(jax.jit(CDiTDH(cfg, "xla").apply)(variables, *args),
                          jax.jit(CDiTDH(cfg, "xla", "float32").apply)(variables, *args))
    for choice in ("bf16_autocast", "bf16_autocast_cpu"):
        v = jax.jit(CDiTDH(cfg, "xla", choice).apply)(variables, *args)
        assert v.dtype == jnp.float32
        assert 0.7 * torch_error <= _rms(np.asarray(v) - ref[False]) <= 1.3 * torch_error, choice


def test_cem_plans_end_to_end_under_bf16_autocast():
    """One CEM call of the tiny model (random weights) with the model built under bf16_autocast: the
    plan's shapes and scores as under float32, the scores within bf16 rounding (5e-2) of float32's."""
    variables = random_variables(CFG, scale=0.1)
    cfg = CEMConfig(num_samples=4, horizon=2, num_elites=2, opt_steps=1, trajectory="line")
    k = jax.random.split(jax.random.key(1), 2)
    context = jax.random.normal(k[0], (2, CFG.context, CFG.tokens, CFG.in_dim))
    goal = jax.random.normal(k[1], (2, CFG.tokens, CFG.in_dim))
    results = {}
    for choice in ("float32", "bf16_autocast"):
        with precision.use(choice):
            rollout_fn = WorldModelRollout(apply_fn_for(CFG), SamplerConfig(num_steps=2))
        results[choice] = cem_plan(variables, context, goal, *get_prior("recon").arrays(1), jax.random.key(2),
                                   rollout_fn=rollout_fn, cfg=cfg)
    res, ref = results["bf16_autocast"], results["float32"]
    assert res.actions.shape == (2, 2, 3) and np.all(np.isfinite(res.score)) and res.score.dtype == jnp.float32
    np.testing.assert_allclose(np.asarray(res.elite_scores), np.asarray(ref.elite_scores), atol=5e-2)
    assert not np.array_equal(np.asarray(res.elite_scores), np.asarray(ref.elite_scores))


def _distances(got, ref):
    e = np.asarray(got, np.float64) - ref
    return float(np.abs(e).max()), _rms(e)


def _bf16_ulp(values) -> float:
    """The spacing of bf16 numbers at the largest magnitude of ``values``."""
    return float(_ulp(np.abs(values).max()))


@pytest.mark.slow
def test_paper_size_world_model_matches_torch_autocast():
    """CDiT-B/2 + DDT head at the paper's size (12 + 2 blocks, 768 / 2048 wide, 16x16x768 tokens,
    context 4), every tensor random (``randomize_``, seed 0), batch 1, one velocity; torch's autocast
    is CPU's. Distances to the torch autocast output, max-abs / RMS (output RMS 1.47), measured in
    this suite's XLA setup:

    - torch float32 (the bar): 0.1201 / 0.02469
    - JAX ``bf16_autocast_cpu`` (like for like): 0.1133 / 0.02223
    - JAX ``bf16_autocast`` (CUDA's rules: the embedders' bias after rounding, float32 final norm):
      0.1133 / 0.02331

    Asserted for both: RMS no larger than torch float32's; max-abs no larger than it plus one bf16
    ulp at the output's largest magnitude (0.03125), since a max over 196,608 bf16 roundings moves
    in whole ulps (other seeds and batch 2: docs/results.md#precision)."""
    from rae_nwm_jax.convert.torch_raenwm import convert_state_dict, infer_config
    from rae_nwm_reference.cdit_dh import TorchCDiTDH, randomize_

    torch_model = randomize_(TorchCDiTDH(), 0).eval()
    sd = {k: t.numpy() for k, t in torch_model.state_dict().items()}
    cfg, _ = infer_config(sd)
    assert (cfg.depth, cfg.head_depth, cfg.hidden, cfg.head_hidden, cfg.tokens, cfg.in_dim) == (12, 2, 768, 2048, 256, 768)
    variables, _ = convert_state_dict(sd, cfg)
    g = torch.Generator().manual_seed(1)
    t_args = (torch.randn(1, 768, 16, 16, generator=g), torch.rand(1, generator=g), torch.randn(1, 3, generator=g),
              torch.randn(1, 4, 768, 16, 16, generator=g), torch.rand(1, generator=g))
    tokens = lambda a: a.float().flatten(-2).transpose(-1, -2).numpy()  # noqa: E731
    ref = {}
    for autocast in (False, True):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=autocast):
            ref[autocast] = tokens(torch_model(*t_args)).astype(np.float64)
    bar_max, bar_rms = _distances(ref[False], ref[True])
    ulp = _bf16_ulp(ref[False])
    args = (tokens(t_args[0]), t_args[1].numpy(), t_args[2].numpy(), tokens(t_args[3]), t_args[4].numpy())
    for choice in ("bf16_autocast_cpu", "bf16_autocast"):
        got_max, got_rms = _distances(jax.jit(CDiTDH(cfg, "xla", choice).apply)(variables, *args), ref[True])
        assert got_rms <= bar_rms, (choice, got_rms, bar_rms)
        assert got_max <= bar_max + ulp, (choice, got_max, bar_max)


def test_encoder_matches_transformers_under_autocast(tmp_path):
    """DINOv2 with registers, a small size (192 wide, 3 heads, 4 layers; ViT-B's 518 px table and
    patch 14) on a 224 px image, random weights, ``last_hidden_state``, against transformers under
    CPU autocast. Distances to torch's autocast output, max-abs / RMS (output RMS ~1), measured in
    this suite's XLA setup:

    - torch float32 (the bar): 0.02952 / 0.004823
    - JAX ``bf16_autocast_cpu`` (like for like): 0.02738 / 0.003425
    - JAX ``bf16_autocast`` (CUDA's rules: the patch embedding's bias after rounding): 0.0321 / 0.004499

    Asserted as for the world model: RMS no larger than torch float32's, max-abs within one bf16
    ulp (0.03125) of it. (ViT-B at full size: docs/results.md#precision.)"""
    from fixtures_torch import make_hf_model
    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.encoders import dinov2

    model = make_hf_model(tmp_path / "hf", True, hidden=192, heads=3, layers=4)
    enc = load_encoder(tmp_path / "hf")
    images = np.random.default_rng(0).uniform(0, 1, (1, 224, 224, 3)).astype(np.float32)
    pixels = torch.from_numpy(((images - np.float32(dinov2.IMAGENET_MEAN)) / np.float32(dinov2.IMAGENET_STD)).transpose(0, 3, 1, 2).copy())
    ref = {}
    for autocast in (False, True):
        with torch.no_grad(), torch.autocast("cpu", torch.bfloat16, enabled=autocast):
            ref[autocast] = model(pixel_values=pixels).last_hidden_state.float().numpy().astype(np.float64)
    bar_max, bar_rms = _distances(ref[False], ref[True])
    ulp = _bf16_ulp(ref[False])
    for choice in ("bf16_autocast_cpu", "bf16_autocast"):
        with precision.use(choice):
            got_max, got_rms = _distances(enc.encode(images, mode="hf"), ref[True])
        assert got_rms <= bar_rms, (choice, got_rms, bar_rms)
        assert got_max <= bar_max + ulp, (choice, got_max, bar_max)
