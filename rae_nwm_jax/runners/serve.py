"""``rae-nwm serve`` (a warm, batching planning server) and ``rae-nwm export planner`` (the same
planner as a ``jax.export`` program). Both build one :class:`rae_nwm_jax.serve.planner.Planner`."""

from __future__ import annotations

import dataclasses
import math

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.options import count, option, positive
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners import RunResult, runner
from rae_nwm_jax.flow.samplers import SAMPLER_METHODS
from rae_nwm_jax.runners.evaluate import (CEM_FLAGS, ENCODER_HELP, NORM_HELP, SAMPLER_HELP, SHIFT_HELP, STEPS_HELP, TRAJECTORY_OPTIONS,
                                         TRUST_HELP)
from rae_nwm_jax.serve.planner import Limits


def _bad(flag: str, value, allowed: str) -> InvalidInputError:
    return InvalidInputError(f"{flag} {value!r} is out of range: {allowed}")


def _check_int(flag: str, value, low: int, high: int | None = None) -> None:
    if not (isinstance(value, int) and not isinstance(value, bool) and value >= low
            and (high is None or value <= high)):
        raise _bad(flag, value, f"an integer in [{low}, {high}]" if high is not None else f"an integer >= {low}")


def _check_real(flag: str, value, low: float, high: float | None = None, low_open: bool = False) -> None:
    real = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
    if not (real and (value > low if low_open else value >= low) and (high is None or value <= high)):
        bound = f"> {low}" if low_open else f">= {low}"
        raise _bad(flag, value, f"a finite number {bound}" + (f" and <= {high}" if high is not None else ""))


@dataclasses.dataclass(frozen=True)
class PlannerOptions:
    """What the planner is made of; shared by ``serve`` and ``export planner``."""

    stats: str | None = option(None, "RAE latent statistics for --encoder (default: the folder's stats.npz)")
    dataset: str | None = option(None, "dataset whose metric_waypoint_spacing turns actions into metres")
    spacing: float | None = option(None, "metres per model waypoint unit (overrides --dataset)", type=positive)
    prior: str = option("default", "CEM prior: a name (planning.trajectory_samplers.DATASET_PRIORS) or a prior .json")
    cem: CEMConfig = option(CEMConfig(), flags=CEM_FLAGS, trajectory=TRAJECTORY_OPTIONS)
    sampler: str | None = option(None, SAMPLER_HELP, choices=SAMPLER_METHODS)
    sampler_steps: int | None = option(None, STEPS_HELP, type=count)
    sampler_shift: float | None = option(None, SHIFT_HELP, type=positive)
    max_batch: int = option(8, "planning problems per compiled call (batches are padded to powers of two)")
    weights: str = option("ema", "ema | params (workdir) | model (PyTorch checkpoint)")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    ignore_normalization: bool = option(False, NORM_HELP)
    ignore_encoder: bool = option(False, ENCODER_HELP)

    def check(self) -> None:
        """Refuse out-of-range settings (``InvalidInputError`` naming the flag and the range), before
        anything is loaded or compiled."""
        _check_int("--max-batch", self.max_batch, 1)
        if self.spacing is not None:
            _check_real("--spacing", self.spacing, 0, low_open=True)
        if self.sampler_steps is not None:
            _check_int("--sampler-steps", self.sampler_steps, 1)
        if self.sampler_shift is not None:
            _check_real("--sampler-shift", self.sampler_shift, 0, low_open=True)


MAX_WAIT_MS = 10_000.0  # a step waits at most 10 s for others: longer is a mistake, not a batching choice


