"""Velocity forward of CDiT-B/2 + DDT head: JAX vs the PyTorch reference, same weights, one run.

Command (from the repository root)::

    .venv/bin/python bench/bench_forward.py                      # batch 1 and 8, float32 and bfloat16
    .venv/bin/python bench/bench_forward.py --full               # adds batch 120 (GPU, or a patient CPU)
    .venv/bin/python bench/bench_forward.py --batches 8 --dtypes float32 --repeats 5
    .venv/bin/python bench/bench_forward.py --batches 8 --dtypes bfloat16 --kernels xla cudnn   # on a GPU

The PyTorch side is ``rae_nwm_reference.cdit_dh`` (eager, ``torch.set_num_threads(2)``,
``inference_mode``; bfloat16 = ``torch.autocast("cpu", bfloat16)``), with every tensor random
(``randomize_``); the JAX side gets the same weights through ``convert_state_dict`` and runs the
jitted ``CDiTDH.apply(variables, ...)`` with the variables as an argument. JAX and torch calls are
interleaved (one of each per round, every ``--kernels`` x ``--compile-options`` variant in the
same rounds; ``--kernels``: ``rae_nwm_jax.kernels`` choices, default the XLA default) so machine load hits all alike; the table shows medians and per-round ratios.
GFLOP/s use the analytic count of ``common.forward_flops`` (checked against XLA's cost analysis),
and "% peak" divides by this machine's measured matmul rate of the same dtype in the same library
(XLA's dot).
Memory: JAX ``compiled.memory_analysis()`` (temp + output), torch peak RSS growth during one call.
Prints the table and a ``BENCH_FORWARD {json}`` line.
"""

from __future__ import annotations

import argparse
import json
import statistics

