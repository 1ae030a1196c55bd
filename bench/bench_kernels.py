"""The model's kernels one at a time, JAX vs PyTorch: every matmul shape of a CDiT-B/2 + DDT forward
and the three attention shapes, float32, at one batch size.

Command (from the repository root)::

    .venv/bin/python bench/bench_kernels.py                 # batch 8, 5 interleaved rounds
    .venv/bin/python bench/bench_kernels.py --batch 1 --repeats 9

It explains ``bench_forward.py``: how much of the JAX/torch gap is the matmul library (XLA:CPU's
YNNPACK dot and its Eigen dot with ``xla_cpu_experimental_ynn_fusion_type=""``, vs torch's MKL) and how much is attention (``nn.attention`` kernels vs
torch's explicit softmax, as the reference's self-attention, and ``F.scaled_dot_product_attention``,
which ``nn.MultiheadAttention`` calls for the reference's cross-attention). Times are the minimum
of interleaved rounds (one call of each kernel per round). ``count`` is how often the shape runs in
one forward; ``share`` is its part of torch's summed kernel time (count x time). Prints the table and a ``BENCH_KERNELS {json}`` line.
"""

from __future__ import annotations

import argparse
import json

import numpy as np

import common

EIGEN = {"xla_cpu_experimental_ynn_fusion_type": ""}


def matmul_shapes(n: int) -> list[tuple[str, int, int, int, int]]:
    """``(name, M, K, N, count per forward)`` of every dense layer at the paper size, batch ``n``."""
    L, D, Dh, ctx = 256, 768, 2048, 4 * 256
    return [
        ("backbone qkv", n * L, D, 3 * D, 12), ("backbone proj / cross q / out_proj", n * L, D, D, 36),
        ("cross k, v (context)", n * ctx, D, D, 24), ("backbone SwiGLU w12", n * L, D, 4096, 12),
        ("backbone SwiGLU w3", n * L, 2048, D, 12), ("head per-token adaLN", n * L, Dh, 6 * Dh, 2),
        ("head qkv", n * L, Dh, 3 * Dh, 2), ("head proj", n * L, Dh, Dh, 2),
        ("head SwiGLU w12", n * L, Dh, 10922, 2), ("head SwiGLU w3", n * L, 5461, Dh, 2),
        ("final adaLN", n * L, Dh, 2 * Dh, 1), ("x_embedder (target + context)", n * 5 * L, D, D, 1),
        ("x_embedder_head / head_projector", n * L, D, Dh, 2),
    ]


