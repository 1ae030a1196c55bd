"""The planning server's HTTP application (FastAPI): sessions, batching, metrics.

Endpoints (JSON in and out; errors are ``{"error": message}`` with a 4xx status):

* ``POST /sessions`` ``{"goal": base64 image, "seed": int?, "settings": {num_samples, opt_steps,
  sampler_steps}?}`` -> ``{"session", "seed", "settings", "horizon", "context", "image_size"}``.
* ``POST /sessions/{id}/step`` with the current view, either as the raw body (``Content-Type:
  image/png`` or ``image/jpeg``) or as ``{"image": base64}`` -> ``{"session", "step", "actions"
  [H, 3] (dx, dy metres, dyaw rad, the agent's frame), "actions_normalized" [H, 3], "score",
  "batch_size", "timing": {"queue_s", "plan_s", "total_s"}}``. The session keeps its last ``C``
  views (the first view repeated at the start); decision ``k`` uses ``planner.step_key(seed, k)``.
* ``DELETE /sessions/{id}``, ``GET /health``, ``GET /metrics`` (request counts by route and status,
  step latency percentiles, planner batch sizes).

Batching: steps wait at most ``max_wait_s`` for others (at most ``planner.max_batch``), then run as
one planner call per distinct setting, on one worker thread, so the event loop keeps answering.
A failed decision leaves its sessions as they were; other sessions are not touched.
"""

import asyncio
import base64
import binascii
import collections
import contextlib
import dataclasses
import io
import json
import secrets
import time
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.serve.planner import Limits, PlanSettings, Planner, step_key


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """Request limits besides the planner settings'."""

    settings: Limits = Limits()
    max_body_bytes: int = 8 << 20
    max_image_side: int = 4096
    max_sessions: int = 64
    max_wait_s: float = 0.01


class HTTPError(Exception):
    def __init__(self, status: int, message: str):
        super().__init__(message)
        self.status = status


@dataclasses.dataclass
class Session:
    id: str
    seed: int
    settings: PlanSettings
    goal: np.ndarray  # [L, D]
    context: np.ndarray | None = None  # [C, L, D], None before the first view
    steps: int = 0
    busy: bool = False


@dataclasses.dataclass
class _Step:
    session: Session
    view: np.ndarray  # [H, W, 3] float in [0, 1]
    arrived: float
    future: asyncio.Future


class Metrics:
    def __init__(self, window: int = 10_000):
        self.requests: collections.Counter = collections.Counter()
        self.batch_sizes: collections.Counter = collections.Counter()
        self.latency = collections.deque(maxlen=window)
        self.decisions = 0

    def summary(self, sessions: int) -> dict:
        lat = np.asarray(self.latency, np.float64)
        pct = {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)} if len(lat) else {}
        return {"requests": dict(sorted(self.requests.items())), "decisions": self.decisions,
                "planner_calls": sum(self.batch_sizes.values()),
                "batch_sizes": {str(k): v for k, v in sorted(self.batch_sizes.items())},
                "step_latency_s": {"count": len(lat), **pct, "max": float(lat.max()) if len(lat) else None},
                "sessions_open": sessions}  # fmt: skip


def decode_image(data: bytes, max_side: int, what: str) -> np.ndarray:
    """PNG/JPEG bytes -> ``[H, W, 3]`` float32 in [0, 1]; a 400/413 naming ``what`` otherwise."""
    from PIL import Image, UnidentifiedImageError

    try:
        with Image.open(io.BytesIO(data)) as im:
            if max(im.size) > max_side:
                raise HTTPError(413, f"{what}: image of {im.size[0]}x{im.size[1]} px is larger than this "
                                     f"server's {max_side} px limit")  # fmt: skip
            rgb = np.asarray(im.convert("RGB"), np.float32) / 255.0
    except (UnidentifiedImageError, OSError, ValueError, Image.DecompressionBombError) as e:
        raise HTTPError(400, f"{what}: not a readable PNG or JPEG image ({e})") from None
    return rgb