import common


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batches", type=int, nargs="+", default=[1, 8])
    p.add_argument("--dtypes", nargs="+", default=["float32", "bfloat16"])
    p.add_argument("--full", action="store_true", help="add batch 120")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--size", choices=sorted(common.SIZES), default="paper")
    p.add_argument("--no-torch", action="store_true", help="JAX only (e.g. on a GPU machine)")
    p.add_argument("--kernels", nargs="+", default=["xla"], help="rae_nwm_jax.kernels choices to compare")
    p.add_argument("--compile-options", nargs="+", default=["{}"], metavar="JSON",
                   help='XLA compile options per variant, e.g. \'{}\' \'{"xla_cpu_experimental_ynn_fusion_type": ""}\'')
    a = p.parse_args(argv)
    batches = sorted(set(a.batches + ([120] if a.full else [])))

    import dataclasses
    import itertools

    import jax

    from rae_nwm_jax.model.world_model import CDiTDH

    torch = None if a.no_torch else common.setup_torch()
    peak = common.matmul_peak(with_torch=not a.no_torch)
    sizes = common.SIZES[a.size]
    flops = common.forward_flops(sizes)
    pair = (common.make_jax_only if a.no_torch else common.make_pair)(sizes)
    rows = []
    for dtype, n in itertools.product(a.dtypes, batches):
        tin, jin = common.random_inputs(sizes, n, with_torch=not a.no_torch)
        # Every (kernels, options) variant of this dtype and batch runs in the same interleaved
        # rounds as torch, so variants compare with each other as fairly as with torch.
        fns, info = {}, {}
        for key in itertools.product(a.kernels, a.compile_options):
            kernels, options = key
            cfg = dataclasses.replace(pair.cfg, dtype=dtype)
            compiled, compile_s, mem, xla_flops = common.compile_jax(
                jax.jit(CDiTDH(cfg, kernels).apply), pair.variables, *jin, compiler_options=json.loads(options) or None)
            fns[key] = lambda compiled=compiled: common.block(compiled(pair.variables, *jin))
            info[key] = (compile_s, mem, xla_flops, "xla")
        torch_mem = None
        if not a.no_torch:
            ctx = torch.autocast("cpu", dtype=torch.bfloat16, enabled=dtype == "bfloat16")

            def run_torch(ctx=ctx, tin=tin):
                with torch.inference_mode(), ctx:
                    return pair.torch_model(*tin)

            with common.PeakRSS() as rss:
                run_torch()
            torch_mem = rss.bytes
            fns["torch"] = run_torch
        r = common.interleaved(fns, a.repeats, warmup=0)  # torch warmed by the RSS call, jax by compile
        total = flops["total"] * n
        for (kernels, options), (compile_s, mem, xla_flops, lib) in info.items():
            rj = r[(kernels, options)]
            row = {
                "dtype": dtype, "kernels": kernels, "matmul_lib": lib, "options": options,
                "batch": n, "jax_s": rj["median"], "torch_s": r["torch"]["median"] if "torch" in r else None,
                "jax_gflops": total / rj["median"] / 1e9,
                "jax_peak_frac": total / rj["median"] / 1e9 / peak[dtype]["jax"],
                "compile_s": compile_s, "jax_mem": mem.get("temp", 0) + mem.get("output", 0),
                "torch_mem": torch_mem,
                "xla_flops_ratio": xla_flops / total if xla_flops else None,
                "times": {"jax": rj["times"], **({"torch": r["torch"]["times"]} if "torch" in r else {})},
            }
            if "torch" in r:
                row["ratio"] = row["jax_s"] / row["torch_s"]
                # Same-round ratios cancel load changes between rounds better than a ratio of medians.
                row["ratio_per_round"] = statistics.median(j / t for j, t in zip(rj["times"], r["torch"]["times"]))
                row["torch_gflops"] = total / row["torch_s"] / 1e9
                row["torch_peak_frac"] = row["torch_gflops"] / peak[dtype]["torch"]
            rows.append(row)
            print(f"  done {dtype} {kernels} {options} batch {n}: jax {row['jax_s']:.3f}s torch {row['torch_s']}", flush=True)

    m = common.machine()
    print(f"\nCDiT-DH ({a.size}) velocity forward, {flops['total'] / 1e9:.1f} GFLOPs/sample "
          f"(backbone {flops['backbone'] / 1e9:.1f}, head {flops.get('head', 0) / 1e9:.1f}); "
          "matmul peak GFLOP/s " + ", ".join(f"{d} {lib} {v:.0f}" for d, libs in peak.items() for lib, v in libs.items()))
    print(f"{'dtype':9s} {'kernels':8s} {'matmul':6s} {'batch':>5s} {'jax s':>8s} {'torch s':>8s} {'jax/torch':>9s} {'per-round':>9s} {'jax GF/s':>8s} "
          f"{'%peak':>6s} {'torch GF/s':>10s} {'%peak':>6s} {'compile s':>9s} {'jax mem':>8s} {'torch mem':>9s} {'xla/anal':>8s}")
    for r in rows:
        print(f"{r['dtype']:9s} {r['kernels']:8s} {r['matmul_lib']:6s} {r['batch']:5d} {r['jax_s']:8.3f} "
              f"{(r['torch_s'] or float('nan')):8.3f} {r.get('ratio', float('nan')):9.2f} {r.get('ratio_per_round', float('nan')):9.2f} {r['jax_gflops']:8.0f} "
              f"{100 * r['jax_peak_frac']:5.0f}% {r.get('torch_gflops', float('nan')):10.0f} "
              f"{100 * r.get('torch_peak_frac', float('nan')):5.0f}% {r['compile_s']:9.1f} "
              f"{common.fmt_bytes(r['jax_mem']):>8s} {common.fmt_bytes(r['torch_mem']):>9s} "
              f"{(r['xla_flops_ratio'] or float('nan')):8.3f}" + (f"  {r['options']}" if r["options"] != "{}" else ""))
    common.print_machine(m)
    print("BENCH_FORWARD " + json.dumps({"machine": m, "size": a.size, "flops_per_sample": flops,
                                         "matmul_peak_gflops": peak, "rows": rows}, default=float))


if __name__ == "__main__":
    main()
