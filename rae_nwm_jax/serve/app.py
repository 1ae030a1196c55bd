"""The planning server's HTTP application (FastAPI): sessions, batching, metrics.

Endpoints (JSON in and out; errors are ``{"error": message}`` with a 4xx status):

* ``POST /sessions`` ``{"goal": base64 image, "seed": int?, "settings": {num_samples, opt_steps,
  sampler_steps}?}`` -> ``{"session", "seed", "settings", "horizon", "context", "image_size",
  "frame_size"}``. At most ``max_sessions`` are open (503 beyond, counted with the openings under
  way, so concurrent requests cannot exceed it).
* ``POST /sessions/{id}/step`` with the current view, either as the raw body (``Content-Type:
  image/png`` or ``image/jpeg``) or as ``{"image": base64}`` -> ``{"session", "step", "actions"
  [H, 3] (dx, dy metres, dyaw rad, the agent's frame), "actions_normalized" [H, 3], "score",
  "batch_size", "batch_index", "timing": {"queue_s", "plan_s", "total_s"}}``. The session keeps
  its last ``C`` views (the first view repeated at the start); decision ``k`` uses
  ``planner.step_key(seed, k)``. A step advances its session only once its answer is ready and its
  client still connected: a client that went away (answered 499, counted as ``steps_abandoned``)
  leaves the session as it was, so its next step is planned as this one would have been.
* ``DELETE /sessions/{id}``, ``GET /health``, ``GET /metrics`` (request counts by route and status,
  step latency percentiles, planner batch sizes, sessions open / expired, steps abandoned).

Images: PNG or JPEG only (anything else is a 415; PIL is never asked to try another format, e.g.
PostScript, which it would hand to Ghostscript). The header's size is checked against
``max_image_side`` and ``max_image_pixels`` before any pixel is decoded (413); a PNG whose image
data hold fewer bytes than its header promises, or a JPEG without its end-of-image marker, is a 400
(PIL would fill the missing rows with black when its ``LOAD_TRUNCATED_IMAGES`` is set, and does so
for a PNG whose compressed stream ends early even when it is not). Decoding runs on
``decode_threads`` threads, off the event loop, and gives uint8 frames, which the planner prepares
as the token cache's frames (:meth:`Planner.prepare_frames`) on the same threads.

Sessions: one idle (no step under way) for ``session_timeout_s`` seconds (``rae-nwm serve
--session-timeout-s``, default 600) is closed by a background sweep every ``min(timeout / 4, 5 s)``
or on its next request, whichever comes first (404 then; counted as ``sessions_expired``), so a
client that gave up on its ``POST /sessions`` leaks no session.

Batching: steps wait at most ``max_wait_s`` for others (at most ``planner.max_batch``), then run as
one planner call per distinct setting, on one worker thread, so the event loop keeps answering. A
session's answer is the planner's for its own problem; bit for bit it equals :meth:`Planner.plan`
called with the same problems in the same rows (``batch_size``, ``batch_index``; the same compiled
program), and up to float32 rounding the planner called with its problem alone
(:mod:`rae_nwm_jax.serve.planner`). A failed decision leaves its sessions as they were; other
sessions are not touched.
"""

import asyncio
import base64
import binascii
import collections
import contextlib
import dataclasses
import io
import json
import math
import secrets
import struct
import time
import zlib
from concurrent.futures import ThreadPoolExecutor

import numpy as np

from rae_nwm_jax.errors import InputError, InvalidInputError
from rae_nwm_jax.serve.planner import Limits, PlanSettings, Planner, step_key

IMAGE_FORMATS = ("PNG", "JPEG")


@dataclasses.dataclass(frozen=True)
class ServerLimits:
    """Request limits besides the planner settings' (module docstring); checked on creation."""

    settings: Limits = Limits()
    max_body_bytes: int = 8 << 20
    max_image_side: int = 4096
    max_image_pixels: int = 2048 * 2048
    max_sessions: int = 64
    max_wait_s: float = 0.01
    session_timeout_s: float = 600.0
    decode_threads: int = 2

    def __post_init__(self):
        for name in ("max_body_bytes", "max_image_side", "max_image_pixels", "max_sessions", "decode_threads"):
            value = getattr(self, name)
            if not (isinstance(value, int) and not isinstance(value, bool) and value >= 1):
                raise InvalidInputError(f"ServerLimits.{name}={value!r}: must be an integer >= 1")
        for name, low_open in (("max_wait_s", False), ("session_timeout_s", True)):
            value = getattr(self, name)
            real = isinstance(value, (int, float)) and not isinstance(value, bool) and math.isfinite(value)
            if not (real and (value > 0 if low_open else value >= 0)):
                raise InvalidInputError(f"ServerLimits.{name}={value!r}: must be a finite number "
                                        f"{'> 0' if low_open else '>= 0'} (seconds)")  # fmt: skip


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
    last_used: float  # time.monotonic() of the last request that touched it
    context: np.ndarray | None = None  # [C, L, D], None before the first view
    steps: int = 0
    busy: bool = False


