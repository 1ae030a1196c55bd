"""Is a planner's score informative? The world model's score of prior samples against what they miss.

CEM can only beat a plan that ignores the world model (the prior's mean) on a metric the score
ranks candidates by. :func:`score_informativeness` draws ``samples`` candidates per problem from the
CEM prior, scores each as CEM does (the world model's rollout, the DINO distance of its final frame
to the goal), and reports per problem the Spearman rank correlation of the score with each
candidate's ATE and with its final yaw error, the ATE / yaw error of the best-scored candidates next
to a random candidate's, and how many candidates score better than the logged actions themselves.
"""

from __future__ import annotations

from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.eval import planning as pl
from rae_nwm_jax.eval.open_loop import step_actions_at
from rae_nwm_jax.eval.trajectory_metrics import ate, final_yaw_error
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import stride_actions
from rae_nwm_jax.planning.scores import dino_distance


def _spearman(a, b) -> float:
    ra, rb = np.argsort(np.argsort(a)), np.argsort(np.argsort(b))
    if ra.std() == 0 or rb.std() == 0:
        return float("nan")
    return float(np.corrcoef(ra, rb)[0, 1])


def world_model_scorer(variables, rollout_fn, contexts, goals, stride: int, key, batch: int = 256) -> Callable:
    """CEM's score as a function ``(problems [K], actions [K, H, 3]) -> [K]``: the world model's rollout
    of each candidate (one step per ``stride`` frames) from its problem's context, DINO distance of
    the final frame to the problem's goal; one compiled rollout of ``batch`` rows (the last padded)."""

    def score(problems, actions):
        acts = np.asarray(stride_actions(jnp.asarray(actions), stride))
        ctx, goal = contexts[problems], goals[problems]
        size = min(batch, len(acts))
        out = []
        for i, b in enumerate(range(0, len(acts), size)):
            sl = slice(b, b + size)
            m = len(acts[sl])
            pad = lambda x: np.concatenate([x[sl], np.repeat(x[sl][-1:], size - m, 0)])  # noqa: E731 (one compile)
            pred = rollout_fn(variables, jnp.asarray(pad(ctx)), jnp.asarray(pad(acts)), stride,
                              jax.random.fold_in(key, i))
            out.append(np.asarray(dino_distance(pred[:, -1], jnp.asarray(pad(goal))))[:m])
        return np.concatenate(out)

    return score


def score_informativeness(variables, trajectories, *, rollout_fn, cfg, prior: ts.ControlPointPrior, key,
                          context: int = 1, every: int = 8, samples: int = 64, top: int = 3, batch: int = 256,
                          scorer: Callable | None = None) -> dict:
    """Per-problem and mean statistics (module docstring) on the problems of ``evaluate_planning``.

    ``cfg`` is the planner's ``CEMConfig`` (horizon, rollout stride, trajectory); the logged
    actions are scored with the same rollout (one world-model step per ``rollout_stride`` frames).
    ``scorer(problems [K], actions [K, H, 3]) -> [K]`` replaces the world model's score (e.g. an
    oracle that renders each candidate's end pose); ``problems`` index the returned ``starts``.
    """
    h = cfg.horizon
    starts = pl.planning_starts([len(tr) for tr in trajectories], h, context, every)
    ctx, goal, gt, gt_yaw = pl.planning_batch(trajectories, starts, h, context)
    n = len(starts)
    mu0, sigma0 = prior.arrays(cfg.num_control_points)
    k_draw, k_roll = jax.random.split(key)
    ctrl = mu0 + sigma0 * jax.random.normal(k_draw, (n, samples, *mu0.shape), jnp.float32)
    acts = jax.vmap(jax.vmap(lambda c: ts.candidate_actions(c, h, cfg.motion_prior)))(ctrl)  # [N, M, H, 3]
    paths = np.asarray(ts.predicted_trajectory(acts))  # [N, M, H, 2]
    cand_ate = np.asarray(ate(paths, np.broadcast_to(gt[:, None], paths.shape)))  # [N, M]
    cand_yaw = np.asarray(final_yaw_error(acts[..., 2].sum(-1), gt_yaw[:, None]))  # [N, M], as the report's
    logged = np.stack([step_actions_at(trajectories[j], t, h) for j, t in starts])  # [N, H, 3]
    every_act = np.concatenate([np.asarray(acts), logged[:, None]], 1).reshape(n * (samples + 1), h, 3)
    if scorer is None:
        scorer = world_model_scorer(variables, rollout_fn, ctx, goal, cfg.rollout_stride, k_roll, batch)
    s = np.asarray(scorer(np.repeat(np.arange(n), samples + 1), every_act)).reshape(n, samples + 1)
    cand, truth = s[:, :samples], s[:, samples]
    best = np.argsort(cand, axis=1)[:, :top]
    rows = np.arange(n)[:, None]
    per = {
        "rho_ate": np.array([_spearman(cand[i], cand_ate[i]) for i in range(n)]),
        "rho_yaw": np.array([_spearman(cand[i], cand_yaw[i]) for i in range(n)]),
        "top_ate": cand_ate[rows, best].mean(1), "random_ate": cand_ate.mean(1),
        "top_yaw": cand_yaw[rows, best].mean(1), "random_yaw": cand_yaw.mean(1),
        "better_than_logged": (cand < truth[:, None]).mean(1),
        "logged_score": truth, "candidate_score": cand.mean(1),
    }
    return {"problems": n, "samples": samples, "top": top, "starts": starts.tolist(),
            "mean": {k: float(np.nanmean(v)) for k, v in per.items()},
            "per_problem": {k: v.tolist() for k, v in per.items()}}
