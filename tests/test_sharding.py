"""Mesh, fsdp rules, global batches, and the (data=4, fsdp=2) run agreeing with one device."""

import jax
import numpy as np
import pytest
from jax.sharding import PartitionSpec as P

from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.train.loop import train
from fixtures_train import standin_config, standin_model

pytestmark = pytest.mark.cross_program  # compares computations across meshes / programs (tests/test_isa.py)

RULES = {"rules": [(r".*kernel", "fsdp"), (r"keep/.*", ("fsdp", None)), (r".*", "replicate")], "fsdp_min_size": 16}


def test_make_mesh_fills_minus_one_and_rejects_mismatch():
    mesh = shd.make_mesh({"data": -1, "fsdp": 2})
    assert dict(mesh.shape) == {"data": 4, "fsdp": 2}
    assert all(t == jax.sharding.AxisType.Auto for t in mesh.axis_types)
    assert dict(shd.make_mesh({"data": 1, "fsdp": 1}, jax.devices()[:1]).shape) == {"data": 1, "fsdp": 1}
    with pytest.raises(ValueError, match="3 x fsdp=2 = 6 devices, but 8"):
        shd.make_mesh({"data": 3, "fsdp": 2})


def test_fsdp_rule_shards_the_largest_divisible_dim():
    mesh = shd.make_mesh({"data": 2, "fsdp": 4})
    params = {
        "a": {"kernel": np.zeros((6, 16))},  # 16 divisible by 4, 6 not -> dim 1
        "b": {"kernel": np.zeros((12, 8))},  # largest divisible is 12 -> dim 0
        "c": {"kernel": np.zeros((3, 5))},  # nothing divides -> replicated
        "d": {"kernel": np.zeros((2, 4))},  # below fsdp_min_size -> replicated
        "e": {"bias": np.zeros((64,))},  # rule "replicate"
        "keep": {"w": np.zeros((8, 3))},  # literal spec
    }
    specs = shd.param_partition_specs(params, mesh, RULES)
    assert specs["a"]["kernel"] == P(None, "fsdp")
    assert specs["b"]["kernel"] == P("fsdp", None)
    assert specs["c"]["kernel"] == P() and specs["d"]["kernel"] == P() and specs["e"]["bias"] == P()
    assert specs["keep"]["w"] == P("fsdp", None)
    with pytest.raises(ValueError, match="'keep/w' has 2 entries but the param has shape"):
        shd.param_partition_specs({"keep": {"w": np.zeros((8,))}}, mesh, RULES)


def test_global_batch_is_split_over_data_and_fsdp():
    mesh = shd.make_mesh({"data": 4, "fsdp": 2})
    local = {"x": np.arange(16 * 3, dtype=np.float32).reshape(16, 3)}
    g = shd.make_global_batch(local, mesh)["x"]
    assert g.shape == (16, 3) and g.sharding.spec == P(("data", "fsdp"), None)
    assert {s.data.shape for s in g.addressable_shards} == {(2, 3)}
    np.testing.assert_array_equal(np.asarray(g), local["x"])
    with pytest.raises(ValueError, match="global batch 12 .* not divisible by the 8"):
        shd.make_global_batch({"x": np.zeros((12, 3))}, mesh)


def test_data4_fsdp2_matches_single_device_for_20_steps(tmp_path):
    """20 steps on a (data=4, fsdp=2) mesh vs one device: same loss sequence within 1e-5 relative
    (only reduction order differs), and params / Adam moments / EMA really are fsdp-sharded."""
    config = standin_config(**{"train.num_steps": 20})
    one = train(config, str(tmp_path / "one"), model=standin_model(config),
                devices=jax.devices()[:1])
    config8 = standin_config(**{"train.num_steps": 20, "mesh.data": 4, "mesh.fsdp": 2})
    eight = train(config8, str(tmp_path / "eight"), model=standin_model(config8))
    assert len(one["losses"]) == len(eight["losses"]) == 20
    np.testing.assert_allclose(eight["losses"], one["losses"], rtol=1e-5)
    assert len(set(np.round(one["losses"], 4))) > 10  # the sequence actually moves

    state = eight["state"]
    kernel = state.params["inp"]["kernel"]  # [16, 32]: the 32 axis is the largest divisible one
    assert kernel.sharding.spec == P(None, "fsdp") and len(kernel.sharding.device_set) == 8
    assert {s.data.shape for s in kernel.addressable_shards} == {(16, 16)}
    assert state.ema_params["inp"]["kernel"].sharding.spec == P(None, "fsdp")
    mu = state.opt_state[1][0].mu["inp"]["kernel"]  # chain(clip, adamw) -> adam's ScaleByAdamState
    assert mu.sharding.spec == P(None, "fsdp")
    assert state.params["inp"]["bias"].sharding.spec == P()
    np.testing.assert_allclose(np.asarray(kernel), np.asarray(one["state"].params["inp"]["kernel"]),
                               rtol=1e-4, atol=1e-6)


