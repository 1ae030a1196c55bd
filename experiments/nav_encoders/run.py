"""Does the demo's observation space say where the goal is? Goal-greedy navigation per encoder.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.nav_encoders.run --demo demo_out [--episodes 24] [--seeds 0 1 2]

The demo's navigation episodes (its ``demo.nav_*`` settings; layouts from seed 10000) are run with
the two world-model-free policies of ``eval.navigation``, whose only signal is the distance between
the current view and the goal image in an encoder's token space (``planning.scores.dino_distance``:
one minus the per-token cosine, averaged):

* ``random DINOv2``: the demo's randomly initialised DINOv2 (its world models' token space);
* ``pixel patches``: the raw frame cut into the same 4x4 grid of 14 px patches, each 2x2
  average-pooled to 7x7x3 = 147 numbers, minus the frame's mean patch (so the cosine compares
  structure, not brightness): no learned features at all.

If goal-greedy finds goals with pixel patches and not with the random DINOv2, the token space, not
the planner, is what limits the demo's navigation. Random walk is the floor. Per encoder: SR, mean
final distance and the paired difference of greedy's final distance to random walk's (95 %
t-interval over episodes). ``--seeds`` repeats with the random policies' keys. Prints a table and
one ``BENCH_NAV_ENCODERS {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from experiments import common
from experiments.common import pixel_patches, t_interval


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0])
    ap.add_argument("--nav-json", default=None, help="take the episode settings from this navigation.json "
                                                     "(default: the demo's eval/navigation/navigation.json)")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.planning import get_prior

    demo = Path(args.demo)
    m = common.machine({"demo": args.demo})
    common.print_machine(m)
    nav_json = Path(args.nav_json or demo / "eval" / "navigation" / "navigation.json")
    d = json.loads(nav_json.read_text())["config"]
    cfg = dataclasses.replace(nav.NavConfig(**d), episodes=args.episodes)
    prior = get_prior(common.demo_nav_prior(demo))
    enc = load_encoder(demo / "encoder" / "dinov2", image_size=cfg.image_size)
    encoders = {"random DINOv2": enc.encode, "pixel patches": pixel_patches}
    policies = {"goal-greedy": nav.greedy_policy(cfg.greedy_step, cfg.greedy_turn),
                "random walk": nav.random_policy(prior, 8, cfg.spacing)}
    rows = {}
    for name, fn in encoders.items():
        per = {p: [] for p in policies}
        for seed in args.seeds:
            rep = nav.navigate(fn, cfg, jax.random.key(seed), policies=policies)
            for p in policies:
                per[p].append(rep["results"][p])
        res = {p: [r for run in runs for r in run] for p, runs in per.items()}
        greedy, rand = res["goal-greedy"], res["random walk"]
        rows[name] = {
            **{f"{p} sr": float(np.mean([r["success"] for r in rs])) for p, rs in res.items()},
            **{f"{p} final m": float(np.mean([r["final_distance"] for r in rs])) for p, rs in res.items()},
            "start m": float(np.mean([r["geodesic"] for r in greedy])),
            "greedy - random final m": t_interval([a["final_distance"] - b["final_distance"]
                                                   for a, b in zip(greedy, rand)]),
            "runs": len(greedy)}
        print(f"  done {name}", flush=True)
    print(f"\n{args.episodes} episodes x seeds {args.seeds}; goals {cfg.min_goal_dist:g}-{cfg.max_goal_dist:g} m, "
          f"{cfg.max_steps} steps, success within {cfg.success_radius:g} m\n")
    print("| encoder | start m | greedy SR | greedy final m | random SR | random final m | greedy - random final m |")
    print("|---|---|---|---|---|---|---|")
    for name, r in rows.items():
        mu, hw = r["greedy - random final m"]
        print(f"| {name} | {r['start m']:.2f} | {r['goal-greedy sr']:.2f} | {r['goal-greedy final m']:.2f} | "
              f"{r['random walk sr']:.2f} | {r['random walk final m']:.2f} | {mu:+.2f} [{mu - hw:+.2f}, {mu + hw:+.2f}] |")
    print("BENCH_NAV_ENCODERS " + json.dumps({"machine": m, "args": vars(args), "rows": rows}, default=float))


if __name__ == "__main__":
    main()
