"""``rae-nwm serve`` (a warm, batching planning server) and ``rae-nwm export planner`` (the same
planner as a ``jax.export`` program). Both build one :class:`rae_nwm_jax.serve.planner.Planner`."""

from __future__ import annotations

import dataclasses

from rae_nwm_jax.options import count, option, positive
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners import RunResult
from rae_nwm_jax.flow.samplers import METHODS
from rae_nwm_jax.runners.evaluate import CEM_FLAGS, NORM_HELP, SAMPLER_HELP, SHIFT_HELP, STEPS_HELP, TRUST_HELP
from rae_nwm_jax.serve.planner import Limits

@dataclasses.dataclass(frozen=True)
class PlannerOptions:
    """What the planner is made of; shared by ``serve`` and ``export planner``."""

    stats: str | None = option(None, "RAE latent statistics for --encoder (default: the folder's stats.npz)")
    dataset: str | None = option(None, "dataset whose metric_waypoint_spacing turns actions into metres")
    spacing: float | None = option(None, "metres per model waypoint unit (overrides --dataset)", type=positive)
    prior: str = option("default", "CEM prior: a name (planning.trajectory_samplers.PRIORS) or a prior .json")
    cem: CEMConfig = option(CEMConfig(), flags=CEM_FLAGS, sampler={"choices": ("curve", "line")})
    sampler: str | None = option(None, SAMPLER_HELP, choices=METHODS)
    sampler_steps: int | None = option(None, STEPS_HELP, type=count)
    sampler_shift: float | None = option(None, SHIFT_HELP, type=positive)
    max_batch: int = option(8, "planning problems per compiled call (batches are padded to powers of two)")
    weights: str = option("ema", "ema | params (workdir) | model (PyTorch checkpoint)")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    ignore_normalization: bool = option(False, NORM_HELP)


@dataclasses.dataclass(frozen=True, kw_only=True)
class ServeJob(PlannerOptions):
    """``rae-nwm serve``: compile and warm the planner, then answer HTTP requests (``serve.app``)."""

    checkpoint: str = option(help="world model: converted folder, training workdir or .pth.tar")
    encoder: str = option(help="encoder folder (the one the world model's tokens came from)")
    host: str = option("127.0.0.1", "address to bind (0.0.0.0 exposes the server to the network)")
    port: int = option(8000, "TCP port")
    max_wait_ms: float = option(10.0, "how long a step waits for others to share its planner call")
    max_sessions: int = option(64, "open sessions at most")
    max_body_mb: float = option(8.0, "largest request body, MiB")
    limits: Limits = option(Limits(), flags={
        "max_samples": ("--max-samples", "largest num_samples a session may ask for"),
        "max_opt_steps": ("--max-opt-steps", "most CEM iterations a session may ask for"),
        "max_sampler_steps": ("--max-sampler-steps", "most sampler steps a session may ask for"),
    })


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportPlannerJob(PlannerOptions):
    """``rae-nwm export planner``: the encoder + CEM planner serialized with ``jax.export``."""

    checkpoint: str = option(help="world model: converted folder, training workdir or .pth.tar", positional=True)
    out: str = option(help="output folder: planner.bin, weights.npz, planner.json, load_planner.py",
                      positional=True, path="dir")  # fmt: skip
    encoder: str = option(help="encoder folder (the one the world model's tokens came from)")
    platforms: tuple[str, ...] = option(("cpu",), "platforms to lower for", choices=("cpu", "cuda", "tpu", "rocm"))
    view_size: tuple[int, ...] | None = option(None, "input image height and width (default: the encoder's size)",
                                               type=int, nargs="+")


def build_planner(job: PlannerOptions):
    """The :class:`Planner` a job describes: the world model, the encoder at the model's grid, the
    dataset's waypoint spacing, the prior and the CEM settings."""
    from rae_nwm_jax.api import check_token_normalization, encoder_for, load_world_model
    from rae_nwm_jax.data.nwm_format import spacing_for
    from rae_nwm_jax.errors import InvalidInputError
    from rae_nwm_jax.planning.trajectory_samplers import get_prior
    from rae_nwm_jax.serve.planner import PlanSettings, Planner

    if job.dataset is None and job.spacing is None:
        raise InvalidInputError("pass --dataset NAME or --spacing METRES: the plan's actions are given in metres "
                                "and the model's units depend on the data it was trained on")  # fmt: skip
    spacing = spacing_for(job.dataset, job.spacing)
    wm = load_world_model(job.checkpoint, weights=job.weights, trust_checkpoint=job.trust_checkpoint)
    encoder = encoder_for(wm, job.encoder, stats=job.stats)
    if not job.ignore_normalization:
        check_token_normalization(wm, encoder.raw_stats is not None, f"encoder {job.encoder}")
    sampler = wm.sampler_for(job.sampler, job.sampler_steps, job.sampler_shift)
    default = PlanSettings(job.cem.num_samples, job.cem.opt_steps, sampler.num_steps)
    return Planner(wm, encoder, job.cem, get_prior(job.prior), spacing, default, job.max_batch, sampler.method,
                   sampler.shift)


def _need(*modules: str) -> None:
    import importlib.util

    from rae_nwm_jax.errors import InputError

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(f"{', '.join(missing)} not installed: pip install 'rae-nwm-jax[serve]'")


def run_serve(job: ServeJob) -> RunResult:
    import time

    _need("fastapi", "uvicorn")
    import uvicorn

    from rae_nwm_jax.serve.app import ServerLimits, create_app

    planner = build_planner(job)
    start = time.perf_counter()
    sizes = planner.warm_up()
    print(f"rae-nwm serve: compiled the planner for batches of {sizes} in {time.perf_counter() - start:.1f} s; "
          f"ready on http://{job.host}:{job.port}", flush=True)  # fmt: skip
    limits = ServerLimits(job.limits, int(job.max_body_mb * (1 << 20)), max_sessions=job.max_sessions,
                          max_wait_s=job.max_wait_ms / 1000)
    app = create_app(planner, limits)
    uvicorn.run(app, host=job.host, port=job.port, log_level="warning")
    return RunResult(app.state.metrics.summary(0), [], "rae-nwm serve: stopped")


def run_export_planner(job: ExportPlannerJob) -> RunResult:
    from rae_nwm_jax.errors import InvalidInputError
    from rae_nwm_jax.serve.export import export_planner

    _need("flatbuffers")
    if job.view_size is not None and len(job.view_size) != 2:
        raise InvalidInputError(f"--view-size takes HEIGHT WIDTH, got {list(job.view_size)}")
    planner = build_planner(job)
    out = export_planner(planner, job.out, job.platforms, view_hw=job.view_size)
    return RunResult({"out": str(out), "platforms": list(job.platforms)}, sorted(out.iterdir()),
                     f"wrote {out} (planner.bin for {', '.join(job.platforms)}; load it with {out}/load_planner.py)")