@pytest.mark.slow
def test_tiny_cdit_dh_data4_fsdp2_matches_single_device():
    """The same property on the real tiny CDiT-DH (configs/tiny_cpu.py) through the compiled step the
    loop uses (``jit_train_step``, the stand-in test above covers the loop itself): 5 steps on the same
    batches and keys, losses within 1e-5 relative, params within 1e-4, and the kernels fsdp-sharded."""
    from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict, init_world_model
    from rae_nwm_jax.train.optim import make_optimizer
    from rae_nwm_jax.train.state import create_train_state
    from rae_nwm_jax.train.step import make_train_step, make_world_model_loss

    config = load_config("tiny_cpu")
    cfg, tcfg = config_from_dict(config), config["train"]
    module, tx = CDiTDH(cfg), make_optimizer(tcfg)
    cond = lambda v, t, y, r: module.apply(v, t, y, r, method=CDiTDH.condition)  # noqa: E731
    step = make_train_step(make_world_model_loss(module.apply, tcfg, cond), tx, tcfg)
    state = create_train_state(init_world_model(cfg, jax.random.key(0)), tx)
    rng = np.random.default_rng(0)
    b, g, length, d = tcfg["global_batch"], config["data"]["goals_per_obs"], cfg.tokens, cfg.in_dim
    batches = [{"context": rng.normal(size=(b, cfg.context, length, d)).astype(np.float32),
                "goals": rng.normal(size=(b, g, length, d)).astype(np.float32),
                "actions": rng.uniform(-1, 1, size=(b, g, 3)).astype(np.float32),
                "rel_t": rng.uniform(-0.5, 0.5, size=(b, g)).astype(np.float32)} for _ in range(5)]

    def run(mesh_cfg):
        mesh = shd.make_mesh(mesh_cfg, jax.devices()[: mesh_cfg["data"] * mesh_cfg["fsdp"]])
        abstract = jax.eval_shape(lambda: state)
        state_sh = shd.train_state_shardings(abstract, mesh, {**config["mesh"], **mesh_cfg}, tx)
        compiled = shd.jit_train_step(step, state_sh, mesh, abstract, shd.abstract_global_batch(batches[0], mesh))
        s, losses = shd.shard_state(jax.tree.map(np.asarray, state), state_sh), []
        for batch in batches:
            s, m = compiled(s, shd.make_global_batch(batch, mesh), jax.random.PRNGKey(3))
            losses.append(float(m["loss"]))
        return s, losses

    one, one_losses = run({"data": 1, "fsdp": 1})
    eight, eight_losses = run({"data": 4, "fsdp": 2})
    assert len(set(one_losses)) == 5  # the steps differ
    np.testing.assert_allclose(eight_losses, one_losses, rtol=1e-5)
    for a, o in zip(jax.tree.leaves(eight.params), jax.tree.leaves(one.params)):
        np.testing.assert_allclose(np.asarray(a), np.asarray(o), rtol=1e-4, atol=1e-6)
    qkv = eight.params["blocks_0"]["attn"]["qkv"]["kernel"]  # [32, 96] -> the 96 axis
    assert qkv.sharding.spec == P(None, "fsdp") and len(qkv.sharding.device_set) == 8


def test_compiled_train_step_donates_the_state_buffers():
    """The AOT step (``jit_train_step``) reuses the incoming state's memory for the new state: the old
    params are deleted after a step, and XLA reports at least the params', moments' and EMA's
    per-device bytes as aliased input/output memory."""
    from rae_nwm_jax.train.optim import make_optimizer
    from rae_nwm_jax.train.state import create_train_state
    from rae_nwm_jax.train.step import make_train_step, make_world_model_loss
    from fixtures_train import toy_batch

    config = standin_config()
    init_fn, apply_fn, _ = standin_model(config)
    tx = make_optimizer(config["train"])
    step = make_train_step(make_world_model_loss(apply_fn, config["train"]), tx, config["train"])
    mesh = shd.make_mesh({"data": 4, "fsdp": 2})
    state = create_train_state(init_fn(jax.random.PRNGKey(0)), tx)
    state_sh = shd.train_state_shardings(jax.eval_shape(lambda: state), mesh, RULES, tx)
    state = shd.shard_state(state, state_sh)
    batch = shd.make_global_batch(toy_batch(n=8), mesh)
    compiled = shd.jit_train_step(step, state_sh, mesh, jax.eval_shape(lambda: state),
                                  shd.abstract_global_batch(toy_batch(n=8), mesh))
    # memory_analysis is per device: count each leaf's shard on one device
    per_device = sum(x.addressable_shards[0].data.nbytes
                     for x in jax.tree.leaves((state.params, state.opt_state, state.ema_params)))
    assert compiled.memory_analysis().alias_size_in_bytes >= per_device
    new_state, _ = compiled(state, batch, jax.random.PRNGKey(0))
    assert all(x.is_deleted() for x in jax.tree.leaves(state.params))
    assert not any(x.is_deleted() for x in jax.tree.leaves(new_state.params))
