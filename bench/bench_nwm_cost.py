"""The cost of one prediction, RAE-NWM (CDiT-B/2 + DDT head, Euler 49) against NWM (CDiT-XL/2, DDPM 250).

Command (from the repository root)::

    .venv/bin/python bench/bench_nwm_cost.py                   # FLOPs and parameters (no compile, seconds)
    .venv/bin/python bench/bench_nwm_cost.py --time 3          # adds one forward each at batch 1, 3 rounds

FLOPs are XLA's ``cost_analysis()`` of the lowered float32 forward of one sample (``jax.jit(apply).lower``
on abstract weights, so nothing is allocated and nothing compiles); a prediction costs one forward per
sampler evaluation: 49 for RAE-NWM's Euler on the 50-point grid, 250 for NWM's respaced DDPM
(docs/protocol.md#nwm-baseline). Parameters are the models' own counts (``model.family.count_parameters``;
NWM's equals its ``sum(p.numel())``). ``--time`` compiles both forwards and times them interleaved
(one of each per round, ``common.interleaved``), random weights at batch 1, the ratio per round.
Prints the table and a ``BENCH_NWM_COST {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import statistics

import common


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--time", type=int, default=0, metavar="ROUNDS", help="also time one forward each (rounds)")
    a = p.parse_args(argv)

    import jax
    import jax.numpy as jnp

    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model import family

    models = {"RAE-NWM (rae_nwm_b)": ("rae_nwm_b", 49), "NWM (nwm_cdit_xl)": ("nwm_cdit_xl", 250)}
    rows, fns = [], {}
    for label, (preset, evals) in models.items():
        cfg = family.config_from_dict(load_config(preset), preset)
        cfg = dataclasses.replace(cfg, dtype="float32")
        apply = family.module_for(cfg, "xla", "float32").apply
        abstract = family.abstract_variables(cfg)
        inputs = (jax.ShapeDtypeStruct((1, cfg.tokens, cfg.in_dim), jnp.float32),
                  jax.ShapeDtypeStruct((1,), jnp.float32), jax.ShapeDtypeStruct((1, 3), jnp.float32),
                  jax.ShapeDtypeStruct((1, cfg.context, cfg.tokens, cfg.in_dim), jnp.float32),
                  jax.ShapeDtypeStruct((1,), jnp.float32))
        lowered = jax.jit(apply).lower(abstract, *inputs)
        ca = lowered.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca["flops"])
        params = sum(family.count_parameters(cfg).values())
        frame_tokens = cfg.tokens if family.family_of(cfg) == "cdit_dh" else cfg.patches
        rows.append({"model": label, "params_M": params / 1e6, "frame_tokens": frame_tokens,
                     "context_tokens": cfg.context * frame_tokens, "gflops_per_eval": flops / 1e9,
                     "evals_per_prediction": evals, "tflops_per_prediction": flops * evals / 1e12})
        if a.time:
            key = jax.random.key(0)
            variables = family.init_variables(cfg, key)
            variables = jax.tree.map(lambda x: 0.02 * jax.random.normal(key, x.shape, x.dtype), variables)
            args = [jax.random.normal(jax.random.fold_in(key, i), s.shape, s.dtype) for i, s in enumerate(inputs)]
            compiled, compile_s, _, _ = common.compile_jax(jax.jit(apply), variables, *args)
            rows[-1]["compile_s"] = compile_s
            fns[label] = (lambda c=compiled, v=variables, xs=args: common.block(c(v, *xs)))
    if a.time:
        res = common.interleaved(fns, a.time)
        for row in rows:
            row["forward_s"] = res[row["model"]]["median"]
        (b, n) = list(fns)
        ratios = [x / y for x, y in zip(res[n]["times"], res[b]["times"])]
        rows[1]["time_ratio_vs_rae_nwm"] = statistics.median(ratios)
    rae, nwm = rows
    summary = {"flops_ratio_per_eval": nwm["gflops_per_eval"] / rae["gflops_per_eval"],
               "flops_ratio_per_prediction": nwm["tflops_per_prediction"] / rae["tflops_per_prediction"],
               "params_ratio": nwm["params_M"] / rae["params_M"]}
    m = common.machine()
    common.print_machine(m)
    cols = list(rows[0]) + [c for c in rows[1] if c not in rows[0]]
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    for row in rows:
        print("| " + " | ".join(f"{row[c]:.4g}" if isinstance(row.get(c), float) else str(row.get(c, "")) for c in cols) + " |")
    print(", ".join(f"{k} {v:.3f}" for k, v in summary.items()))
    print("BENCH_NWM_COST " + json.dumps({"machine": m, "rows": rows, "summary": summary}))


if __name__ == "__main__":
    main()
