"""The demo's training throughput with XLA's multi-threaded vs single-threaded CPU kernels.

Command (from the repository root, on a finished demo's data and token cache)::

    .venv/bin/python bench/bench_demo_train.py --demo demo_out [--steps 300 1300] [--rounds 2]

Each row trains the demo's flow model (``configs/demo.py``, the real ``rae-nwm train`` loop with
checkpoints off) in a fresh process, alternating the settings within a round so machine drift
hits both alike: ``default`` (XLA's CPU flags untouched) and ``single`` (``--xla_cpu_multi_thread_eigen
=false``, what the demo sets for itself). A setting's per-step time is the slope between the two
step counts (compile and start-up cancel); the first round also warms each setting's compilation
cache. Prints a table and one ``BENCH_DEMO_TRAIN {json}`` line.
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
demo, steps, workdir = sys.argv[1], int(sys.argv[2]), sys.argv[3]
cfg["data"].update(root=f"{demo}/data", token_cache=f"{demo}/tokens/cache")
cfg["train"].update(num_steps=steps, progress=False, checkpoint_every=10**9, tensorboard=False)
run_train(TrainJob(config=cfg, workdir=workdir))
"""


def run(demo: str, steps: int, flags: str) -> float:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {flags}".strip()
    with tempfile.TemporaryDirectory() as wd:
        t0 = time.perf_counter()
        subprocess.run([sys.executable, "-c", CHILD, demo, str(steps), wd], check=True, env=env, cwd=ROOT,
                       stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        return time.perf_counter() - t0


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--demo", required=True, help="a finished `rae-nwm demo --out` folder (its data and token cache)")
    p.add_argument("--steps", type=int, nargs=2, default=(300, 1300))
    p.add_argument("--rounds", type=int, default=2)
    a = p.parse_args(argv)
    lo, hi = a.steps
    times = {name: {lo: [], hi: []} for name in SETTINGS}
    for r in range(a.rounds):
        for n in (lo, hi):
            for name, flags in SETTINGS.items():
                times[name][n].append(run(a.demo, n, flags))
                print(f"round {r}: {name:8s} {n:5d} steps {times[name][n][-1]:7.1f} s", flush=True)
    # Per-step time from the last round (the first warms the compilation caches).
    rows = {name: (t[hi][-1] - t[lo][-1]) / (hi - lo) for name, t in times.items()}
    print("\n| setting | s per 1000 steps | steps/s | vs default |\n|---|---|---|---|")
    for name, per in rows.items():
        print(f"| {name} | {1000 * per:.1f} | {1 / per:.1f} | {rows['default'] / per:.2f}x |")
    print("BENCH_DEMO_TRAIN " + json.dumps({"machine": machine(), "steps": [lo, hi], "rounds": a.rounds,
                                            "seconds": times, "per_step": rows}))


if __name__ == "__main__":
    main()
