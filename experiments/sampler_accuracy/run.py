"""Fewer evaluations at equal quality: Euler and Heun at S steps vs the 49-step Euler answer.

Command (from the repository root)::

    .venv/bin/python -m experiments.sampler_accuracy.run                    # random-weight tiny model, 64 problems
    .venv/bin/python -m experiments.sampler_accuracy.run --size paper --problems 4   # CDiT-B/2 + DDT (slow on a CPU)
    .venv/bin/python -m experiments.sampler_accuracy.run --model-dir CKPT_DIR      # a converted/trained world model

Model: by default a **random-weight** CDiT-DH (every tensor random, ``randomize_``: the same weights
as the PyTorch reference in the benchmarks, ``bench.common.make_pair``; needs torch), since no trained
checkpoint exists here; with ``--model-dir`` a world-model folder
(``model.store.read_world_model_folder``). Inputs are random context tokens, actions ``0.1 * N(0, 1)`` and ``rel_t`` in (0, 0.5].
For each method and step count S the prediction starts from the **same noise** as the reference
(49-step Euler, the reference sampler), on the shifted grid ``shift(1 - 0.999 i / S)``.
Columns: ``evals`` (velocity evaluations: S for Euler, 2S for Heun), ``dino_to_ref`` (mean DINO
distance to the 49-step answer), ``rel`` = dino_to_ref / spread, where spread is the mean DINO
distance between two 49-step answers from independent noise (how much the sample itself varies).
A setting is "within 2 %" when ``rel <= 0.02``: switching to it changes the answer by less than 2 %
of what re-drawing the noise does. With ``--planning`` it also runs one CEM iteration per setting
(``cem_plan``, 120 candidates, same keys) and reports the ATE of the plan's trajectory to the
49-step Euler plan's trajectory (waypoint-spacing units).
Each method is one compiled program: shorter grids are padded with zero-length steps (``t_next ==
t`` leaves the state unchanged), so every S reuses it and only the timed count differs.
Prints the table and a ``BENCH_ACCURACY {json}`` line.
"""

from __future__ import annotations

import argparse
import functools
import json

from bench import common

EULER_STEPS = (2, 3, 4, 6, 8, 10, 12, 16, 20, 24, 32, 49)
HEUN_STEPS = (1, 2, 3, 4, 5, 6, 8, 10, 12, 16, 24)


