"""rae-nwm-jax: the RAE-NWM navigation world model in JAX/Flax.

Tokens are channels-last everywhere: a frame is ``[L, D]`` with ``L = h*w`` row-major, a batch
``[N, L, D]``, a context ``[N, C, L, D]``.

The public API (imported lazily, so ``import rae_nwm_jax`` stays cheap):
``load_world_model``, ``WorldModel``, ``load_encoder``, ``Encoder``, ``SamplerConfig``, ``load_config``.
"""

__version__ = "0.1.0"

_EXPORTS = {
    "load_world_model": "rae_nwm_jax.api",
    "WorldModel": "rae_nwm_jax.api",
    "load_encoder": "rae_nwm_jax.api",
    "Encoder": "rae_nwm_jax.encoders.encoder",
    "SamplerConfig": "rae_nwm_jax.flow.samplers",
    "load_config": "rae_nwm_jax.configs",
}


def __getattr__(name):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'rae_nwm_jax' has no attribute {name!r}")


__all__ = sorted(_EXPORTS)
