"""One full prediction (49 Euler evaluations) and one 8-step sequential rollout: JAX vs PyTorch loops.

Command (from the repository root)::

    .venv/bin/python bench/bench_sampling.py                        # tiny model, batch 8 (CPU default)
    .venv/bin/python bench/bench_sampling.py --size paper --batch 1 --full   # CDiT-B/2 + DDT head
    .venv/bin/python bench/bench_sampling.py --size paper --no-torch --dtypes bfloat16 --batch 8

JAX: ``flow.rollout.predict`` / ``flow.rollout.rollout`` (one jitted ``lax.scan`` program each, the
variables an argument, ``apply_fn`` static). PyTorch: ``common.torch_predict`` / ``torch_rollout``,
the reference's Python loop over Euler steps (and over rollout steps) calling the reference model
(``inference_mode``, ``torch.set_num_threads(2)``). Same random weights (converter), interleaved
timing, medians. At the paper size one prediction is ~9 TFLOPs per sample and a rollout ~70, so on
a 2-core CPU the paper size runs only the prediction unless ``--full`` is given.
Prints the table and a ``BENCH_SAMPLING {json}`` line.
"""

from __future__ import annotations

import argparse
import dataclasses
import json

import common


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--size", choices=sorted(common.SIZES), default="tiny")
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--evals", type=int, default=49, help="Euler evaluations per prediction")
    p.add_argument("--rollout-steps", type=int, default=8)
    p.add_argument("--dtypes", nargs="+", default=["float32"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--full", action="store_true", help="also the rollout at the paper size")
    p.add_argument("--no-torch", action="store_true")
    a = p.parse_args(argv)

    import jax
    import jax.numpy as jnp
    import numpy as np

    from rae_nwm_jax.flow.rollout import predict, rel_time, rollout
    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.model.world_model import CDiTDH

    torch = None if a.no_torch else common.setup_torch()
    sizes = common.SIZES[a.size]
    pair = (common.make_jax_only if a.no_torch else common.make_pair)(sizes)
    flops = common.forward_flops(sizes)["total"]
    sampler = SamplerConfig(num_steps=a.evals)
    n, steps = a.batch, a.rollout_steps
    tin, jin = common.random_inputs(sizes, n, with_torch=not a.no_torch)
    t_ctx, t_noise = (tin[3], tin[0]) if tin else (None, None)
    j_ctx = jin[3]
    actions = 0.05 * np.random.default_rng(2).standard_normal((n, steps, 3), dtype=np.float32)
    t_actions = None if a.no_torch else torch.from_numpy(actions)
    j_actions = jnp.asarray(actions)
    key = jax.random.key(0)
    tasks = ["prediction"] + (["rollout"] if a.size != "paper" or a.full else [])
    rows = []
    for dtype in a.dtypes:
        cfg = dataclasses.replace(pair.cfg, dtype=dtype)
        apply_fn = CDiTDH(cfg).apply
        for task in tasks:
            if task == "prediction":
                jargs = (apply_fn, pair.variables, key, j_ctx, j_actions[:, 0], rel_time(1))
                jitted, evals = predict, a.evals
                torch_fn = lambda: common.torch_predict(  # noqa: E731
                    pair.torch_model, t_ctx, t_actions[:, 0], torch.full((n,), 1 / 128), t_noise, a.evals)
            else:
                jargs = (apply_fn, pair.variables, key, j_ctx, j_actions, 1)
                jitted, evals = rollout, a.evals * steps
                torch_fn = lambda: common.torch_rollout(pair.torch_model, t_ctx, t_actions, a.evals)  # noqa: E731
            compiled, compile_s, mem, _ = common.compile_jax(jitted, *jargs, sampler=sampler)
            fns = {"jax": lambda: common.block(compiled(*jargs[1:]))}
            torch_mem = None
            if not a.no_torch:
                ctx = torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bfloat16")

                def run_torch(ctx=ctx, torch_fn=torch_fn):
                    with torch.inference_mode(), ctx:
                        return torch_fn()

                with common.PeakRSS() as rss:
                    run_torch()
                torch_mem = rss.bytes
                fns["torch"] = run_torch
            r = common.interleaved(fns, a.repeats)
            row = common.timing_row(r, "jax", compile_s, mem, torch_mem, flops * n * evals,
                                    task=task, dtype=dtype, batch=n, evals=evals)
            rows.append(row)
            print(f"  done {task} {dtype}: jax {row['jax_s']:.3f}s torch {row['torch_s']}", flush=True)

    m = common.machine()
    print(f"\nCDiT-DH ({a.size}) sampling, batch {n}, {a.evals} Euler evaluations per prediction, "
          f"rollout {steps} steps")
    print(f"{'task':10s} {'dtype':9s} {'evals':>5s} {'jax s':>8s} {'torch s':>8s} {'torch/jax':>9s} "
          f"{'jax GF/s':>8s} {'compile s':>9s} {'jax mem':>8s} {'torch mem':>9s}")
    for r in rows:
        print(f"{r['task']:10s} {r['dtype']:9s} {r['evals']:5d} {r['jax_s']:8.3f} {(r['torch_s'] or float('nan')):8.3f} "
              f"{r.get('speedup', float('nan')):9.2f} {r['jax_gflops']:8.1f} {r['compile_s']:9.1f} "
              f"{common.fmt_bytes(r['jax_mem']):>8s} {common.fmt_bytes(r['torch_mem']):>9s}")
    common.print_machine(m)
    print("BENCH_SAMPLING " + json.dumps({"machine": m, "size": a.size, "rows": rows}, default=float))


if __name__ == "__main__":
    main()
