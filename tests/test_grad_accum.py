"""Gradient accumulation (train.grad_accum): k micro-batches give the update of one step on the whole
global batch, on one device and on a (data=4, fsdp=2) mesh, and each micro-batch keeps the batch sharding.

Uses the stand-in world model of fixtures_train (the accumulation does not depend on the network).
"""

import re

import jax
import numpy as np
import pytest

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.train.loop import train
from rae_nwm_jax.train.optim import make_optimizer
from rae_nwm_jax.train.state import create_train_state
from rae_nwm_jax.train.step import make_train_step, make_world_model_loss
from fixtures_train import standin_config, standin_model, toy_batch

pytestmark = pytest.mark.cross_program  # compares computations across meshes / programs (tests/test_isa.py)

BATCH = 16  # observations per global batch (2 goals each)


def _compiled_step(k: int, mesh_cfg: dict):
    """(compiled step with train.grad_accum=k, the initial state placed on the mesh, the mesh)."""
    config = standin_config(**{"train.grad_accum": k})
    init_fn, apply_fn, _ = standin_model(config)
    tx = make_optimizer(config["train"])
    step = make_train_step(make_world_model_loss(apply_fn, config["train"]), tx, config["train"])
    mesh = shd.make_mesh(mesh_cfg, jax.devices()[: mesh_cfg["data"] * mesh_cfg["fsdp"]])
    state = create_train_state(init_fn(jax.random.PRNGKey(0)), tx)
    abstract = jax.eval_shape(lambda: state)
    state_sh = shd.train_state_shardings(abstract, mesh, {**config["mesh"], **mesh_cfg}, tx)
    compiled = shd.jit_train_step(step, state_sh, mesh, abstract, shd.abstract_global_batch(toy_batch(n=BATCH), mesh))
    return compiled, shd.shard_state(state, state_sh), mesh


def _two_steps(k: int, mesh_cfg: dict):
    compiled, state, mesh = _compiled_step(k, mesh_cfg)
    metrics = []
    for seed in (0, 1):  # the second step also goes through the Adam moments of the first
        state, m = compiled(state, shd.make_global_batch(toy_batch(n=BATCH, seed=seed), mesh), jax.random.PRNGKey(3))
        metrics.append(jax.device_get(m))
    return jax.device_get(state), metrics


@pytest.mark.parametrize("mesh_cfg,k", [({"data": 1, "fsdp": 1}, 4), ({"data": 4, "fsdp": 2}, 2)],
                         ids=["1-device-k4", "data4-fsdp2-k2"])
def test_k_micro_batches_match_one_step_on_the_whole_batch(mesh_cfg, k):
    """Same loss, gradient norm, params, Adam moments and EMA within 1e-5 relative after two steps:
    the gradients are averaged over equal micro-batches and every observation draws its noise and
    flow time from its own key, whichever micro-batch it falls in."""
    whole, m_whole = _two_steps(1, mesh_cfg)
    accum, m_accum = _two_steps(k, mesh_cfg)
    for a, b in zip(m_accum, m_whole):
        assert int(a["finite"]) == int(b["finite"]) == 1
        np.testing.assert_allclose(a["loss"], b["loss"], rtol=1e-5)
        np.testing.assert_allclose(a["grad_norm"], b["grad_norm"], rtol=1e-5)
    assert m_whole[0]["loss"] != m_whole[1]["loss"]
    for a, b in zip(jax.tree.leaves((accum.params, accum.opt_state, accum.ema_params)),
                    jax.tree.leaves((whole.params, whole.opt_state, whole.ema_params))):
        np.testing.assert_allclose(a, b, rtol=1e-5, atol=1e-7)


def test_micro_batches_keep_the_batch_sharding():
    """On a data=8 mesh the accumulating step moves no batch rows between devices: its only
    collective is the gradient all-reduce (a contiguous cut of the batch would need an all-gather)."""
    compiled, _, _ = _compiled_step(2, {"data": 8, "fsdp": 1})
    collectives = set(re.findall(r"\b(all-gather|all-to-all|collective-permute|all-reduce|reduce-scatter)\(",
                                 compiled.as_text()))
    assert collectives == {"all-reduce"}


def test_loop_refuses_micro_batches_that_cannot_split_over_the_shards(tmp_path):
    """8 observations in 2 micro-batches of 4 cannot cover 8 data shards: refused before compiling."""
    bad = standin_config(**{"train.grad_accum": 2, "mesh.data": 8})
    with pytest.raises(InvalidInputError, match="train.grad_accum=2 x the 8 data x fsdp shards"):
        train(bad, str(tmp_path), model=standin_model(bad))
