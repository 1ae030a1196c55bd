"""Flow matching (Eq. 5), ODE samplers and world-model rollouts; tokens channels-last ``[N, L, D]``."""

from rae_nwm_jax.flow.path import (
    dino_reg_loss,
    dino_reg_predict,
    flow_matching_loss,
    interpolate,
    sample_time,
    shift_factor,
    shift_time,
    target_velocity,
)
from rae_nwm_jax.flow.rollout import predict, predict_direct, rel_time, rollout
from rae_nwm_jax.flow.samplers import SamplerConfig, euler_sample, heun_sample, sample, time_grid

__all__ = [
    "SamplerConfig",
    "dino_reg_loss",
    "dino_reg_predict",
    "euler_sample",
    "flow_matching_loss",
    "heun_sample",
    "interpolate",
    "predict",
    "predict_direct",
    "rel_time",
    "rollout",
    "sample",
    "sample_time",
    "shift_factor",
    "shift_time",
    "target_velocity",
    "time_grid",
]
