"""Few-step samplers on a trained world model, measured against the logged future (issue 22).

Command (from the repository root), on a finished demo::

    .venv/bin/python bench/bench_solvers.py --demo demo_out
    .venv/bin/python bench/bench_solvers.py --demo demo_out --configs euler:49 euler:8 ab2:8 --seeds 0 1 2
    .venv/bin/python bench/bench_solvers.py --demo demo_out --checkpoint student --label "student " \
        --configs euler:1 euler:2 euler:4

For each sampler configuration (``method:steps[:shift]``; evaluations per prediction = steps, Heun
2x; ``shift`` overrides the time-grid shift, default ``sqrt(L * D / 4096)``, for a grid search) and
seed: the open-loop DINO distance to the logged frames on the demo's own windows and horizons
(``eval.open_loop.evaluate_prediction`` with the settings of ``demo_out/eval/jobs.json``), and,
unless ``--no-planning``, CEM planning ATE on the demo's problems (its ``PlanJob``: prior, CEM
settings) with the wall time of one planning call. Mean and 95 % t-interval over seeds; "vs 49" is
the relative difference of the seed means to the reference (Euler, 49 steps). Prints a table and a
``BENCH_SOLVERS {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time

import numpy as np

import common

T95 = {2: 12.706, 3: 4.303, 4: 3.182, 5: 2.776}  # two-sided 95 % t quantiles by sample count


def interval(xs) -> tuple[float, float]:
    xs = np.asarray(xs, np.float64)
    if len(xs) < 2:
        return float(xs.mean()), float("nan")
    return float(xs.mean()), T95.get(len(xs), 1.96) * float(xs.std(ddof=1)) / math.sqrt(len(xs))


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True, help="a finished `rae-nwm demo` output folder")
    ap.add_argument("--configs", nargs="+", default=["euler:49", "euler:4", "euler:8", "heun:4", "ab2:4", "ab2:8",
                                                      "dpm2m:4", "dpm2m:8"])  # fmt: skip
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--no-planning", action="store_true")
    ap.add_argument("--checkpoint", default=None, help="evaluate this world model (e.g. a distilled student) "
                                                       "instead of the demo's; name it with --label")
    ap.add_argument("--label", default="", help="prefix of the table's sampler names")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.eval import open_loop as ol
    from rae_nwm_jax.eval.planning import evaluate_planning
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.eval.trajectory_metrics import summarize
    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.options import job_from_dict
    from rae_nwm_jax.planning import WorldModelRollout, get_prior
    from rae_nwm_jax.runners.evaluate import EvalJob, PlanJob

    m = common.machine({"demo": args.demo})
    common.print_machine(m)
    jobs = json.loads(open(f"{args.demo}/eval/jobs.json").read())
    ev, pj = job_from_dict(EvalJob, jobs["eval"]), job_from_dict(PlanJob, jobs["plan"])
    wm = load_world_model(args.checkpoint or ev.checkpoint)
    trajs = load_trajectories(ev.data, ev.dataset, ev.split, cache=ev.cache)
    prior = get_prior(pj.prior)
    rows = {}
    for spec in args.configs:
        method, steps, *shift = spec.split(":")  # method:steps[:shift] (default shift: from the token shape)
        sampler = SamplerConfig(method, int(steps), float(shift[0]) if shift else None)
        cfg = dataclasses.replace(ev.prediction, context=wm.cfg.context, sampler=sampler)
        per_seed = {"dino": [], "ate": [], "plan_s": []}
        for seed in args.seeds:
            res = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajs, jax.random.key(seed), cfg)
            per_seed["dino"].append({k: v["dino (tokens)"] for k, v in ol.prediction_rows(res).items()})
            if not args.no_planning:
                rollout_fn = WorldModelRollout(wm.apply_fn, sampler)
                kw = dict(rollout_fn=rollout_fn, cfg=pj.cem, prior=prior, context=wm.cfg.context, every=pj.every,
                          batch_size=pj.batch, max_problems=pj.max_problems)  # fmt: skip
                evaluate_planning(wm.variables, trajs, key=jax.random.key(seed), **kw)  # compile once
                t = time.perf_counter()
                run = evaluate_planning(wm.variables, trajs, key=jax.random.fold_in(jax.random.key(seed), 0), **kw)
                per_seed["plan_s"].append((time.perf_counter() - t) / math.ceil(len(run.starts) / pj.batch))
                per_seed["ate"].append(summarize(run.metrics)["ate"])
        horizons = list(per_seed["dino"][0])
        spec = args.label + spec
        rows[spec] = {"evaluations": sampler.num_evaluations,
                      "dino": {h: interval([d[h] for d in per_seed["dino"]]) for h in horizons},
                      **({"ate": interval(per_seed["ate"]), "plan_call_s": float(np.median(per_seed["plan_s"]))}
                         if per_seed["ate"] else {}), "per_seed": per_seed}  # fmt: skip
        print(f"  done {spec}", flush=True)
    ref = rows.get("euler:49")
    horizons = list(next(iter(rows.values()))["dino"])
    print(f"\nDINO distance to the logged frames (token space), mean +- 95 % interval over seeds {args.seeds};"
          " (rel): seed-mean difference to euler:49\n")
    print("| sampler | evals | " + " | ".join(horizons) + (" | planning ATE | one planning call s |"
                                                          if not args.no_planning else " |"))
    print("|---" * (2 + len(horizons) + (2 if not args.no_planning else 0)) + "|")
    for spec, r in rows.items():
        cells = []
        for h in horizons:
            mu, hw = r["dino"][h]
            rel = f" ({100 * (mu / ref['dino'][h][0] - 1):+.1f} %)" if ref and spec != "euler:49" else ""
            cells.append(f"{mu:.3f} +- {hw:.3f}{rel}")
        if "ate" in r:
            cells += [f"{r['ate'][0]:.3f} +- {r['ate'][1]:.3f}", f"{r['plan_call_s']:.2f}"]
        print(f"| {spec} | {r['evaluations']} | " + " | ".join(cells) + " |")
    print("BENCH_SOLVERS " + json.dumps({"machine": m, "args": vars(args), "rows": rows}, default=float))


if __name__ == "__main__":
    main()
