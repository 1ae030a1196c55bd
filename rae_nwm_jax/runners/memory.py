"""``rae-nwm plan-memory``: memory per chip of a config's train step on a data / FSDP mesh, before renting it."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.options import option
from rae_nwm_jax.runners import RunResult, runner


@dataclasses.dataclass(frozen=True)
class PlanMemoryJob:
    """``rae-nwm plan-memory``: params, AdamW moments and EMA per chip (exact shard bytes) and XLA's
    memory analysis of the compiled train step (activations and temporaries at the micro-batch)."""

    config: str = option("rae_nwm_b", "config name (rae_nwm_jax/configs) or a path to a .py file")
    mesh: str = option("data=8", "mesh as axis=size pairs: data=8, fsdp=8 or data=2,fsdp=4 (on a CPU host, "
                       "that many fake CPU devices compile the step)")
    micro_batch: int = option(1, "observations per chip in one micro-batch (each with data.goals_per_obs goals)")
    grad_accum: int = option(1, "micro-batches per step (train.grad_accum); adds one gradient accumulator")
    compile_depth: int | None = option(None, "compile at backbone depths N and N+1 and extrapolate XLA's figures "
                                       "linearly to the config's depth (faster for deep presets); the state "
                                       "bytes stay exact", type=int)
    state_only: bool = option(False, "only the exact state bytes (seconds for any preset); skip compiling")
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set model.dtype=float32 (repeatable)",
                                        flag="--set", nargs="append")
    json: str | None = option(None, "also write the figures to this .json file", path="file")


@runner
def run_plan_memory(job: PlanMemoryJob) -> RunResult:
    import os

    from rae_nwm_jax.train.memory import ensure_devices, parse_mesh

    mesh = parse_mesh(job.mesh)
    # The step is compiled, never run: the backend's code-generation level changes no buffer (same
    # figures) and halves the compile time. XLA reads the flag when JAX starts its backends.
    if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
        os.environ["XLA_FLAGS"] = (os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0").strip()
    ensure_devices(mesh["data"] * mesh["fsdp"])  # before anything else starts JAX's backends
    import json

    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.runners.train import distillation_teacher
    from rae_nwm_jax.train.memory import plan_memory

    config = apply_overrides(load_config(job.config), job.overrides)
    name = Path(job.config).stem
    plan = plan_memory(config, mesh, job.micro_batch, grad_accum=job.grad_accum, name=name,
                       compile_depth=job.compile_depth, state_only=job.state_only,
                       teacher=distillation_teacher(config))
    paths = []
    if job.json:
        Path(job.json).write_text(json.dumps(plan.as_dict(), indent=1) + "\n")
        paths.append(Path(job.json))
    return RunResult(plan.as_dict(), paths, plan.table())