def _b64(value, what: str) -> bytes:
    if not isinstance(value, str):
        raise HTTPError(422, f"{what} must be a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise HTTPError(400, f"{what} is not valid base64") from None


class Batcher:
    """Collects steps for up to ``max_wait_s`` (or ``max_batch`` of them) and plans them together."""

    def __init__(self, planner: Planner, max_wait_s: float, metrics: Metrics):
        self.planner, self.max_wait_s, self.metrics = planner, max_wait_s, metrics
        self.queue: asyncio.Queue = asyncio.Queue()
        self.executor = ThreadPoolExecutor(1, thread_name_prefix="planner")

    async def submit(self, step: _Step):
        await self.queue.put(step)
        return await step.future

    async def run(self):
        loop = asyncio.get_running_loop()
        while True:
            batch = [await self.queue.get()]
            deadline = loop.time() + self.max_wait_s
            while len(batch) < self.planner.max_batch:
                try:
                    batch.append(self.queue.get_nowait() if self.queue.qsize() else
                                 await asyncio.wait_for(self.queue.get(), max(deadline - loop.time(), 0)))
                except (asyncio.TimeoutError, asyncio.QueueEmpty):
                    break
            groups: dict[PlanSettings, list[_Step]] = {}
            for step in batch:
                groups.setdefault(step.session.settings, []).append(step)
            for settings, steps in groups.items():
                started = time.perf_counter()
                try:
                    contexts, plan = await loop.run_in_executor(self.executor, self._decide, settings, steps)
                except Exception as e:  # noqa: BLE001 -- handed to each waiting request, which re-raises it
                    for step in steps:
                        step.future.set_exception(e)
                    continue
                took = time.perf_counter() - started
                self.metrics.batch_sizes[len(steps)] += 1
                for i, step in enumerate(steps):
                    s = step.session
                    result = {"session": s.id, "step": s.steps, "actions": plan.actions[i].tolist(),
                              "actions_normalized": plan.actions_normalized[i].tolist(),
                              "score": float(plan.score[i]), "batch_size": len(steps),
                              "timing": {"queue_s": started - step.arrived, "plan_s": took}}  # fmt: skip
                    s.context, s.steps = contexts[i], s.steps + 1
                    step.future.set_result(result)

    def _decide(self, settings: PlanSettings, steps: list[_Step]):
        """Encode the views (one call per image size), update contexts (not committed), plan."""
        views: list = [None] * len(steps)
        by_shape: dict[tuple, list[int]] = {}
        for i, step in enumerate(steps):
            by_shape.setdefault(step.view.shape, []).append(i)
        for idx in by_shape.values():
            for i, tok in zip(idx, self.planner.encode(np.stack([steps[i].view for i in idx]))):
                views[i] = tok
        contexts = []
        for step, tok in zip(steps, views):
            ctx = step.session.context
            contexts.append(np.repeat(tok[None], self.planner.context, axis=0) if ctx is None
                            else np.concatenate([ctx[1:], tok[None]]))
        keys = np.stack([step_key(step.session.seed, step.session.steps) for step in steps])
        goals = np.stack([step.session.goal for step in steps])
        return contexts, self.planner.plan(np.stack(contexts), goals, keys, settings)


def create_app(planner: Planner, limits: ServerLimits = ServerLimits()):
    """The FastAPI application around a warm ``planner``."""
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse

    sessions: dict[str, Session] = {}
    metrics = Metrics()
    batcher = Batcher(planner, limits.max_wait_s, metrics)

    @contextlib.asynccontextmanager
    async def lifespan(app):
        task = asyncio.create_task(batcher.run())
        yield
        task.cancel()
        batcher.executor.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="rae-nwm planning server", lifespan=lifespan)
    app.state.sessions, app.state.metrics, app.state.planner = sessions, metrics, planner

    @app.middleware("http")
    async def count(request: Request, call_next):
        response = await call_next(request)
        route = request.scope.get("route")
        metrics.requests[f"{request.method} {getattr(route, 'path', 'unmatched')} {response.status_code}"] += 1
        return response

    @app.exception_handler(HTTPError)
    async def http_error(request: Request, e: HTTPError):
        return JSONResponse({"error": str(e)}, status_code=e.status)

    async def body(request: Request) -> bytes:
        declared = request.headers.get("content-length")
        if declared is not None and declared.isdigit() and int(declared) > limits.max_body_bytes:
            raise HTTPError(413, f"request body of {declared} bytes is over this server's {limits.max_body_bytes}")
        data = bytearray()
        async for chunk in request.stream():
            data += chunk
            if len(data) > limits.max_body_bytes:
                raise HTTPError(413, f"request body is over this server's {limits.max_body_bytes} bytes")
        return bytes(data)

    async def json_body(request: Request) -> dict:
        try:
            value = json.loads(await body(request))
        except (json.JSONDecodeError, UnicodeDecodeError) as e:
            raise HTTPError(400, f"the body is not JSON ({e})") from None
        if not isinstance(value, dict):
            raise HTTPError(422, "the body must be a JSON object")
        return value

    def session_of(sid: str) -> Session:
        if sid not in sessions:
            raise HTTPError(404, f"no open session {sid!r}")
        return sessions[sid]

    @app.get("/health")
    async def health():
        return {"status": "ready", "sessions": len(sessions), "max_batch": planner.max_batch,
                "context": planner.context, "horizon": planner.cem.horizon, "image_size": planner.image_size}

    @app.get("/metrics")
    async def get_metrics():
        return metrics.summary(len(sessions))

    @app.post("/sessions")
    async def open_session(request: Request):
        req = await json_body(request)
        unknown = set(req) - {"goal", "seed", "settings"}
        if unknown:
            raise HTTPError(422, f"unknown fields {sorted(unknown)}; expected goal, seed, settings")
        if "goal" not in req:
            raise HTTPError(422, "the goal image is missing (field 'goal', base64 PNG or JPEG)")
        settings = req.get("settings") or {}
        if not isinstance(settings, dict) or set(settings) - {f.name for f in dataclasses.fields(PlanSettings)}:
            raise HTTPError(422, f"settings must be an object with keys {[f.name for f in dataclasses.fields(PlanSettings)]}")
        try:
            chosen = limits.settings.check(dataclasses.replace(planner.default, **settings), planner.cem.num_elites)
        except InputError as e:
            raise HTTPError(422, str(e)) from None
        seed = req.get("seed", secrets.randbits(31))
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise HTTPError(422, f"seed must be an integer in [0, 2^31), got {seed!r}")
        if len(sessions) >= limits.max_sessions:
            raise HTTPError(503, f"this server holds {limits.max_sessions} sessions; close one first")
        goal_image = decode_image(_b64(req["goal"], "goal"), limits.max_image_side, "goal")
        loop = asyncio.get_running_loop()
        goal = (await loop.run_in_executor(batcher.executor, planner.encode, goal_image[None]))[0]
        sid = secrets.token_hex(8)
        sessions[sid] = Session(sid, seed, chosen, goal)
        return {"session": sid, "seed": seed, "settings": dataclasses.asdict(chosen), "horizon": planner.cem.horizon,
                "context": planner.context, "image_size": planner.image_size}

    @app.post("/sessions/{sid}/step")
    async def step(sid: str, request: Request):
        start = time.perf_counter()
        s = session_of(sid)
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if kind == "application/json":
            req = await json_body(request)
            data = _b64(req.get("image"), "image")
        elif kind.startswith("image/") or kind == "application/octet-stream":
            data = await body(request)
        else:
            raise HTTPError(415, f"send the view as image/png, image/jpeg or JSON {{'image': base64}}, not {kind!r}")
        view = decode_image(data, limits.max_image_side, "view")
        if s.busy:
            raise HTTPError(409, f"session {sid} is still planning its previous step")
        s.busy = True
        try:
            result = await batcher.submit(_Step(s, view, time.perf_counter(), asyncio.get_running_loop().create_future()))
        finally:
            s.busy = False
        result["timing"]["total_s"] = time.perf_counter() - start
        metrics.latency.append(result["timing"]["total_s"])
        metrics.decisions += 1
        return result

    @app.delete("/sessions/{sid}")
    async def close(sid: str):
        s = session_of(sid)
        del sessions[sid]
        return {"closed": sid, "steps": s.steps}

    return app


class BackgroundServer:
    """``create_app(...)`` served by uvicorn on a thread (tests, benchmarks, notebooks)::

        with BackgroundServer(app) as url:   # "http://127.0.0.1:<free port>"
            httpx.get(f"{url}/health")
    """

    def __init__(self, app, host: str = "127.0.0.1", port: int = 0):
        import uvicorn

        self.server = uvicorn.Server(uvicorn.Config(app, host=host, port=port, log_level="warning"))
        self.thread = None

    def __enter__(self) -> str:
        import threading

        self.thread = threading.Thread(target=self.server.run, daemon=True)
        self.thread.start()
        deadline = time.monotonic() + 30
        while not self.server.started:
            if not self.thread.is_alive() or time.monotonic() > deadline:
                raise RuntimeError("the planning server did not start (see the log above)")
            time.sleep(0.01)
        host, port = self.server.servers[0].sockets[0].getsockname()[:2]
        return f"http://{host}:{port}"

    def __exit__(self, *exc):
        self.server.should_exit = True
        self.thread.join(timeout=30)
