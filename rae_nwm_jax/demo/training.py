"""The demo's training stages: every (model, seed) run of the real training loop, several at a time.

On a small CPU one training step of the demo's model is a few milliseconds of many tiny kernels,
which XLA's multi-threaded Eigen runs slower than one thread does (``bench/RESULTS.md``: the demo
flow model trains ~1.5x faster per step with ``--xla_cpu_multi_thread_eigen=false``). So with
``workers > 1`` each run is its own ``rae-nwm train`` process with single-threaded kernels, ``workers``
at a time; one progress bar follows all of them (the steps in their ``metrics.jsonl``). With
``workers = 1`` the runs train one after another in this process. A run's numbers do not depend on
which way it trained alongside others: each process is deterministic on its own.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
import time
from pathlib import Path

from rae_nwm_jax.demo.stages import Stage, _log

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false"


def _stage(out: Path, name: str, cfg: dict, single_thread: bool) -> Stage:
    from rae_nwm_jax.flow.path import DINO_REG_INPUT

    # DINO-Reg's fixed input is part of what the stage trained (a change retrains it), and so are
    # single-threaded kernels (they may round reductions differently).
    extra = {"dino_reg_input": DINO_REG_INPUT} if cfg["train"]["objective"] == "dino_reg" else {}
    return Stage(out, name, {"config": cfg, **extra, **({"xla_flags": SINGLE_THREAD} if single_thread else {})})


def _last_step(workdir: Path) -> int:
    path = workdir / "metrics.jsonl"
    if not path.is_file():
        return 0
    step = 0
    with open(path) as f:
        for line in f:
            if '"step"' in line:
                try:
                    step = max(step, int(json.loads(line).get("step", 0)))
                except ValueError:  # a line being written
                    pass
    return step


def _launch(st: Stage, cfg: dict) -> subprocess.Popen:
    cfg = {**cfg, "train": {**cfg["train"], "progress": False}}  # the parent draws one bar for all runs
    conf = st.dir / "demo_train_config.py"
    conf.write_text(f"def get_config():\n    return {cfg!r}\n")
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"{env.get('XLA_FLAGS', '')} {SINGLE_THREAD}".strip()
    log = open(st.dir / "train.log", "w")
    return subprocess.Popen([sys.executable, "-m", "rae_nwm_jax.cli", "train", "--config", str(conf),
                             "--workdir", str(st.dir)], stdout=log, stderr=subprocess.STDOUT, env=env)


def _failed(name: str, st: Stage, code: int) -> RuntimeError:
    tail = (st.dir / "train.log").read_text()[-3000:]
    return RuntimeError(f"{name}: `rae-nwm train` exited with status {code}; the end of {st.dir / 'train.log'}:\n{tail}")


def train_models(out: Path, runs: dict[str, dict], workers: int = 1) -> dict[str, Stage]:
    """``{stage name: training config}`` -> the finished stages (reused when their inputs are unchanged)."""
    from tqdm.auto import tqdm

    stages = {name: _stage(out, name, cfg, workers > 1) for name, cfg in runs.items()}
    todo = [name for name, st in stages.items() if not st.done]
    if not todo:
        return stages
    total = sum(runs[n]["train"]["num_steps"] for n in todo)
    _log(f"training {len(todo)} models ({', '.join(todo)}), {total} steps in all, "
         f"{min(workers, len(todo))} at a time")
    if workers <= 1:
        from rae_nwm_jax.runners.train import TrainJob, run_train

        for name in todo:
            res = run_train(TrainJob(config=runs[name], workdir=str(stages[name].dir)))
            if res.results["status"] != "done":
                raise RuntimeError(f"{name}: training stopped with status {res.results['status']!r} at step "
                                   f"{res.results['step']}")
            stages[name].finish({"step": res.results["step"]})
        return stages
    pending, running = list(todo), {}
    with tqdm(total=total, desc="train (all runs)", unit="step", dynamic_ncols=True) as bar:
        while pending or running:
            while pending and len(running) < workers:
                name = pending.pop(0)
                running[name] = (_launch(stages[name], runs[name]), time.perf_counter())
            time.sleep(0.5)
            bar.n = sum(min(_last_step(stages[n].dir), runs[n]["train"]["num_steps"]) for n in todo)
            bar.refresh()
            for name, (proc, t0) in list(running.items()):
                code = proc.poll()
                if code is None:
                    continue
                del running[name]
                if code != 0:
                    for other, _ in running.values():
                        other.kill()
                    raise _failed(name, stages[name], code)
                stages[name].finish({"step": runs[name]["train"]["num_steps"], "process_seconds": time.perf_counter() - t0})
    return stages
