"""The CDiT-DH transition model: config, module, initialization, dynamics conditioning."""

from rae_nwm_jax.model.conditioning import GlobalCondition, dynamics_share
from rae_nwm_jax.model.world_model import CDiTDH, WorldModelConfig, abstract_variables, init_world_model

__all__ = ["CDiTDH", "GlobalCondition", "WorldModelConfig", "abstract_variables", "dynamics_share", "init_world_model"]
