"""Does training longer make the demo's flow model meet its targets? A training-length sweep.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.training_length.run --demo demo_out --out steps_sweep --steps 5000 10000 20000 \
        [--seeds 0 1 2]

For each step count N and seed s, the demo's flow model of seed s is trained again with the demo's
recorded training config (``train_flow``'s, seed s) and only ``train.num_steps = N`` changed (the
learning rate still decays linearly over the whole run, to the same end value), on the demo's own
token cache; N equal to the demo's own count reuses the demo's checkpoint. Each model then runs the
demo's open-loop job and its CEM planning job (``eval/jobs.json``: the same held-out windows,
33 problems, CEM settings, prior and sampler; seed s's evaluation key). ``--max-windows N`` keeps N of
the test split's windows under the same rule instead of the demo's (0: all of them);
``--no-planning`` skips the planning jobs. ``--set train.lr=4e-3 ...`` changes the training config of
every model further (then the demo's own step count is retrained too).

Reported per N, paired over windows or problems with each unit's difference averaged over the
seeds (``demo.claims.paired``, 95 % t-interval): the flow model - copy-last at every reported
horizon (the demo's target: below everywhere), CEM + world model - prior mean and - random prior
sample on ATE and final yaw error; plus the training seconds. Prints tables and one
``BENCH_DEMO_STEPS {json}`` line. Reruns reuse finished trainings under ``--out``.
"""

from __future__ import annotations

import argparse
import copy
import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from experiments import common


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--out", required=True)
    ap.add_argument("--steps", type=int, nargs="+", required=True)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--max-windows", type=int, default=None,
                    help="held-out open-loop windows (0: every window of the test split; default: the demo's)")
    ap.add_argument("--no-planning", action="store_true", help="open loop only (skip the CEM planning jobs)")
    ap.add_argument("--set", nargs="*", default=[], metavar="SECTION.KEY=VALUE",
                    help="more training-config changes for every retrained model (e.g. train.lr=4e-3; "
                         "the demo's own checkpoints are then retrained too)")
    args = ap.parse_args()
    overrides = {}
    for item in args.set:
        key, _, value = item.partition("=")
        section, _, name = key.partition(".")
        try:
            overrides[section, name] = json.loads(value)
        except json.JSONDecodeError:
            overrides[section, name] = value

    m, ev, pj, seeds0 = common.start_demo_bench(args.demo)
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, horizons, paired
    from rae_nwm_jax.runners.evaluate import run_eval, run_plan
    from rae_nwm_jax.runners.train import TrainJob, run_train
    from rae_nwm_jax.train.checkpoint import trained_config

    demo, out = Path(args.demo), Path(args.out)
    if args.max_windows is not None:  # the same window rule, more (or all) of its windows
        ev = dataclasses.replace(ev, prediction=dataclasses.replace(ev.prediction,
                                                                    max_windows=args.max_windows or None))
    wtag = "" if args.max_windows is None else f"_w{args.max_windows or 'all'}"
    stag = "".join(f"_{section}.{name}={value}" for (section, name), value in overrides.items())

    rows, train_s = {}, {}
    for n in args.steps:
        ol, plans = {}, {}
        for s in args.seeds:
            run = demo / training_stage("flow", s, seeds0)
            cfg = copy.deepcopy(trained_config(run))
            if n == int(cfg["train"]["num_steps"]) and not overrides:
                work = run
            else:
                work = out / f"flow_{n}{stag}_seed{s}"
                cfg["train"].update(num_steps=n, progress=True, tensorboard=False)
                for (section, name), value in overrides.items():
                    if name not in cfg.get(section, {}):
                        raise SystemExit(f"--set {section}.{name}: {run}'s training config has no such key")
                    cfg[section][name] = value
                cfg.pop("sampler", None)
                t0 = time.perf_counter()
                res = run_train(TrainJob(config=cfg, workdir=str(work)))
                if res.results["status"] != "done":
                    raise RuntimeError(f"{work}: training stopped ({res.results['status']}) at {res.results['step']}")
                if res.results["losses"]:  # trained now (a finished run under --out resumes at its end)
                    train_s[f"{n} seed {s}"] = time.perf_counter() - t0
            tag = f"{n}{stag}_seed{s}"
            ol[s] = run_eval(dataclasses.replace(ev, checkpoint=str(work), out=str(out / f"open_loop_{tag}{wtag}"),
                                                 seed=s)).results
            if args.no_planning:
                continue
            plans[s] = run_plan(dataclasses.replace(pj, checkpoint=str(work), out=str(out / f"planning_{tag}"),
                                                    seed=s)).results
        claims = {f"flow - copy last, {label}": paired(f, copy) for label, _, _, copy, f in horizons(ol)}
        for metric in () if args.no_planning else ("ate", "final_yaw_err"):
            def per(row):
                return np.stack([np.asarray(plans[s]["per_problem"][row][metric]) for s in args.seeds])

            cem = per("CEM + world model")
            claims[f"CEM - prior mean ({metric})"] = paired(cem, per("prior mean"))
            claims[f"CEM - random prior sample ({metric})"] = paired(cem, per("random (prior sample)"))
        rows[n] = claims

    n_win = next(iter(next(iter(rows.values())).values()))["units"]
    print(f"\nseeds {args.seeds}; {n_win} held-out windows; training seconds: " + ", ".join(f"{k}: {v:.0f}" for k, v in train_s.items()))
    names = list(next(iter(rows.values())))
    print("\n| comparison | " + " | ".join(f"{n} steps" for n in rows) + " |")
    print("|---|" + "---|" * len(rows))
    for name in names:
        cells = [f"{fmt(rows[n][name])} {rows[n][name]['verdict'].replace('inside the noise', 'noise')}"
                 for n in rows]
        print(f"| {name} | " + " | ".join(cells) + " |")
    print("BENCH_DEMO_STEPS " + json.dumps({"machine": m, "args": vars(args), "claims": rows, "train_s": train_s},
                                           default=float))


if __name__ == "__main__":
    main()
