"""``rae-nwm train``: a config (preset name or file) plus ``--set`` overrides, trained or resumed in
its workdir, on every device of every process (``jax.distributed`` from the launcher's environment)."""

from __future__ import annotations

import dataclasses
import logging
import os
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.options import option
from rae_nwm_jax.runners import RunResult


class NonFiniteTraining(InputError):
    """Training stopped at a non-finite loss or gradient (too high a learning rate, or NaN/inf data)."""


@dataclasses.dataclass(frozen=True)
class TrainJob:
    config: str | dict = option("rae_nwm_b", "config name (rae_nwm_jax/configs) or a path to a .py file "
                                "(from Python also the config dict itself)")
    workdir: str | None = option(None, "checkpoints + metrics (default: runs/<config>); resumes if present",
                                 path="dir")
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set train.lr=2e-4 (repeatable)",
                                        flag="--set", nargs="append")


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
    logging.getLogger("rae_nwm_jax").info("distributed: %s; workdir %s", dist, workdir)
    out = train(config, workdir)
    if out["status"] == "nonfinite":
        good = sorted(int(p.name) for p in Path(workdir, "checkpoints").glob("*") if p.name.isdigit())
        where = f"{workdir}/checkpoints/{good[-1]} is the last good state" if good else "no checkpoint was written before it"
        raise NonFiniteTraining(f"stopped at step {out['step'] + 1}: non-finite loss or gradient; {where} "
                                "(lower train.lr, or look for NaN/inf in the data)")
    results = {"status": out["status"], "step": out["step"], "losses": out["losses"]}
    return RunResult(results, [Path(workdir)], f"{workdir}: {out['status']} at step {out['step']}")