def padded_grid(num_steps: int, length: int, shift: float):
    """The S-step grid ``[S + 1]`` padded to ``[length + 1]`` by repeating its last time."""
    import jax.numpy as jnp

    from rae_nwm_jax.flow.samplers import time_grid

    g = time_grid(num_steps, shift)
    return jnp.concatenate([g, jnp.full((length - num_steps,), g[-1])])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=sorted(common.SIZES), default="tiny")
    p.add_argument("--model-dir", default=None)
    p.add_argument("--problems", type=int, default=64)
    p.add_argument("--planning", action="store_true", help="also the CEM plan ATE per setting")
    p.add_argument("--seed", type=int, default=0)
    a = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rae_nwm_jax.flow import samplers
    from rae_nwm_jax.flow.path import shift_factor
    from rae_nwm_jax.flow.rollout import conditional_velocity
    from rae_nwm_jax.model.world_model import CDiTDH
    from rae_nwm_jax.planning.scores import dino_distance

    if a.model_dir:
        from rae_nwm_jax.model.store import read_world_model_folder

        cfg, variables = read_world_model_folder(a.model_dir)
        variables = jax.tree.map(jnp.asarray, variables)
        sizes = {k: getattr(cfg, k) for k in common.PAPER}
        source = f"world model folder {a.model_dir}"
    else:
        sizes = common.SIZES[a.size]
        pair = common.make_pair(sizes, seed=a.seed)
        cfg, variables = pair.cfg, pair.variables
        source = f"random weights (randomize_, seed {a.seed}), size {a.size}"
    apply_fn = CDiTDH(cfg).apply
    n, L, D = a.problems, cfg.tokens, cfg.in_dim
    k = jax.random.split(jax.random.key(a.seed + 1), 5)
    ctx = jax.random.normal(k[0], (n, cfg.context, L, D))
    action = 0.1 * jax.random.normal(k[1], (n, 3))
    rel_t = jax.random.uniform(k[2], (n,), minval=1 / 128, maxval=0.5)
    noise = jax.random.normal(k[3], (n, L, D))
    noise_b = jax.random.normal(k[4], (n, L, D))
    shift = shift_factor(L, D)

    @functools.partial(jax.jit, static_argnames="method")
    def solve(variables, x1, grid, ctx, action, rel_t, method):
        velocity = conditional_velocity(apply_fn, variables, ctx, action, rel_t)
        return (samplers.euler_sample if method == "euler" else samplers.heun_sample)(velocity, x1, grid)

    ref = solve(variables, noise, samplers.time_grid(49, shift), ctx, action, rel_t, "euler")
    ref_b = solve(variables, noise_b, samplers.time_grid(49, shift), ctx, action, rel_t, "euler")
    spread = float(dino_distance(ref, ref_b).mean())

    plan = None
    if a.planning:
        from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
        from rae_nwm_jax.planning.trajectory_samplers import get_prior

        mu0, sigma0 = (jnp.asarray(x) for x in get_prior("recon").arrays(3))
        goal = jax.random.normal(jax.random.key(a.seed + 7), (n, L, D))
        cem_cfg = CEMConfig(opt_steps=1)

        def plan(method, steps):
            roll = WorldModelRollout(apply_fn, samplers.SamplerConfig(method=method, num_steps=steps))
            return np.asarray(cem_plan(variables, ctx, goal, mu0, sigma0, jax.random.key(3),
                                       rollout_fn=roll, cfg=cem_cfg).trajectory)

        ref_traj = plan("euler", 49)

    rows = []
    for method, all_steps, length in (("euler", EULER_STEPS, 49), ("heun", HEUN_STEPS, 24)):
        for s in all_steps:
            out = solve(variables, noise, padded_grid(s, length, shift), ctx, action, rel_t, method)
            d = float(dino_distance(out, ref).mean())
            row = {"method": method, "steps": s, "evals": s * (2 if method == "heun" else 1),
                   "dino_to_ref": d, "rel": d / spread}
            if plan is not None:
                traj = plan(method, s)
                row["plan_ate_to_ref"] = float(np.sqrt(((traj - ref_traj) ** 2).sum(-1).mean(-1)).mean())
            rows.append(row)
            print(f"  {method} S={s}: dino {d:.5f} rel {d / spread:.4f}", flush=True)

    ok = [r for r in rows if r["rel"] <= 0.02]
    best = min(ok, key=lambda r: (r["evals"], r["rel"])) if ok else None
    m = common.machine()
    print(f"\nSampler accuracy vs 49-step Euler; model: {source}; {n} problems; "
          f"spread between two 49-step samples (DINO) = {spread:.4f}")
    print(f"{'method':6s} {'steps':>5s} {'evals':>5s} {'dino_to_ref':>11s} {'rel':>7s}"
          + (f" {'plan ATE':>9s}" if a.planning else ""))
    for r in sorted(rows, key=lambda r: (r["evals"], r["method"])):
        print(f"{r['method']:6s} {r['steps']:5d} {r['evals']:5d} {r['dino_to_ref']:11.5f} {r['rel']:7.4f}"
              + (f" {r['plan_ate_to_ref']:9.4f}" if a.planning else ""))
    print("cheapest within 2 %: " + (f"{best['method']} {best['steps']} steps = {best['evals']} evaluations "
                                     f"(rel {best['rel']:.4f})" if best else "none"))
    common.print_machine(m)
    print("BENCH_ACCURACY " + json.dumps({"machine": m, "model": source, "problems": n, "spread": spread,
                                          "rows": rows, "cheapest_within_2pct": best}, default=float))


if __name__ == "__main__":
    main()
