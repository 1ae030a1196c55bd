"""One CEM iteration (120 candidates x 8 steps x N evaluations): jitted/vmapped JAX vs a PyTorch loop.

Command (from the repository root)::

    .venv/bin/python bench/bench_cem.py                          # tiny model, N = 49 (CPU default)
    .venv/bin/python bench/bench_cem.py --evals 10 --repeats 5
    .venv/bin/python bench/bench_cem.py --sizes tiny paper --full   # paper size: GPU only in practice

One iteration = sample 120 "curve" candidates from the prior, expand each to 8 per-step actions,
roll all 120 out sequentially (8 predictions of N Euler evaluations, batch 120), score the final
latent against the goal (DINO distance), refit the Gaussian to the top 3, then roll out and score
the new mean once (as ``cem_plan`` returns the plan's score).
JAX: ``planning.cem.cem_plan`` (``opt_steps=1``, one jitted program: ``vmap`` over problems,
``lax.scan`` over rollout and Euler steps, variables an argument). PyTorch: :func:`torch_cem_iteration`
below, the reference planner's straightforward loop over rollout steps and Euler steps with the
model batched over the candidates. Same random weights (converter), interleaved timing, medians.
Prints the table and a ``BENCH_CEM {json}`` line.
"""

from __future__ import annotations

import argparse
import itertools
import json
import math

import common


def torch_candidate_actions(ctrl, horizon: int):
    """``ctrl [M, P, 3]`` of (dx, dy, b) -> per-step actions ``[M, H, 3]`` (the "curve" sampler).

    dx, dy: ``F.interpolate(linear, align_corners=True)`` to H steps (normalized units); yaw:
    ``diff(atan2)`` of the un-normalized steps from a 0 heading, plus ``b * pi`` on the last step.
    """
    import torch
    import torch.nn.functional as F

    ndxy = F.interpolate(ctrl[:, :, :2].transpose(1, 2), size=horizon, mode="linear", align_corners=True)
    ndxy = ndxy.transpose(1, 2)  # [M, H, 2]
    dxy = (ndxy + 1) / 2 * 128 - 64
    heading = torch.atan2(dxy[..., 1], dxy[..., 0])
    yaw = torch.diff(heading, dim=1, prepend=torch.zeros_like(heading[:, :1]))
    yaw[:, -1] += ctrl[:, -1, 2] * math.pi
    return torch.cat([ndxy, yaw[..., None]], dim=-1)


def torch_dino_distance(pred, goal):
    """``[M, D, h, w]`` vs ``[1, D, h, w]`` -> ``[M]``: mean over positions of 1 - channel cosine."""
    import torch.nn.functional as F

    return (1 - (F.normalize(pred, dim=1) * F.normalize(goal, dim=1)).sum(1)).flatten(1).mean(1)


