"""The demo's training throughput with XLA's multi-threaded vs single-threaded CPU kernels.

Command (from the repository root, on a finished demo's data and token cache)::

    .venv/bin/python bench/bench_demo_train.py --demo demo_out [--steps 300 1300] [--rounds 2] [--batches 8 16 32]

Each row trains the demo's flow model (``configs/demo.py``, the real ``rae-nwm train`` loop with
checkpoints off) in a fresh process, alternating the settings within a round so machine drift
hits both alike: ``default`` (XLA's CPU flags untouched) and ``single`` (``--xla_cpu_multi_thread_eigen
=false``, what the demo sets for itself). A setting's per-step time is the slope between the two
step counts (compile and start-up cancel); the first round also warms each setting's compilation
cache. ``--batches``: the same at other ``train.global_batch`` values (the demo's is 8), per step and per
observation. Prints a table and one ``BENCH_DEMO_TRAIN {json}`` line.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
import time

from common import ROOT, machine

SETTINGS = {"default": "", "single": "--xla_cpu_multi_thread_eigen=false"}

CHILD = r"""
import sys
from rae_nwm_jax.configs import load_config
from rae_nwm_jax.runners.train import TrainJob, run_train
cfg = load_config("demo"); cfg.pop("demo")
demo, steps, workdir, batch = sys.argv[1], int(sys.argv[2]), sys.argv[3], int(sys.argv[4])
cfg["data"].update(root=f"{demo}/data", token_cache=f"{demo}/tokens/cache")
cfg["train"].update(num_steps=steps, progress=False, checkpoint_every=10**9, tensorboard=False, global_batch=batch)
run_train(TrainJob(config=cfg, workdir=workdir))
"""


def run(demo: str, steps: int, flags: str, batch: int = 8) -> float:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    with tempfile.TemporaryDirectory() as wd:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", CHILD, demo, str(steps), wd, str(batch)], check=True, env=env, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demo", required=True, help="a finished `rae-nwm demo --out` folder (its data and token cache)")
    p.add_argument("--steps", type=int, nargs=2, default=(300, 1300))
    p.add_argument("--rounds", type=int, default=2)
    p.add_argument("--batches", type=int, nargs="+", default=[8], help="train.global_batch values")
    a = p.parse_args(argv)
    lo, hi = a.steps
    rows_of = [(name, b) for b in a.batches for name in SETTINGS]
    times = {f"{name} b{b}": {lo: [], hi: []} for name, b in rows_of}
    for r in range(a.rounds):
        for n in (lo, hi):
            for name, b in rows_of:
                key = f"{name} b{b}"
                times[key][n].append(run(a.demo, n, SETTINGS[name], b))
                print(f"round {r}: {key:12s} {n:5d} steps {times[key][n][-1]:7.1f} s", flush=True)
    # Per-step time from the last round (the first warms the compilation caches).
    rows = {key: (t[hi][-1] - t[lo][-1]) / (hi - lo) for key, t in times.items()}
    base = rows[f"default b{a.batches[0]}"]
    print("\n| setting | batch | s per 1000 steps | steps/s | ms per observation | per step vs default at the first batch |"
          "\n|---|---|---|---|---|---|")
    for name, b in rows_of:
        per = rows[f"{name} b{b}"]
        print(f"| {name} | {b} | {1000 * per:.1f} | {1 / per:.1f} | {1000 * per / b:.2f} | {per / base:.2f}x |")
    print("BENCH_DEMO_TRAIN " + json.dumps({"machine": machine(), "steps": [lo, hi], "rounds": a.rounds,
                                            "batches": a.batches, "seconds": times, "per_step": rows}))


if __name__ == "__main__":
    main()
