"""One library function per job, the same for the command line, the demo and notebooks.

Each runner takes a job dataclass (its fields are the job's settings, with their defaults and the
help ``rae-nwm`` shows: ``rae_nwm_jax.options``) and returns a :class:`RunResult`. The CLI only
parses flags into the job and prints ``result.text``.

    from rae_nwm_jax.runners.evaluate import PlanJob, run_plan
    res = run_plan(PlanJob(checkpoint="wm", cache="cache", data="data", dataset="recon", out="out"))
    res.results["recon"]["ate"], res.paths
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path


@dataclasses.dataclass
class RunResult:
    """``results``: the job's numbers (JSON-able); ``paths``: the files it wrote; ``text``: what the
    command line prints (a report table, the paths); ``objects``: arrays and records a notebook may
    want beside the numbers (e.g. ``run_plan``'s ``PlanningRun``)."""

    results: dict
    paths: list[Path] = dataclasses.field(default_factory=list)
    text: str = ""
    objects: dict = dataclasses.field(default_factory=dict)  # what is not JSON (e.g. the planning run), for notebooks


def runner(fn):
    """Mark a ``run_*(job)`` function: the job's output folders and files (fields declared with
    ``option(path=...)``) are checked before any work (``rae_nwm_jax.outputs``), from the command
    line and from Python alike."""

    @functools.wraps(fn)
    def run(job):
        from rae_nwm_jax.outputs import check_job_outputs

        check_job_outputs(job)
        return fn(job)

    return run
