"""Does the navigation score say how far the goal is? The goal-view distance along the start-goal line.

Command (from the repository root), on a finished demo::

    .venv/bin/python -m experiments.nav_score_profile.run --demo demo_out [--episodes 24] [--first-layout 20000]

For each of ``--episodes`` navigation episodes built as the demo builds them (its ``demo.nav_*``
settings; by default layouts from seed 20000, clear of the demo's 10000-10011, so nothing here is
tuned on the demo's episodes), MiniWorld renders the view at points on the straight start-goal
line, every 0.25 m from 1.5 m past the goal to 3 m before it, all facing the goal view's own heading
(so only the position differs), plus 16 views at random free poses with random headings within 4 m;
the demo's encoder encodes them and the DINO distance to the goal image is taken, as CEM's score and
the stop rule take it. Printed: the mean distance by offset, the AUC with which the distance tells a
view within 1 m of the goal (the success radius; the goal pose itself excluded) from one 1.25-3 m
before it on the same line, and the random poses' distances by range. Prints one
``BENCH_NAV_SCORE_PROFILE {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
from pathlib import Path

import numpy as np

from experiments import common


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", required=True)
    ap.add_argument("--episodes", type=int, default=24)
    ap.add_argument("--first-layout", type=int, default=20_000)
    args = ap.parse_args()

    m, *_ = common.start_demo_bench(args.demo)
    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.data import miniworld as mw
    from rae_nwm_jax.demo.evaluation import navigation_settings
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.planning.scores import dino_distance

    demo = Path(args.demo)
    d = common.demo_settings(demo)
    cfg, _ = navigation_settings(d)
    cfg = dataclasses.replace(cfg, episodes=args.episodes, seed=args.first_layout)
    encoder = load_encoder(str(demo / "encoder" / "dinov2"), image_size=cfg.image_size)
    offsets = np.arange(-1.5, 3.0 + 1e-9, 0.25)  # metres before the goal on the line (negative: past it)
    by_offset, rand_d, rand_v, near, far = {}, [], [], [], []
    for i in range(args.episodes):
        env = mw.make_env(cfg.env, cfg.width, cfg.height, seed=cfg.seed + i)
        try:
            ep = nav.sample_episode(env, cfg.seed + i, cfg)
            goal, start = np.asarray(ep.goal_pos), np.asarray(ep.start_pos)
            unit = (goal - start) / np.linalg.norm(goal - start)
            images = [nav.observe(env, ep.goal_pos, ep.goal_yaw, cfg.image_size)]
            kept = [o for o in offsets if nav._free(env, goal - o * unit)]
            images += [nav.observe(env, tuple(goal - o * unit), ep.goal_yaw, cfg.image_size) for o in kept]
            rng = np.random.default_rng(i)
            poses = []
            while len(poses) < 16:
                p = goal + rng.uniform(-4, 4, 2)
                if nav._free(env, p):
                    poses.append((p, rng.uniform(-np.pi, np.pi)))
            images += [nav.observe(env, tuple(p), yaw, cfg.image_size) for p, yaw in poses]
        finally:
            env.close()
        z = np.asarray(encoder.encode(np.stack(images)))
        dist = np.asarray(dino_distance(z[1:], z[:1]))
        line = dict(zip((round(float(o), 2) for o in kept), dist[:len(kept)].tolist()))
        for o, v in line.items():
            by_offset.setdefault(o, []).append(v)
        near += [v for o, v in line.items() if 0 < abs(o) <= 1.0]
        far += [v for o, v in line.items() if o >= 1.25]
        rand_d += [float(np.linalg.norm(p - goal)) for p, _ in poses]
        rand_v += dist[len(kept):].tolist()

    print(f"\n{args.episodes} episodes, layouts from {args.first_layout}; DINO distance to the goal image "
          "(mean +- std over episodes)\n")
    print("| metres before the goal, goal heading | DINO distance | episodes |\n|---|---|---|")
    profile = {o: (float(np.mean(v)), float(np.std(v)), len(v)) for o, v in sorted(by_offset.items())}
    for o, (mu, sd, n) in profile.items():
        print(f"| {o:+.2f} | {mu:.3f} +- {sd:.3f} | {n} |")
    near, far = np.asarray(near), np.asarray(far)
    auc = float((near[:, None] < far[None, :]).mean() + 0.5 * (near[:, None] == far[None, :]).mean())
    print(f"\nAUC, within 1 m (goal pose excluded) vs 1.25-3 m before the goal on the line: {auc:.2f}")
    rand_d, rand_v = np.asarray(rand_d), np.asarray(rand_v)
    ranges = {}
    for lo, hi in ((0, 1), (1, 2), (2, 3), (3, 9)):
        sel = (rand_d >= lo) & (rand_d < hi)
        if sel.any():
            ranges[f"{lo}-{hi} m"] = (float(rand_v[sel].mean()), float(rand_v[sel].std()), int(sel.sum()))
            print(f"random pose and heading {lo}-{hi} m from the goal: {ranges[f'{lo}-{hi} m'][0]:.3f} "
                  f"+- {ranges[f'{lo}-{hi} m'][1]:.3f} ({int(sel.sum())} views)")
    print("BENCH_NAV_SCORE_PROFILE " + json.dumps({"machine": m, "args": vars(args), "profile": profile, "auc": auc,
                                                  "random": ranges}))


if __name__ == "__main__":
    main()
