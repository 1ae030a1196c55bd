"""CEM planning in token space (docs/protocol.md#cem): trajectory parametrisations, the motion prior, the jitted
planner, its scores (DINO distance by default), predefined problem lists (``planning.problems``)."""

from rae_nwm_jax.planning.cem import (
    CEMConfig,
    CEMResult,
    WorldModelRollout,
    cem_plan,
    cem_update,
    plan_sharded,
    problem_mesh,
)
from rae_nwm_jax.planning.motion_prior import MotionPrior
from rae_nwm_jax.planning.scores import dino_distance, dino_score
from rae_nwm_jax.planning.trajectory_samplers import (
    DATASET_PRIORS,
    ControlPointPrior,
    candidate_actions,
    fit_prior,
    get_prior,
    predicted_trajectory,
)

__all__ = [
    "CEMConfig",
    "CEMResult",
    "ControlPointPrior",
    "DATASET_PRIORS",
    "MotionPrior",
    "WorldModelRollout",
    "candidate_actions",
    "cem_plan",
    "cem_update",
    "dino_distance",
    "dino_score",
    "fit_prior",
    "get_prior",
    "plan_sharded",
    "predicted_trajectory",
    "problem_mesh",
]
