"""Few-step samplers on the demo's trained world models, measured against the logged future (issue 22).

Commands (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.solvers.run --demo demo_out
    .venv/bin/python -m experiments.solvers.run --demo demo_out --search euler:8 ab2:8 dpm2m:8 euler:4 \
        --shifts 0.25 0.35 0.5 0.7 1 1.4 2
    .venv/bin/python -m experiments.solvers.run --demo demo_out --checkpoint student --label "student " \
        --configs euler:1 euler:2 euler:4 euler:8

A sampler is ``method:steps[:shift]`` (evaluations per prediction = steps, Heun 2x; ``shift``
overrides the time-grid shift, default ``sqrt(L * D / 4096)``). Seed ``s`` = the demo's flow model
trained with seed ``s`` (``train_flow``, ``train_flow_seed<s>``), evaluated with noise seed ``s``, as
the demo's claims; ``--checkpoint`` evaluates one model (e.g. a distilled student) with every seed.

For each sampler: the open-loop DINO distance to the logged frames on the demo's own windows and
horizons (``eval.open_loop.evaluate_prediction`` with the settings of ``demo_out/eval/jobs.json``),
and, unless ``--no-planning``, CEM planning ATE on the demo's problems (its ``PlanJob``: prior, CEM
settings) with the wall time of one planning call (``batch`` problems) and of one CEM decision (one
problem's share). Every sampler gets the same initial noise per window (same key), so its
difference to the reference (Euler, 49 steps) is paired: "vs 49" is the relative difference of the
means with a 95 % t-interval over windows (each window's difference averaged over the seeds), and
for planning the ATE difference over problems. Also the mean and 95 % t-interval over seeds, and each
sampler's paired difference to copy-last-frame at every horizon: the demo's open-loop claim.

``--navigation`` adds the demo's closed-loop navigation (its episodes, CEM settings and prior; the
CEM policy only) per sampler and seed: SR and final distance, the latter paired to Euler 49 over
episodes. Seed ``s`` uses layout seeds from 10000 as the demo, with the policy key folded with ``s``.

``--search SPEC ...`` is the time-grid search: each ``method:steps`` with each ``--shifts`` value is
run on the demo's **training-split** windows (``--search-windows``, first seed only); the shift
whose worst relative difference to Euler 49 over the horizons is smallest is kept, and that setting
is then measured on the held-out windows like the others (the held-out numbers never choose).

Prints tables and a ``BENCH_SOLVERS {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import time
from pathlib import Path

import numpy as np

from experiments import common
from experiments.common import t_interval

REF = "euler:49"


def parse(spec: str):
    from rae_nwm_jax.flow.samplers import SamplerConfig

    method, steps, *shift = spec.split(":")
    return SamplerConfig(method, int(steps), float(shift[0]) if shift else None)


def per_window(res: dict, which: str = "dino") -> dict[str, np.ndarray]:
    """``{"direct 1s": [windows], "rollout_4fps 0.25s": ...}``: each window's DINO distance (``which``:
    ``"dino"`` the model's, ``"copy_last"`` the copy-last-frame baseline's)."""
    out = {}
    for mode, per_h in res.items():
        if mode != "direct" and not mode.startswith("rollout_"):
            continue
        for m in per_h.values():
            if isinstance(m, dict) and "values" in m.get(which, {}):
                out[f"{mode} {m['seconds']:g}s"] = np.asarray(m[which]["values"], np.float64)
    return out


def relative(values: np.ndarray, ref: np.ndarray) -> tuple[float, float, float]:
    """``values``, ``ref``: ``[seeds, units]`` -> relative difference of the means (mean(v) / mean(ref)
    - 1) with a 95 % t-interval over units of the seed-averaged per-unit difference."""
    diff = values.mean(0) - ref.mean(0)
    mu, hw = t_interval(diff)
    base = float(ref.mean())
    return mu / base, (mu - hw) / base, (mu + hw) / base


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True, help="a finished `rae-nwm demo` output folder")
    ap.add_argument("--configs", nargs="+", default=[REF, "euler:4", "euler:8", "heun:4", "ab2:4", "ab2:8",
                                                      "dpm2m:4", "dpm2m:8"])  # fmt: skip
    ap.add_argument("--seeds", type=int, nargs="+", default=None, help="default: the demo's seeds")
    ap.add_argument("--no-planning", action="store_true")
    ap.add_argument("--checkpoint", default=None, help="evaluate this world model (e.g. a distilled student) "
                                                       "with every seed instead of the demo's per-seed models")
    ap.add_argument("--label", default="", help="prefix of the table's sampler names")
    ap.add_argument("--search", nargs="*", default=[], help="method:steps settings whose time-grid shift is "
                                                            "chosen on the training split")
    ap.add_argument("--shifts", type=float, nargs="+", default=[0.25, 0.35, 0.5, 0.7, 1.0, 1.4, 2.0])
    ap.add_argument("--search-windows", type=int, default=48)
    ap.add_argument("--navigation", action="store_true", help="also the demo's closed-loop navigation (CEM "
                                                              "policy, its episodes and CEM settings) per sampler "
                                                              "and seed")
    args = ap.parse_args()

    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.demo import training_stage
    from rae_nwm_jax.demo.claims import fmt, paired
    from rae_nwm_jax.eval import open_loop as ol
    from rae_nwm_jax.eval.planning import evaluate_planning
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import WorldModelRollout, get_prior
    from rae_nwm_jax.runners.notebook import demo_jobs

    demo = Path(args.demo)
    m = common.machine({"demo": args.demo})
    common.print_machine(m)
    ev, pj = demo_jobs(demo)
    seeds = args.seeds or json.loads((demo / "metrics.json").read_text())["seeds"]
    if args.checkpoint:
        models = dict.fromkeys(seeds, load_world_model(args.checkpoint))
    else:
        models = {s: load_world_model(demo / training_stage("flow", s, seeds)) for s in seeds}
    wm0 = models[seeds[0]]
    trajs = load_trajectories(ev.data, ev.dataset, ev.split, cache=ev.cache)
    prior = get_prior(pj.prior)
    base_cfg = dataclasses.replace(ev.prediction, context=wm0.cfg.context, per_window=True)

    copy_last = {}  # the copy-last baseline on the held-out windows (the same for every sampler and seed)

    def open_loop(sampler, wm, seed, trajectories, cfg=base_cfg):
        cfg = dataclasses.replace(cfg, sampler=sampler)
        res = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajectories, jax.random.key(seed), cfg)
        if trajectories is trajs and not copy_last:
            copy_last.update(per_window(res, "copy_last"))
        return per_window(res)

    nav_setup = None
    if args.navigation:
        from rae_nwm_jax.api import load_encoder
        from rae_nwm_jax.eval import navigation as nav
        from rae_nwm_jax.demo.evaluation import navigation_settings

        d = common.demo_settings(demo)
        nav_cfg = nav.NavConfig(**json.loads((demo / "eval" / "navigation" / "navigation.json").read_text())["config"])
        nav_cem = navigation_settings(d)[1]  # the demo's navigation CEM
        encoder = load_encoder(demo / "encoder" / "dinov2", image_size=nav_cfg.image_size)
        nav_setup = (nav, nav_cfg, nav_cem, encoder, get_prior(common.demo_nav_prior(demo)))

    def navigation(sampler, wm, seed):
        nav, nav_cfg, nav_cem, encoder, nav_prior = nav_setup
        policy = nav.cem_policy(WorldModelRollout(wm.apply_fn, sampler), wm.variables, nav_cem, nav_prior,
                                nav_cfg.spacing)
        key = jax.random.key(nav_cfg.seed) if seed == seeds[0] else jax.random.fold_in(jax.random.key(nav_cfg.seed), seed)
        rep = nav.navigate(encoder.encode, nav_cfg, key, policies={"cem": policy})
        return [r["success"] for r in rep["results"]["cem"]], [r["final_distance"] for r in rep["results"]["cem"]]

    # ---- the time-grid search, on the training split (first seed's model and noise only)
    search = {}
    if args.search:
        train = load_trajectories(ev.data, ev.dataset, "train", cache=ev.cache)
        scfg = dataclasses.replace(base_cfg, max_windows=args.search_windows)
        ref = open_loop(parse(REF), wm0, seeds[0], train, scfg)
        for spec in args.search:
            tried = {}
            for shift in args.shifts:
                got = open_loop(parse(f"{spec}:{shift:g}"), wm0, seeds[0], train, scfg)
                tried[shift] = {h: float(got[h].mean() / ref[h].mean() - 1) for h in ref}
            best = min(tried, key=lambda s: max(abs(v) for v in tried[s].values()))
            search[spec] = {"tried": {f"{s:g}": v for s, v in tried.items()}, "best": best}
            print(f"  search {spec}: " + ", ".join(f"shift {s:g} worst {max(abs(v) for v in r.values()):.1%}"
                                                 for s, r in tried.items()) + f" -> {best:g}", flush=True)
        args.configs += [f"{spec}:{r['best']:g}" for spec, r in search.items()]

    # ---- held-out windows and planning problems, every seed
    rows, raw = {}, {}
    configs = [REF] + [c for c in args.configs if c != REF]
    for spec in configs:
        sampler = parse(spec)
        dino, ate, plan_s, nav_sr, nav_dist = [], [], [], [], []
        for seed in seeds:
            wm = models[seed]
            dino.append(open_loop(sampler, wm, seed, trajs))
            if not args.no_planning:
                rollout_fn = WorldModelRollout(wm.apply_fn, sampler)
                kw = dict(rollout_fn=rollout_fn, cfg=pj.cem, prior=prior, context=wm.cfg.context, every=pj.every,
                          batch_size=pj.batch, max_problems=pj.max_problems)  # fmt: skip
                if seed == seeds[0]:
                    evaluate_planning(wm.variables, trajs, key=jax.random.key(10_000), **kw)  # compile once
                t0 = time.perf_counter()
                run = evaluate_planning(wm.variables, trajs, key=jax.random.key(seed), **kw)
                plan_s.append((time.perf_counter() - t0) / math.ceil(len(run.starts) / pj.batch))
                ate.append(np.asarray(run.metrics["ate"], np.float64))
            if nav_setup is not None:
                ok, dist = navigation(sampler, wm, seed)
                nav_sr.append(float(np.mean(ok)))
                nav_dist.append(np.asarray(dist, np.float64))
        raw[spec] = {"dino": {h: np.stack([d[h] for d in dino]) for h in dino[0]},
                     "ate": np.stack(ate) if ate else None}
        r = raw[spec]
        row = {"evaluations": sampler.num_evaluations,
               "dino": {h: t_interval(v.mean(1)) for h, v in r["dino"].items()}}
        if spec != REF:
            row["vs49"] = {h: relative(v, raw[REF]["dino"][h]) for h, v in r["dino"].items()}
        if r["ate"] is not None:
            row["ate"] = t_interval(r["ate"].mean(1))
            row["plan_call_s"] = float(np.median(plan_s))
            row["decision_s"] = row["plan_call_s"] / pj.batch
            if spec != REF:
                d = r["ate"].mean(0) - raw[REF]["ate"].mean(0)
                row["ate_vs49"] = t_interval(d)
        if nav_sr:
            row["nav_sr"] = t_interval(nav_sr)
            row["nav_final_m"] = t_interval([x.mean() for x in nav_dist])
            raw[spec]["nav_dist"] = np.stack(nav_dist)
            if spec != REF:
                row["nav_final_vs49"] = t_interval(raw[spec]["nav_dist"].mean(0) - raw[REF]["nav_dist"].mean(0))
        row["within_2pct_everywhere"] = spec != REF and all(abs(v[0]) <= 0.02 for v in row["vs49"].values())
        rows[args.label + spec] = row
        print(f"  done {spec}", flush=True)

    horizons = list(raw[REF]["dino"])
    print(f"\nDINO distance to the logged frames (token space), mean +- 95 % t-interval over seeds {seeds}\n")
    plan_cols = not args.no_planning
    print("| sampler | evals | " + " | ".join(horizons) + (" | planning ATE | one call s | one decision s |"
                                                          if plan_cols else " |"))
    print("|---" * (2 + len(horizons) + (3 if plan_cols else 0)) + "|")
    for spec, r in rows.items():
        cells = [f"{r['dino'][h][0]:.3f} +- {r['dino'][h][1]:.3f}" for h in horizons]
        if "ate" in r:
            cells += [f"{r['ate'][0]:.3f} +- {r['ate'][1]:.3f}", f"{r['plan_call_s']:.2f}", f"{r['decision_s']:.3f}"]
        print(f"| {spec} | {r['evaluations']} | " + " | ".join(cells) + " |")
    print(f"\nvs {REF}: relative difference of the mean DINO distance [95 % interval over windows, paired: same "
          "noise]; ATE difference [95 % interval over problems]\n")
    print("| sampler | evals | " + " | ".join(horizons) + (" | ATE - 49 |" if plan_cols else " |") + " all within 2 % |")
    print("|---" * (3 + len(horizons) + (1 if plan_cols else 0)) + "|")
    for spec, r in rows.items():
        if "vs49" not in r:
            continue
        cells = [f"{100 * a:+.1f} % [{100 * lo:+.1f}, {100 * hi:+.1f}]" for a, lo, hi in r["vs49"].values()]
        if "ate_vs49" in r:
            mu, hw = r["ate_vs49"]
            cells.append(f"{mu:+.3f} [{mu - hw:+.3f}, {mu + hw:+.3f}]")
        cells.append("yes" if r["within_2pct_everywhere"] else "no")
        print(f"| {spec} | {r['evaluations']} | " + " | ".join(cells) + " |")
    print("\nSampler - copy last frame, the demo's open-loop claim (DINO distance; paired over windows, each "
          "window averaged over the seeds, 95 % t-interval; **holds**: below zero)\n")
    print("| sampler | evals | " + " | ".join(horizons) + " | holds at |")
    print("|---" * (3 + len(horizons)) + "|")
    for spec in configs:
        cl = {h: paired(raw[spec]["dino"][h], copy_last[h]) for h in horizons}
        rows[args.label + spec]["vs_copy_last"] = cl
        cells = [fmt(c) + (" **holds**" if c["verdict"] == "holds" else "") for c in cl.values()]
        held = sum(c["verdict"] == "holds" for c in cl.values())
        print(f"| {args.label}{spec} | {rows[args.label + spec]['evaluations']} | " + " | ".join(cells)
              + f" | {held} of {len(cl)} |")
    if args.navigation:
        print(f"\nNavigation (the demo's episodes, CEM policy), mean +- 95 % t-interval over seeds {seeds}; final "
              "distance vs 49 paired over episodes\n")
        print("| sampler | evals | SR | final distance m | final distance - 49 |")
        print("|---|---|---|---|---|")
        for spec, r in rows.items():
            vs = r.get("nav_final_vs49")
            cell = f"{vs[0]:+.2f} [{vs[0] - vs[1]:+.2f}, {vs[0] + vs[1]:+.2f}]" if vs else ""
            print(f"| {spec} | {r['evaluations']} | {r['nav_sr'][0]:.2f} +- {r['nav_sr'][1]:.2f} | "
                  f"{r['nav_final_m'][0]:.2f} +- {r['nav_final_m'][1]:.2f} | {cell} |")
    print("BENCH_SOLVERS " + json.dumps({"machine": m, "args": vars(args), "seeds": seeds, "search": search,
                                         "rows": rows}, default=float))


if __name__ == "__main__":
    main()
