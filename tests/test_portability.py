"""The default path lowers for GPU and TPU from this CPU host (jax.export, no device needed).

One velocity evaluation, a few-step prediction, one CEM iteration and one training step of the tiny
model, exported with ``platforms=["cuda"]`` and ``["tpu"]`` under the default kernel choice: each
succeeds and its module holds no custom call at all (so none that only a CPU runs). The cuDNN
opt-in is picked per lowering platform. The bf16 autocast precision (``rae_nwm_jax.precision``)
exports the same way: the velocity, a CEM iteration and the encoder.
"""

import re

import jax
import jax.numpy as jnp
import numpy as np
import optax
import pytest

from rae_nwm_jax import kernels
from rae_nwm_jax.encoders import dinov2
from rae_nwm_jax.encoders.encoder import encode_images
from rae_nwm_jax.api import apply_fn_for
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.flow.rollout import predict
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.model.world_model import config_from_dict
from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
from rae_nwm_jax.planning.trajectory_samplers import get_prior
from rae_nwm_jax.train.state import create_train_state
from rae_nwm_jax.train.step import make_train_step, make_world_model_loss

from helpers import random_variables

CONFIG = load_config("tiny_cpu")
CFG = config_from_dict(CONFIG)
N, L, D, C = 2, CFG.tokens, CFG.in_dim, CFG.context


def _custom_calls(exported) -> set[str]:
    return set(re.findall(r"custom_call\s*@(\w+)", exported.mlir_module()))


def _spec(*shape, dtype=jnp.float32):
    return jax.ShapeDtypeStruct(shape, dtype)


def _jobs(apply_fn):
    """name -> (jitted function, abstract arguments); variables are arguments, never constants."""
    variables = jax.tree.map(lambda a: _spec(*a.shape), random_variables(CFG))
    key = jax.eval_shape(lambda: jax.random.key(0))
    velocity = jax.jit(apply_fn)
    vel_args = (variables, _spec(N, L, D), _spec(N), _spec(N, 3), _spec(N, C, L, D), _spec(N))
    few_step = jax.jit(lambda v, k, ctx, a, r: predict(apply_fn, v, k, ctx, a, r, SamplerConfig(num_steps=2)))
    cem_cfg = CEMConfig(num_samples=4, horizon=4, num_elites=2, opt_steps=1)
    mu0, sigma0 = (np.asarray(a) for a in get_prior("default").arrays(3))
    cem = jax.jit(lambda v, ctx, g, k: cem_plan(v, ctx, g, jnp.asarray(mu0), jnp.asarray(sigma0), k,
                                                rollout_fn=WorldModelRollout(apply_fn, SamplerConfig(num_steps=2)),
                                                cfg=cem_cfg))  # fmt: skip
    optimizer = optax.adamw(1e-3)
    step = make_train_step(make_world_model_loss(apply_fn, CONFIG["train"]), optimizer, CONFIG["train"])
    state = jax.eval_shape(lambda v: create_train_state(v, optimizer), variables)
    batch = {"context": _spec(N, C, L, D), "goals": _spec(N, 2, L, D), "actions": _spec(N, 2, 3), "rel_t": _spec(N, 2)}
    return {
        "velocity": (velocity, vel_args),
        "few-step prediction": (few_step, (variables, key, _spec(N, C, L, D), _spec(N, 3), _spec(N))),
        "CEM iteration": (cem, (variables, _spec(1, C, L, D), _spec(1, L, D), key)),
        "training step": (jax.jit(step), (state, batch, key)),
    }


@pytest.mark.parametrize("platform", ["cuda", "tpu"])
def test_default_path_exports_for_accelerators_without_cpu_custom_calls(platform):
    assert kernels.current() == "xla"
    for name, (fn, args) in _jobs(apply_fn_for(CFG)).items():
        exported = jax.export.export(fn, platforms=[platform])(*args)
        assert exported.platforms == (platform,), name
        assert not _custom_calls(exported), f"{name}: the {platform} module calls {_custom_calls(exported)}"


@pytest.mark.parametrize("platform", ["cuda", "tpu"])
def test_bf16_autocast_exports_for_accelerators_without_custom_calls(platform):
    """--precision bf16_autocast: the velocity and a CEM iteration of the tiny model, and a tiny
    encoder's tokens, export with no custom call, and their modules compute in bf16."""
    jobs = _jobs(apply_fn_for(CFG, precision="bf16_autocast"))
    enc_cfg = dinov2.DinoV2Config(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, num_register_tokens=4,
                                  model_type="dinov2_with_registers")
    params = jax.tree.map(lambda a: _spec(*a.shape), dinov2.param_shapes(enc_cfg))
    encode = jax.jit(lambda p, im: encode_images(p, None, im, cfg=enc_cfg, mode="rae", image_size=56,
                                                 precision="bf16_autocast"))
    for name, (fn, args) in {"velocity": jobs["velocity"], "CEM iteration": jobs["CEM iteration"],
                             "encoder": (encode, (params, _spec(2, 64, 64, 3)))}.items():
        exported = jax.export.export(fn, platforms=[platform])(*args)
        assert not _custom_calls(exported), f"{name}: the {platform} module calls {_custom_calls(exported)}"
        assert "bf16" in exported.mlir_module(), name


def test_cudnn_opt_in_is_chosen_per_lowering_platform():
    """--kernels cudnn never breaks another platform: the bf16 velocity built with it lowers for this
    CPU host and exports for tpu with no custom call, and float32 exports for cuda as XLA. (On a
    host without a GPU, which cannot lower cuDNN code at all, the choice is the XLA attention; on
    a GPU host it is made per lowering platform: bench/check_cudnn_attention.py.)"""
    import dataclasses

    bf16 = dataclasses.replace(CFG, dtype="bfloat16")
    fn, args = _jobs(apply_fn_for(bf16, "cudnn"))["velocity"]
    assert "custom_call" not in fn.lower(*args).as_text()  # this (CPU) host
    assert not _custom_calls(jax.export.export(fn, platforms=["tpu"])(*args))
    fn32, args32 = _jobs(apply_fn_for(CFG, "cudnn"))["velocity"]
    assert not _custom_calls(jax.export.export(fn32, platforms=["cuda"])(*args32))
