"""Navigation actions: goal pose in the current frame, normalized for the model (docs/protocol.md#actions).

Units: a pose difference in metres is divided by the dataset's ``metric_waypoint_spacing`` (giving
"waypoint" units), then min-max normalized from ``[ACTION_MIN, ACTION_MAX] = [-64, 64]`` to
``[-1, 1]``. The yaw entry stays in radians, wrapped to ``[-pi, pi)``, never normalized. The SE(2)
algebra itself (relative pose, composition) lives in ``rae_nwm_jax.geometry`` and works on
un-normalized units; this module is the only place that converts between the two.

Functions accept NumPy or JAX arrays (via ``geometry``), so the pipeline uses them in NumPy and
rollouts/planners under ``jit``.
"""

from __future__ import annotations

import numpy as np

from rae_nwm_jax import geometry

ACTION_MIN = -64.0
ACTION_MAX = 64.0
REL_T_SCALE = 128.0


def normalize_xy(xy):
    """Min-max map ``[..., 2]`` waypoint units from ``[ACTION_MIN, ACTION_MAX]`` to ``[-1, 1]``."""
    return (xy - ACTION_MIN) / (ACTION_MAX - ACTION_MIN) * 2.0 - 1.0


def unnormalize_xy(xy):
    """Inverse of ``normalize_xy``: ``[-1, 1]`` back to waypoint units."""
    return (xy + 1.0) / 2.0 * (ACTION_MAX - ACTION_MIN) + ACTION_MIN


def _with_xy(action, xy):
    xp = geometry.array_module(action, xy)
    return xp.concatenate([xy, action[..., 2:3]], axis=-1)


def normalize_action(action_waypoints):
    """``[..., 3]`` (dx, dy in waypoint units, dyaw rad) -> model units (dx, dy in [-1, 1], dyaw rad)."""
    return _with_xy(action_waypoints, normalize_xy(action_waypoints[..., :2]))


def unnormalize_action(action):
    """Model units ``[..., 3]`` -> (dx, dy in waypoint units, dyaw rad)."""
    return _with_xy(action, unnormalize_xy(action[..., :2]))


def goal_actions(positions, yaws, t: int, goal_times, spacing: float) -> np.ndarray:
    """The model's action for each goal: the goal pose in frame ``t``, normalized (docs/protocol.md#actions).

    ``dxy = (p_goal - p_t) @ R(yaw_t) / spacing``, min-max normalized by ``[-64, 64]``;
    ``dyaw = wrap(yaw_goal - yaw_t)`` in radians.

    Args:
      positions: ``[T, 2]`` metres; yaws: ``[T]`` radians (counter-clockwise, forward = +x).
      t: the current (last context) frame. goal_times: ``[G]`` frame indices (may precede ``t``).
      spacing: the dataset's ``metric_waypoint_spacing`` in metres.
    Returns: ``[G, 3]`` float32.
    """
    goal_times = np.asarray(goal_times)
    rel = geometry.relative_pose(positions[t], yaws[t], positions[goal_times], yaws[goal_times])
    rel = _with_xy(rel, rel[..., :2] / spacing)
    return normalize_action(rel).astype(np.float32)


def rel_time(offsets):
    """Horizon conditioning ``rel_t = k / 128`` for frame offsets ``k [...]`` (docs/protocol.md#actions)."""
    xp = geometry.array_module(offsets)
    return xp.asarray(offsets, xp.float32) / REL_T_SCALE


def step_deltas(positions, yaws, spacing: float):
    """Per-step actions along waypoints, each in the previous waypoint's frame, normalized (docs/protocol.md#actions).

    Args: ``positions [..., K+1, 2]`` metres, ``yaws [..., K+1]`` radians, ``spacing`` metres.
    Returns: ``[..., K, 3]`` in model units; ``compose_deltas`` of them equals the direct
    ``goal_actions`` from waypoint 0 to waypoint K.
    """
    steps = geometry.step_actions(positions, yaws)
    return normalize_action(_with_xy(steps, steps[..., :2] / spacing))


def accumulate_deltas(deltas):
    """Poses after each normalized per-step action, relative to the start: ``[..., K, 3]`` model units.

    Un-normalizes, composes in SE(2) (``geometry.accumulate_steps``), and normalizes back.
    """
    return normalize_action(geometry.accumulate_steps(unnormalize_action(deltas)))


def compose_deltas(deltas):
    """Compose normalized per-step actions ``[..., K, 3]`` into one direct action ``[..., 3]`` (model units).

    Used for direct ("time") prediction at horizon K (docs/protocol.md#rollouts): ``rel_t = K / 128``.
    """
    return normalize_action(geometry.compose_steps(unnormalize_action(deltas)))


def action_to_metric(action, spacing: float):
    """Model units ``[..., 3]`` -> (dx, dy in metres, dyaw rad), the inverse of the normalization."""
    a = unnormalize_action(action)
    return _with_xy(a, a[..., :2] * spacing)
