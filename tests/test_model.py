"""CDiT-DH (rae_nwm_jax.model): init properties, conditioning, parameter names/count, compilation."""

import dataclasses
import functools
import re

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.configs import available_configs, load_config
from rae_nwm_jax.model import conditioning as cond_lib
from rae_nwm_jax.model.world_model import (
    CDiTDH,
    WorldModelConfig,
    abstract_variables,
    condition_outputs,
    config_from_dict,
    count_parameters,
    dummy_inputs,
    init_world_model,
    unused_reference_parameters,
)
from rae_nwm_jax.model import family
from rae_nwm_jax.model.family import print_param_count
from rae_nwm_jax.nn.embeddings import sincos_2d_table

TINY = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
# For tests that build a model of their own: one backbone block and no head keep the compiles short.
SHALLOW = dataclasses.replace(TINY, depth=1, use_ddt_head=False)


@functools.cache
def _apply(cfg, method="__call__"):
    """One jitted apply per (config, method): eager op-by-op dispatch is far slower on CPU."""
    return jax.jit(functools.partial(CDiTDH(cfg).apply, method=method))


@functools.cache
def _init(cfg):
    return init_world_model(cfg, jax.random.key(0))


def _inputs(cfg, n=3, seed=0):
    k = jax.random.split(jax.random.key(seed), 5)
    return (
        jax.random.normal(k[0], (n, cfg.tokens, cfg.in_dim)),
        jax.random.uniform(k[1], (n,)),
        jax.random.uniform(k[2], (n, 3), minval=-1, maxval=1),
        jax.random.normal(k[3], (n, cfg.context, cfg.tokens, cfg.in_dim)),
        jax.random.uniform(k[4], (n,), minval=-0.5, maxval=0.5),
    )


def _wake(params, key, scale=0.1):
    """Add N(0, scale) to every parameter: the zero-initialized layers (adaLN outputs, final linear)
    come alive and the N(0, 0.02) embedders no longer make the action's effect vanishingly small."""
    # numpy noise: one jax.random call per leaf shape would compile a program per shape.
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel().tolist())
    return jax.tree.map(lambda x: x + scale * rng.normal(size=x.shape).astype(np.float32), params)


@pytest.fixture(scope="module")
def tiny():
    variables = init_world_model(TINY, jax.random.key(0))
    awake = {**variables, "params": _wake(variables["params"], jax.random.key(1))}
    return variables, awake, _apply(TINY)


@pytest.mark.parametrize("use_ddt_head", [True, False])
def test_untrained_model_outputs_exactly_zero(tiny, use_ddt_head):
    cfg = TINY if use_ddt_head else SHALLOW
    variables = tiny[0] if use_ddt_head else _init(cfg)
    v = _apply(cfg)(variables, *_inputs(cfg))
    assert v.shape == (3, cfg.tokens, cfg.in_dim) and v.dtype == jnp.float32
    np.testing.assert_array_equal(v, 0.0)


def test_reference_init(tiny):
    params = tiny[0]["params"]
    for zero in (params["blocks_0"]["adaLN_modulation_1"], params["head_blocks_0"]["adaLN_modulation_1"],
                 params["final_layer"]["adaLN_modulation_1"], params["final_layer"]["linear"]):  # fmt: skip
        assert not np.any(zero["kernel"]) and not np.any(zero["bias"])
    k = params["blocks_0"]["attn"]["qkv"]["kernel"]  # xavier-uniform bound sqrt(6 / (fan_in + fan_out))
    assert np.abs(k).max() <= np.sqrt(6 / sum(k.shape)) and np.abs(k).max() > 0.8 * np.sqrt(6 / sum(k.shape))
    assert not np.any(params["blocks_0"]["attn"]["qkv"]["bias"])
    emb = np.concatenate([np.ravel(params[n][m]["kernel"]) for n in ("t_embedder", "time_embedder") for m in ("mlp_0", "mlp_2")])
    assert 0.015 < emb.std() < 0.025  # N(0, 0.02)
    np.testing.assert_array_equal(params["blocks_0"]["norm_cond"]["weight"], 1.0)