@dataclasses.dataclass
class _Step:
    session: Session
    view: np.ndarray  # [S, S, 3] uint8, prepared (Planner.prepare_frames)
    arrived: float
    future: asyncio.Future  # -> (answer, the session's context after this view [C, L, D])


class Metrics:
    def __init__(self, window: int = 10_000):
        self.requests: collections.Counter = collections.Counter()
        self.batch_sizes: collections.Counter = collections.Counter()
        self.latency = collections.deque(maxlen=window)
        self.decisions = 0
        self.sessions_expired = 0
        self.steps_abandoned = 0

    def summary(self, sessions: int) -> dict:
        lat = np.asarray(self.latency, np.float64)
        pct = {f"p{q}": float(np.percentile(lat, q)) for q in (50, 95, 99)} if len(lat) else {}
        return {"requests": dict(sorted(self.requests.items())), "decisions": self.decisions,
                "planner_calls": sum(self.batch_sizes.values()),
                "batch_sizes": {str(k): v for k, v in sorted(self.batch_sizes.items())},
                "step_latency_s": {"count": len(lat), **pct, "max": float(lat.max()) if len(lat) else None},
                "sessions_open": sessions, "sessions_expired": self.sessions_expired,
                "steps_abandoned": self.steps_abandoned}  # fmt: skip


_ADAM7 = ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2), (0, 1, 1, 2))
_PNG_CHANNELS = {0: 1, 2: 3, 3: 1, 4: 2, 6: 4}  # by colour type


