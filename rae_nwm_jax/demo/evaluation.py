"""The demo's evaluation stage: the ``eval``, ``plan`` and ``navigate`` runners on its two models."""

from __future__ import annotations

import dataclasses
import shutil
import time
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rae_nwm_jax.demo.report import open_loop_rows, plot_losses, plot_open_loop
from rae_nwm_jax.eval import plots
from rae_nwm_jax.demo.claims import claims_of, navigation_claims
from rae_nwm_jax.demo.stages import CEM, FLOW, ORACLE, REG, Stage, progress

# Part of the eval stage's inputs: raise it whenever what the evaluation measures changes, so that a
# finished evaluation of an earlier definition is redone instead of reused.
EVAL_VERSION = 5


def rollout_strip(path: Path, data: Stage, tokens: Stage, flow_dir: Path, d: dict, key) -> Path:
    """Predicted vs true frames for one held-out rollout (``eval.strips.rollout_strip``), the logged
    frame nearest to each prediction retrieved from the same trajectory."""
    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.data.miniworld import DATASET
    from rae_nwm_jax.eval import strips
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.flow.samplers import SamplerConfig

    flow = load_world_model(flow_dir)
    tr = load_trajectories(data.dir, DATASET, "test", cache=tokens.dir / "cache", max_trajectories=1)[0]
    steps = d["rollout_steps"]
    fig, _ = strips.rollout_strip(flow, tr, steps, key, SamplerConfig("euler", d["sampler_steps"]), pool=[tr],
                                  panels=steps)
    return plots.save(fig, path, dpi=90)



class SamplerChoice(NamedTuple):
    """The ODE sampler a demo model is evaluated, planned and diagnosed with (``steps`` None: the
    model's recorded one)."""

    method: str
    steps: int | None

def diagnose_scores(d: dict, data: Stage, tokens: Stage, encoder_dir: Path, prior, cem, models: dict,
                    seed: int) -> dict:
    """``eval.planning_diagnostics.score_informativeness`` of each world model on the planning problems,
    and with ``demo.diagnosis_oracle`` of MiniWorld itself (``eval.oracle``: the view each candidate's
    actions really lead to, through the same encoder and score) on the same prior draws."""
    import jax

    from rae_nwm_jax.api import load_encoder, load_world_model
    from rae_nwm_jax.data.miniworld import DATASET
    from rae_nwm_jax.eval.oracle import oracle_for_problems
    from rae_nwm_jax.eval.planning_diagnostics import score_informativeness
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import WorldModelRollout

    trajs = load_trajectories(data.dir, DATASET, "test", cache=tokens.dir / "cache")
    out, context = {}, 1
    for name, (st, sampler) in models.items():
        wm = load_world_model(st.dir)
        context = wm.cfg.context
        rollout_fn = WorldModelRollout(wm.apply_fn, wm.sampler_for(sampler.method, sampler.steps))
        out[name] = score_informativeness(wm.variables, trajs, rollout_fn=rollout_fn, cfg=cem, prior=prior,
                                          key=jax.random.key(seed), context=context, every=d["plan_every"],
                                          samples=d["diagnosis_samples"], top=cem.num_elites)
    if d["diagnosis_oracle"]:
        encoder = load_encoder(str(encoder_dir), image_size=d["image_size"])
        oracle = oracle_for_problems(trajs, horizon=cem.horizon, context=context, every=d["plan_every"],
                                     encode=encoder.encode, env_name=d["env"], render=d["render"],
                                     image_size=d["image_size"])
        try:
            out[ORACLE] = score_informativeness(None, trajs, rollout_fn=None, cfg=cem, prior=prior,
                                                key=jax.random.key(seed), context=context, every=d["plan_every"],
                                                samples=d["diagnosis_samples"], top=cem.num_elites,
                                                scorer=oracle.score)
        finally:
            oracle.views.close()
    return out