def test_woken_model_depends_on_every_input(tiny):
    _, awake, apply = tiny
    args = _inputs(TINY)
    v = apply(awake, *args)
    assert np.isfinite(v).all() and np.abs(v).mean() > 1e-3
    for i, name in enumerate(["x_t", "t", "y", "x_cond", "rel_t"]):
        changed = list(args)
        changed[i] = args[i] + 0.3
        assert np.abs(apply(awake, *changed) - v).max() > 1e-3, f"output ignores {name}"
    # samples are independent
    np.testing.assert_allclose(apply(awake, *(a[:1] for a in args)), v[:1], atol=1e-5)


def test_context_frames_are_unordered(tiny):
    """All pos_embed slots are identical and there is no temporal embedding, so the cross-attention
    sees a set of context tokens: permuting frames leaves v unchanged (a property of the reference)."""
    _, awake, apply = tiny
    x_t, t, y, x_cond, rel_t = _inputs(TINY)
    perm = apply(awake, x_t, t, y, x_cond[:, ::-1], rel_t)
    np.testing.assert_allclose(perm, apply(awake, x_t, t, y, x_cond, rel_t), atol=1e-5)


def test_gate_in_unit_interval_and_depends_on_t(tiny):
    _, awake, _ = tiny
    _, _, y, _, rel_t = _inputs(TINY, n=2)
    conds = [_apply(TINY, "condition")(awake, jnp.full((2,), t), y, rel_t) for t in (0.02, 0.5, 0.98)]
    for c in conds:
        assert c.g.shape == (2, TINY.hidden) and np.all((c.g > 0) & (c.g < 1))
        np.testing.assert_allclose(c.c, c.t_emb + c.g * c.c_dyn, atol=1e-6)  # Eq. 3
    assert np.abs(conds[0].g - conds[2].g).max() > 1e-3
    np.testing.assert_allclose(conds[0].c_dyn, conds[2].c_dyn, atol=1e-6)  # c_dyn does not see t
    p_dyn, r_dyn = cond_lib.dynamics_share(conds[1])
    assert p_dyn.shape == (2,) and np.all((p_dyn > 0) & (p_dyn < 1)) and np.all(r_dyn > 0)


@pytest.mark.slow  # compiles one forward per conditioning kind
def test_conditioning_variants_run_and_differ():
    t, y, rel_t = jnp.array([0.1, 0.9]), jnp.array([[0.3, -0.2, 0.5], [-0.1, 0.4, -1.0]]), jnp.array([0.25, -0.125])
    conds = {}
    base = {jax.tree_util.keystr(k): v for k, v in jax.tree_util.tree_flatten_with_path(_init(SHALLOW))[0]}
    rng = np.random.default_rng(0)
    for kind in cond_lib.CONDITIONING_KINDS:
        cfg = dataclasses.replace(SHALLOW, conditioning=kind)
        # The leaves every kind shares come from one reference init (the learned gate's); the kind's
        # own layers get N(0, 0.02) (no init compile per kind). Same shared leaves -> same t_emb.
        variables = jax.tree_util.tree_map_with_path(
            lambda k, a: base.get(jax.tree_util.keystr(k), (0.02 * rng.normal(size=a.shape)).astype(np.float32)),
            abstract_variables(cfg))
        conds[kind] = condition_outputs(cfg, variables, t, y, rel_t)
        awake = {**variables, "params": _wake(variables["params"], jax.random.key(1))}
        v = _apply(cfg)(awake, *_inputs(cfg))
        assert np.isfinite(v).all() and np.abs(v).mean() > 1e-3
    np.testing.assert_allclose(conds["scheduled_gate"].g, np.broadcast_to(t[:, None], (2, TINY.hidden)))
    emb = conds["add"]
    np.testing.assert_allclose(emb.c, emb.t_emb + emb.c_dyn, atol=1e-6)
    # same init key -> same t_emb everywhere, so any difference comes from the conditioning rule
    for a in cond_lib.CONDITIONING_KINDS:
        np.testing.assert_allclose(conds[a].t_emb, conds["learned_gate"].t_emb, atol=1e-6)
        for b in cond_lib.CONDITIONING_KINDS:
            if a < b:
                assert np.abs(conds[a].c - conds[b].c).max() > 1e-4, (a, b)


