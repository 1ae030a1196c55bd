"""CEM candidate parametrisations (``CEMConfig.trajectory``): "curve" and "line" (docs/protocol.md#cem).

A candidate is a ``[P, 3]`` array of control points ``(dx, dy, b)``: ``P = 3`` for "curve",
``P = 1`` for "line". It expands to ``H`` per-step actions ``[H, 3]`` = ``(dx, dy, yaw)`` in the
training action convention (docs/protocol.md#actions): ``dx, dy`` in waypoint-spacing units
min-max normalized with min -64 / max 64 (``rae_nwm_jax.data.actions``), ``yaw`` in radians.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data.actions import normalize_xy, unnormalize_xy
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError
from rae_nwm_jax.planning.motion_prior import MotionPrior, apply_motion_prior

# CEMConfig.trajectory -> control points per candidate.
TRAJECTORIES = {"curve": 3, "line": 1}


@dataclasses.dataclass(frozen=True)
class ControlPointPrior:
    """The CEM prior: CEM's initial Gaussian over a candidate's control points ``(dx, dy, b)``,
    normalized units (``--prior``; named ones in :data:`DATASET_PRIORS`). Not the authors' motion
    prior (``motion_prior.MotionPrior``), which blends the steps of every candidate.

    ``mu`` and ``sigma`` are either one control point (3 numbers, the same at every point: the
    authors' per-dataset priors) or one row of 3 per control point (``[P][3]``, e.g. a
    :func:`fit_prior` of logged motion). The authors' CEM fills its ``[P, 3]`` state from the prior
    by broadcasting, so both are the same planner from its first update on.
    """

    mu: tuple
    sigma: tuple

    @property
    def per_point(self) -> bool:
        return np.ndim(self.mu) == 2

    def arrays(self, num_control_points: int) -> tuple[np.ndarray, np.ndarray]:
        """``(mu, sigma)``, each ``[P, 3]`` float32: a one-point prior repeated at every control point,
        a per-point prior as it is (an error if it has another number of points)."""
        mu, sigma = np.asarray(self.mu, np.float32), np.asarray(self.sigma, np.float32)
        if mu.ndim == 1:
            return np.tile(mu, (num_control_points, 1)), np.tile(sigma, (num_control_points, 1))
        if mu.shape[0] != num_control_points:
            raise InvalidInputError(f"the CEM prior has {mu.shape[0]} control points but the trajectory uses "
                                    f"{num_control_points} (a per-point prior is fitted for one trajectory: "
                                    "`rae-nwm fit-prior --trajectory`, fit_prior(..., num_control_points=...))")
        return mu, sigma

    def save(self, path, fit: dict | None = None) -> Path:
        """Write ``{"mu": ..., "sigma": ...}`` as JSON (read back by :func:`get_prior`). ``fit``: how the
        prior was fitted (JSON-able; ``rae-nwm fit-prior`` records its data, settings and the values in
        metres), kept under ``"fit"``, which :func:`get_prior` does not read."""
        rec = {"mu": np.asarray(self.mu).tolist(), "sigma": np.asarray(self.sigma).tolist()}
        Path(path).write_text(json.dumps(rec if fit is None else {**rec, "fit": fit}))
        return Path(path)


def control_point_matrix(steps: int, num_control_points: int) -> np.ndarray:
    """``[steps, P]``: row j holds the weights :func:`interpolate_align_corners` gives each control point."""
    return np.asarray(interpolate_align_corners(jnp.eye(num_control_points, dtype=jnp.float32), steps))


def fit_prior(trajectories, spacing: float, *, horizon: int = 8, num_control_points: int = 3,
              every: int = 1, per_point: bool = True) -> ControlPointPrior:
    """A per-control-point prior fitted to logged motion, in the convention the planner scores.

    A candidate's path is ``cumsum`` of its interpolated steps in the **start** frame
    (:func:`predicted_trajectory`, the authors' ATE), so each logged window of ``horizon`` steps
    (one starting every ``every`` frames) is turned into its increments in its start frame and fitted
    by least squares with ``num_control_points`` control points (the curve trajectory's interpolation);
    ``b`` is what the final yaw needs beyond the fitted steps' heading, over pi. The prior is the mean
    and standard deviation of those fits per control point.

    Each control point gets its own spread: on logged motion that curves, a path bends sideways more
    and more along it, so the first point's lateral spread is narrow and the last one's wide, and a
    candidate's final heading is tied to where it ends. With one spread at every point (the
    authors' priors, ``per_point=False``) a candidate's final heading is independent of its path.
    Which prior the demo plans and navigates with, and why: docs/results.md#cem-prior.

    ``per_point=False``: one control point for every point instead: the forward mean and spread of
    one logged step, a lateral spread as large as the forward step (turns up to ~45 degrees per point)
    and the default turn spread: the first step is as free to turn as the last.

    ``trajectories``: objects with ``positions [T, 2]`` (m) and ``yaws [T]`` (rad); ``spacing``: the
    dataset's metres per waypoint unit. Returns a :class:`ControlPointPrior` in normalized units: ``mu`` and
    ``sigma`` ``[num_control_points][3]``, or 3 numbers each with ``per_point=False`` (a fitted sigma is
    at least 1e-4).
    """
    from rae_nwm_jax import geometry

    if not per_point:
        from rae_nwm_jax.data.actions import step_deltas

        steps = np.concatenate([np.asarray(step_deltas(tr.positions, tr.yaws, spacing)) for tr in trajectories
                                if len(tr.yaws) > 1])
        fwd, spread = float(steps[:, 0].mean()), float(steps[:, 0].std())
        return ControlPointPrior((fwd, 0.0, 0.0), (max(spread, 1e-3), fwd, 0.1))
    a = control_point_matrix(horizon, num_control_points)
    ctrl, bias = [], []
    for tr in trajectories:
        pos, yaw = np.asarray(tr.positions, np.float64), np.asarray(tr.yaws, np.float64)
        for t in range(0, len(yaw) - horizon, every):
            rel = np.asarray(geometry.relative_pose(pos[t], yaw[t], pos[t:t + horizon + 1], yaw[t:t + horizon + 1]))
            inc = np.asarray(normalize_xy(np.diff(rel[:, :2], axis=0) / spacing))
            c = np.linalg.lstsq(a, inc, rcond=None)[0]
            last = a[-1] @ c
            heading = math.atan2(last[1], last[0]) if np.any(last) else 0.0
            ctrl.append(c)
            bias.append(float(geometry.wrap_angle(rel[-1, 2] - heading)) / math.pi)
    if len(ctrl) < 2:
        raise InvalidInputError(f"fit_prior: need at least 2 windows of {horizon + 1} poses; got {len(ctrl)} "
                                f"from {len(trajectories)} trajectories")
    ctrl, bias = np.stack(ctrl), np.asarray(bias)
    mu = np.concatenate([ctrl.mean(0), np.full((num_control_points, 1), bias.mean())], axis=1)
    sigma = np.concatenate([ctrl.std(0), np.full((num_control_points, 1), bias.std())], axis=1)
    sigma = np.maximum(sigma, 1e-4)
    return ControlPointPrior(tuple(map(tuple, mu.tolist())), tuple(map(tuple, sigma.tolist())))


# Named CEM priors: the authors' per dataset (data_hyperparams_plan.yaml). "default" is this project's
# generic prior for other datasets: ~0.6 spacings forward per step, broad lateral/turn spread.
DATASET_PRIORS = {
    "recon": ControlPointPrior((0.01367, 0.0, 0.0), (0.00117, 0.00625, 0.1)),
    "scand": ControlPointPrior((0.015, 0.0, 0.0), (0.005, 0.003, 0.1)),
    "sacson": ControlPointPrior((0.005, 0.0, 0.0), (0.01, 0.01, 0.1)),
    "default": ControlPointPrior((0.01, 0.0, 0.0), (0.01, 0.01, 0.1)),
}


def get_prior(name: str) -> ControlPointPrior:
    """A named CEM prior (:data:`DATASET_PRIORS`) or one saved as JSON (``ControlPointPrior.save``, e.g. a
    :func:`fit_prior` of the training split); anything else is an error listing the names."""
    if name in DATASET_PRIORS:
        return DATASET_PRIORS[name]
    path = Path(name)
    if path.suffix != ".json" and not path.is_file():
        raise UnknownKeyError(f"no CEM prior for dataset {name!r}; known: {sorted(DATASET_PRIORS)} "
                              "(use 'default', a prior .json file, or pass a ControlPointPrior)")
    if not path.is_file():
        raise InputFileNotFoundError(f"CEM prior file {path} does not exist")
    try:
        rec = json.loads(path.read_text())
        mu, sigma = np.asarray(rec["mu"], np.float64), np.asarray(rec["sigma"], np.float64)
    except (ValueError, KeyError, TypeError) as e:
        raise InvalidInputError(f"{path}: not a CEM prior ({type(e).__name__}: {e}); expected "
                                '{"mu": [dx, dy, b], "sigma": [dx, dy, b]} (or one row per control point)') from None
    if mu.shape != sigma.shape or mu.ndim not in (1, 2) or mu.shape[-1] != 3 or mu.size == 0 \
            or not np.isfinite(mu).all() or not np.isfinite(sigma).all() or (sigma < 0).any():
        raise InvalidInputError(f"{path}: mu and sigma must be 3 finite numbers each (or the same number of "
                                f"rows of 3), sigma >= 0; got mu {rec['mu']}, sigma {rec['sigma']}")
    to_tuple = (lambda a: tuple(a.tolist())) if mu.ndim == 1 else (lambda a: tuple(map(tuple, a.tolist())))
    prior = ControlPointPrior(to_tuple(mu), to_tuple(sigma))
    return prior


def num_control_points(trajectory: str) -> int:
    """Control points per candidate of the ``trajectory`` parametrisation ("curve" -> 3, "line" -> 1)."""
    if trajectory not in TRAJECTORIES:
        raise InvalidInputError(f"unknown CEM trajectory {trajectory!r}; choose one of {sorted(TRAJECTORIES)}")
    return TRAJECTORIES[trajectory]


def interpolate_align_corners(ctrl, steps: int):
    """Linear interpolation of ``ctrl [P, C]`` to ``[steps, C]`` with aligned end points.

    Matches ``F.interpolate(mode="linear", align_corners=True)``: output j samples the control
    polyline at ``j * (P - 1) / (steps - 1)``; a single control point is repeated.
    """
    p = ctrl.shape[0]
    if p == 1 or steps == 1:
        return jnp.broadcast_to(ctrl[:1], (steps, ctrl.shape[1]))
    pos = jnp.arange(steps, dtype=jnp.float32) * ((p - 1) / (steps - 1))
    lo = jnp.clip(jnp.floor(pos).astype(jnp.int32), 0, p - 2)
    w = (pos - lo)[:, None]
    return ctrl[lo] * (1.0 - w) + ctrl[lo + 1] * w


def heading_deltas(dxy):
    """Per-step yaw ``[H]`` from steps ``dxy [H, 2]`` (waypoint-spacing units).

    ``diff(atan2(dy, dx))`` with a leading 0 heading, so the first step turns to its own heading
    (docs/protocol.md#cem; not wrapped, as in the reference).
    """
    heading = jnp.arctan2(dxy[:, 1], dxy[:, 0])
    return jnp.diff(heading, prepend=jnp.zeros((1,), heading.dtype))


def candidate_actions(ctrl, horizon: int, motion: MotionPrior | None = None):
    """Expand one candidate ``ctrl [P, 3]`` of ``(dx, dy, b)`` to actions ``[horizon, 3]``.

    ``(dx, dy)`` are interpolated (normalized units) and, with ``motion`` on, blended by the motion
    prior (``planning.motion_prior``); yaw is :func:`heading_deltas` of the un-normalized steps,
    plus ``b * pi`` on the last step, applied once (NWM applies it twice).
    """
    ndxy = apply_motion_prior(interpolate_align_corners(ctrl[:, :2], horizon), motion)
    yaw = heading_deltas(unnormalize_xy(ndxy))
    yaw = yaw.at[-1].add(ctrl[-1, 2] * jnp.pi)
    return jnp.concatenate([ndxy, yaw[:, None]], axis=-1)


def predicted_trajectory(actions):
    """Positions ``[..., H, 2]`` (waypoint-spacing units) of actions ``[..., H, 3]``.

    ``cumsum(unnormalize(dxy))`` as in the reference evaluation (steps are summed in the start
    frame, not composed in SE(2)); the final yaw is ``actions[..., 2].sum(-1)``.
    """
    return jnp.cumsum(unnormalize_xy(actions[..., :2]), axis=-2)
