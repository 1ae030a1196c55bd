"""Can CEM navigate at all with the demo's score? Its navigation with MiniWorld as CEM's world model.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.nav_oracle.run --demo demo_out [--seeds 0 1 2] [--cem demo 96:24:2 32:12:1:4]

The demo's navigation episodes (its ``demo.nav_*`` settings, the same layouts, starts and goals) are
driven by CEM with an **oracle** world model (``eval.oracle.NavigationOracle``): every step each
candidate is driven in the episode's own layout from the agent's true pose, the demo's random
encoder encodes the view at its end, and CEM scores it against the goal view's tokens as it scores a
learned model's prediction; the first action of the plan is executed. Draw seed s gives the oracle
CEM the draws the demo's CEM had with seed s's model, and the random walk and goal-greedy are run
again beside it (they must reproduce the demo's navigation JSON: a check of the episodes and draws).
Every comparison is paired over episodes with each episode averaged over the seeds (95 % t-interval):
the oracle against the random walk (the demo's unmet "CEM above random on SR"), and against the demo's
CEM with the learned model. ``--cem`` adds SAMPLES:ELITES:ITERATIONS[:HORIZON] settings for the oracle
('demo': the demo's own; the horizon in frames, default the demo's 8). Prints tables and one
``BENCH_NAV_ORACLE {json}`` line.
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
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="draw seeds (default: the demo's)")
    ap.add_argument("--cem", nargs="+", default=["demo"],
                    help="oracle CEM settings SAMPLES:ELITES:ITERATIONS[:HORIZON] ('demo': the demo's navigation CEM)")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.demo.evaluation import navigation_settings
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.eval.oracle import NavigationOracle
    from rae_nwm_jax.planning import get_prior
    from rae_nwm_jax.runners.navigate import POLICY_LABELS

    # the demo's policy names in its navigation JSON
    CEM_LEARNED, RANDOM, GREEDY = (POLICY_LABELS[k] for k in ("cem", "random", "greedy"))

    demo = Path(args.demo)
    m = common.machine({"demo": str(demo)})
    common.print_machine(m)
    d = common.demo_settings(demo)
    seeds0 = json.loads((demo / "metrics.json").read_text())["seeds"]
    seeds = args.seeds or seeds0
    nav_cfg, nav_cem = navigation_settings(d)
    encoder = load_encoder(str(demo / "encoder" / "dinov2"), image_size=d["image_size"])
    prior = get_prior(common.demo_nav_prior(demo))
    settings = {}
    for spec in args.cem:
        if spec == "demo":
            settings[f"{nav_cem.num_samples}:{nav_cem.num_elites}:{nav_cem.opt_steps}"] = nav_cem
        else:
            n, k, i, *h = (int(x) for x in spec.split(":"))
            settings[spec] = dataclasses.replace(nav_cem, num_samples=n, num_elites=k, opt_steps=i,
                                                 horizon=h[0] if h else nav_cem.horizon)

    results, seconds = {}, {}  # results[seed][policy] = per-episode dicts
    for s in seeds:
        sub = "navigation" if s == seeds0[0] else f"navigation_{training_stage('flow', s, seeds0)}"
        logged = json.loads((demo / "eval" / sub / "navigation.json").read_text())
        if logged.get("draw_seed", s) != s:
            raise SystemExit(f"{demo}/eval/{sub}: draw seed {logged['draw_seed']}, expected {s}")
        cfg = dataclasses.replace(nav_cfg, context=int(logged["config"]["context"]))
        results[s] = {CEM_LEARNED: logged["results"][CEM_LEARNED]}
        for j, (label, cem) in enumerate(settings.items()):
            oracle = NavigationOracle(cem, prior, encoder.encode, env_name=cfg.env, render=(cfg.width, cfg.height),
                                      image_size=cfg.image_size, spacing=cfg.spacing)
            policies = {f"CEM + oracle {label}": oracle}
            if j == 0:  # the demo's policy order: CEM's draws from fold_in(key, 0), the random walk's from 1
                policies[RANDOM] = nav.random_policy(prior, nav_cem.horizon, cfg.spacing, nav_cem.num_control_points)
                policies[GREEDY] = nav.greedy_policy(cfg.greedy_step, cfg.greedy_turn)
            t0 = time.perf_counter()
            try:
                report = nav.navigate(encoder.encode, cfg, jax.random.key(s), policies=policies)
            finally:
                oracle.views.close()
            seconds.setdefault(s, {})[label] = time.perf_counter() - t0
            if json.loads(json.dumps(report["episodes"])) != logged["episodes"]:
                raise SystemExit(f"seed {s}: the episodes differ from {demo}/eval/{sub}/navigation.json")
            for name, res in report["results"].items():
                results[s][name] = res
            print(f"seed {s}, oracle {label}: {seconds[s][label]:.0f} s; "
                  + "; ".join(f"{n} SR {r['sr']:.2f} final {r['final_distance']:.2f} m"
                              for n, r in report["summary"].items()), flush=True)
        for name in (RANDOM, GREEDY):  # the re-run baselines must be the demo's
            got = [(r["success"], round(r["final_distance"], 6)) for r in results[s][name]]
            want = [(r["success"], round(r["final_distance"], 6)) for r in logged["results"][name]]
            if got != want:
                raise SystemExit(f"seed {s}: {name} does not reproduce {demo}/eval/{sub}/navigation.json")

    names = list(results[seeds[0]])

    def per(name, metric):
        return np.stack([[float(r[metric]) for r in results[s][name]] for s in seeds])

    episodes = len(results[seeds[0]][names[0]])
    print(f"\n{episodes} episodes, draw seeds {seeds} (per-policy means over the seeds; start distance "
          f"{np.mean([nav.Episode(**e).geodesic for e in logged['episodes']]):.2f} m)\n")
    print("| policy | SR | final distance m | SPL |\n|---|---|---|---|")
    summary = {name: {k: float(per(name, k).mean()) for k in ("success", "final_distance", "spl")} for name in names}
    for name, r in summary.items():
        print(f"| {name} | {r['success']:.2f} | {r['final_distance']:.2f} | {r['spl']:.2f} |")
    claims = {}
    for name in names:
        if not name.startswith("CEM + oracle"):
            continue
        for other in (RANDOM, CEM_LEARNED):
            claims[f"{name} - {other} (SR)"] = paired(per(name, "success"), per(other, "success"), True)
            claims[f"{name} - {other} (final distance)"] = paired(per(name, "final_distance"),
                                                                  per(other, "final_distance"))
    claims[f"{CEM_LEARNED} - {RANDOM} (SR)"] = paired(per(CEM_LEARNED, "success"), per(RANDOM, "success"), True)
    claims[f"{CEM_LEARNED} - {RANDOM} (final distance)"] = paired(per(CEM_LEARNED, "final_distance"),
                                                                per(RANDOM, "final_distance"))
    print("\n| comparison | difference [95 % interval] | verdict | per seed |\n|---|---|---|---|")
    for name, c in claims.items():
        print(f"| {name} | {fmt(c, 2)} | {c['verdict']} | " + " / ".join(f"{v:+.2f}" for v in c["per_seed"]) + " |")
    print("BENCH_NAV_ORACLE " + json.dumps({"machine": m, "args": vars(args), "summary": summary, "claims": claims,
                                           "seconds": seconds}, default=float))


if __name__ == "__main__":
    main()