def test_constants_hold_frozen_tensors_only(tiny):
    variables = tiny[0]
    params = jax.tree_util.tree_flatten_with_path(variables["params"])[0]
    names = {jax.tree_util.keystr(p) for p, _ in params}
    assert not any("'W'" in n or "pos_embed" in n for n in names)
    consts = {jax.tree_util.keystr(p) for p, _ in jax.tree_util.tree_flatten_with_path(variables["constants"])[0]}
    assert consts == {
        "['pos_embed']", "['t_embedder']['W']", "['time_embedder']['W']",
        "['y_embedder']['x_emb']['W']", "['y_embedder']['y_emb']['W']", "['y_embedder']['angle_emb']['W']",
    }  # fmt: skip
    pos = variables["constants"]["pos_embed"]
    assert pos.shape == (TINY.context + 1, TINY.tokens, TINY.hidden)
    for slot in pos:
        np.testing.assert_allclose(slot, sincos_2d_table(TINY.hidden, TINY.grid), atol=1e-7)


def test_bfloat16_compute_close_to_float32(tiny):
    _, awake, apply = tiny
    cfg = dataclasses.replace(TINY, dtype="bfloat16")
    v16 = _apply(cfg)(awake, *_inputs(cfg))
    v32 = apply(awake, *_inputs(TINY))
    assert v16.dtype == jnp.float32
    assert np.abs(v16 - v32).max() < 0.05 * np.abs(v32).max() + 1e-3


def test_bad_input_shape_names_the_input(tiny):
    x_t, t, y, x_cond, rel_t = _inputs(TINY)
    with pytest.raises(ValueError, match="x_cond has shape"):
        CDiTDH(TINY).apply(tiny[0], x_t, t, y, x_cond[:, :3], rel_t)
    with pytest.raises(ValueError, match="conditioning"):
        WorldModelConfig(conditioning="gate")
    with pytest.raises(ValueError, match="head width"):
        WorldModelConfig(hidden=40, heads=4)


def test_all_configs_build():
    names = available_configs()
    assert {"rae_nwm_b", "tiny_cpu", "ablation_add", "ablation_mlp", "ablation_scheduled_gate", "ablation_no_ddt_head"} <= set(names)
    for name in names:
        config = load_config(name)
        if "model" in config:
            # in_dim / grid None are the token cache's (small_cpu, filled when training starts)
            sized = {k: 16 for k in ("in_dim", "grid") if k in config["model"] and config["model"][k] is None}
            family.config_from_dict({**config, "model": {**config["model"], **sized}}, name)
    assert family.family_of(family.config_from_dict(load_config("nwm_cdit_xl"))) == "nwm"
    assert config_from_dict(load_config("ablation_scheduled_gate")).conditioning == "scheduled_gate"
    assert not config_from_dict(load_config("ablation_no_ddt_head")).use_ddt_head
    with pytest.raises(FileNotFoundError, match="tiny_cpu"):
        load_config("no_such_config")


def _reference_state_dict_shapes():
    """CDiT-B/2 + DDT head tensors as listed in docs/conversion.md#state-dict-keys (torch layout)."""
    s = {"pos_embed": (5, 256, 768), "x_embedder.proj.weight": (768, 768, 1, 1), "x_embedder.proj.bias": (768,)}

    def linear(name, out, inp):
        s[f"{name}.weight"], s[f"{name}.bias"] = (out, inp), (out,)

    for e in ("t_embedder", "time_embedder"):
        s[f"{e}.W"] = (256,)
        linear(f"{e}.mlp.0", 768, 512)
        linear(f"{e}.mlp.2", 768, 768)
    for e in ("x_emb", "y_emb", "angle_emb"):
        s[f"y_embedder.{e}.W"] = (256,)
        linear(f"y_embedder.{e}.mlp.0", 256, 512)
        linear(f"y_embedder.{e}.mlp.2", 256, 256)
    linear("dyn_fuse.1", 768, 1536)
    linear("dyn_fuse.3", 768, 768)
    linear("dyn_gate.1", 768, 768)
    for i in range(12):
        b = f"blocks.{i}"
        for n in ("norm1", "norm2", "norm_cond", "norm3"):
            s[f"{b}.{n}.weight"] = (768,)
        linear(f"{b}.attn.qkv", 2304, 768)
        linear(f"{b}.attn.proj", 768, 768)
        s[f"{b}.cttn.in_proj_weight"], s[f"{b}.cttn.in_proj_bias"] = (2304, 768), (2304,)
        s[f"{b}.cttn.bias_k"] = s[f"{b}.cttn.bias_v"] = (1, 1, 768)
        linear(f"{b}.cttn.out_proj", 768, 768)
        linear(f"{b}.adaLN_modulation.1", 8448, 768)
        linear(f"{b}.mlp.w12", 4096, 768)
        linear(f"{b}.mlp.w3", 768, 2048)
    s["x_embedder_head.proj.weight"], s["x_embedder_head.proj.bias"] = (2048, 768, 1, 1), (2048,)
    linear("head_projector", 2048, 768)
    linear("head_cond_projector", 2048, 768)
    linear("final_cond_proj", 2048, 768)
    for i in range(2):
        b = f"head_blocks.{i}"
        s[f"{b}.norm1.weight"] = s[f"{b}.norm2.weight"] = (2048,)
        linear(f"{b}.attn.qkv", 6144, 2048)
        linear(f"{b}.attn.proj", 2048, 2048)
        linear(f"{b}.mlp.w12", 10922, 2048)
        linear(f"{b}.mlp.w3", 2048, 5461)
        linear(f"{b}.adaLN_modulation.1", 12288, 2048)
    linear("final_layer.linear", 768, 2048)
    linear("final_layer.adaLN_modulation.1", 4096, 2048)
    return s


