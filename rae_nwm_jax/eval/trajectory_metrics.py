"""Planning metrics (docs/protocol.md#ate-and-rpe): ATE, RPE, final position and yaw error
(the evaluation that uses them: ``eval.planning``).

Positions are ``[..., T, 2]`` in waypoint-spacing units, the ``T`` poses after each step (the start
pose is not included, as in the reference evaluation); no alignment or scale correction.
"""

from __future__ import annotations

import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.geometry import wrap_angle


def _check(pred, gt, name):
    if pred.shape != gt.shape or pred.shape[-1] != 2:
        raise InvalidInputError(f"{name}: expected pred and gt positions of the same shape [..., T, 2], "
                         f"got {pred.shape} and {gt.shape}")


def ate(pred, gt):
    """Absolute trajectory error ``sqrt(mean_i |p_hat_i - p_i|^2)`` over ``T`` -> ``[...]``."""
    _check(pred, gt, "ate")
    return jnp.sqrt(jnp.mean(jnp.sum((pred - gt) ** 2, axis=-1), axis=-1))


def rpe(pred, gt):
    """Relative pose error: RMSE of 1-step deltas ``|(p_hat_{i+1} - p_hat_i) - (p_{i+1} - p_i)|``.

    Over the ``T - 1`` consecutive pairs (needs ``T >= 2``) -> ``[...]``.
    """
    _check(pred, gt, "rpe")
    if pred.shape[-2] < 2:
        raise InvalidInputError(f"rpe: needs at least 2 poses per trajectory, got T={pred.shape[-2]}")
    err = jnp.diff(pred, axis=-2) - jnp.diff(gt, axis=-2)
    return jnp.sqrt(jnp.mean(jnp.sum(err ** 2, axis=-1), axis=-1))


def final_position_error(pred, gt):
    """``|p_hat_T - p_T|`` -> ``[...]``."""
    _check(pred, gt, "final_position_error")
    return jnp.linalg.norm(pred[..., -1, :] - gt[..., -1, :], axis=-1)


def final_yaw_error(pred_yaw, gt_yaw):
    """``|wrap(yaw_hat - yaw)|`` in radians, in [0, pi]."""
    return jnp.abs(wrap_angle(jnp.asarray(pred_yaw) - jnp.asarray(gt_yaw)))


def trajectory_metrics(pred, gt, pred_yaw, gt_yaw) -> dict[str, np.ndarray]:
    """All four metrics per trajectory: ``pred, gt [N, T, 2]``, yaws ``[N]`` -> dict of ``[N]``."""
    return {
        "ate": np.asarray(ate(pred, gt)),
        "rpe": np.asarray(rpe(pred, gt)),
        "final_pos_err": np.asarray(final_position_error(pred, gt)),
        "final_yaw_err": np.asarray(final_yaw_error(pred_yaw, gt_yaw)),
    }


def summarize(per_traj: dict[str, np.ndarray]) -> dict[str, float]:
    """Mean of each metric over trajectories (the paper's tables report means)."""
    return {k: float(np.mean(v)) for k, v in per_traj.items()}
