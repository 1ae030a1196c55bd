"""CEM candidate parametrisations: the "curve" and "line" samplers (REFERENCE.md section 6).

A candidate is a ``[P, 3]`` array of control points ``(dx, dy, b)``: ``P = 3`` for "curve",
``P = 1`` for "line". It expands to ``H`` per-step actions ``[H, 3]`` = ``(dx, dy, yaw)`` in the
training action convention (REFERENCE.md section 7): ``dx, dy`` in waypoint-spacing units
min-max normalized with min -64 / max 64 (``rae_nwm_jax.data.actions``), ``yaw`` in radians.
"""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data.actions import unnormalize_xy
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError
from rae_nwm_jax.planning.motion_prior import MotionPrior, apply_motion_prior

SAMPLER_CONTROL_POINTS = {"curve": 3, "line": 1}


@dataclasses.dataclass(frozen=True)
class Prior:
    """Initial CEM Gaussian over one control point ``(dx, dy, b)``, normalized units."""

    mu: tuple[float, float, float]
    sigma: tuple[float, float, float]

    def arrays(self, num_control_points: int) -> tuple[np.ndarray, np.ndarray]:
        """``(mu, sigma)``, each ``[P, 3]`` float32, the same prior at every control point."""
        mu = np.tile(np.asarray(self.mu, np.float32), (num_control_points, 1))
        sigma = np.tile(np.asarray(self.sigma, np.float32), (num_control_points, 1))
        return mu, sigma

    def save(self, path) -> Path:
        """Write ``{"mu": [3], "sigma": [3]}`` as JSON (read back by :func:`get_prior`)."""
        Path(path).write_text(json.dumps(dataclasses.asdict(self)))
        return Path(path)


def fit_prior(trajectories, spacing: float) -> Prior:
    """A prior fitted to logged motion: the forward mean and spread of one step, a lateral spread as
    large as the forward step (turns up to ~45 degrees per control point) and the default turn spread.

    ``trajectories``: objects with ``positions [T, 2]`` (m) and ``yaws [T]`` (rad).
    """
    from rae_nwm_jax.data.actions import step_deltas

    steps = np.concatenate([np.asarray(step_deltas(tr.positions, tr.yaws, spacing)) for tr in trajectories
                            if len(tr.yaws) > 1])
    fwd, spread = float(steps[:, 0].mean()), float(steps[:, 0].std())
    return Prior((fwd, 0.0, 0.0), (max(spread, 1e-3), fwd, 0.1))


# Reference planning priors (authors' data_hyperparams_plan.yaml). "default" is this project's
# generic prior for other datasets: ~0.6 spacings forward per step, broad lateral/turn spread.
PRIORS = {
    "recon": Prior((0.01367, 0.0, 0.0), (0.00117, 0.00625, 0.1)),
    "scand": Prior((0.015, 0.0, 0.0), (0.005, 0.003, 0.1)),
    "sacson": Prior((0.005, 0.0, 0.0), (0.01, 0.01, 0.1)),
    "default": Prior((0.01, 0.0, 0.0), (0.01, 0.01, 0.1)),
}


def get_prior(name: str) -> Prior:
    """A named planning prior (:data:`PRIORS`) or one saved as JSON (``Prior.save``, e.g. a
    :func:`fit_prior` of the training split); anything else is an error listing the names."""
    if name in PRIORS:
        return PRIORS[name]
    path = Path(name)
    if path.suffix != ".json" and not path.is_file():
        raise UnknownKeyError(f"no CEM prior for dataset {name!r}; known: {sorted(PRIORS)} "
                              "(use 'default', a prior .json file, or pass a Prior)")
    if not path.is_file():
        raise InputFileNotFoundError(f"CEM prior file {path} does not exist")
    try:
        rec = json.loads(path.read_text())
        prior = Prior(tuple(map(float, rec["mu"])), tuple(map(float, rec["sigma"])))
    except (ValueError, KeyError, TypeError) as e:
        raise InvalidInputError(f"{path}: not a CEM prior ({type(e).__name__}: {e}); expected "
                                '{"mu": [dx, dy, b], "sigma": [dx, dy, b]}') from None
    if len(prior.mu) != 3 or len(prior.sigma) != 3 or not np.isfinite(prior.mu + prior.sigma).all() \
            or min(prior.sigma) < 0:
        raise InvalidInputError(f"{path}: mu and sigma must be 3 finite numbers each, sigma >= 0; got {prior}")
    return prior


def num_control_points(sampler: str) -> int:
    """Control points per candidate for ``sampler`` ("curve" -> 3, "line" -> 1)."""
    if sampler not in SAMPLER_CONTROL_POINTS:
        raise InvalidInputError(f"unknown trajectory sampler {sampler!r}; choose one of "
                         f"{sorted(SAMPLER_CONTROL_POINTS)}")
    return SAMPLER_CONTROL_POINTS[sampler]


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
    (REFERENCE.md section 6; not wrapped, as in the reference).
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
