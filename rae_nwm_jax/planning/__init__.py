"""CEM planning in token space (REFERENCE.md section 6): samplers, the jitted planner, DINO distance."""

from rae_nwm_jax.planning.cem import (
    CEMConfig,
    CEMResult,
    WorldModelRollout,
    cem_plan,
    cem_update,
    plan_sharded,
    problem_mesh,
)
from rae_nwm_jax.planning.scores import dino_distance
from rae_nwm_jax.planning.trajectory_samplers import (
    PRIORS,
    Prior,
    candidate_actions,
    fit_prior,
    get_prior,
    predicted_trajectory,
)

__all__ = [
    "CEMConfig",
    "CEMResult",
    "PRIORS",
    "Prior",
    "WorldModelRollout",
    "candidate_actions",
    "cem_plan",
    "cem_update",
    "dino_distance",
    "fit_prior",
    "get_prior",
    "plan_sharded",
    "predicted_trajectory",
    "problem_mesh",
]