def torch_cem_iteration(model, ctx, goal, mu, sigma, *, num_samples=120, horizon=8, num_elites=3,
                        evals=49, seed=0):
    """One CEM iteration for one problem: ``ctx [1, C, D, h, w]``, ``goal [1, D, h, w]``,
    ``mu, sigma [P, 3]`` -> ``(mu, sigma, score of the new mean)``."""
    import torch

    gen = torch.Generator().manual_seed(seed)
    samples = mu + sigma * torch.randn(num_samples, *mu.shape, generator=gen)
    actions = torch_candidate_actions(samples, horizon)
    pred = common.torch_rollout(model, ctx.expand(num_samples, *ctx.shape[1:]), actions, evals, seed=seed)
    scores = torch_dino_distance(pred[:, -1], goal)
    elites = samples[torch.topk(-scores, num_elites).indices]
    mu, sigma = elites.mean(0), elites.std(0)
    final = common.torch_rollout(model, ctx, torch_candidate_actions(mu[None], horizon), evals, seed=seed + 1)
    return mu, sigma, torch_dino_distance(final[:, -1], goal)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--sizes", nargs="+", choices=sorted(common.SIZES), default=["tiny"])
    p.add_argument("--evals", type=int, default=49, help="Euler evaluations per prediction (N)")
    p.add_argument("--samples", type=int, default=120)
    p.add_argument("--horizon", type=int, default=8)
    p.add_argument("--dtype", default="float32", choices=["float32", "bfloat16"])
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--full", action="store_true", help="allow the paper size (~8 PFLOPs per iteration)")
    p.add_argument("--no-torch", action="store_true")
    p.add_argument("--kernels", nargs="+", default=["xla"], help="rae_nwm_jax.kernels choices to compare")
    p.add_argument("--compile-options", nargs="+", default=["{}"], metavar="JSON",
                   help="XLA compile options per JAX variant (as in bench_forward.py)")
    a = p.parse_args(argv)
    if "paper" in a.sizes and not a.full:
        p.error("--sizes paper needs --full (one iteration is ~8 PFLOPs: a GPU job)")

    import dataclasses

    import jax
    import jax.numpy as jnp

    from rae_nwm_jax.flow.samplers import SamplerConfig
    from rae_nwm_jax.model.world_model import CDiTDH
    from rae_nwm_jax.planning.cem import CEMConfig, WorldModelRollout, cem_plan
    from rae_nwm_jax.planning.trajectory_samplers import get_prior

    torch = None if a.no_torch else common.setup_torch()
    mu0, sigma0 = get_prior("recon").arrays(3)
    cem_cfg = CEMConfig(num_samples=a.samples, horizon=a.horizon, num_elites=3, opt_steps=1)
    rows = []
    for size in a.sizes:
        sizes = common.SIZES[size]
        pair = (common.make_jax_only if a.no_torch else common.make_pair)(sizes)
        tin, jin = common.random_inputs(sizes, 1, with_torch=not a.no_torch)
        t_ctx, t_goal = (tin[3], tin[0]) if tin else (None, None)
        j_ctx, j_goal = jin[3], jin[0]
        jargs = (pair.variables, j_ctx, j_goal, jnp.asarray(mu0), jnp.asarray(sigma0), jax.random.key(0))
        fns, compiled_info = {}, {}
        for kernels, options in itertools.product(a.kernels, a.compile_options):
            cfg = dataclasses.replace(pair.cfg, dtype=a.dtype)
            rollout_fn = WorldModelRollout(CDiTDH(cfg, kernels).apply, SamplerConfig(num_steps=a.evals))
            compiled, compile_s, mem, _ = common.compile_jax(cem_plan, *jargs, rollout_fn=rollout_fn, cfg=cem_cfg,
                                                             compiler_options=json.loads(options) or None)
            name = f"jax {kernels}" + ("" if options == "{}" else f" {options}")
            fns[name] = lambda compiled=compiled: common.block(compiled(*jargs))
            compiled_info[name] = (compile_s, mem)
        torch_mem = None
        if not a.no_torch:
            t_mu, t_sigma = torch.from_numpy(mu0), torch.from_numpy(sigma0)
            ac = torch.autocast("cpu", dtype=torch.bfloat16, enabled=a.dtype == "bfloat16")

            def run_torch(ac=ac):
                with torch.inference_mode(), ac:
                    return torch_cem_iteration(pair.torch_model, t_ctx, t_goal, t_mu, t_sigma,
                                               num_samples=a.samples, horizon=a.horizon, evals=a.evals)

            with common.PeakRSS() as rss:
                run_torch()
            torch_mem = rss.bytes
            fns["torch"] = run_torch
        r = common.interleaved(fns, a.repeats, warmup=0)
        evals = (a.samples + 1) * a.horizon * a.evals
        flops = common.forward_flops(sizes)["total"] * evals
        for name, (compile_s, mem) in compiled_info.items():
            row = common.timing_row(r, name, compile_s, mem, torch_mem, flops, size=size, variant=name, dtype=a.dtype,
                                    evals=a.evals, sample_evals=evals)
            row["times"] = {k: r[k]["times"] for k in (name, "torch") if k in r}
            rows.append(row)
            print(f"  done {size} {name}: jax {row['jax_s']:.3f}s torch {row['torch_s']}", flush=True)

    m = common.machine()
    print(f"\nOne CEM iteration: {a.samples} candidates (+ the new mean) x {a.horizon} rollout steps x "
          f"{a.evals} Euler evaluations, {a.dtype}")
    print(f"{'size':6s} {'variant':24s} {'jax s':>8s} {'torch s':>8s} {'torch/jax':>9s} {'jax GF/s':>8s} {'compile s':>9s} "
          f"{'jax mem':>8s} {'torch mem':>9s}")
    for r in rows:
        print(f"{r['size']:6s} {r['variant']:24s} {r['jax_s']:8.3f} {(r['torch_s'] or float('nan')):8.3f} "
              f"{r.get('speedup', float('nan')):9.2f} {r['jax_gflops']:8.1f} {r['compile_s']:9.1f} "
              f"{common.fmt_bytes(r['jax_mem']):>8s} {common.fmt_bytes(r['torch_mem']):>9s}")
    common.print_machine(m)
    print("BENCH_CEM " + json.dumps({"machine": m, "rows": rows}, default=float))


if __name__ == "__main__":
    main()