def _torch_key(path):
    """flax path -> torch key: ``a_N`` -> ``a.N``, kernel -> weight, ``in_proj/kernel`` -> ``in_proj_weight``."""
    parts = [re.sub(r"_(\d+)$", r".\1", p.key) for p in path]
    if parts[-2:] in (["in_proj", "kernel"], ["in_proj", "bias"]):
        parts[-2:] = ["in_proj_" + ("weight" if parts[-1] == "kernel" else "bias")]
    if parts[-1] == "kernel":
        parts[-1] = "weight"
    return ".".join(parts)


def test_parameter_names_and_count_mirror_the_reference(capsys):
    cfg = config_from_dict(load_config("rae_nwm_b"))
    ref = _reference_state_dict_shapes()
    ours = {}
    for collection in abstract_variables(cfg).values():
        for path, leaf in jax.tree_util.tree_flatten_with_path(collection)[0]:
            shape = leaf.shape[::-1] if path[-1].key == "kernel" else leaf.shape
            key = _torch_key(path)
            ours[key] = shape + (1, 1) if key.endswith("embedder.proj.weight") or "embedder_head.proj.weight" in key else shape
    unused = {"head_cond_projector.weight", "head_cond_projector.bias", "final_cond_proj.weight", "final_cond_proj.bias"}
    assert set(ours) == set(ref) - unused
    assert {k: ours[k] for k in ours} == {k: ref[k] for k in ours}
    ref_total = sum(int(np.prod(v)) for v in ref.values())
    ours_total = sum(count_parameters(cfg).values())
    assert ref_total == 365_220_692 and ours_total + unused_reference_parameters(cfg) == ref_total
    assert ours_total == sum(int(np.prod(ref[k])) for k in ours) == 362_070_868
    print_param_count("rae_nwm_b")
    out = capsys.readouterr().out
    assert "362.07M" in out and "365.22M" in out


@pytest.mark.slow
def test_full_size_forward_compiles_ahead_of_time():
    cfg = config_from_dict(load_config("rae_nwm_b"))
    variables = abstract_variables(cfg)
    inputs = [jax.ShapeDtypeStruct(a.shape, a.dtype) for a in dummy_inputs(cfg, 2)]
    compiled = jax.jit(CDiTDH(cfg).apply).lower(variables, *inputs).compile()
    out = compiled.out_info
    assert out.shape == (2, 256, 768) and out.dtype == jnp.float32


@pytest.mark.slow  # two gradient compiles
def test_every_parameter_gets_gradient_and_remat_changes_nothing(tiny):
    _, awake, _ = tiny
    args = _inputs(TINY, n=2)

    def loss(cfg):
        return jax.jit(jax.grad(lambda p: jnp.mean(CDiTDH(cfg).apply({**awake, "params": p}, *args) ** 2)))

    grads = loss(TINY)(awake["params"])
    dead = [jax.tree_util.keystr(p) for p, g in jax.tree_util.tree_flatten_with_path(grads)[0] if not np.any(g)]
    assert not dead, f"parameters without gradient: {dead}"
    remat_grads = loss(dataclasses.replace(TINY, remat=True))(awake["params"])
    jax.tree_util.tree_map(lambda a, b: np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7), grads, remat_grads)
