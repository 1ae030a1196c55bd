"""The world-model families one config, folder and runner can hold (docs/protocol.md#nwm-baseline).

* ``"cdit_dh"`` (the default): RAE-NWM's CDiT-DH over DINOv2 tokens, trained by flow matching
  (``model.world_model``).
* ``"nwm"``: NWM's CDiT over SD-VAE latents, trained and sampled as a Gaussian diffusion
  (``model.nwm_cdit``; the sampler is ``rae_nwm_jax.diffusion``).

A config's ``model`` section names its family in ``model.family`` (absent: ``"cdit_dh"``, so every
config and folder written before NWM reads as before). Both networks take the same arguments,
``apply(variables, x_t [N, L, D], t [N], y [N, 3], x_cond [N, C, L, D], rel_t [N])``, on tokens in the
same channels-last layout (an SD-VAE latent frame is ``[N, 28 * 28, 4]`` at 224 px), so rollouts,
CEM and the evaluation runners take either; they differ in what ``t`` is (flow time in [0, 1] or a
diffusion step in [0, 1000)) and what comes out (a velocity ``[N, L, D]`` or NWM's noise and variance
values ``[N, L, 2D]``), which the sampler a model carries accounts for.
"""

from __future__ import annotations

import dataclasses

from rae_nwm_jax.errors import InvalidInputError, UnknownKeyError
from rae_nwm_jax.model import nwm_cdit, world_model
from rae_nwm_jax.model.nwm_cdit import NWMCDiT, NWMConfig
from rae_nwm_jax.model.world_model import CDiTDH, WorldModelConfig

FAMILIES = ("cdit_dh", "nwm")
AnyConfig = WorldModelConfig | NWMConfig


def family_of(cfg: AnyConfig) -> str:
    """``"nwm"`` for an ``NWMConfig``, ``"cdit_dh"`` for a ``WorldModelConfig``."""
    if isinstance(cfg, NWMConfig):
        return "nwm"
    if isinstance(cfg, WorldModelConfig):
        return "cdit_dh"
    raise InvalidInputError(f"not a world-model config: {type(cfg).__name__}")


def config_from_dict(config: dict, source: str = "config") -> AnyConfig:
    """The model config of ``config["model"]`` for its ``family`` (default ``"cdit_dh"``), with errors
    naming ``source`` and the bad keys."""
    if not isinstance(config, dict) or "model" not in config:
        raise UnknownKeyError(f"{source} has no 'model' entry (found {sorted(config) if isinstance(config, dict) else config!r})")
    model = dict(config["model"])
    family = model.pop("family", "cdit_dh")
    if family not in FAMILIES:
        raise InvalidInputError(f"{source}: model.family={family!r}; choose one of {FAMILIES}")
    if family == "nwm":
        return nwm_cdit.nwm_config_from_dict(model, source)
    return world_model.config_from_dict({**config, "model": model}, source)


def model_dict(cfg: AnyConfig) -> dict:
    """``cfg``'s fields as a config's ``model`` section, ``family`` included for NWM (a CDiT-DH section
    stays as it always was)."""
    fields = dataclasses.asdict(cfg)
    return {"family": "nwm", **fields} if family_of(cfg) == "nwm" else fields


def module_for(cfg: AnyConfig, kernels: str | None = None, precision: str | None = None):
    """The Flax module of ``cfg``'s family (``kernels``/``precision``: the runtime choices)."""
    return NWMCDiT(cfg, kernels, precision) if family_of(cfg) == "nwm" else CDiTDH(cfg, kernels, precision)


def init_variables(cfg: AnyConfig, key) -> dict:
    """Each family's own initialization -> ``{"params", "constants"}`` (NWM's constants are empty: its
    positional table is learned)."""
    if family_of(cfg) == "nwm":
        variables = nwm_cdit.init_nwm(cfg, key)
        return {"params": variables["params"], "constants": dict(variables.get("constants", {}))}
    return world_model.init_world_model(cfg, key)


def abstract_variables(cfg: AnyConfig) -> dict:
    """:func:`init_variables`'s pytree as ``jax.ShapeDtypeStruct`` leaves (nothing allocated)."""
    import jax

    return jax.eval_shape(lambda key: init_variables(cfg, key), jax.random.key(0))


def count_parameters(cfg: AnyConfig) -> dict[str, int]:
    """Element counts by part (each family's own breakdown)."""
    if family_of(cfg) == "nwm":
        return nwm_cdit.count_nwm_parameters(cfg)
    return world_model.count_parameters(cfg)


def describe(cfg: AnyConfig) -> str:
    """One line naming the family and its main switches, for logs and ``rae-nwm params``."""
    if family_of(cfg) == "nwm":
        return (f"NWM CDiT (hidden={cfg.hidden}, depth={cfg.depth}, patch={cfg.patch}, "
                f"learn_sigma={cfg.learn_sigma}; SD-VAE latents {cfg.grid}x{cfg.grid}x{cfg.in_dim})")
    return f"CDiT-DH (conditioning={cfg.conditioning}, ddt_head={cfg.use_ddt_head})"


def print_param_count(config_name: str, config: dict | None = None) -> None:
    """``rae-nwm params``: the parameter count of ``configs/<config_name>.py`` (or a path; ``config``:
    that config already loaded, e.g. with ``--set`` overrides), by part."""
    from rae_nwm_jax.configs import load_config

    cfg = config_from_dict(load_config(config_name) if config is None else config, config_name)
    counts = count_parameters(cfg)
    total = sum(counts.values())
    print(f"world model {config_name}: {describe(cfg)}")
    for part, count in counts.items():
        print(f"  {part:<16} {count:>13,d}  {count / 1e6:8.2f}M")
    frozen = "  (frozen W and pos_embed included)" if family_of(cfg) == "cdit_dh" else ""
    print(f"  {'total':<16} {total:>13,d}  {total / 1e6:8.2f}M{frozen}")
    unused = world_model.unused_reference_parameters(cfg) if family_of(cfg) == "cdit_dh" else 0
    if unused:
        ref = total + unused
        print(f"  reference total  {ref:>13,d}  {ref / 1e6:8.2f}M  (+ unused head_cond_projector, final_cond_proj)")
