"""Open-loop planning evaluation on logged trajectories (docs/protocol.md#planning-problems; ``rae-nwm plan``).

A planning problem is a start frame ``t`` of a logged :class:`~rae_nwm_jax.eval.trajectories.Trajectory`:
the context is frames ``t-C+1..t``, the goal is the frame ``cfg.horizon`` ahead, and a plan is
scored against the poses the robot actually took (ATE, RPE, final position and yaw error,
``trajectory_metrics``) in the start frame, in waypoint-spacing units, and the three distances also in
metres (``ate_m``, ``rpe_m``, ``final_pos_err_m``: :func:`in_metres`). The CEM planner with the
world model (:func:`evaluate_planning`) and the world-model-free baselines (:func:`planning_baselines`:
one draw from the CEM prior, the prior's mean) are scored on the same problems;
:func:`compare_planners` runs all three and :func:`write_planning_report` writes the table and a
figure of the plans. The problems are every start of every trajectory (:func:`planning_starts`)
or a predefined list (``planning.problems``; :func:`load_problem_trajectories` reads the trajectories
it names), passed to each as ``starts``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from tqdm import tqdm

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import plots
from rae_nwm_jax.eval.trajectory_metrics import summarize, trajectory_metrics
from rae_nwm_jax.geometry import relative_pose
from rae_nwm_jax.planning import trajectory_samplers as ts

METRICS_NOTE = "ATE / RPE / final position error in waypoint-spacing units, final yaw error in rad."
# The distances of trajectory_metrics and their names in metres.
METRE_KEYS = {"ate": "ate_m", "rpe": "rpe_m", "final_pos_err": "final_pos_err_m"}


def in_metres(metrics: dict, spacing) -> dict:
    """``metrics`` (``trajectory_metrics``' per-problem arrays ``[M]``, or a row of their means) with
    ``ate_m``, ``rpe_m`` and ``final_pos_err_m`` added after the others: each waypoint-unit distance
    times ``spacing``, the metres per waypoint unit (docs/protocol.md#waypoint-spacing; a number, or
    ``[M]``, one per problem's trajectory). ATE and RPE are root-mean-square distances, so they scale
    with the spacing exactly like the final position error. Metrics it does not hold are left out."""
    return {**metrics, **{m: metrics[k] * spacing for k, m in METRE_KEYS.items() if k in metrics}}


def planning_starts(lengths: Sequence[int], horizon: int, context: int, every: int) -> np.ndarray:
    """``[M, 2]`` (trajectory, t) planning starts: ``t`` in ``[context - 1, T - horizon)`` every ``every``."""
    starts = [(j, t) for j, n in enumerate(lengths) for t in range(context - 1, n - horizon, every)]
    if not starts:
        raise InvalidInputError(f"no trajectory has the {context + horizon} frames a planning problem needs "
                                f"(context {context} + horizon {horizon})")
    return np.asarray(starts)


def planning_batch(trajectories, starts, horizon: int, context: int):
    """Inputs and ground truth for problems ``starts [B, 2]`` of (trajectory, t).

    Returns ``context [B, C, L, D]`` (frames t-C+1..t), ``goal [B, L, D]`` (frame t+H), ``gt [B, H, 2]``
    (poses t+1..t+H in frame t, in each trajectory's waypoint-spacing units) and ``gt_yaw [B]``
    (yaw of t+H in frame t).
    """
    ctx, goal, gt, gt_yaw = [], [], [], []
    for j, t in starts:
        tr = trajectories[j]
        ctx.append(np.asarray(tr.tokens[t - context + 1:t + 1], np.float32))
        goal.append(np.asarray(tr.tokens[t + horizon], np.float32))
        fut = slice(t + 1, t + horizon + 1)
        rel = relative_pose(tr.positions[t], tr.yaws[t], tr.positions[fut], tr.yaws[fut])
        gt.append(rel[:, :2] / tr.spacing)
        gt_yaw.append(rel[-1, 2])
    return np.stack(ctx), np.stack(goal), np.stack(gt).astype(np.float32), np.asarray(gt_yaw, np.float32)


class PlanningScore(NamedTuple):
    """A CEM score other than the default DINO distance: ``fn`` (hashable, the ``planning.cem`` score
    signature), its ``variables`` (passed into the planner) and ``inputs(trajectories, starts [B, 2],
    horizon)`` -> the per-problem pytree (leading axis ``B``) or None."""

    fn: Callable
    variables: object = None
    inputs: Callable | None = None


def goal_images(trajectories, starts, horizon: int, size: int = 224) -> dict:
    """``{"goal_image": [B, size, size, 3]}`` in [0, 1]: the logged frame ``horizon`` ahead of each
    start, read as the open-loop evaluation reads its truth frames (the LPIPS score's goal)."""
    from rae_nwm_jax.eval.open_loop import truth_frame_loader

    frames = truth_frame_loader(trajectories, starts, horizon)(size)
    if frames is None:
        name = next(trajectories[j].name for j, _ in starts if trajectories[j].frames_dir is None)
        raise InvalidInputError(f"the LPIPS planning score needs the goal frames on disk; trajectory {name} "
                                "has no frames folder")
    return {"goal_image": frames.astype(np.float32) / 255.0}


@dataclasses.dataclass(frozen=True)
class LpipsScore:
    """The authors' ``--score_type lpips`` (``planning_eval.py``): decode the final predicted tokens
    with the RAE decoder, ``nan_to_num``, resize to the goal image (torch bicubic, no antialias),
    clamp to [0, 1], and take LPIPS (AlexNet) to the **logged goal image** (not a decoded goal).

    ``score_variables = {"decoder": RAE decoder variables, "lpips": eval.nets.lpips params}``;
    ``score_input = {"goal_image": [S, S, 3] in [0, 1]}`` per problem (``goal_images``). Hashable
    (frozen), so equal instances share the compiled planner.
    """

    decoder: object  # encoders.rae_decoder.RAEDecoderConfig

    def __call__(self, score_variables, final, goal, score_input):
        del goal  # the tokens' goal; LPIPS compares with the goal image
        from rae_nwm_jax.encoders.rae_decoder import decode_unclamped
        from rae_nwm_jax.encoders.resize import resize_bicubic
        from rae_nwm_jax.eval.nets.lpips import lpips_distance

        images = jnp.nan_to_num(decode_unclamped(self.decoder, score_variables["decoder"], final))
        target = score_input["goal_image"]
        if images.shape[1:3] != target.shape[:2]:
            images = resize_bicubic(images, target.shape[:2])
        images = jnp.clip(images, 0.0, 1.0)
        return lpips_distance(score_variables["lpips"], images, jnp.broadcast_to(target, images.shape))


@dataclasses.dataclass(frozen=True)
class VAELpipsScore:
    """NWM's planning score (its ``planning_eval.py``): the final predicted SD-VAE latent decoded
    (``vae.decode(z / 0.18215)``, clipped to [-1, 1]), LPIPS (AlexNet) to the logged goal image at the
    decoded size. Inputs as :class:`LpipsScore`'s, ``score_variables["decoder"]`` the VAE's variables."""

    vae: object  # encoders.sd_vae.SDVAEConfig

    def __call__(self, score_variables, final, goal, score_input):
        del goal
        from rae_nwm_jax.encoders.resize import resize_bicubic
        from rae_nwm_jax.encoders.sd_vae import decode_tokens
        from rae_nwm_jax.eval.nets.lpips import lpips_distance

        side = math.isqrt(final.shape[1])
        images = decode_tokens(score_variables["decoder"], final, cfg=self.vae, grid=(side, side))
        target = score_input["goal_image"]
        if images.shape[1:3] != target.shape[:2]:
            images = jnp.clip(resize_bicubic(images, target.shape[:2]), 0.0, 1.0)
        return lpips_distance(score_variables["lpips"], images, jnp.broadcast_to(target, images.shape))


def lpips_planning_score(decoder_dir, pixel_weights, size: int = 224) -> PlanningScore:
    """The authors' LPIPS planning score (:class:`LpipsScore`) from an RAE decoder folder, or NWM's
    (:class:`VAELpipsScore`) from an SD-VAE folder (``rae-nwm convert sd-vae``), and a
    ``--pixel-weights`` folder holding the LPIPS (AlexNet) files."""
    from rae_nwm_jax.eval.pixel_metrics import lpips_params
    from rae_nwm_jax.folders import folder_kind
    from rae_nwm_jax.hub import resolve

    decoder_dir = resolve(decoder_dir, "decoder")  # a repo id or hf:// path: its kind is the snapshot's
    if folder_kind(decoder_dir) == "sd_vae":
        from rae_nwm_jax.encoders.sd_vae import load_sd_vae

        vae_cfg, vae_vars = load_sd_vae(decoder_dir)
        return PlanningScore(VAELpipsScore(vae_cfg), {"decoder": vae_vars, "lpips": lpips_params(pixel_weights)},
                             functools.partial(goal_images, size=size))
    from rae_nwm_jax.encoders.rae_decoder import load_rae_decoder

    dec_cfg, dec_vars = load_rae_decoder(decoder_dir)
    return PlanningScore(LpipsScore(dec_cfg), {"decoder": dec_vars, "lpips": lpips_params(pixel_weights)},
                         functools.partial(goal_images, size=size))


class PlanningRun(NamedTuple):
    """Per-problem results: ``metrics`` (``trajectory_metrics`` + the planner's ``score``, each ``[M]``),
    the plans ``trajectory [M, H, 2]`` and the logged ``truth [M, H, 2]``, the problems ``starts [M, 2]``."""

    metrics: dict[str, np.ndarray]
    trajectory: np.ndarray
    truth: np.ndarray
    starts: np.ndarray
    # compare_planners: each baseline's per-problem metrics and paths, {name: {metric: [M], "trajectory": [M, H, 2]}}
    baselines: dict | None = None


def _starts(trajectories, cfg, context, every, max_problems, starts=None):
    if starts is None:
        starts = planning_starts([len(tr) for tr in trajectories], cfg.horizon, context, every)
    return np.asarray(starts)[:max_problems]


def load_problem_trajectories(data_root, dataset: str, problems, *, cache, spacing: float | None = None):
    """The trajectories a ``planning.problems.ProblemList`` names (its ``names`` order), poses from
    ``data_root`` and tokens from the token cache ``cache`` (memory maps, stored dtype), whether or
    not the split's ``traj_names.txt`` lists them (the authors load them by name). Names without a
    trajectory folder are one error listing them."""
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.token_cache import TokenCache
    from rae_nwm_jax.eval.trajectories import Trajectory

    missing = [n for n in problems.names if not (Path(data_root) / dataset / n / nwm_format.TRAJ_DATA).is_file()]
    if missing:
        raise InvalidInputError(f"{problems.source}: {len(missing)} listed trajectories have no "
                                f"{nwm_format.TRAJ_DATA} under {Path(data_root) / dataset}: "
                                f"{missing[:5]}{' ...' if len(missing) > 5 else ''}")
    store, spacing = TokenCache(cache, out_dtype=None), nwm_format.spacing_for(dataset, spacing)
    out = []
    for name in problems.names:
        tr = nwm_format.load_trajectory(data_root, dataset, name)
        store.check(tr)
        out.append(Trajectory(name, store.tokens(dataset, name), tr.positions, tr.yaws, spacing, tr.path))
    return out


def evaluate_planning(variables, trajectories, *, rollout_fn, cfg, prior: ts.ControlPointPrior, key,
                      context: int = 4, every: int = 8, batch_size: int = 8, max_problems: int | None = None,
                      mesh=None, starts=None, score: PlanningScore | None = None, journal=None,
                      progress: bool = True) -> PlanningRun:
    """CEM-plan every problem of ``trajectories`` (or the problems ``starts [M, 2]`` of (trajectory, t))
    toward the frame ``cfg.horizon`` ahead.

    Problems go through ``planning.cem.plan_sharded`` in batches of ``batch_size`` (the last batch
    padded, so the planner compiles once); batch ``i`` uses ``fold_in(key, i)``. ``score``: a CEM
    score other than the DINO distance (e.g. :func:`lpips_planning_score`). ``journal``: an
    ``eval.journal.Journal`` that keeps each finished batch on disk (and gives back the batches a
    stopped run with the same settings finished).
    """
    from rae_nwm_jax.planning.cem import plan_sharded

    starts = _starts(trajectories, cfg, context, every, max_problems, starts)
    mu0, sigma0 = prior.arrays(cfg.num_control_points)
    out: dict[str, list] = {}
    batches = list(enumerate(range(0, len(starts), batch_size)))
    for i, b in tqdm(batches, desc="plan", unit="batch", disable=not progress or len(batches) < 2,
                     dynamic_ncols=True):
        idx = starts[b:b + batch_size]
        m = len(idx)
        metrics = journal.get(f"batch {i}") if journal is not None else None
        if metrics is None:
            padded = np.concatenate([idx, np.repeat(idx[-1:], batch_size - m, axis=0)])
            ctx, goal, gt, gt_yaw = planning_batch(trajectories, padded, cfg.horizon, context)
            scoring = {} if score is None else {
                "score_fn": score.fn, "score_variables": score.variables,
                "score_inputs": None if score.inputs is None else score.inputs(trajectories, padded, cfg.horizon)}
            res = plan_sharded(variables, ctx, goal, mu0, sigma0, jax.random.fold_in(key, i),
                               rollout_fn=rollout_fn, cfg=cfg, mesh=mesh, **scoring)
            metrics = trajectory_metrics(res.trajectory, gt, res.final_yaw, gt_yaw)
            metrics |= {"score": np.asarray(res.score), "trajectory": np.asarray(res.trajectory), "truth": gt}
            metrics = {name: np.asarray(v)[:m] for name, v in metrics.items()}
            if journal is not None:
                journal.put(f"batch {i}", metrics)
        for name, v in metrics.items():
            out.setdefault(name, []).append(v)
    out = {name: np.concatenate(v) for name, v in out.items()}
    # Metres from each problem's own trajectory spacing, after the journal (whose batches hold the
    # waypoint-unit metrics only).
    out = in_metres(out, np.asarray([trajectories[j].spacing for j, _ in starts], np.float64))
    return PlanningRun(out, out.pop("trajectory"), out.pop("truth"), starts)


@functools.partial(jax.jit, static_argnames=("horizon", "motion"))
def prior_sample_plans(key, mu0, sigma0, *, horizon: int, motion=None):
    """One candidate per problem drawn from the CEM prior, expanded like a CEM candidate (with the
    planner's motion prior ``motion``, if any).

    ``mu0, sigma0 [N, P, 3]`` -> ``(trajectory [N, H, 2], final_yaw [N])`` in the planner's units.
    With ``sigma0 = 0`` this is the prior's mean candidate.
    """
    ctrl = mu0 + sigma0 * jax.random.normal(key, mu0.shape, mu0.dtype)
    acts = jax.vmap(functools.partial(ts.candidate_actions, horizon=horizon, motion=motion))(ctrl)
    return ts.predicted_trajectory(acts), acts[..., 2].sum(-1)


def planning_baselines(trajectories, cfg, prior: ts.ControlPointPrior, key, *, context: int = 4, every: int = 8,
                       max_problems: int | None = None, starts=None) -> dict[str, dict[str, np.ndarray]]:
    """World-model-free plans on the problems of :func:`evaluate_planning`, scored the same way.

    "random (prior sample)": one draw from the CEM prior per problem (what CEM starts from);
    "prior mean": the prior's mean candidate. Returns ``{name: {metric: [M], "trajectory": [M, H, 2]}}``
    (the metrics in waypoint units and metres, as :func:`evaluate_planning`'s).
    """
    starts = _starts(trajectories, cfg, context, every, max_problems, starts)
    _, _, gt, gt_yaw = planning_batch(trajectories, starts, cfg.horizon, context)
    spacing = np.asarray([trajectories[j].spacing for j, _ in starts], np.float64)
    mu, sigma = (jnp.broadcast_to(a, (len(starts), *a.shape)) for a in prior.arrays(cfg.num_control_points))
    out = {}
    for name, sig in (("random (prior sample)", sigma), ("prior mean", jnp.zeros_like(sigma))):
        xy, yaw = prior_sample_plans(key, mu, sig, horizon=cfg.horizon, motion=cfg.motion_prior)
        out[name] = {**in_metres(trajectory_metrics(xy, gt, yaw, gt_yaw), spacing), "trajectory": np.asarray(xy)}
    return out


def baseline_metrics(baseline: dict) -> dict[str, np.ndarray]:
    """A :func:`planning_baselines` entry without its paths: the per-problem metrics only."""
    return {k: a for k, a in baseline.items() if k != "trajectory"}


def compare_planners(variables, trajectories, *, rollout_fn, cfg, prior: ts.ControlPointPrior, key,
                     label: str = "CEM + world model", context: int = 4, every: int = 8, batch_size: int = 8,
                     max_problems: int | None = None, mesh=None, starts=None, score: PlanningScore | None = None, journal=None
                     ) -> tuple[dict[str, dict[str, float]], PlanningRun]:
    """CEM with the world model (key ``fold_in(key, 0)``) and both baselines (``fold_in(key, 1)``) on
    the same problems: table rows ``{planner: mean metrics}`` (baselines have no score: NaN) and the
    world model's :class:`PlanningRun`. ``journal``: as :func:`evaluate_planning`'s."""
    run = evaluate_planning(variables, trajectories, rollout_fn=rollout_fn, cfg=cfg, prior=prior,
                            key=jax.random.fold_in(key, 0), context=context, every=every, batch_size=batch_size,
                            max_problems=max_problems, mesh=mesh, starts=starts, score=score, journal=journal)
    rows = {label: summarize(run.metrics)}
    base = planning_baselines(trajectories, cfg, prior, jax.random.fold_in(key, 1), context=context, every=every,
                              max_problems=max_problems, starts=starts)
    rows |= {name: {**summarize(baseline_metrics(v)), "score": float("nan")} for name, v in base.items()}
    return rows, run._replace(baselines=base)


def plans_figure(run: PlanningRun, *, problems=4, baselines: dict | None = None):
    """Plans next to the logged trajectories (start pose at the origin, the goal marked):
    ``problems`` is a count (the first ones) or a list of problem indices; ``baselines`` maps a
    name to ``[N, H, 2]`` paths drawn beside the plan (e.g. the prior mean's)."""
    idx = list(range(min(problems, len(run.starts)))) if isinstance(problems, int) else list(problems)
    fig, axes = plots.figure(1, len(idx), figsize=(3 * len(idx), 3), squeeze=False)
    for ax, i in zip(axes[0], idx):
        paths = [(run.truth[i], "k.-", "logged"), (run.trajectory[i], "o-", "CEM plan")]
        paths += [(np.asarray(b)[i], "--", name) for name, b in (baselines or {}).items()]
        for xy, style, label in paths:
            xy = np.concatenate([[[0.0, 0.0]], np.asarray(xy)])
            ax.plot(xy[:, 1], xy[:, 0], style, ms=3, label=label)
        goal = np.asarray(run.truth[i])[-1]
        ax.plot([0], [0], "ks", ms=5, label="start")
        ax.plot([goal[1]], [goal[0]], "r*", ms=10, label="goal")
        ax.set_aspect("equal", "datalim"), ax.invert_xaxis(), ax.grid(alpha=0.3)
        j, t = run.starts[i]
        ax.set_title(f"problem {i}: trajectory {j}, t={t}", fontsize=8)
        ax.set_xlabel("left (spacings)"), ax.set_ylabel("forward (spacings)")
    axes[0, 0].legend(fontsize=7)
    fig.suptitle("Planned vs logged trajectories (start frame at the origin)", fontsize=9)
    fig.tight_layout()
    return fig


def plot_plans(path, run: PlanningRun, *, problems: int = 4) -> Path:
    """:func:`plans_figure` of the first ``problems`` plans (with the prior mean's path when the run
    has its baselines), saved to a PNG."""
    base = {"prior mean": run.baselines["prior mean"]["trajectory"]} if run.baselines else None
    return plots.save(plans_figure(run, problems=problems, baselines=base), path)


def per_problem(run: PlanningRun, label: str = "CEM + world model") -> dict:
    """JSON-able per-problem results: ``{"problems": [[trajectory, t], ...], planner: {metric: [M]}}``."""
    out = {"problems": np.asarray(run.starts).tolist(), label: {k: np.asarray(v).tolist() for k, v in run.metrics.items()}}
    for name, v in (run.baselines or {}).items():
        out[name] = {k: np.asarray(a).tolist() for k, a in baseline_metrics(v).items()}
    return out


def write_planning_report(rows: dict[str, dict[str, float]], out_dir, *, title: str = "Planning (CEM)",
                          run: PlanningRun | None = None, meta: dict | None = None,
                          spacing: float | None = None) -> dict[str, Path]:
    """``plan_metrics.{json,md}`` (one row per planner or dataset) and, with ``run``, ``plans.png``.
    ``spacing``: the dataset's metres per waypoint unit, stated in the report (and as ``"spacing"`` in
    the JSON) beside the metre columns of ``rows`` (:func:`in_metres`)."""
    intro, results = METRICS_NOTE, {"metrics": rows, **(meta or {})}
    if spacing is not None:
        intro += (f" ate_m, rpe_m, final_pos_err_m: the same distances in metres, at the dataset's waypoint "
                  f"spacing of {spacing:g} m per unit.")
        results["spacing"] = spacing
    paths = plots.write_report(out_dir, "plan_metrics", results, rows, title=title, intro=intro,
                               first_col="planner")
    if run is not None:
        paths["plans"] = plot_plans(Path(out_dir) / "plans.png", run)
    return paths
