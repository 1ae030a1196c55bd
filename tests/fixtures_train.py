"""The stand-in world model the training tests share (imported as ``fixtures_train``; pytest puts
tests/ on the path, and tests/test_multiprocess.py's worker processes get it on ``PYTHONPATH``).

A two-layer Flax MLP with the CDiT-DH call signature and a frozen ``constants`` collection. It
compiles in a second or two, where the tiny CDiT-DH takes tens of seconds on a loaded two-core
machine; the machinery under test (sharding, checkpoints, resume, multi-process) does not depend on
what the network is. No torch here: the multi-process workers import this module.
"""

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.configs import apply_overrides, load_config


class StandIn(nn.Module):
    """``v = MLP(x_t + mean_c x_cond, Fourier(t, rel_t), y)``; ``constants/W`` plays the frozen Fourier W."""

    hidden: int = 32

    @nn.compact
    def __call__(self, x_t, t, y, x_cond, rel_t):
        w = self.variable("constants", "W", lambda: jax.random.normal(jax.random.PRNGKey(7), (8,))).value
        feats = jnp.concatenate([jnp.sin(t[:, None] * w), jnp.cos(rel_t[:, None] * w), y], axis=-1)
        h = nn.Dense(self.hidden, name="inp")(x_t + x_cond.mean(axis=1))
        h = h + nn.Dense(self.hidden, name="cond")(feats)[:, None]
        return nn.Dense(x_t.shape[-1], name="out")(nn.gelu(h))


def standin_model(config):
    """``(init_fn, apply_fn, None)`` for ``train(..., model=...)``, shaped by ``config["model"]``."""
    m = config["model"]
    module = StandIn()
    length, dim, ctx = m["grid"] ** 2, m["in_dim"], m["context"]

    def init_fn(key):
        return module.init(key, jnp.zeros((1, length, dim)), jnp.zeros((1,)), jnp.zeros((1, 3)),
                           jnp.zeros((1, ctx, length, dim)), jnp.zeros((1,)))

    return init_fn, module.apply, None


def standin_config(**overrides):
    """tiny_cpu with small shapes for the stand-in; ``overrides`` as ``{"train.num_steps": 4}``."""
    config = load_config("tiny_cpu")
    config["model"].update(grid=2, in_dim=16, context=2)
    config["train"].update(progress=False, tensorboard=False, checkpoint_every=1000)
    config["mesh"]["fsdp_min_size"] = 16
    return apply_overrides(config, [f"{k}={v!r}" for k, v in overrides.items()])


def toy_batch(n=2, g=2, c=2, length=4, dim=16, seed=0):
    """A random training batch of the stand-in's shapes (numpy float32): ``context [n, c, length, dim]``,
    ``goals [n, g, length, dim]``, ``actions [n, g, 3]`` in [-1, 1), ``rel_t [n, g]`` in [0, 0.5)."""
    r = np.random.default_rng(seed)
    return {
        "context": r.standard_normal((n, c, length, dim), np.float32),
        "goals": r.standard_normal((n, g, length, dim), np.float32),
        "actions": r.uniform(-1, 1, (n, g, 3)).astype(np.float32),
        "rel_t": r.uniform(0, 0.5, (n, g)).astype(np.float32),
    }
