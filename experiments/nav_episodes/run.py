"""Is CEM's navigation SR level with the random walk's, or are 12 episodes too few to tell? More episodes.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.nav_episodes.run --demo demo_out --out nav_episodes --episodes 48 \
        [--batches 2] [--seeds 0 1 2] [--cem demo 96:24:2]

The demo's navigation job (``runners.navigate.run_navigate`` with the demo's ``demo.nav_*`` episodes,
seed s's flow model, the demo's prior, sampler steps and draw seed s) on ``--episodes`` layouts
instead of the demo's 12: the same generator, so the first 12 layouts, starts and goals are the
demo's (the draws differ: every policy draws for all episodes at once). ``--cem`` adds
SAMPLES:ELITES:ITERATIONS settings for the learned model's CEM ('demo': the demo's own, run with the
random walk and goal-greedy in the demo's policy order; the others run CEM alone, drawing as the
demo's CEM does); ``--batches K`` pools K runs of ``--episodes`` layouts each (each run's layouts
follow the last one's). With ``--episodes`` equal to the demo's, the random walk and goal-greedy must
drive as in the demo's navigation JSON (checked), and how many of CEM's episodes follow the demo's
track is printed (the views' token distances differ at ~1e-3 from the demo process's). Every
comparison is paired over episodes with each episode averaged over the seeds (``demo.claims.paired``,
95 % t-interval): each CEM against the random walk (the demo's "CEM above random on SR") and against
goal-greedy. Prints tables and one ``BENCH_NAV_EPISODES {json}``
line; reruns reuse finished runs under ``--out``.
"""

from __future__ import annotations

import argparse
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
    ap.add_argument("--episodes", type=int, required=True)
    ap.add_argument("--batches", type=int, default=1,
                    help="runs of --episodes layouts each, pooled (batch b starts at the demo's first layout "
                         "seed + b x --episodes)")
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="seeds (default: the demo's)")
    ap.add_argument("--cem", nargs="+", default=["demo"],
                    help="CEM settings SAMPLES:ELITES:ITERATIONS ('demo': the demo's navigation CEM)")
    args = ap.parse_args()

    m, _, _, seeds0 = common.start_demo_bench(args.demo)
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.demo.evaluation import navigation_settings
    from rae_nwm_jax.runners.navigate import POLICY_LABELS, NavigateJob, run_navigate

    CEM, RANDOM, GREEDY = (POLICY_LABELS[k] for k in ("cem", "random", "greedy"))
    demo, out = Path(args.demo), Path(args.out)
    d = common.demo_settings(demo)
    seeds = args.seeds or seeds0
    nav_cfg, nav_cem = navigation_settings(d)
    nav_cfg = dataclasses.replace(nav_cfg, episodes=args.episodes)
    settings = {}
    for spec in args.cem:
        n, k, i = (nav_cem.num_samples, nav_cem.num_elites, nav_cem.opt_steps) if spec == "demo" else \
            (int(x) for x in spec.split(":"))
        settings[f"{n}:{k}:{i}" + (" (the demo's)" if spec == "demo" else "")] = (
            spec == "demo", dataclasses.replace(nav_cem, num_samples=n, num_elites=k, opt_steps=i))

    results, seconds = {}, {}  # results[seed][policy] = per-episode dicts
    for s, b in ((s, b) for b in range(args.batches) for s in seeds):
        flow = demo / training_stage("flow", s, seeds0)
        first = nav_cfg.seed + b * args.episodes
        for label, (is_demo, cem) in settings.items():
            sub = out / (f"seed{s}_{label.split()[0].replace(':', '-')}_{args.episodes}" + (f"_from{first}" if b else ""))
            job = NavigateJob(checkpoint=str(flow), encoder=str(demo / "encoder" / "dinov2"), out=str(sub),
                              nav=dataclasses.replace(nav_cfg, seed=first), prior=common.demo_nav_prior(demo),
                              cem=cem,
                              sampler_steps=d["nav_sampler_steps"], draw_seed=s,
                              policies=("cem", "random", "greedy") if is_demo else ("cem",))
            t0 = time.perf_counter()
            if (sub / "navigation.json").exists():  # a finished run under --out
                report = json.loads((sub / "navigation.json").read_text())
            else:
                report = run_navigate(job).results
                seconds[f"seed {s}, {label}, layouts from {first}"] = time.perf_counter() - t0
            for name, res in report["results"].items():
                results.setdefault(s, {}).setdefault(f"CEM {label}" if name == CEM else name, []).extend(res)
            print(f"seed {s}, {label}, layouts from {first}: {time.perf_counter() - t0:.0f} s; "
                  + "; ".join(f"{n} SR {r['sr']:.2f} final {r['final_distance']:.2f} m"
                              for n, r in report["summary"].items()), flush=True)
            if is_demo and b == 0 and args.episodes == d["nav_episodes"]:  # the demo's own episodes
                # The world-model-free policies must drive as in the demo (their draws and the episodes). The
                # views' token distances differ from the demo process's at ~1e-3 (MiniWorld's rendering in
                # another process), which flips some of CEM's choices: its episodes are compared, not checked.
                logged = demo / "eval" / ("navigation" if s == seeds0[0] else f"navigation_{flow.name}")
                want = json.loads((logged / "navigation.json").read_text())["results"]
                for name in (RANDOM, GREEDY):
                    if [round(r["final_distance"], 6) for r in report["results"][name]] != \
                            [round(r["final_distance"], 6) for r in want[name]]:
                        raise SystemExit(f"seed {s}: {name} does not reproduce {logged}/navigation.json")
                same = sum(a["track"] == b["track"] for a, b in zip(report["results"][CEM], want[CEM]))
                print(f"seed {s}: CEM drove the demo's track in {same} of {len(want[CEM])} episodes; SR "
                      f"{np.mean([r['success'] for r in want[CEM]]):.2f} in the demo", flush=True)

    names = list(results[seeds[0]])
    if RANDOM not in names:
        raise SystemExit("--cem must include 'demo' (it runs the random walk and goal-greedy)")

    def per(name, metric):
        return np.stack([[float(r[metric]) for r in results[s][name]] for s in seeds])

    print(f"\n{args.episodes * args.batches} episodes, seeds {seeds} (per-policy means over the seeds)\n")
    print("| policy | SR | final distance m | SPL |\n|---|---|---|---|")
    summary = {name: {k: float(per(name, k).mean()) for k in ("success", "final_distance", "spl")} for name in names}
    for name, r in summary.items():
        print(f"| {name} | {r['success']:.2f} | {r['final_distance']:.2f} | {r['spl']:.2f} |")
    claims = {}
    for name in (n for n in names if n.startswith("CEM ")):
        for other in (RANDOM, GREEDY):
            claims[f"{name} - {other} (SR)"] = paired(per(name, "success"), per(other, "success"), True)
            claims[f"{name} - {other} (final distance)"] = paired(per(name, "final_distance"),
                                                                  per(other, "final_distance"))
    claims[f"{GREEDY} (SR)"] = paired(per(GREEDY, "success"), np.zeros_like(per(GREEDY, "success")), True)
    print("\n| comparison | difference [95 % interval] | verdict | per seed |\n|---|---|---|---|")
    for name, c in claims.items():
        print(f"| {name} | {fmt(c, 2)} | {c['verdict']} | " + " / ".join(f"{v:+.2f}" for v in c["per_seed"]) + " |")
    print("BENCH_NAV_EPISODES " + json.dumps({"machine": m, "args": vars(args), "summary": summary,
                                             "claims": claims, "seconds": seconds}, default=float))


if __name__ == "__main__":
    main()
