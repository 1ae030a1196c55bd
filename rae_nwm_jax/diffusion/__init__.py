"""NWM's Gaussian diffusion (DDPM / IDDPM learned-range variance, respacing, DDIM); tokens ``[N, L, C]``.

The diffusion counterpart of ``flow/``: ``schedule`` (betas, respacing, the float64 tables),
``gaussian`` (the reverse process and the ``lax.scan`` samplers), ``losses`` (NWM's hybrid objective).
"""

from rae_nwm_jax.diffusion.gaussian import (
    ddim_step,
    p_mean_variance,
    p_sample_step,
    q_sample,
    sample,
    sample_with_noises,
)
from rae_nwm_jax.diffusion.losses import sample_timesteps, training_losses
from rae_nwm_jax.diffusion.schedule import (
    DiffusionConfig,
    Schedule,
    schedule,
    space_timesteps,
    training_schedule,
)

__all__ = [
    "DiffusionConfig",
    "Schedule",
    "ddim_step",
    "p_mean_variance",
    "p_sample_step",
    "q_sample",
    "sample",
    "sample_timesteps",
    "sample_with_noises",
    "schedule",
    "space_timesteps",
    "training_losses",
    "training_schedule",
]
