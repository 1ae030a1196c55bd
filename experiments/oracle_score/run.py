"""Is the world model or the score what keeps the demo's CEM from beating the prior mean on ATE?

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.oracle_score.run --demo demo_out [--seeds 0 1 2] [--samples 64]

The demo's planning-score diagnosis (``eval.planning_diagnostics.score_informativeness``: prior
samples per planning problem, each scored as CEM scores it, against its ATE and final yaw error) is
run twice on the same draws: with the demo's flow model as CEM's world model (seed s's), and with an
**oracle**: MiniWorld itself drives each candidate's per-step actions from the problem's logged
start pose (halting at walls, as the navigation episodes move; the held-out trajectory's layout
rebuilt from its reset seed) and renders the view at the end, the demo's random encoder encodes it,
and the score is its DINO distance to the goal frame's cached tokens: a perfect world model under
the same score. Then CEM plans every problem with each (``--cem`` settings), against the prior mean. If the oracle's
score orders candidates by ATE no better than the world model's, the limit is the score (a goal
view seen through the random encoder), not the world model. The logged actions' oracle score (the
render at the logged end pose against the logged goal frame, which differ only by the JPEG round
trip) checks the poses. Prints tables and one ``BENCH_ORACLE_SCORE {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from experiments import common
from rae_nwm_jax.eval.oracle import oracle_for_problems


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--samples", type=int, default=64, help="prior samples per problem for the diagnosis")
    ap.add_argument("--cem", nargs="+", default=["demo"],
                    help="CEM settings SAMPLES:ELITES:ITERATIONS to plan with ('demo': the demo's own)")
    ap.add_argument("--no-world-model-cem", action="store_true", help="plan with the oracle only")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_encoder, load_world_model
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.eval import planning as pl
    from rae_nwm_jax.eval.planning_diagnostics import score_informativeness
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import WorldModelRollout, get_prior

    demo = Path(args.demo)
    m, ev, pj, seeds0 = common.start_demo_bench(demo, single_thread=False)
    d = common.demo_settings(demo)
    trajs = load_trajectories(pj.data, pj.dataset, pj.split, cache=pj.cache)
    prior = get_prior(pj.prior)
    encoder = load_encoder(str(demo / "encoder" / "dinov2"), image_size=d["image_size"])
    models = {s: load_world_model(demo / training_stage("flow", s, seeds0)) for s in args.seeds}
    context = models[args.seeds[0]].cfg.context
    starts, oracle_score, oracle_rollout = oracle_for_problems(
        trajs, horizon=pj.cem.horizon, context=context, every=pj.every, encode=encoder.encode, env_name=d["env"],
        render=d["render"], image_size=d["image_size"])[1:]
    settings = {}
    for spec in args.cem:
        if spec == "demo":
            settings[f"{pj.cem.num_samples}:{pj.cem.num_elites}:{pj.cem.opt_steps}"] = pj.cem
        else:
            n, k, i = (int(x) for x in spec.split(":"))
            settings[spec] = dataclasses.replace(pj.cem, num_samples=n, num_elites=k, opt_steps=i)
    diag, plans = {}, {}
    for s in args.seeds:
        wm = models[s]
        rollout = WorldModelRollout(wm.apply_fn, wm.sampler_for(pj.sampler, pj.sampler_steps))
        for name, scorer in (("world model", None), ("oracle (MiniWorld view)", oracle_score)):
            t0 = time.perf_counter()
            res = score_informativeness(wm.variables, trajs, rollout_fn=rollout, scorer=scorer, cfg=pj.cem,
                                        prior=prior, key=jax.random.key(s), context=context, every=pj.every,
                                        samples=args.samples, top=pj.cem.num_elites)
            diag.setdefault(name, {})[s] = {**res["mean"], "seconds": time.perf_counter() - t0}
        for label, cem in settings.items():
            # rollout stride 1: the oracle drives each candidate's own steps (CEM's world model gets them
            # summed over rollout_stride, an approximation a simulator need not make)
            planners = [("oracle (MiniWorld view)", oracle_rollout, None, dataclasses.replace(cem, rollout_stride=1))]
            if not args.no_world_model_cem:
                planners.insert(0, ("world model", rollout, wm.variables, cem))
            for name, fn, variables, cfg in planners:
                t0 = time.perf_counter()
                _, run = pl.compare_planners(variables, trajs, rollout_fn=fn, cfg=cfg, prior=prior,
                                             key=jax.random.key(s), context=context, every=pj.every, starts=starts)
                plans.setdefault(label, {}).setdefault(name, {})[s] = {
                    "cem": {k: np.asarray(v) for k, v in run.metrics.items()},
                    **{b: pl.baseline_metrics(v) for b, v in run.baselines.items()},
                    "seconds": time.perf_counter() - t0}

    keys = ("rho_ate", "rho_yaw", "top_ate", "random_ate", "top_yaw", "random_yaw", "better_than_logged",
            "logged_score", "candidate_score")
    print(f"\n{len(starts)} problems, {args.samples} prior samples each, top {pj.cem.num_elites}; seeds {args.seeds} "
          "(mean +- 95 % t-interval over seeds)\n")
    print("| score | " + " | ".join(keys) + " |\n|---|" + "---|" * len(keys))
    for name, by_seed in diag.items():
        cells = []
        for k in keys:
            mean, half = common.t_interval([r[k] for r in by_seed.values()])
            cells.append(f"{mean:.3f}" + (f" +- {half:.3f}" if len(by_seed) > 1 else ""))
        print(f"| {name} | " + " | ".join(cells) + " |")

    claims, means = {}, {}
    for label, by_name in plans.items():
        def per(name, row, metric):
            return np.stack([np.asarray(by_name[name][s][row][metric]) for s in args.seeds])

        for metric in ("ate", "final_yaw_err"):
            for name in by_name:
                claims[f"{label} CEM + {name} - prior mean ({metric})"] = paired(per(name, "cem", metric),
                                                                                per(name, "prior mean", metric))
            if len(by_name) == 2:
                claims[f"{label} CEM + oracle - CEM + world model ({metric})"] = paired(
                    per("oracle (MiniWorld view)", "cem", metric), per("world model", "cem", metric))
        means[label] = {name: {k: float(np.mean(per(name, "cem", k))) for k in ("ate", "final_yaw_err", "score")}
                        for name in by_name}
        means[label]["prior mean"] = {k: float(np.mean(per(next(iter(by_name)), "prior mean", k)))
                                      for k in ("ate", "final_yaw_err")}
    print("\nCEM, SAMPLES:ELITES:ITERATIONS (paired over problems, seeds averaged, 95 % t-interval):\n")
    print("| comparison | difference [95 % interval] | verdict |\n|---|---|---|")
    for name, c in claims.items():
        print(f"| {name} | {fmt(c)} | {c['verdict']} |")
    print("\nmeans (score: the planner's own score of its plan):")
    for label, rows in means.items():
        print(f"  {label}: " + "; ".join(f"{n} " + ", ".join(f"{k} {v:.3f}" for k, v in r.items())
                                        for n, r in rows.items()))
    print("BENCH_ORACLE_SCORE " + json.dumps({"machine": m, "args": vars(args), "diagnosis": diag, "claims": claims,
                                             "means": means,
                                             "seconds": {lab: {n: {s: r["seconds"] for s, r in by.items()}
                                                               for n, by in v.items()} for lab, v in plans.items()}},
                                            default=float))


if __name__ == "__main__":
    main()