def _png_data_complete(data: bytes) -> str | None:
    """Why a PNG's image data are not what its header promises (None when they are): the IDAT
    chunks' zlib stream must end, and inflate to exactly the filtered rows' bytes (one filter byte
    per row plus its packed pixels; the seven Adam7 passes' rows when interlaced)."""
    ihdr, idat, pos = None, [], 8
    while pos + 8 <= len(data):
        length, kind = struct.unpack(">I4s", data[pos:pos + 8])
        body = data[pos + 8:pos + 8 + length]
        if kind == b"IHDR":
            ihdr = body
        elif kind == b"IDAT":
            idat.append(body)
        elif kind == b"IEND":
            break
        pos += 12 + length
    if ihdr is None or len(ihdr) < 13:
        return "no image header"
    width, height, depth, colour, _, _, interlace = struct.unpack(">IIBBBBB", ihdr[:13])
    bits = depth * _PNG_CHANNELS.get(colour, 0)
    passes = _ADAM7 if interlace else ((0, 0, 1, 1),)
    expected = 0
    for x0, y0, dx, dy in passes:
        cols, rows = -(-(width - x0) // dx), -(-(height - y0) // dy)
        if cols > 0 and rows > 0:
            expected += rows * (1 + (cols * bits + 7) // 8)
    inflate = zlib.decompressobj()
    try:
        got = len(inflate.decompress(b"".join(idat), expected + 1))  # bounded: never more than promised + 1
    except zlib.error as e:
        return f"its compressed data are corrupt ({e})"
    if got != expected or not inflate.eof:
        return f"its image data hold {got} of the {expected} bytes its {width}x{height} header promises"
    return None


def decode_image(data: bytes, max_side: int, max_pixels: int, what: str) -> np.ndarray:
    """PNG/JPEG bytes -> ``[H, W, 3]`` uint8 (module docstring); otherwise an ``HTTPError`` naming
    ``what``: 415 (not PNG or JPEG), 413 (over ``max_side`` or ``max_pixels``, from the header),
    400 (truncated or corrupt)."""
    from PIL import Image, UnidentifiedImageError

    try:
        im = Image.open(io.BytesIO(data), formats=IMAGE_FORMATS)
    except UnidentifiedImageError:
        raise HTTPError(415, f"{what}: not a PNG or JPEG image (this server accepts PNG and JPEG only)") from None
    except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
        raise HTTPError(400, f"{what}: not a readable PNG or JPEG image ({e})") from None
    with im:
        w, h = im.size
        if max(w, h) > max_side or w * h > max_pixels:
            raise HTTPError(413, f"{what}: image of {w}x{h} px is larger than this server's limits "
                                 f"({max_side} px a side, {max_pixels} px in all)")  # fmt: skip
        if im.format == "PNG":
            problem = _png_data_complete(data)
        else:  # JPEG: no EOI marker can hide in entropy-coded data (0xFF is stuffed), so one must follow the last scan
            problem = None if data.find(b"\xff\xd9", max(data.rfind(b"\xff\xda"), 0)) >= 0 else \
                "no end-of-image marker after its last scan"
        if problem:
            raise HTTPError(400, f"{what}: a truncated or corrupt {im.format} image: {problem}")
        try:
            im.load()
            return np.asarray(im.convert("RGB"))
        except (OSError, ValueError, SyntaxError, Image.DecompressionBombError) as e:
            raise HTTPError(400, f"{what}: not a readable {im.format} image ({e})") from None


def _b64(value, what: str) -> bytes:
    if not isinstance(value, str):
        raise HTTPError(422, f"{what} must be a base64 string")
    try:
        return base64.b64decode(value, validate=True)
    except (binascii.Error, ValueError):
        raise HTTPError(400, f"{what} is not valid base64") from None


class Batcher:
    """Collects steps for up to ``max_wait_s`` (or ``max_batch`` of them) and plans them together.
    It never changes a session: each step's future gets ``(answer, new context)``, which the
    request handler commits."""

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
                if not step.future.done():  # its handler was cancelled while it waited
                    groups.setdefault(step.session.settings, []).append(step)
            for settings, steps in groups.items():
                started = time.perf_counter()
                try:
                    contexts, plan = await loop.run_in_executor(self.executor, self._decide, settings, steps)
                except Exception as e:  # noqa: BLE001 -- handed to each waiting request, which re-raises it
                    for step in steps:
                        if not step.future.done():
                            step.future.set_exception(e)
                    continue
                took = time.perf_counter() - started
                self.metrics.batch_sizes[len(steps)] += 1
                for i, step in enumerate(steps):
                    s = step.session
                    result = {"session": s.id, "step": s.steps, "actions": plan.actions[i].tolist(),
                              "actions_normalized": plan.actions_normalized[i].tolist(),
                              "score": float(plan.score[i]), "batch_size": len(steps), "batch_index": i,
                              "timing": {"queue_s": started - step.arrived, "plan_s": took}}  # fmt: skip
                    if not step.future.done():
                        step.future.set_result((result, contexts[i]))

    def _decide(self, settings: PlanSettings, steps: list[_Step]):
        """Encode the views (one call), the contexts with them (not committed), plan."""
        views = self.planner.encode_prepared(np.stack([step.view for step in steps]))
        contexts = []
        for step, tok in zip(steps, views):
            ctx = step.session.context
            contexts.append(np.repeat(tok[None], self.planner.context, axis=0) if ctx is None
                            else np.concatenate([ctx[1:], tok[None]]))
        keys = np.stack([step_key(step.session.seed, step.session.steps) for step in steps])
        goals = np.stack([step.session.goal for step in steps])
        return contexts, self.planner.plan(np.stack(contexts), goals, keys, settings)


class _CountRequests:
    """ASGI middleware counting requests by method, route and status in ``metrics.requests``. Plain
    ASGI (not Starlette's ``BaseHTTPMiddleware``, whose wrapped ``receive`` hides a client's
    disconnection from ``request.is_disconnected()``)."""

    def __init__(self, app, metrics: Metrics):
        self.app, self.metrics = app, metrics

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        status = [500]  # what a request that never started its response counts as

        async def send_and_note(message):
            if message["type"] == "http.response.start":
                status[0] = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, send_and_note)
        finally:
            route = getattr(scope.get("route"), "path", "unmatched")  # the router sets it in this scope
            self.metrics.requests[f"{scope['method']} {route} {status[0]}"] += 1


def create_app(planner: Planner, limits: ServerLimits = ServerLimits()):
    """The FastAPI application around a warm ``planner``."""
    from fastapi import FastAPI, Request
    from fastapi.responses import JSONResponse

    sessions: dict[str, Session] = {}
    opening = [0]  # sessions being opened (their slot is reserved before the goal is decoded)
    metrics = Metrics()
    batcher = Batcher(planner, limits.max_wait_s, metrics)
    decoder = ThreadPoolExecutor(limits.decode_threads, thread_name_prefix="decode")

    def expire(now: float) -> None:
        for sid, s in list(sessions.items()):
            if not s.busy and now - s.last_used > limits.session_timeout_s:
                del sessions[sid]
                metrics.sessions_expired += 1

    async def sweep():
        while True:
            await asyncio.sleep(min(limits.session_timeout_s / 4, 5.0))
            expire(time.monotonic())

    @contextlib.asynccontextmanager
    async def lifespan(app):
        tasks = [asyncio.create_task(batcher.run()), asyncio.create_task(sweep())]
        yield
        for task in tasks:
            task.cancel()
        batcher.executor.shutdown(wait=False, cancel_futures=True)
        decoder.shutdown(wait=False, cancel_futures=True)

    app = FastAPI(title="rae-nwm planning server", lifespan=lifespan)
    app.state.sessions, app.state.metrics, app.state.planner = sessions, metrics, planner

    app.add_middleware(_CountRequests, metrics=metrics)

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
        except RecursionError:
            raise HTTPError(400, "the body's JSON is nested too deeply") from None
        if not isinstance(value, dict):
            raise HTTPError(422, "the body must be a JSON object")
        return value

    def decode_and_prepare(data: bytes, what: str) -> np.ndarray:
        rgb = decode_image(data, limits.max_image_side, limits.max_image_pixels, what)
        try:
            return planner.prepare_frames(rgb[None])[0]
        except InputError as e:
            raise HTTPError(400, f"{what}: {e}") from None

    async def frame(data: bytes, what: str) -> np.ndarray:
        """The prepared frame ``[S, S, 3]`` uint8 of an image body, decoded on the decode threads."""
        return await asyncio.get_running_loop().run_in_executor(decoder, decode_and_prepare, data, what)

    def session_of(sid: str) -> Session:
        expire(time.monotonic())
        if sid not in sessions:
            raise HTTPError(404, f"no open session {sid!r}")
        return sessions[sid]

    @app.get("/health")
    async def health():
        return {"status": "ready", "sessions": len(sessions), "max_batch": planner.max_batch,
                "context": planner.context, "horizon": planner.cem.horizon, "image_size": planner.image_size,
                "frame_size": planner.frame_size}  # fmt: skip

    @app.get("/metrics")
    async def get_metrics():
        return metrics.summary(len(sessions))

    @app.post("/sessions")
    async def open_session(request: Request):
        req = await json_body(request)
        names = [f.name for f in dataclasses.fields(PlanSettings)]
        unknown = set(req) - {"goal", "seed", "settings"}
        if unknown:
            raise HTTPError(422, f"unknown fields {sorted(unknown)}; expected goal, seed, settings")
        if "goal" not in req:
            raise HTTPError(422, "the goal image is missing (field 'goal', base64 PNG or JPEG)")
        settings = {} if req.get("settings") is None else req["settings"]
        if not isinstance(settings, dict) or set(settings) - set(names):
            raise HTTPError(422, f"field 'settings' must be an object with keys among {names}, got {settings!r}")
        try:
            chosen = limits.settings.check(dataclasses.replace(planner.default, **settings), planner.cem.num_elites)
        except InputError as e:
            raise HTTPError(422, str(e)) from None
        seed = req.get("seed", secrets.randbits(31))
        if not isinstance(seed, int) or isinstance(seed, bool) or not 0 <= seed < 2**31:
            raise HTTPError(422, f"seed must be an integer in [0, 2^31), got {seed!r}")
        data = _b64(req["goal"], "goal")
        expire(time.monotonic())
        if len(sessions) + opening[0] >= limits.max_sessions:
            raise HTTPError(503, f"this server holds {limits.max_sessions} sessions; close one first")
        opening[0] += 1  # the slot is taken from here on, through every await below
        try:
            goal_frame = await frame(data, "goal")
            loop = asyncio.get_running_loop()
            goal = (await loop.run_in_executor(batcher.executor, planner.encode_prepared, goal_frame[None]))[0]
            sid = secrets.token_hex(8)
            sessions[sid] = Session(sid, seed, chosen, goal, time.monotonic())
        finally:
            opening[0] -= 1
        return {"session": sid, "seed": seed, "settings": dataclasses.asdict(chosen), "horizon": planner.cem.horizon,
                "context": planner.context, "image_size": planner.image_size, "frame_size": planner.frame_size}

    @app.post("/sessions/{sid}/step")
    async def step(sid: str, request: Request):
        start = time.perf_counter()
        s = session_of(sid)
        kind = request.headers.get("content-type", "").split(";")[0].strip().lower()
        if not (kind in ("application/json", "application/octet-stream") or kind.startswith("image/")):
            raise HTTPError(415, f"send the view as image/png, image/jpeg or JSON {{'image': base64}}, not {kind!r}")
        if s.busy:
            raise HTTPError(409, f"session {sid} is still planning its previous step")
        s.busy, s.last_used = True, time.monotonic()
        try:
            data = _b64((await json_body(request)).get("image"), "image") if kind == "application/json" \
                else await body(request)
            view = await frame(data, "view")
            result, context = await batcher.submit(
                _Step(s, view, time.perf_counter(), asyncio.get_running_loop().create_future()))
            if await request.is_disconnected():
                metrics.steps_abandoned += 1
                raise HTTPError(499, f"the client of session {sid} closed the connection before the answer; "
                                     "the session did not advance")  # fmt: skip
            s.context, s.steps = context, s.steps + 1  # the commit: only for an answer that is delivered
        finally:
            s.busy, s.last_used = False, time.monotonic()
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
