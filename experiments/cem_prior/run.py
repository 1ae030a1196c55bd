"""Which CEM prior lets a heading-informative score find the path? One spread per control point or a fit.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.cem_prior.run --demo demo_out --out prior_sweep [--seeds 0 1 2] \
        [--models flow dino_reg] [--cem 48:3:2 96:12:2 ...]

Two priors over the curve sampler's 3 control points ``(dx, dy, b)``, both fitted to the demo's
training split (normalized units):

- ``uniform``: ``fit_prior(per_point=False)`` (the demo's planning prior before, and still its
  navigation prior): the forward mean and spread of one logged step at every control point, a
  lateral spread as large as the forward step, ``b`` spread 0.1 (the shape of the authors'
  per-dataset priors);
- ``per-point fit``: ``planning.fit_prior``: each logged 8-step window's increments in its start
  frame (the frame the authors' ATE sums a candidate's steps in) fitted by the 3 control points,
  mean and spread per point.

For each prior, on the demo's held-out planning problems (``eval/jobs.json``'s planning job):

1. **Heading oracle** (no world model, no images): CEM at the demo's budget whose score is the exact
   final-yaw error of a candidate (what the demo's score measures best,
   docs/results.md#oracle-world-models), three draw seeds: does knowing the heading move the plan's
   ATE below the prior mean's?
2. **The demo's planning job** with each seed's trained model (``--models``), only the prior
   changed: CEM - prior mean and CEM - random prior sample on ATE and final yaw error, paired over
   problems with each problem averaged over the seeds (``demo.claims.paired``, 95 % t-interval), and
   for two models CEM + flow - CEM + DINO-Reg.
3. ``--cem S:E:I ...``: the same planning comparisons with the per-point prior at other CEM settings
   (samples, elites, iterations), beside the demo's.

Prints tables and one ``BENCH_PRIOR {json}`` line. Reruns redo every job (minutes each).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from experiments import common


def heading_oracle(trajectories, prior, cem, seeds, every, context):
    """Per-problem ATE and final yaw error ``[S, M]`` of CEM scored by the exact final-yaw error, and of
    the prior mean ``[M]``, on the planning problems of ``trajectories`` (start every ``every`` frames,
    after ``context`` frames, as the planning job poses them for a model with that context)."""
    import jax
    import jax.numpy as jnp

    from rae_nwm_jax.eval.planning import planning_batch, planning_starts
    from rae_nwm_jax.eval.trajectory_metrics import trajectory_metrics
    from rae_nwm_jax.planning import trajectory_samplers as ts

    starts = planning_starts([len(tr) for tr in trajectories], cem.horizon, context=context, every=every)
    _, _, gt, gt_yaw = planning_batch(trajectories, starts, cem.horizon, context)
    expand = jax.jit(jax.vmap(jax.vmap(lambda c: ts.candidate_actions(c, cem.horizon))))
    mu0, sigma0 = prior.arrays(cem.num_control_points)
    m = len(starts)

    def metrics(ctrl):  # ctrl [M, P, 3] -> per-problem metrics of those plans
        acts = np.asarray(expand(jnp.asarray(ctrl[:, None], jnp.float32)))[:, 0]
        return trajectory_metrics(np.asarray(ts.predicted_trajectory(jnp.asarray(acts))), gt,
                                  acts[..., 2].sum(-1), gt_yaw)

    out = {"ate": [], "final_yaw_err": []}
    for s in seeds:
        rng = np.random.default_rng(s)
        mu, sigma = np.broadcast_to(mu0, (m, *mu0.shape)).copy(), np.broadcast_to(sigma0, (m, *mu0.shape)).copy()
        for _ in range(cem.opt_steps):
            ctrl = mu[:, None] + sigma[:, None] * rng.standard_normal((m, cem.num_samples, *mu0.shape))
            yaw = np.asarray(expand(jnp.asarray(ctrl, jnp.float32)))[..., 2].sum(-1)
            err = np.abs(np.angle(np.exp(1j * (yaw - gt_yaw[:, None]))))
            elites = np.take_along_axis(ctrl, np.argsort(err, axis=1)[:, :cem.num_elites, None, None], axis=1)
            mu, sigma = elites.mean(1), elites.std(1, ddof=1)
        for k, v in metrics(mu).items():
            if k in out:
                out[k].append(v)
    base = metrics(np.broadcast_to(mu0, (m, *mu0.shape)))
    return {k: np.stack(v) for k, v in out.items()}, {k: base[k] for k in out}


def plan_claims(pj, demo, out, tag, prior_path, models, seeds, seeds0, cem=None):
    """The demo's planning job with each seed's model, ``prior_path`` and ``cem`` (default the job's):
    the paired claims and the mean of each row."""
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import paired
    from rae_nwm_jax.runners.evaluate import run_plan

    cem = cem or pj.cem
    plans = {}
    for model in models:
        for s in seeds:
            run = demo / training_stage(model, s, seeds0)
            sampler = {"sampler": "dino_reg", "sampler_steps": None} if model == "dino_reg" else {}
            plans[model, s] = run_plan(dataclasses.replace(
                pj, checkpoint=str(run), prior=str(prior_path), cem=cem, **sampler,
                out=str(out / f"planning_{model}_seed{s}_{tag}"), seed=s)).results

    def per(model, row, metric):
        return np.stack([np.asarray(plans[model, s]["per_problem"][row][metric]) for s in seeds])

    claims = {}
    for metric in ("ate", "final_yaw_err"):
        for model in models:
            c = per(model, "CEM + world model", metric)
            claims[f"CEM + {model} - prior mean ({metric})"] = paired(c, per(model, "prior mean", metric))
            claims[f"CEM + {model} - random prior sample ({metric})"] = paired(
                c, per(model, "random (prior sample)", metric))
        if len(models) == 2:
            claims[f"CEM + flow - CEM + dino_reg ({metric})"] = paired(per("flow", "CEM + world model", metric),
                                                                        per("dino_reg", "CEM + world model", metric))
    claims["means"] = {f"{model} {row} ({metric})": float(per(model, row, metric).mean())
                       for model in models for row in ("CEM + world model", "prior mean", "random (prior sample)")
                       for metric in ("ate", "final_yaw_err")}
    return claims


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2])
    ap.add_argument("--models", nargs="+", default=["flow"], choices=["flow", "dino_reg"])
    ap.add_argument("--cem", nargs="*", default=[],
                    help="more CEM settings SAMPLES:ELITES:ITERATIONS, planned with the per-point prior only")
    args = ap.parse_args()

    m, _, pj, seeds0 = common.start_demo_bench(args.demo)
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.planning import fit_prior
    from rae_nwm_jax.train.checkpoint import trained_config

    demo, out = Path(args.demo), Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    train = nwm_format.load_split(pj.data, pj.dataset, "train")
    spacing = nwm_format.spacing_for(pj.dataset)
    priors = {"uniform": fit_prior(train, spacing, per_point=False),
              "per-point fit": fit_prior(train, spacing, horizon=pj.cem.horizon,
                                         num_control_points=pj.cem.num_control_points)}
    test = load_trajectories(pj.data, pj.dataset, "test", cache=pj.cache, dtype=None)
    context = trained_config(demo / training_stage("flow", seeds0[0], seeds0))["model"]["context"]

    rows, oracle = {}, {}
    for name, prior in priors.items():
        path = prior.save(out / f"prior_{name.replace(' ', '_')}.json")
        cem_o, base = heading_oracle(test, prior, pj.cem, args.seeds, pj.every, context)
        oracle[name] = {f"heading oracle - prior mean ({k})": paired(cem_o[k], np.broadcast_to(base[k], cem_o[k].shape))
                        for k in cem_o}
        oracle[name]["prior mean ATE"] = float(base["ate"].mean())
        claims = plan_claims(pj, demo, out, name.replace(' ', '_'), path, args.models, args.seeds, seeds0)
        rows[name] = claims

    print(f"\nseeds {args.seeds}; models {args.models}; CEM {pj.cem.num_samples}:{pj.cem.num_elites}:"
          f"{pj.cem.opt_steps}; priors (mu / sigma per control point):")
    for name, prior in priors.items():
        print(f"  {name}: mu {np.round(prior.arrays(3)[0], 5).tolist()} sigma {np.round(prior.arrays(3)[1], 5).tolist()}")
    print("\n| comparison | " + " | ".join(priors) + " |\n|---|" + "---|" * len(priors))
    for key in oracle["uniform"]:
        if key != "prior mean ATE":
            print(f"| {key} | " + " | ".join(f"{fmt(oracle[n][key])} {oracle[n][key]['verdict']}" for n in priors) + " |")
    print("| prior mean ATE | " + " | ".join(f"{oracle[n]['prior mean ATE']:.3f}" for n in priors) + " |")
    for key in rows["uniform"]:
        if key != "means":
            print(f"| {key} | " + " | ".join(f"{fmt(rows[n][key])} {rows[n][key]['verdict']}" for n in priors) + " |")
    for key in rows["uniform"]["means"]:
        print(f"| mean {key} | " + " | ".join(f"{rows[n]['means'][key]:.3f}" for n in priors) + " |")
    sweep = {}
    for spec in args.cem:
        n, e, it = (int(x) for x in spec.split(":"))
        cem = dataclasses.replace(pj.cem, num_samples=n, num_elites=e, opt_steps=it)  # validated again
        sweep[spec] = plan_claims(pj, demo, out, f"per-point_fit_{n}_{e}_{it}", out / "prior_per-point_fit.json",
                                  args.models, args.seeds, seeds0, cem=cem)
    if sweep:
        demo_spec = f"{pj.cem.num_samples}:{pj.cem.num_elites}:{pj.cem.opt_steps}"
        cols = {demo_spec + " (the demo)": rows["per-point fit"], **sweep}
        keys = [k for k in rows["per-point fit"] if k != "means" and ("prior mean" in k or "- CEM + dino_reg" in k)]
        print("\nPer-point prior, CEM SAMPLES:ELITES:ITERATIONS\n\n| comparison | " + " | ".join(cols) + " |\n|---|"
              + "---|" * len(cols))
        for key in keys:
            print(f"| {key} | " + " | ".join(f"{fmt(c[key])} {c[key]['verdict']}" for c in cols.values()) + " |")
    print("BENCH_PRIOR " + json.dumps({"machine": m, "args": vars(args), "oracle": oracle, "planning": rows, "sweep": sweep,
                                       "priors": {n: dataclasses.asdict(p) for n, p in priors.items()}}, default=float))


if __name__ == "__main__":
    main()
