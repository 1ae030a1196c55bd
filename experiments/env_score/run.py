"""Which MiniWorld scene makes the planning score informative about the path? (a perfect world model)

Command (from the repository root), on a finished demo (its random encoder, render and CEM)::

    .venv/bin/python -m experiments.env_score.run --demo demo_out --out env_score \
        --envs OneRoom PickupObjects RoomObjects ThreeRooms [--seeds 0 1 2]

For each environment the demo's explorer collects ``--trajectories`` runs of ``--steps`` frames (the
demo's collection, reset seeds 0, 1, ...), the demo's encoder caches their tokens, the CEM prior is
fitted to the first runs and the last ``--problems-from`` runs give the planning problems (a start
every 8 frames, goal 8 frames ahead, as the demo). No world model is trained: the score is the
**oracle** of ``experiments/oracle_score`` (MiniWorld drives each candidate from the logged pose and
the encoder sees the view at its end), so what is measured is how well "DINO distance of the end view to
the goal view" ranks candidates by their ATE in that scene, and whether CEM under it beats the
prior mean on ATE, with each draw seed's problems paired. A scene where even the oracle cannot beat
the prior mean cannot show the claim with any learned model. Prints tables and one
``BENCH_ENV_SCORE {json}`` line.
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


def scene(out: Path, env: str, d: dict, encoder_dir: Path, trajectories: int, steps: int, held_out: int):
    """Collect and cache one environment's runs (reused when present); returns ``(root, cache)``."""
    from rae_nwm_jax.data import miniworld as mw
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.runners.data import CacheTokensJob, run_cache_tokens

    root, cache = out / env / "data", out / env / "cache"
    info = root / mw.DATASET / "collect_info.json"
    if not info.is_file() or json.loads(info.read_text())["trajectories"] != trajectories:
        names = mw.collect(root, env, trajectories=trajectories, seed=0, steps=steps, width=d["render"][0],
                           height=d["render"][1])
        nwm_format.write_splits(root / nwm_format.SPLITS_DIR, mw.DATASET,
                                {"train": names[:-held_out], "test": names[-held_out:]})
    if not (cache / "done").is_file():
        run_cache_tokens(CacheTokensJob(data=str(root), encoder=str(encoder_dir), out=str(cache), dtype="float32",
                                        batch=32, image_size=d["image_size"], unnormalized=True))
        (cache / "done").write_text("")
    return root, cache


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--out", required=True, help="folder for each environment's data and token cache")
    ap.add_argument("--envs", nargs="+", default=["OneRoom", "PickupObjects", "RoomObjects", "ThreeRooms"])
    ap.add_argument("--trajectories", type=int, default=12)
    ap.add_argument("--problems-from", type=int, default=4, help="runs (the last ones) that give the problems")
    ap.add_argument("--steps", type=int, default=96)
    ap.add_argument("--seeds", type=int, nargs="+", default=[0], help="draw seeds (prior samples and CEM)")
    ap.add_argument("--samples", type=int, default=64, help="prior samples per problem for the diagnosis")
    ap.add_argument("--cem", default="demo", help="CEM SAMPLES:ELITES:ITERATIONS ('demo': the demo's own)")
    ap.add_argument("--image-size", type=int, default=None,
                    help="encoder input size (default the demo's; 14 px per token: 112 = 8x8 tokens)")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.data import miniworld as mw
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.eval import planning as pl
    from rae_nwm_jax.eval.planning_diagnostics import score_informativeness
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import fit_prior

    demo, out = Path(args.demo), Path(args.out)
    m, _, pj, _ = common.start_demo_bench(demo, single_thread=False)
    d = common.demo_settings(demo)
    d["image_size"] = args.image_size or d["image_size"]
    encoder_dir = demo / "encoder" / "dinov2"
    encoder = load_encoder(str(encoder_dir), image_size=d["image_size"])
    cem = pj.cem
    if args.cem != "demo":
        n, k, i = (int(x) for x in args.cem.split(":"))
        cem = dataclasses.replace(cem, num_samples=n, num_elites=k, opt_steps=i)
    label = f"{cem.num_samples}:{cem.num_elites}:{cem.opt_steps}"
    results = {}
    for env in args.envs:
        t0 = time.perf_counter()
        root, cache = scene(out, env, d, encoder_dir, args.trajectories, args.steps, args.problems_from)
        prior = fit_prior(nwm_format.load_split(root, mw.DATASET, "train"), nwm_format.spacing_for(mw.DATASET))
        trajs = load_trajectories(root, mw.DATASET, "test", cache=cache)
        _, starts, score, rollout = oracle_for_problems(trajs, horizon=cem.horizon, context=1, every=pj.every,
                                                        encode=encoder.encode, env_name=env, render=d["render"],
                                                        image_size=d["image_size"])
        diag, runs = {}, {}
        for s in args.seeds:
            res = score_informativeness(None, trajs, rollout_fn=None, scorer=score, cfg=cem, prior=prior,
                                        key=jax.random.key(s), context=1, every=pj.every, samples=args.samples,
                                        top=cem.num_elites)
            diag[s] = res["mean"]
            _, run = pl.compare_planners(None, trajs, rollout_fn=rollout, cfg=dataclasses.replace(cem, rollout_stride=1),
                                         prior=prior, key=jax.random.key(s), context=1, every=pj.every, starts=starts)
            runs[s] = {"cem": {k: np.asarray(v) for k, v in run.metrics.items()},
                       **{b: pl.baseline_metrics(v) for b, v in run.baselines.items()}}

        def per(row, metric):
            return np.stack([np.asarray(runs[s][row][metric]) for s in args.seeds])

        results[env] = {
            "problems": len(starts), "seconds": time.perf_counter() - t0,
            "diagnosis": {k: common.t_interval([diag[s][k] for s in args.seeds])
                          for k in ("rho_ate", "rho_yaw", "logged_score", "candidate_score")},
            "means": {row: {k: float(per(row, k).mean()) for k in ("ate", "final_yaw_err")}
                      for row in ("cem", "prior mean")},
            "claims": {metric: paired(per("cem", metric), per("prior mean", metric))
                       for metric in ("ate", "final_yaw_err")}}
        r = results[env]
        print(f"[{env}] {len(starts)} problems, {time.perf_counter() - t0:.0f} s: rho_ate {r['diagnosis']['rho_ate'][0]:.3f}"
              f", CEM - prior mean ATE {fmt(r['claims']['ate'])}", flush=True)

    print(f"\nOracle score (the demo's random encoder), {args.samples} prior samples per problem; CEM {label} with "
          f"the oracle; draw seeds {args.seeds}; paired over problems, seeds averaged, 95 % t-interval\n")
    print("| environment | problems | rho(score, ATE) | rho(score, yaw err) | logged score | CEM ATE / prior mean ATE "
          "| CEM - prior mean (ATE) | CEM - prior mean (yaw err) |\n|---|---|---|---|---|---|---|---|")
    for env, r in results.items():
        g = r["diagnosis"]
        cells = [f"{g[k][0]:.3f}" + (f" +- {g[k][1]:.3f}" if len(args.seeds) > 1 else "") for k in ("rho_ate", "rho_yaw")]
        print(f"| {env} | {r['problems']} | {cells[0]} | {cells[1]} | {g['logged_score'][0]:.3f} | "
              f"{r['means']['cem']['ate']:.3f} / {r['means']['prior mean']['ate']:.3f} | "
              f"{fmt(r['claims']['ate'])} {r['claims']['ate']['verdict']} | "
              f"{fmt(r['claims']['final_yaw_err'])} {r['claims']['final_yaw_err']['verdict']} |")
    print("BENCH_ENV_SCORE " + json.dumps({"machine": m, "args": vars(args), "cem": label, "results": results},
                                          default=float))


if __name__ == "__main__":
    main()
