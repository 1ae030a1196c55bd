"""The demo's training stages: every (model, seed) run of the real training loop, one after another.

One training step of the demo's model is a few milliseconds of many small kernels. With
``demo.single_thread_kernels`` the demo runs XLA's CPU kernels single-threaded for its own process:
the flag is added to ``XLA_FLAGS`` before JAX starts its backends, and a process whose JAX already
runs keeps its kernels. The runs train one at a time, in one process. Timings behind both choices:
docs/results.md#demo-training-step.
"""

from __future__ import annotations

import os
from pathlib import Path

from rae_nwm_jax.demo.stages import Stage, progress

SINGLE_THREAD = "--xla_cpu_multi_thread_eigen=false"
# Training settings that change how a run executes, not the model it trains (not in a stage's key).
HOW_IT_RUNS = ("checkpoint_every", "async_checkpointing")


def single_thread_kernels() -> bool:
    """Ask XLA's CPU backend for single-threaded kernels if it has not started yet; whether they are on."""
    try:
        from jax._src.xla_bridge import backends_are_initialized
    except ImportError:  # a jax without it: only the environment can tell
        return SINGLE_THREAD in os.environ.get("XLA_FLAGS", "")
    if not backends_are_initialized() and SINGLE_THREAD not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = f"{os.environ.get('XLA_FLAGS', '')} {SINGLE_THREAD}".strip()
    return SINGLE_THREAD in os.environ.get("XLA_FLAGS", "")


def _stage(out: Path, name: str, cfg: dict) -> Stage:
    from rae_nwm_jax.flow.path import DINO_REG_INPUT

    # DINO-Reg's fixed input is part of what the stage trained (a change retrains it). The kernels'
    # threading is not: like the thread count, it is how a run executes, not what it trains; nor is
    # how often it checkpoints (the steps are the same).
    extra = {"dino_reg_input": DINO_REG_INPUT} if cfg["train"]["objective"] == "dino_reg" else {}
    trained = {**cfg, "train": {k: v for k, v in cfg["train"].items() if k not in HOW_IT_RUNS}}
    return Stage(out, name, {"config": trained, **extra})


def train_models(out: Path, runs: dict[str, dict]) -> dict[str, Stage]:
    """``{stage name: training config}`` -> the finished stages (reused when their inputs are unchanged)."""
    from rae_nwm_jax.runners.train import TrainJob, run_train

    stages = {name: _stage(out, name, cfg) for name, cfg in runs.items()}
    todo = [name for name, st in stages.items() if not st.done]
    for i, name in enumerate(todo):
        cfg = runs[name]
        progress(f"{name} ({i + 1} of {len(todo)} to train): {cfg['train']['num_steps']} steps "
             f"({cfg['train']['objective']}, seed {cfg['train']['seed']})")
        stages[name].start_clock()  # its own time, not since the first run began
        res = run_train(TrainJob(config=cfg, workdir=str(stages[name].dir)))
        if res.results["status"] != "done":
            raise RuntimeError(f"{name}: training stopped with status {res.results['status']!r} at step "
                               f"{res.results['step']}")
        stages[name].finish({"step": res.results["step"]})
    return stages
