"""The public API: ``load_world_model`` from each kind of source, and compile-once behaviour."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import torch

import rae_nwm_jax
from rae_nwm_jax import api
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.convert.torch_raenwm import export_state_dict
from rae_nwm_jax.model.store import save_world_model
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict

from helpers import count_compilations, random_variables

CFG = config_from_dict(load_config("tiny_cpu"))
SAMPLER = SamplerConfig(num_steps=2)


def inputs(n=2, seed=0):
    k = jax.random.split(jax.random.key(seed), 4)
    x = jax.random.normal(k[0], (n, CFG.tokens, CFG.in_dim))
    ctx = jax.random.normal(k[1], (n, CFG.context, CFG.tokens, CFG.in_dim))
    return x, ctx, jax.random.uniform(k[2], (n, 3), minval=-1, maxval=1)


def direct_velocity(variables, x, t, ctx, a, rel_t):
    n = x.shape[0]
    return CDiTDH(CFG).apply(variables, x, jnp.full((n,), t), a, ctx, jnp.full((n,), rel_t))


@pytest.mark.parametrize("source", ["converted", "pth"])
def test_load_world_model_gives_the_saved_network(tmp_path, source):
    variables = random_variables(CFG, scale=0.3)
    if source == "converted":
        path = save_world_model(tmp_path / "wm", CFG, variables)
    else:  # the authors' layout: a training-checkpoint dict with EMA weights
        sd = {k: torch.from_numpy(np.ascontiguousarray(v)) for k, v in export_state_dict(CFG, variables).items()}
        path = tmp_path / "ckpt.pth.tar"
        torch.save({"model": sd, "ema": sd, "epoch": 3}, path)
    wm = rae_nwm_jax.load_world_model(path)
    assert wm.cfg.hidden == CFG.hidden and wm.cfg.depth == CFG.depth and wm.cfg.context == CFG.context
    x, ctx, a = inputs()
    v = wm.velocity(x, 0.4, ctx, a, 8 / 128)
    ref = direct_velocity(variables, x, 0.4, ctx, a, 8 / 128)
    scale = float(jnp.abs(ref).max())
    assert scale > 1e-3  # random weights: a zero output would make the check vacuous
    # Same float32 network on the same weights: equal up to the converter's transposes (exact) and
    # XLA reassociation between the two jitted programs: <= 1e-5 of the output scale.
    assert float(jnp.abs(v - ref).max()) <= 1e-5 * scale


def test_saved_config_holds_no_kernel_choice_and_older_ones_still_load(tmp_path):
    """The kernel choice is a runtime switch (rae_nwm_jax.kernels): a saved config.json never holds it,
    and a folder saved before it left the model config (with "attention"/"matmul") loads the same."""
    import json

    variables = random_variables(CFG, scale=0.3)
    path = save_world_model(tmp_path / "wm", CFG, variables)
    saved = json.loads((path / "config.json").read_text())
    assert not {"attention", "matmul", "kernels"} & set(saved["model"])
    saved["model"].update(attention="auto", matmul="auto")  # what older versions wrote
    (path / "config.json").write_text(json.dumps(saved))
    wm = rae_nwm_jax.load_world_model(path)
    assert wm.cfg == CFG
    with pytest.raises(KeyError, match="unknown model fields"):  # other unknown fields still refused
        config_from_dict({"model": {**saved["model"], "atention": "auto"}})


def test_missing_path_is_a_clear_error(tmp_path):
    with pytest.raises(FileNotFoundError, match="no world model"):
        rae_nwm_jax.load_world_model(tmp_path / "nope")


@pytest.mark.cross_program
def test_rollout_compiles_once_across_weights_and_matches_predict():
    a_model = api.WorldModel(CFG, random_variables(CFG, seed=1, scale=0.3))
    b_model = a_model.with_variables(random_variables(CFG, seed=2, scale=0.3))
    x, ctx, _ = inputs()
    actions = jax.random.uniform(jax.random.key(5), (2, 3, 3), minval=-1, maxval=1)
    key = jax.random.key(7)
    first = a_model.rollout(ctx, actions, key, sampler=SAMPLER)
    with count_compilations() as events:
        second = b_model.rollout(ctx, actions, key, sampler=SAMPLER)
    assert not events, "new weights of the same config and shapes must reuse the compiled rollout"
    assert not np.allclose(first, second)  # the weights really are arguments, not baked constants
    # Step 0 of the rollout is one prediction from the given context with fold_in(key, 0).
    step0 = b_model.predict(ctx, actions[:, 0], 1 / 128, jax.random.fold_in(key, 0), sampler=SAMPLER)
    assert float(jnp.abs(second[:, 0] - step0).max()) <= 1e-5 * float(jnp.abs(step0).max())


def test_condition_exposes_the_gate():
    wm = api.WorldModel(CFG, random_variables(CFG, scale=0.3))
    n = 3
    cond = wm.condition(jnp.linspace(0.1, 0.9, n), jnp.zeros((n, 3)), jnp.full((n,), 0.1))
    assert cond.g.shape == (n, CFG.hidden)
    assert float(cond.g.min()) > 0 and float(cond.g.max()) < 1
