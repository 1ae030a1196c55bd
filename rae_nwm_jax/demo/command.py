"""``rae-nwm demo``: its job (the flags) and its runner, which calls :func:`rae_nwm_jax.demo.run_demo`.

The demo composes the runners of ``rae_nwm_jax.runners`` (collect, cache, train, eval, plan, navigate);
its own command lives here, beside it, so that nothing in ``rae_nwm_jax.runners`` imports the demo.
"""

from __future__ import annotations

import dataclasses
import json
import logging
from pathlib import Path

from rae_nwm_jax.options import option
from rae_nwm_jax.runners import RunResult, runner


@dataclasses.dataclass(frozen=True)
class DemoJob:
    out: str = option("demo_out", "output directory (re-running resumes here)", path="dir")
    encoder: str | None = option(None, "converted or Hugging Face DINOv2 folder (default: a randomly initialised "
                                 "small DINOv2)")
    config: str = option("demo", "config name (rae_nwm_jax/configs) or a path (default: demo)")
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set demo.trajectories=8 (repeatable)",
                                        flag="--set", nargs="append")


@runner
def run_demo_job(job: DemoJob) -> RunResult:
    """Run (or resume) the demo under ``job.out``: the metrics as results, ``report.md`` and
    ``metrics.json`` as paths."""
    from rae_nwm_jax.demo import run_demo

    logging.basicConfig(level=logging.WARNING)
    metrics = run_demo(job.out, encoder=job.encoder, config=job.config, overrides=job.overrides)
    out = Path(job.out)
    return RunResult(json.loads(json.dumps(metrics, default=float)), [out / "report.md", out / "metrics.json"], "")