@dataclasses.dataclass(frozen=True, kw_only=True)
class ServeJob(PlannerOptions):
    """``rae-nwm serve``: bind the port, compile and warm the planner, then answer HTTP requests
    (``serve.app``). A session idle for ``--session-timeout-s`` seconds is closed."""

    checkpoint: str = option(help="world model: converted folder, training workdir or .pth.tar")
    encoder: str = option(help="encoder folder (the one the world model's tokens came from)")
    host: str = option("127.0.0.1", "address to bind (0.0.0.0 exposes the server to the network)")
    port: int = option(8000, "TCP port, 0..65535 (0: any free port, printed in the ready line)", any_int=True)
    max_wait_ms: float = option(10.0, f"how long a step waits for others to share its planner call, "
                                      f"0..{MAX_WAIT_MS:.0f} ms")  # fmt: skip
    max_sessions: int = option(64, "open sessions at most")
    session_timeout_s: float = option(600.0, "seconds a session may stay idle (no step under way) before the server "
                                             "closes it (default 600; > 0)", type=positive)  # fmt: skip
    max_body_mb: float = option(8.0, "largest request body, MiB (> 0)")
    max_image_side: int = option(4096, "largest image side, pixels (larger images are refused with 413)")
    max_image_pixels: int = option(2048 * 2048, "largest image, pixels (refused from its header, before decoding)")
    decode_threads: int = option(2, "images decoded at once (off the event loop; bounds the decoding memory)")
    limits: Limits = option(Limits(), flags={
        "max_samples": ("--max-samples", "largest num_samples a session may ask for"),
        "max_opt_steps": ("--max-opt-steps", "most CEM iterations a session may ask for"),
        "max_sampler_steps": ("--max-sampler-steps", "most sampler steps a session may ask for"),
    })

    def check(self) -> None:
        super().check()
        _check_int("--port", self.port, 0, 65535)
        _check_real("--max-wait-ms", self.max_wait_ms, 0, MAX_WAIT_MS)
        _check_int("--max-sessions", self.max_sessions, 1)
        _check_real("--session-timeout-s", self.session_timeout_s, 0, low_open=True)
        _check_real("--max-body-mb", self.max_body_mb, 0, low_open=True)
        if self.max_body_mb * (1 << 20) < 1:
            raise _bad("--max-body-mb", self.max_body_mb, "at least one byte (1 / 2^20 MiB)")
        _check_int("--max-image-side", self.max_image_side, 1)
        _check_int("--max-image-pixels", self.max_image_pixels, 1)
        _check_int("--decode-threads", self.decode_threads, 1)
        _check_int("--max-samples", self.limits.max_samples, self.cem.num_elites)
        _check_int("--max-opt-steps", self.limits.max_opt_steps, 1)
        _check_int("--max-sampler-steps", self.limits.max_sampler_steps, 1)
        for flag, value, limit_flag, limit in (
                ("--samples", self.cem.num_samples, "--max-samples", self.limits.max_samples),
                ("--opt-steps", self.cem.opt_steps, "--max-opt-steps", self.limits.max_opt_steps),
                ("--sampler-steps", self.sampler_steps, "--max-sampler-steps", self.limits.max_sampler_steps)):
            if value is not None and value > limit:
                raise InvalidInputError(f"{flag} {value} (the sessions' default) is above {limit_flag} {limit}")

    def server_limits(self):
        """The :class:`rae_nwm_jax.serve.app.ServerLimits` these flags give."""
        from rae_nwm_jax.serve.app import ServerLimits

        return ServerLimits(self.limits, int(self.max_body_mb * (1 << 20)), self.max_image_side, self.max_image_pixels,
                            self.max_sessions, self.max_wait_ms / 1000, self.session_timeout_s,
                            self.decode_threads)  # fmt: skip


@dataclasses.dataclass(frozen=True, kw_only=True)
class ExportPlannerJob(PlannerOptions):
    """``rae-nwm export planner``: camera frames -> encoder -> CEM plan, serialized with ``jax.export``."""

    checkpoint: str = option(help="world model: converted folder, training workdir or .pth.tar", positional=True)
    out: str = option(help="output folder: planner.bin, weights.npz, planner.json, load_planner.py",
                      positional=True, path="dir")  # fmt: skip
    encoder: str = option(help="encoder folder (the one the world model's tokens came from)")
    platforms: tuple[str, ...] = option(("cpu",), "platforms to lower for", choices=("cpu", "cuda", "tpu", "rocm"))
    view_size: tuple[int, ...] | None = option(
        None, "the camera frames' height and width in pixels, as the program takes them (it crops and resizes "
              "them as the token cache did; default: the prepared frame size, square)", type=int, nargs="+")

    def check(self) -> None:
        super().check()
        if self.view_size is not None and not (
                len(self.view_size) == 2 and all(isinstance(v, int) and not isinstance(v, bool) and v >= 1
                                                 for v in self.view_size)):
            raise InvalidInputError(f"--view-size takes HEIGHT WIDTH, two integers >= 1 (pixels), "
                                    f"got {list(self.view_size)}")
        if not self.platforms:
            raise InvalidInputError("--platforms: name at least one of cpu, cuda, tpu, rocm")


def frame_size_for(checkpoint: str) -> int:
    """The side of the frames the world model's token cache was encoded from: a training workdir's
    recorded ``data.image_size``, else NWM's 224 (``nwm_format.IMAGE_SIZE``; world-model folders and
    PyTorch checkpoints record none)."""
    from rae_nwm_jax.data.nwm_format import IMAGE_SIZE
    from rae_nwm_jax.hub import resolve
    from rae_nwm_jax.model.store import is_world_model_dir
    from rae_nwm_jax.train.checkpoint import trained_config

    path = resolve(checkpoint, "world model")
    if path.is_dir() and not is_world_model_dir(path):
        size = ((trained_config(path) or {}).get("data") or {}).get("image_size")
        if size is not None:
            return int(size)
    return IMAGE_SIZE