def attention_shapes(n: int) -> list[tuple[str, int, int, int, int, int, int, str]]:
    """``(name, N, H, Lq, Lk, hd, count, torch kernel of the reference)``."""
    return [("backbone self-attention", n, 12, 256, 256, 64, 12, "explicit"),
            ("cross-attention (1024 + 1 keys)", n, 12, 256, 1025, 64, 12, "sdpa"),
            ("head self-attention", n, 16, 256, 256, 128, 2, "explicit")]


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--batch", type=int, default=8)
    p.add_argument("--repeats", type=int, default=5)
    a = p.parse_args(argv)

    import jax

    from rae_nwm_jax.nn.attention import scaled_dot_product

    torch = common.setup_torch()
    rng = np.random.default_rng(0)
    rows = []
    for name, m, k, n, count in matmul_shapes(a.batch):
        x = rng.standard_normal((m, k), dtype=np.float32)
        w = rng.standard_normal((k, n), dtype=np.float32) * k**-0.5
        mm = jax.jit(lambda x, w: x @ w)
        ynn, eigen = mm.lower(x, w).compile(), mm.lower(x, w).compile(EIGEN)
        tx, tw = torch.from_numpy(x), torch.from_numpy(w)
        fns = {"jax": lambda: common.block(ynn(x, w)), "jax_eigen": lambda: common.block(eigen(x, w)),
               "torch": lambda: torch.mm(tx, tw)}
        r = common.interleaved(fns, a.repeats)
        rows.append({"kind": "matmul", "name": name, "shape": f"{m}x{k}x{n}", "count": count,
                     "gflop": 2 * m * k * n / 1e9, **{f"{lib}_s": v["min"] for lib, v in r.items()}})
        print(f"  done {name}", flush=True)
    for name, n, h, lq, lk, hd, count, ref in attention_shapes(a.batch):
        q, kk, v = (rng.standard_normal(s, dtype=np.float32) for s in ((n, lq, h, hd), (n, lk, h, hd), (n, lk, h, hd)))
        fns = {}
        # "einsum": the model's XLA attention (kernels "xla"); "xla": jax.nn.dot_product_attention
        variants = {"einsum": lambda q, k, v: scaled_dot_product(q, k, v, "xla"),
                    "xla": lambda q, k, v: jax.nn.dot_product_attention(q, k, v, implementation="xla")}
        for impl, fn in variants.items():
            c = jax.jit(fn).lower(q, kk, v).compile()
            fns[f"jax_{impl}"] = lambda c=c: common.block(c(q, kk, v))
        tq, tk, tv = (torch.from_numpy(np.ascontiguousarray(np.swapaxes(t, 1, 2))) for t in (q, kk, v))

        def explicit():
            with torch.inference_mode():
                return torch.softmax((tq @ tk.transpose(-1, -2)) * hd**-0.5, dim=-1) @ tv

        def sdpa():
            with torch.inference_mode():
                return torch.nn.functional.scaled_dot_product_attention(tq, tk, tv)

        fns["torch_explicit"], fns["torch_sdpa"] = explicit, sdpa
        r = common.interleaved(fns, a.repeats)
        rows.append({"kind": "attention", "name": name, "shape": f"N{n} H{h} Lq{lq} Lk{lk} hd{hd}", "count": count,
                     "gflop": 4 * n * h * lq * lk * hd / 1e9, "reference_torch_kernel": ref,
                     **{f"{lib}_s": v["min"] for lib, v in r.items()}})
        print(f"  done {name}", flush=True)

    def torch_time(r):
        return r["torch_s"] if r["kind"] == "matmul" else r[f"torch_{r['reference_torch_kernel']}_s"]

    total_torch = sum(r["count"] * torch_time(r) for r in rows)
    print(f"\nbatch {a.batch}, float32, min of {a.repeats} interleaved rounds (ms); ratio = jax / torch")
    print(f"{'kernel':36s} {'shape':26s} {'count':>5s} {'share':>6s} {'jax':>8s} {'eigen':>8s} {'torch':>8s} "
          f"{'ratio':>6s} {'jax GF/s':>8s}")
    for r in [r for r in rows if r["kind"] == "matmul"]:
        print(f"{r['name']:36s} {r['shape']:26s} {r['count']:5d} {100 * r['count'] * r['torch_s'] / total_torch:5.1f}% "
              f"{1e3 * r['jax_s']:8.1f} {1e3 * r['jax_eigen_s']:8.1f} {1e3 * r['torch_s']:8.1f} "
              f"{r['jax_s'] / r['torch_s']:6.2f} {r['gflop'] / r['jax_s']:8.0f}")
    mm = [r for r in rows if r["kind"] == "matmul"]
    jax_mm = sum(r["count"] * r["jax_s"] for r in mm)
    torch_mm = sum(r["count"] * r["torch_s"] for r in mm)
    print(f"{'all matmuls of one forward':36s} {'':26s} {'':5s} {100 * torch_mm / total_torch:5.1f}% "
          f"{1e3 * jax_mm:8.0f} {1e3 * sum(r['count'] * r['jax_eigen_s'] for r in mm):8.0f} "
          f"{1e3 * torch_mm:8.0f} {jax_mm / torch_mm:6.2f}")
    print(f"\n{'attention':36s} {'shape':26s} {'count':>5s} {'share':>6s} {'einsum':>8s} {'xla':>8s} "
          f"{'t-expl':>8s} {'t-sdpa':>8s} {'ref':>8s}")
    for r in [r for r in rows if r["kind"] == "attention"]:
        print(f"{r['name']:36s} {r['shape']:26s} {r['count']:5d} {100 * r['count'] * torch_time(r) / total_torch:5.1f}% "
              f"{1e3 * r['jax_einsum_s']:8.1f} {1e3 * r['jax_xla_s']:8.1f} "
              f"{1e3 * r['torch_explicit_s']:8.1f} {1e3 * r['torch_sdpa_s']:8.1f} {r['reference_torch_kernel']:>8s}")
    m = common.machine()
    common.print_machine(m)
    print("BENCH_KERNELS " + json.dumps({"machine": m, "batch": a.batch, "rows": rows}, default=float))


if __name__ == "__main__":
    main()
