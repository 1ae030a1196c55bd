"""``rae-nwm train``: a config (preset name or file) plus ``--set`` overrides, trained or resumed in
its workdir, on every device of every process (``jax.distributed`` from the launcher's environment)."""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.flow.samplers import ODE_METHODS
from rae_nwm_jax.options import option, renamed_fields
from rae_nwm_jax.runners import RunResult, runner


class NonFiniteTraining(InputError):
    """Training stopped at a non-finite loss or gradient (too high a learning rate, or NaN/inf data)."""


@dataclasses.dataclass(frozen=True)
class TrainJob:
    config: str | dict = option("rae_nwm_b", "config name (rae_nwm_jax/configs) or a path to a .py file "
                                "(from Python also the config dict itself)")
    # min_free: the loop itself checks for room for one checkpoint of the model it builds.
    workdir: str | None = option(None, "checkpoints + metrics (default: runs/<config>); resumes if present",
                                 path="dir", min_free=1 << 20)
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set train.lr=2e-4 (repeatable)",
                                        flag="--set", nargs="append")


@runner
def run_train(job: TrainJob) -> RunResult:
    from rae_nwm_jax.train.distributed import maybe_initialize_distributed

    dist = maybe_initialize_distributed()  # before anything touches the devices
    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.train.loop import train

    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(name)s: %(message)s")
    if isinstance(job.config, dict):
        if job.workdir is None:
            raise InputError("TrainJob(config=<dict>) needs a workdir")
        config, workdir = apply_overrides(job.config, job.overrides), job.workdir
    else:
        config = apply_overrides(load_config(job.config), job.overrides)
        workdir = job.workdir or os.path.join("runs", os.path.splitext(os.path.basename(job.config))[0])
    if job.workdir is None:
        from rae_nwm_jax.outputs import check_output_dir

        check_output_dir(workdir, "workdir", 1 << 20)
    logging.getLogger("rae_nwm_jax").info("distributed: %s; workdir %s", dist, workdir)
    out = train(config, workdir, teacher=distillation_teacher(config))
    if out["status"] == "nonfinite":
        good = sorted(int(p.name) for p in Path(workdir, "checkpoints").glob("*") if p.name.isdigit())
        where = f"{workdir}/checkpoints/{good[-1]} is the last good state" if good else "no checkpoint was written before it"
        raise NonFiniteTraining(f"stopped at step {out['step'] + 1}: non-finite loss or gradient; {where} "
                                "(lower train.lr, or look for NaN/inf in the data)")
    results = {"status": out["status"], "step": out["step"], "losses": out["losses"]}
    return RunResult(results, [Path(workdir)], f"{workdir}: {out['status']} at step {out['step']}")


def distillation_teacher(config: dict) -> tuple | None:
    """``(WorldModelConfig, variables)`` of a reflow config's ``train.distill.teacher`` (any source
    ``load_world_model`` reads; ``train.distill.weights``, default ``ema``), else None: what
    ``train.loop.train(..., teacher=...)`` starts the student from."""
    if config["train"].get("objective") != "reflow":
        return None
    from rae_nwm_jax.api import load_world_model

    distill = config["train"]["distill"]
    wm = load_world_model(distill["teacher"], weights=distill.get("weights", "ema"))
    return wm.cfg, wm.variables


@renamed_fields(steps="student_steps", num_steps="train_steps")
@dataclasses.dataclass(frozen=True)
class DistillJob:
    """``rae-nwm distill``: a few-step student of a world model by reflow (``flow.reflow.reflow_loss``),
    trained through the same loop as ``train`` (sharded, resumable, orbax checkpoints); the student
    starts as the teacher and records its sampler in its config, so every command loads it as any
    world model (pass ``--sampler-steps`` equal to its ``--student-steps``)."""

    teacher: str = option(help="teacher: a training workdir (its config is reused), a world-model folder (--config), or a Hub "
                                "repo id / hf:// path")
    workdir: str = option(help="the student's workdir (resumes if present)", path="dir", min_free=1 << 20)
    student_steps: int = option(4, "Euler steps the student is distilled for (its evaluations per prediction)",
                                aliases=("--steps",))
    teacher_sampler: str = option("euler", "the teacher's ODE sampler", choices=ODE_METHODS)
    teacher_steps: int = option(49, "the teacher's sampler steps (49 = reference)")
    train_steps: int = option(1000, "distillation training steps (train.num_steps of the student's run)",
                              aliases=("--num-steps",))
    config: str | None = option(None, "training config for the data, batch and optimizer (default: the teacher "
                                      "workdir's own)")  # fmt: skip
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set train.lr=1e-4 (repeatable)",
                                        flag="--set", nargs="append")


def distill_config(job: DistillJob) -> dict:
    """The student's training config: the teacher's (or ``job.config``) with the reflow objective, a
    constant-then-decaying learning rate from the teacher's final one, and the student's sampler."""
    import copy

    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.train.checkpoint import trained_config

    saved = trained_config(job.teacher) if Path(job.teacher).is_dir() else None
    if job.config is None and saved is None:
        raise InputError(f"{job.teacher} holds no training config (a world-model folder or a .pth.tar): pass --config "
                         "for the data and the optimizer")  # fmt: skip
    config = copy.deepcopy(load_config(job.config) if job.config is not None else saved)
    tcfg = config["train"]
    end = float(tcfg.get("end_lr") or tcfg["lr"])
    tcfg.update(objective="reflow", num_steps=job.train_steps, epochs=None, lr=end, end_lr=end / 10, warmup_steps=0,
                decay_steps=None, distill={"teacher": str(Path(job.teacher).absolute()),
                                           "teacher_sampler": job.teacher_sampler,
                                           "teacher_steps": job.teacher_steps, "student_steps": job.student_steps})
    config["sampler"] = {"method": "euler", "num_steps": job.student_steps}
    return apply_overrides(config, job.overrides)


@runner
def run_distill(job: DistillJob) -> RunResult:
    if job.student_steps < 1 or job.teacher_steps < 1:
        raise InputError("--student-steps and --teacher-steps must be >= 1")
    from rae_nwm_jax import hub

    # A Hub teacher (org/name, hf://...) is fetched into the cache; its snapshot path is recorded.
    job = dataclasses.replace(job, teacher=str(hub.resolve(job.teacher, "teacher world model")))
    if not Path(job.teacher).exists():
        raise InputError(f"no teacher at {job.teacher}")
    res = run_train(TrainJob(config=distill_config(job), workdir=job.workdir))
    res.text += f"; a {job.student_steps}-step student of {job.teacher} (sample it with {job.student_steps} Euler steps)"
    return res