def navigation_settings(d: dict):
    """The demo's navigation episodes and CEM (``NavConfig``, ``CEMConfig``) from its ``demo`` config."""
    from rae_nwm_jax.eval.navigation import NavConfig
    from rae_nwm_jax.planning import CEMConfig

    nav = NavConfig(env=d["nav_env"], episodes=d["nav_episodes"], seed=10_000, max_steps=d["nav_max_steps"],
                    min_goal_dist=d["nav_min_goal_dist"], max_goal_dist=d["nav_max_goal_dist"],
                    goal_heading=d["nav_goal_heading"], goal_clearance=d["nav_clearance"],
                    start_clearance=d["nav_clearance"], stop_distance=d["nav_stop_distance"],
                    greedy_turn=d["nav_greedy_turn"], width=d["render"][0], height=d["render"][1],
                    image_size=d["image_size"])
    cem = CEMConfig(num_samples=d["nav_samples"], horizon=d["plan_horizon"], opt_steps=d["nav_iterations"],
                    num_elites=d["nav_elites"], rollout_stride=d["plan_stride"])
    return nav, cem


def evaluate(ev: Stage, d: dict, data: Stage, tokens: Stage, encoder_dir: Path, flows: dict, regs: dict):
    """The ``eval``, ``plan`` and ``navigate`` runners on the demo's models; returns the metrics,
    the figures (file names under ``ev.dir``) and the seconds each part took."""
    import jax

    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.miniworld import DATASET
    from rae_nwm_jax.eval.open_loop import PredictionConfig
    from rae_nwm_jax.planning import CEMConfig, fit_prior
    from rae_nwm_jax.runners.evaluate import EvalJob, PlanJob, run_eval, run_plan
    from rae_nwm_jax.runners.navigate import NavigateJob, run_navigate
    from rae_nwm_jax.runners.notebook import write_demo_jobs

    timings = {}

    def timed(name, fn, *args):
        t0 = time.perf_counter()
        res = fn(*args)
        timings[name] = time.perf_counter() - t0
        return res

    # Planning's CEM prior: fitted per control point to the training split's windows of plan_horizon steps
    # (planning.fit_prior); navigation's: one spread at every point (per_point=False), whose first step,
    # the only one a closed loop executes, is as free to turn as the last. Why: docs/results.md#cem-prior.
    train, spacing = nwm_format.load_split(data.dir, DATASET, "train"), nwm_format.spacing_for(DATASET)
    prior = fit_prior(train, spacing, horizon=d["plan_horizon"])
    prior_file = str(prior.save(ev.dir / "prior.json"))
    nav_prior_file = str(fit_prior(train, spacing, per_point=False).save(ev.dir / "nav_prior.json"))
    split = {"data": str(data.dir), "dataset": DATASET, "cache": str(tokens.dir / "cache")}
    seeds = tuple(d["seeds"])
    horizons = tuple(d["eval_horizons"])
    # The authors' window rule (the same windows for every horizon) with the demo's shorter horizons;
    # every window's distance is kept for the paired intervals.
    pred = PredictionConfig(horizons=horizons, rollout_lengths=(d["rollout_steps"],), stride=4,
                            window_frames=max(*horizons, d["rollout_steps"]), max_windows=d["eval_windows"],
                            batch_size=8, per_window=True)
    # Seed s: the models trained with seed s, evaluated with seed s (the sampler's and CEM's draws).
    # (method, steps) of each model's sampler, for every job and the diagnosis alike (None: the model's own)
    models = {FLOW: (flows, SamplerChoice("euler", d["sampler_steps"])), REG: (regs, SamplerChoice("dino_reg", None))}
    ol_seeds, plans, jobs = {FLOW: {}, REG: {}}, {FLOW: {}, REG: {}}, {}
    cem = CEMConfig(num_samples=d["plan_samples"], horizon=d["plan_horizon"], opt_steps=d["plan_iterations"],
                    num_elites=d["plan_elites"], rollout_stride=d["plan_stride"])
    for s in seeds:
        for name, (by_seed, sampler) in models.items():
            st = by_seed[s]
            progress(f"open-loop evaluation and CEM planning: {name}, seed {s}")
            job = EvalJob(checkpoint=str(st.dir), out=str(ev.dir / "open_loop" / st.name), prediction=pred,
                          seed=s, sampler=sampler.method, sampler_steps=sampler.steps, **split)
            ol_seeds[name][s] = timed(f"open-loop eval ({name}, seed {s})", run_eval, job).results
            jobs.setdefault("eval", dataclasses.asdict(job))  # the first seed's flow model: the notebook reruns it
            sub = "planning" if (name, s) == (FLOW, seeds[0]) else f"planning_{st.name}"
            job = PlanJob(checkpoint=str(st.dir), out=str(ev.dir / sub), prior=prior_file, cem=cem,
                          sampler=sampler.method, sampler_steps=sampler.steps, every=d["plan_every"],
                          batch=8, max_problems=d["plan_problems"], seed=s, problems="all", **split)
            jobs.setdefault("plan", dataclasses.asdict(job))
            plans[name][s] = timed(f"planning ({name}, seed {s})", run_plan, job).results
    ol = {name: by[seeds[0]] for name, by in ol_seeds.items()}
    flow, reg = flows[seeds[0]], regs[seeds[0]]
    figures = {"open_loop": plot_open_loop(ev.dir / "dino_vs_horizon.png", ol).name,
               "rollout_strip": timed("rollout strip", rollout_strip, ev.dir / "rollout_strip.png", data, tokens,
                                      flow.dir, d, jax.random.key(seeds[0])).name,
               "loss": plot_losses(ev.dir / "loss_curve.png", {"RAE-NWM (flow matching)": flow.dir,
                                                               "DINO-Reg": reg.dir}).name}
    first = {name: (by_seed[seeds[0]], sampler) for name, (by_seed, sampler) in models.items()}
    # The exact runner jobs, so notebooks/evaluate_checkpoint.ipynb reproduces this report's numbers; paths
    # relative to the demo folder, so a copied one's jobs point into the copy.
    write_demo_jobs(ev.dir / "jobs.json", jobs, ev.dir.parent)
    shutil.copy(ev.dir / "planning" / "plans.png", ev.dir / "plans.png")
    figures["plans"] = "plans.png"
    nav_cfg, nav_cem = navigation_settings(d)
    nav = {}  # seed s: the same episodes, seed s's flow model, the policies' draws from seed s
    for s in seeds:
        progress(f"closed-loop navigation: {d['nav_episodes']} episodes, seed {s}")
        sub = "navigation" if s == seeds[0] else f"navigation_{flows[s].name}"
        nav[s] = timed(f"navigation (seed {s})", run_navigate, NavigateJob(
            checkpoint=str(flows[s].dir), encoder=str(encoder_dir), out=str(ev.dir / sub), nav=nav_cfg,
            prior=nav_prior_file, cem=nav_cem, sampler_steps=d["nav_sampler_steps"], draw_seed=s)).results
    shutil.copy(ev.dir / "navigation" / "navigation_strip.png", ev.dir / "navigation_strip.png")
    figures["navigation"] = "navigation_strip.png"
    # The diagnosis runs after every navigation: its oracle renders MiniWorld on a worker thread, and each
    # seed's navigation must equal `rae-nwm navigate` run alone on that seed's model
    # (docs/results.md#navigation-episodes).
    diagnosis = (timed("planning score diagnosis", diagnose_scores, d, data, tokens, encoder_dir, prior, cem, first,
                       seeds[0]) if d["diagnosis_samples"] else {})
    table = open_loop_rows(ol)
    rows = plans[FLOW][seeds[0]]["metrics"]
    metrics = {
        "open_loop": ol, "open_loop_table": table, "planning": rows,
        "navigation": {name: {k: float(np.mean([r["summary"][name][k] for r in nav.values()])) for k in row}
                       for name, row in nav[seeds[0]]["summary"].items()},  # the seeds' mean
        "navigation_seeds": {str(s): r["summary"] for s, r in nav.items()},
        "navigation_claims": navigation_claims({s: r["results"] for s, r in nav.items()}),
        "prior": plans[FLOW][seeds[0]]["prior"], "seeds": list(seeds),
        "planning_seeds": {name: {str(s): r["metrics"] for s, r in by.items()} for name, by in plans.items()},
        "claims": claims_of(ol_seeds, plans, seeds),
        "diagnosis": diagnosis,
        # Comparisons of the seed-0 means, without intervals (for scripts); the report's verdicts are the
        # claims'.
        "checks": {"beats_copy_last_everywhere": all(r[FLOW] < r["copy last frame"] for r in table.values()),
                   "beats_random_ate": rows[CEM]["ate"] < rows["random (prior sample)"]["ate"]},
    }
    return metrics, figures, timings
