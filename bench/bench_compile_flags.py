"""XLA:CPU compile flags: compile time and run time of one training step, side by side.

Command (from the repository root)::

    .venv/bin/python bench/bench_compile_flags.py [--configs tiny_cpu demo] [--rounds 3]

For each model preset (``tiny_cpu`` with one block: the test suite's tiny model; ``demo``: the
demo's world model) and flag setting, a fresh process builds the flow-matching training step (Adam,
batch 16, the preset's token grid), compiles it with the persistent cache off and times 20 calls.
Settings alternate within a round so machine drift hits all alike:
``O0`` (``--xla_backend_optimization_level=0``, what the suite used before), ``O0 loop emitters``
(plus ``--xla_cpu_use_fusion_emitters=false``: the suite's setting, tests/conftest.py), ``default``
and ``loop emitters`` (XLA's default optimisation level, with and without the MLIR fusion emitters).
Prints a table (median over rounds) and one ``BENCH_COMPILE_FLAGS {json}`` line.
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys

from common import ROOT, machine, print_machine

SETTINGS = {
    "O0": "--xla_backend_optimization_level=0",
    "O0 loop emitters": "--xla_backend_optimization_level=0 --xla_cpu_use_fusion_emitters=false",
    "default": "",
    "loop emitters": "--xla_cpu_use_fusion_emitters=false",
}

CHILD = r"""
import json, sys, time
import jax, jax.numpy as jnp, optax
jax.config.update("jax_default_matmul_precision", "highest")
from rae_nwm_jax.configs import apply_overrides, load_config
from rae_nwm_jax.flow import path
from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict, init_world_model

preset = sys.argv[1]
overrides = ["model.depth=1"] if preset == "tiny_cpu" else []
cfg = config_from_dict(apply_overrides(load_config(preset), overrides), preset)
n = 16
ks = jax.random.split(jax.random.key(1), 2)
x_cond = jax.random.normal(ks[0], (n, cfg.context, cfg.tokens, cfg.in_dim))
y = jax.random.uniform(ks[1], (n, 3), minval=-1, maxval=1)
rel_t = jnp.full((n,), 1 / 128)
model, variables = CDiTDH(cfg), init_world_model(cfg, jax.random.key(0))
x = x_cond[:, -1]
opt = optax.adam(1e-3)

def loss(params, key):
    return path.flow_matching_loss(model.apply, {**variables, "params": params}, key, x, x_cond, y, rel_t, shift=1.0)

def step(params, opt_state, key):
    value, grads = jax.value_and_grad(loss)(params, key)
    updates, opt_state = opt.update(grads, opt_state, params)
    return optax.apply_updates(params, updates), opt_state, value

params = variables["params"]
state = opt.init(params)
lowered = jax.jit(step).lower(params, state, jax.random.key(0))
t0 = time.perf_counter()
compiled = lowered.compile()
compile_s = time.perf_counter() - t0
out = jax.block_until_ready(compiled(params, state, jax.random.key(0)))
t0 = time.perf_counter()
for i in range(20):
    out = compiled(out[0], out[1], jax.random.key(i))
jax.block_until_ready(out)
print(json.dumps({"compile_s": compile_s, "step_ms": (time.perf_counter() - t0) / 20 * 1e3,
                  "loss": float(out[2])}))
"""


def run(preset: str, flags: str) -> dict:
    env = {**os.environ, "XLA_FLAGS": flags, "JAX_ENABLE_COMPILATION_CACHE": "false"}
    res = subprocess.run([sys.executable, "-c", CHILD, preset], check=True, env=env, cwd=ROOT,
                         capture_output=True, text=True)
    return json.loads(res.stdout.strip().splitlines()[-1])


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--configs", nargs="+", default=["tiny_cpu", "demo"])
    p.add_argument("--rounds", type=int, default=3)
    a = p.parse_args(argv)
    m = machine()
    print_machine(m)
    rows = {(c, s): [] for c in a.configs for s in SETTINGS}
    for _ in range(a.rounds):
        for c in a.configs:
            for s, flags in SETTINGS.items():
                rows[c, s].append(run(c, flags))
    table = []
    print("| model | setting | compile s | step ms | compile vs O0 | step vs O0 |")
    print("|---|---|---|---|---|---|")
    for c in a.configs:
        base = rows[c, "O0"]
        b_comp = statistics.median(r["compile_s"] for r in base)
        b_step = statistics.median(r["step_ms"] for r in base)
        for s in SETTINGS:
            comp = statistics.median(r["compile_s"] for r in rows[c, s])
            step = statistics.median(r["step_ms"] for r in rows[c, s])
            table.append({"model": c, "setting": s, "compile_s": comp, "step_ms": step,
                          "compile_all": [r["compile_s"] for r in rows[c, s]],
                          "step_all": [r["step_ms"] for r in rows[c, s]]})
            print(f"| {c} | {s} | {comp:.2f} | {step:.1f} | {b_comp / comp:.2f}x | {b_step / step:.2f}x |")
    print("BENCH_COMPILE_FLAGS " + json.dumps({"machine": m, "rows": table}))


if __name__ == "__main__":
    main()