def build_planner(job: PlannerOptions):
    """The :class:`Planner` a job describes: the world model, the encoder at the model's grid, the
    dataset's waypoint spacing, the prior, the CEM settings and the frame size of the model's
    training frames (:func:`frame_size_for`)."""
    from rae_nwm_jax.api import check_encoder, check_token_normalization, encoder_for, load_world_model
    from rae_nwm_jax.data.nwm_format import spacing_for
    from rae_nwm_jax.planning.trajectory_samplers import get_prior
    from rae_nwm_jax.serve.planner import PlanSettings, Planner

    job.check()
    if job.dataset is None and job.spacing is None:
        raise InvalidInputError("pass --dataset NAME or --spacing METRES: the plan's actions are given in metres "
                                "and the model's units depend on the data it was trained on")  # fmt: skip
    spacing = spacing_for(job.dataset, job.spacing)
    wm = load_world_model(job.checkpoint, weights=job.weights, trust_checkpoint=job.trust_checkpoint)
    encoder = encoder_for(wm, job.encoder, stats=job.stats)
    if not job.ignore_normalization:
        check_token_normalization(wm, encoder.raw_stats is not None, f"encoder {job.encoder}")
    if not job.ignore_encoder:
        from rae_nwm_jax.data.token_cache import encoder_identity
        from rae_nwm_jax.hub import resolve

        check_encoder(wm, encoder_identity(resolve(job.encoder, "encoder"), job.stats), f"encoder {job.encoder}")
    sampler = wm.sampler_for(job.sampler, job.sampler_steps, job.sampler_shift)
    default = PlanSettings(job.cem.num_samples, job.cem.opt_steps, sampler.num_steps)
    return Planner(wm, encoder, job.cem, get_prior(job.prior), spacing, default, job.max_batch, sampler.method,
                   sampler.shift, frame_size_for(job.checkpoint))


def _need(*modules: str) -> None:
    import importlib.util

    from rae_nwm_jax.errors import InputError

    missing = [m for m in modules if importlib.util.find_spec(m) is None]
    if missing:
        raise InputError(f"{', '.join(missing)} not installed: pip install 'rae-nwm-jax[serve]'")


def listen_socket(host: str, port: int):
    """A TCP socket bound to ``host:port`` (port 0: any free one), not yet listening; a taken port or
    an unknown host is an ``InputError`` naming both."""
    import socket

    from rae_nwm_jax.errors import InputError

    try:
        family, kind, proto, _, address = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM,
                                                             flags=socket.AI_PASSIVE)[0]  # fmt: skip
    except socket.gaierror as e:
        raise InputError(f"--host {host}: not an address this machine can listen on ({e.strerror})") from None
    sock = socket.socket(family, kind, proto)
    try:
        # Rebinding a port a previous server left in TIME_WAIT; a port another socket holds still fails.
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.bind(address)
    except OSError as e:
        sock.close()
        raise InputError(f"cannot listen on {host}:{port} (--host, --port): {e.strerror}") from None
    return sock


@runner
def run_serve(job: ServeJob) -> RunResult:
    """Check the flags, bind the port (before anything is compiled), build and warm the planner,
    then serve until SIGINT / SIGTERM; prints the ready line once the server accepts requests."""
    import time

    job.check()
    _need("fastapi", "uvicorn")
    import uvicorn

    from rae_nwm_jax.serve.app import create_app

    class Server(uvicorn.Server):
        ready = ""

        async def startup(self, sockets=None):
            await super().startup(sockets=sockets)
            if self.started:
                print(self.ready, flush=True)

        def handle_exit(self, sig, frame):
            super().handle_exit(sig, frame)
            # uvicorn re-raises the signal once it has shut down (KeyboardInterrupt, or death by
            # SIGTERM); here the signal means "stop": run_serve returns.
            self._captured_signals.clear()

    sock = listen_socket(job.host, job.port)
    try:
        planner = build_planner(job)
        try:
            job.limits.check(planner.default, job.cem.num_elites)
        except InvalidInputError as e:
            raise InvalidInputError(f"the sessions' default settings are outside the server's limits: {e} "
                                    "(--samples, --opt-steps, --sampler-steps against --max-samples, "
                                    "--max-opt-steps, --max-sampler-steps)") from None
        start = time.perf_counter()
        sizes = planner.warm_up()
        app = create_app(planner, job.server_limits())
        host, port = sock.getsockname()[:2]
        server = Server(uvicorn.Config(app, log_level="warning"))
        server.ready = (f"rae-nwm serve: compiled the planner for batches of {sizes} in "
                        f"{time.perf_counter() - start:.1f} s; ready on http://"
                        f"{f'[{host}]' if ':' in host else host}:{port}")  # fmt: skip
        server.run(sockets=[sock])
    finally:
        sock.close()
    return RunResult(app.state.metrics.summary(0), [], "rae-nwm serve: stopped")


@runner
def run_export_planner(job: ExportPlannerJob) -> RunResult:
    from rae_nwm_jax.serve.export import export_planner

    job.check()
    _need("flatbuffers")
    planner = build_planner(job)
    out = export_planner(planner, job.out, job.platforms, view_hw=job.view_size)
    return RunResult({"out": str(out), "platforms": list(job.platforms)}, sorted(out.iterdir()),
                     f"wrote {out} (planner.bin for {', '.join(job.platforms)}; load it with {out}/load_planner.py)")
