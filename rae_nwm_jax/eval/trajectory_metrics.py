"""Planning metrics (REFERENCE.md section 6): ATE, RPE, final position and yaw error, and the
planning evaluation on a split (``rae-nwm plan``).

Positions are ``[..., T, 2]`` in waypoint-spacing units, the ``T`` poses after each step (the start
pose is not included, as in the reference evaluation); no alignment or scale correction.
"""

from __future__ import annotations

import json
import os
from collections.abc import Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.geometry import relative_pose, wrap_angle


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



# ------------------------------------------------------------------------- planning evaluation


def planning_starts(lengths: Sequence[int], horizon: int, context: int, every: int) -> np.ndarray:
    """``[M, 2]`` (trajectory, t) planning starts: ``t`` in ``[context - 1, T - horizon)`` every ``every``."""
    starts = [(j, t) for j, n in enumerate(lengths) for t in range(context - 1, n - horizon, every)]
    if not starts:
        raise InvalidInputError(f"no trajectory has the {context + horizon} frames a planning problem needs "
                         f"(context {context} + horizon {horizon})")
    return np.asarray(starts)


def planning_batch(trajectories, starts, horizon: int, context: int, spacing: float):
    """Inputs and ground truth for problems ``starts [B, 2]`` of (trajectory, t).

    ``trajectories[j]`` has ``tokens [T, L, D]``, ``positions [T, 2]`` (m), ``yaws [T]``. Returns
    ``context [B, C, L, D]`` (frames t-C+1..t), ``goal [B, L, D]`` (frame t+H), ``gt [B, H, 2]``
    (poses t+1..t+H in frame t, waypoint-spacing units) and ``gt_yaw [B]`` (yaw of t+H in frame t).
    """
    ctx, goal, gt, gt_yaw = [], [], [], []
    for j, t in starts:
        tr = trajectories[j]
        ctx.append(np.asarray(tr.tokens[t - context + 1:t + 1], np.float32))
        goal.append(np.asarray(tr.tokens[t + horizon], np.float32))
        fut = slice(t + 1, t + horizon + 1)
        rel = relative_pose(tr.positions[t], tr.yaws[t], tr.positions[fut], tr.yaws[fut])
        gt.append(rel[:, :2] / spacing)
        gt_yaw.append(rel[-1, 2])
    return np.stack(ctx), np.stack(goal), np.stack(gt).astype(np.float32), np.asarray(gt_yaw, np.float32)


def evaluate_planning(variables, trajectories, spacing: float, *, rollout_fn, cfg, prior, key,
                      context: int = 4, every: int = 8, batch_size: int = 8,
                      max_problems: int | None = None, mesh=None) -> dict[str, np.ndarray]:
    """CEM-plan every problem of ``trajectories`` toward the frame ``cfg.horizon`` ahead; per-problem metrics.

    Problems go through ``planning.cem.plan_sharded`` in batches of ``batch_size`` (the last batch
    padded, so the planner compiles once); batch ``i`` uses ``fold_in(key, i)``. ``prior`` is
    ``(mu0, sigma0)``. Returns ``trajectory_metrics`` plus the planner's ``score``, each ``[M]``.
    """
    from rae_nwm_jax.planning.cem import plan_sharded

    starts = planning_starts([len(tr.yaws) for tr in trajectories], cfg.horizon, context, every)
    if max_problems is not None:
        starts = starts[:max_problems]
    mu0, sigma0 = prior
    out: dict[str, list] = {}
    for i, b in enumerate(range(0, len(starts), batch_size)):
        idx = starts[b:b + batch_size]
        m = len(idx)
        padded = np.concatenate([idx, np.repeat(idx[-1:], batch_size - m, axis=0)])
        ctx, goal, gt, gt_yaw = planning_batch(trajectories, padded, cfg.horizon, context, spacing)
        res = plan_sharded(variables, ctx, goal, mu0, sigma0, jax.random.fold_in(key, i),
                           rollout_fn=rollout_fn, cfg=cfg, mesh=mesh)
        metrics = trajectory_metrics(res.trajectory, gt, res.final_yaw, gt_yaw)
        metrics["score"] = np.asarray(res.score)
        for name, v in metrics.items():
            out.setdefault(name, []).append(v[:m])
    return {name: np.concatenate(v) for name, v in out.items()}


def write_planning_report(rows: dict[str, dict[str, float]], out_dir, *, meta: dict | None = None) -> dict[str, str]:
    """``plan_metrics.json`` and ``plan_metrics.md`` (one row per dataset or method)."""
    from rae_nwm_jax.eval.plots import markdown_table

    os.makedirs(out_dir, exist_ok=True)
    paths = {ext: os.path.join(out_dir, f"plan_metrics.{ext}") for ext in ("json", "md")}
    with open(paths["json"], "w") as f:
        json.dump({"metrics": rows, **(meta or {})}, f, indent=1)
    with open(paths["md"], "w") as f:
        f.write("Planning (CEM): ATE / RPE / final errors in waypoint-spacing units, yaw in rad.\n\n"
                + markdown_table(rows, first_col="dataset"))
    return paths
