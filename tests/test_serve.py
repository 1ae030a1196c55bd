"""`rae-nwm serve` and `rae-nwm export planner` on a tiny random encoder + world model.

The server runs on loopback and is driven with a real HTTP client (httpx). Answers are compared
with the :class:`Planner` called directly on the same camera frames and keys. What holds exactly:
a step planned in a batch of ``n`` equals, bit for bit, the planner called with the same ``n``
problems in the same rows (the answer's ``batch_index``), frames encoded the same way (one call for
the batch's views, one per goal): both run the very same compiled programs on the same inputs. A
step planned alone equals the planner called alone bit for bit for the same reason. Against the
planner called alone, a batched step agrees up to float32 rounding only: a batch of 2 and a batch
of 1 are different XLA programs (seen on an AMD EPYC: scores 6e-8 apart, equal actions), so that
comparison has a tolerance. The exported planner runs in a fresh interpreter where importing flax
or rae_nwm_jax fails.
"""

import base64
import io
import json
import math
import re
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
import zlib

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")
httpx = pytest.importorskip("httpx")
# One worker for the module: the compiled planner fixture is built once, and the CLI test's
# subprocess finds the same programs in the persistent compilation cache.
pytestmark = pytest.mark.xdist_group("serve")

from rae_nwm_jax.cli import main  # noqa: E402
from rae_nwm_jax.errors import InvalidInputError  # noqa: E402
from rae_nwm_jax.planning.cem import CEMConfig  # noqa: E402
from rae_nwm_jax.runners import serve as serve_runner  # noqa: E402
from rae_nwm_jax.runners.serve import ServeJob, build_planner, frame_size_for, run_serve  # noqa: E402
from rae_nwm_jax.serve import app as app_module  # noqa: E402
from rae_nwm_jax.serve.app import BackgroundServer, ServerLimits, create_app, decode_image  # noqa: E402
from rae_nwm_jax.serve.planner import Limits, step_key  # noqa: E402

from helpers import random_variables  # noqa: E402

CEM = CEMConfig(num_samples=6, num_elites=2, horizon=2, trajectory="line")
# A batched answer against the planner alone: float32 rounding of two different XLA programs (6e-8
# seen), 1e-5 is far above it and far below a change of plan (CEM's elite choice is discrete: a
# different choice moves the actions by the candidates' spread, ~0.1).
ACROSS_PROGRAMS = 1e-5


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A random 1-layer DINOv2 on 8x8 images with 2 px patches (4x4 grid of 32 channels, the tiny
    world model's tokens) and the tiny_cpu world model with random weights."""
    import jax
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import config_from_dict

    root = tmp_path_factory.mktemp("serve")
    hf = Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                                   patch_size=2, image_size=8, num_register_tokens=0)  # fmt: skip
    save_converted(root / "enc", hf.to_json_string(), dinov2.init_params(dinov2.DinoV2Config.from_hf(hf),
                                                                         jax.random.key(0)))
    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    save_world_model(root / "wm", wm, random_variables(wm, scale=0.1))
    return root


def job(folders, **kw) -> ServeJob:
    return ServeJob(**{"checkpoint": str(folders / "wm"), "encoder": str(folders / "enc"), "spacing": 0.25, "cem": CEM,
                       "sampler_steps": 1, "max_batch": 2, "ignore_normalization": True, **kw})  # fmt: skip


@pytest.fixture(scope="module")
def planner(folders):
    p = build_planner(job(folders))
    assert p.warm_up() == [1, 2] and p.frame_size == 224  # a world-model folder records no frame size
    return p


def png(rng, size=(8, 8)) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (*size, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def frame_of(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"))


def encode_one_by_one(planner, images) -> np.ndarray:
    """Tokens of each image encoded alone, as a session's views and goal are when it steps alone."""
    return np.concatenate([planner.encode_frames(frame_of(v)[None]) for v in images])


def context_of(planner, tokens) -> np.ndarray:
    """A session's context after the views ``tokens [n, L, D]``: the first repeated, the last C."""
    return np.concatenate([np.repeat(tokens[:1], planner.context, axis=0), tokens[1:]])[-planner.context:]


def direct(planner, views, goal, seed, step):
    """The planner alone on a session's decision ``step`` after ``views`` (raw PNGs), each image
    encoded alone: bit for bit a server answer planned in a batch of 1."""
    ctx = context_of(planner, encode_one_by_one(planner, views))
    return planner.plan(ctx[None], encode_one_by_one(planner, [goal]), step_key(seed, step)[None])


@pytest.fixture(scope="module")
def server(planner):
    # A long wait (for loopback) and batches of 2: two concurrent steps share one planner call.
    app = create_app(planner, ServerLimits(Limits(max_samples=8), max_body_bytes=32 << 10, max_wait_s=0.5))
    with BackgroundServer(app) as url:
        yield url, app


@pytest.fixture(scope="module")
def roomy(planner):
    """The default limits (8 MiB bodies, 2048 x 2048 px images)."""
    app = create_app(planner, ServerLimits())
    with BackgroundServer(app) as url:
        yield url, app


def open_session(client, url, goal, **fields):
    r = client.post(f"{url}/sessions", json={"goal": base64.b64encode(goal).decode(), **fields})
    assert r.status_code == 200, r.text
    return r.json()


def post_view(client, url, sid, data, kind="image/png"):
    return client.post(f"{url}/sessions/{sid}/step", content=data, headers={"content-type": kind})


def assert_same_answer(got: dict, plan, row: int):
    np.testing.assert_array_equal(np.asarray(got["actions"], np.float32), plan.actions[row])
    np.testing.assert_array_equal(np.asarray(got["actions_normalized"], np.float32), plan.actions_normalized[row])
    assert got["score"] == float(plan.score[row])


@pytest.mark.cross_program
def test_batched_sessions_equal_the_planner_on_the_same_batch_bit_for_bit_and_alone_within_float32(server, planner):
    url, app = server
    rng = np.random.default_rng(1)
    goals, first, second = [png(rng) for _ in range(2)], [png(rng) for _ in range(2)], [png(rng) for _ in range(2)]
    with httpx.Client(timeout=60) as client:
        assert client.get(f"{url}/health").json()["status"] == "ready"
        sessions = [open_session(client, url, goals[i], seed=10 + i) for i in range(2)]
        answers = [None, None]

        def step(i, view):
            with httpx.Client(timeout=60) as c:
                answers[i] = post_view(c, url, sessions[i]["session"], view)

        threads = [threading.Thread(target=step, args=(i, first[i])) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        got = [a.json() for a in answers]
        assert [a.status_code for a in answers] == [200, 200], got
        assert [g["batch_size"] for g in got] == [2, 2] and [g["step"] for g in got] == [0, 0]
        order = sorted(range(2), key=lambda i: got[i]["batch_index"])  # session in row 0, row 1
        assert sorted(got[i]["batch_index"] for i in range(2)) == [0, 1]
        # The same batch: the views encoded in one call, in the batch's rows, the goals one by one
        # (as each session's open did), one plan call of 2 -- the server's programs and inputs.
        views = planner.encode_frames(np.stack([frame_of(first[i]) for i in order]))
        goal_tokens = encode_one_by_one(planner, [goals[i] for i in order])
        same = planner.plan(np.repeat(views[:, None], planner.context, axis=1), goal_tokens,
                            np.stack([step_key(10 + i, 0) for i in order]))  # fmt: skip
        for row, i in enumerate(order):
            assert_same_answer(got[i], same, row)
            alone = direct(planner, first[i:i + 1], goals[i], 10 + i, 0)
            np.testing.assert_allclose(np.asarray(got[i]["actions"]), alone.actions[0], rtol=0, atol=ACROSS_PROGRAMS)
            np.testing.assert_allclose(np.asarray(got[i]["actions_normalized"]), alone.actions_normalized[0], rtol=0,
                                       atol=ACROSS_PROGRAMS)  # fmt: skip
            assert abs(got[i]["score"] - float(alone.score[0])) <= ACROSS_PROGRAMS
        # The second decision, alone (the JSON form): its context holds the first view's token from
        # the batch's encoding and the second view's, encoded alone; the key of step 1.
        row0 = order.index(0)
        nxt = client.post(f"{url}/sessions/{sessions[0]['session']}/step",
                          json={"image": base64.b64encode(second[0]).decode()}).json()
        ctx = context_of(planner, np.concatenate([views[row0:row0 + 1], encode_one_by_one(planner, second[:1])]))
        assert nxt["step"] == 1 and nxt["batch_size"] == 1 and nxt["batch_index"] == 0 and nxt["timing"]["total_s"] > 0
        assert_same_answer(nxt, planner.plan(ctx[None], goal_tokens[order.index(0)][None], step_key(10, 1)[None]), 0)
        metrics = client.get(f"{url}/metrics").json()
        assert metrics["batch_sizes"].get("2", 0) >= 1 and metrics["decisions"] >= 3
        assert metrics["step_latency_s"]["count"] >= 3 and metrics["step_latency_s"]["p95"] > 0


def test_planner_encodes_a_16_9_camera_frame_exactly_as_cache_tokens_does(planner, tmp_path):
    """The server's and plan_images' frames are the token cache's: ``load_frame`` (4:3 crop, PIL
    bilinear to the frame size), its [0, 1] scaling, the encoder's resize; same encoder program."""
    from rae_nwm_jax.data import nwm_format

    frame = np.random.default_rng(26).integers(0, 256, (90, 160, 3), dtype=np.uint8)
    Image.fromarray(frame).save(tmp_path / "0.png")
    cached = nwm_format.load_frame(tmp_path / "0.png", planner.frame_size)[None]
    np.testing.assert_array_equal(planner.prepare_frames(frame[None]), cached)
    want = np.asarray(planner.encoder.encode(nwm_format.to_encoder_range(nwm_format.to_model_range(cached))))
    np.testing.assert_array_equal(planner.encode_frames(frame[None]), want)


def test_bad_requests_get_4xx_and_the_good_session_goes_on(server, planner):
    url, app = server
    rng = np.random.default_rng(2)
    goal, views = png(rng), [png(rng, (12, 16)) for _ in range(2)]  # a camera frame of another size
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, goal, seed=7)["session"]
        assert post_view(client, url, sid, views[0]).status_code == 200
        bad = {
            "not an image": post_view(client, url, sid, b"GIF89a-not-really"),
            "truncated PNG": post_view(client, url, sid, views[1][:60]),
            "bad base64": client.post(f"{url}/sessions/{sid}/step", json={"image": "%%%"}),
            "not JSON": client.post(f"{url}/sessions", content=b"{goal", headers={"content-type": "application/json"}),
            "wrong content type": post_view(client, url, sid, b"x", "text/plain"),
            "unknown session": post_view(client, url, "nope", views[1]),
            "settings out of range": client.post(f"{url}/sessions", json={
                "goal": base64.b64encode(goal).decode(), "settings": {"num_samples": 9}}),
            "unknown setting": client.post(f"{url}/sessions", json={
                "goal": base64.b64encode(goal).decode(), "settings": {"temperature": 1}}),
            "missing goal": client.post(f"{url}/sessions", json={"seed": 3}),
            "body too large": post_view(client, url, sid, b"\0" * (40 << 10)),
        }
        want = {"not an image": 415, "truncated PNG": 400, "bad base64": 400, "not JSON": 400,
                "wrong content type": 415, "unknown session": 404, "settings out of range": 422,
                "unknown setting": 422, "missing goal": 422, "body too large": 413}  # fmt: skip
        assert {k: r.status_code for k, r in bad.items()} == want
        assert all(r.json()["error"] for r in bad.values())
        assert "num_samples=9" in bad["settings out of range"].json()["error"]
        # Nothing of the session was lost or advanced by the bad requests.
        got = post_view(client, url, sid, views[1]).json()
        assert got["step"] == 1
        assert_same_answer(got, direct(planner, views, goal, 7, 1), 0)
        # Two steps of one session at once: the batcher holds the first for its wait, the second is refused.
        codes = []

        def step():
            with httpx.Client(timeout=60) as c:
                codes.append(post_view(c, url, sid, views[0]).status_code)

        threads = [threading.Thread(target=step) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(codes) == [200, 409]
        assert client.delete(f"{url}/sessions/{sid}").json() == {"closed": sid, "steps": 3}
        assert post_view(client, url, sid, views[1]).status_code == 404
        counts = client.get(f"{url}/metrics").json()["requests"]
        assert counts["POST /sessions/{sid}/step 415"] >= 2 and counts["POST /sessions 422"] >= 3


def test_bounded_load_every_request_answered(server):
    """3 clients x 4 steps each, on loopback: every request answered with 200 (figures: docs/results.md#serving)."""
    url, _ = server
    rng = np.random.default_rng(3)
    images = [png(rng) for _ in range(4)]
    codes = []

    def client_run(i):
        with httpx.Client(timeout=60) as c:
            sid = open_session(c, url, images[i])["session"]
            codes.extend(post_view(c, url, sid, images[(i + k) % 4]).status_code for k in range(4))
            codes.append(c.delete(f"{url}/sessions/{sid}").status_code)

    threads = [threading.Thread(target=client_run, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert codes == [200] * 15


# ------------------------------------------------------------------------------------ images


def _chunk(kind: bytes, payload: bytes) -> bytes:
    return struct.pack(">I", len(payload)) + kind + payload + struct.pack(">I", zlib.crc32(kind + payload))


def png_of_rows(pixels: np.ndarray, rows_in_stream: int) -> bytes:
    """A well-formed RGB PNG (every chunk and CRC valid) for ``pixels [H, W, 3]`` whose compressed
    stream holds only its first ``rows_in_stream`` rows and then ends."""
    h, w, _ = pixels.shape
    raw = b"".join(b"\0" + pixels[r].tobytes() for r in range(rows_in_stream))
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 0))
            + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b""))


def adam7_png(pixels: np.ndarray) -> bytes:
    """An interlaced (Adam7) RGB PNG of ``pixels [H, W, 3]`` (PIL writes none)."""
    h, w, _ = pixels.shape
    raw = b""
    for x0, y0, dx, dy in ((0, 0, 8, 8), (4, 0, 8, 8), (0, 4, 4, 8), (2, 0, 4, 4), (0, 2, 2, 4), (1, 0, 2, 2),
                           (0, 1, 1, 2)):
        sub = pixels[y0::dy, x0::dx]
        if sub.size:
            raw += b"".join(b"\0" + row.tobytes() for row in sub)
    return (b"\x89PNG\r\n\x1a\n" + _chunk(b"IHDR", struct.pack(">IIBBBBB", w, h, 8, 2, 0, 0, 1))
            + _chunk(b"IDAT", zlib.compress(raw)) + _chunk(b"IEND", b""))


def saved(image: Image.Image, fmt: str, **kw) -> bytes:
    buf = io.BytesIO()
    image.save(buf, fmt, **kw)
    return buf.getvalue()


def test_decode_image_accepts_every_png_layout_and_progressive_jpeg_as_pil_decodes_them():
    """The completeness check must not refuse valid images: interlaced, palette, 16-bit grey, 1-bit,
    grey + alpha, RGBA PNGs, baseline and progressive JPEGs; uint8 RGB out, equal to PIL's decoding."""
    rng = np.random.default_rng(11)
    rgb = rng.integers(0, 256, (13, 11, 3), dtype=np.uint8)
    images = {
        "interlaced": adam7_png(rgb),
        "palette": saved(Image.fromarray(rgb).convert("P"), "PNG"),
        "16-bit grey": saved(Image.fromarray(rng.integers(0, 65536, (13, 11), dtype=np.uint16)), "PNG"),
        "1-bit": saved(Image.fromarray(rgb).convert("1"), "PNG"),
        "grey + alpha": saved(Image.fromarray(rgb).convert("LA"), "PNG"),
        "RGBA": saved(Image.fromarray(rgb).convert("RGBA"), "PNG"),
        "JPEG": saved(Image.fromarray(rgb), "JPEG"),
        "progressive JPEG": saved(Image.fromarray(rgb), "JPEG", progressive=True),
    }
    for name, data in images.items():
        got = decode_image(data, 4096, 1 << 22, name)
        assert got.dtype == np.uint8 and got.shape == (13, 11, 3), name
        np.testing.assert_array_equal(got, np.asarray(Image.open(io.BytesIO(data)).convert("RGB")), err_msg=name)
    np.testing.assert_array_equal(decode_image(images["interlaced"], 4096, 1 << 22, "x"), rgb)


def test_eps_gif_tiff_and_bmp_bodies_are_refused_415_naming_png_and_jpeg_and_never_reach_ghostscript(
        server, monkeypatch):
    from PIL import EpsImagePlugin

    url, _ = server
    opened = []

    def spy(self):  # PIL asked the EPS plugin to open the body: the road to Ghostscript
        opened.append(True)
        raise SyntaxError("not for this test")

    monkeypatch.setattr(EpsImagePlugin.EpsImageFile, "_open", spy)
    rgb = Image.fromarray(np.random.default_rng(12).integers(0, 256, (8, 8, 3), dtype=np.uint8))
    bodies = {"EPS": b"%!PS-Adobe-3.0 EPSF-3.0\n%%BoundingBox: 0 0 8 8\n0 0 moveto showpage\n%%EOF\n",
              "GIF": saved(rgb, "GIF"), "TIFF": saved(rgb, "TIFF"), "BMP": saved(rgb, "BMP")}
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(13)))["session"]
        for name, data in bodies.items():
            r = post_view(client, url, sid, data)
            assert r.status_code == 415 and "PNG and JPEG" in r.json()["error"], (name, r.text)
            r = client.post(f"{url}/sessions", json={"goal": base64.b64encode(data).decode()})
            assert r.status_code == 415 and "goal" in r.json()["error"], (name, r.text)
    assert opened == []


def test_png_whose_data_end_after_1_of_300_rows_is_refused_400_not_filled_with_black(server):
    url, _ = server
    pixels = np.random.default_rng(14).integers(1, 256, (300, 8, 3), dtype=np.uint8)
    cut = png_of_rows(pixels, 1)
    with Image.open(io.BytesIO(cut)) as im:  # what PIL does with it: 299 black rows, no error
        assert (np.asarray(im.convert("RGB"))[1:] == 0).all()
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(15)))["session"]
        r = post_view(client, url, sid, cut)
        assert r.status_code == 400 and "truncated" in r.json()["error"], r.text
        assert post_view(client, url, sid, png_of_rows(pixels, 300)).json()["step"] == 0  # the whole image is fine


def test_truncated_png_and_jpeg_are_refused_400_even_with_pil_load_truncated_images_set(server, monkeypatch):
    from PIL import ImageFile

    url, _ = server
    rgb = Image.fromarray(np.random.default_rng(16).integers(0, 256, (64, 48, 3), dtype=np.uint8))
    bodies = {"PNG": saved(rgb, "PNG"), "JPEG": saved(rgb, "JPEG", quality=95)}
    monkeypatch.setattr(ImageFile, "LOAD_TRUNCATED_IMAGES", True)  # as another library may set it
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(17)))["session"]
        for name, data in bodies.items():
            r = post_view(client, url, sid, data[:len(data) // 2])
            assert r.status_code == 400 and "truncated" in r.json()["error"], (name, r.text)


def test_4096_square_all_zero_png_of_49_kb_is_refused_413_from_its_header_without_decoding(roomy, monkeypatch):
    from PIL import ImageFile

    url, _ = roomy
    data = saved(Image.new("RGB", (4096, 4096)), "PNG", compress_level=9)
    assert len(data) < 64 << 10  # 16.7 M pixels (48 MiB decoded) in a small body
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(18)))["session"]
        loads = []
        real = ImageFile.ImageFile.load
        monkeypatch.setattr(ImageFile.ImageFile, "load", lambda self: loads.append(self.size) or real(self))
        r = post_view(client, url, sid, data)
        assert r.status_code == 413 and "4096x4096" in r.json()["error"], r.text
        assert loads == []


def test_health_answers_while_large_views_decode_off_the_event_loop_at_most_decode_threads_at_once(
        planner, monkeypatch):
    """Three steps with 2000 x 1500 px views, their decoding held until /health has answered: the
    event loop is free meanwhile, and two decodes run at once (decode_threads=2), the third waits."""
    rng = np.random.default_rng(19)
    ramp = np.broadcast_to(np.arange(2000, dtype=np.uint8)[None, :, None], (1500, 2000, 3))
    big = saved(Image.fromarray(np.ascontiguousarray(ramp)), "PNG")
    app = create_app(planner, ServerLimits(decode_threads=2))
    gate, lock, running = threading.Event(), threading.Lock(), {"now": 0, "most": 0}
    real = app_module.decode_image

    def held(*args):
        with lock:
            running["now"] += 1
            running["most"] = max(running["most"], running["now"])
        try:
            gate.wait(timeout=120)
            return real(*args)
        finally:
            with lock:
                running["now"] -= 1

    with BackgroundServer(app) as url, httpx.Client(timeout=120) as client:
        sids = [open_session(client, url, png(rng))["session"] for _ in range(3)]
        monkeypatch.setattr(app_module, "decode_image", held)
        codes = []

        def step(sid):
            with httpx.Client(timeout=300) as c:
                codes.append(post_view(c, url, sid, big).status_code)

        threads = [threading.Thread(target=step, args=(sid,)) for sid in sids]
        try:
            for t in threads:
                t.start()
            deadline = time.monotonic() + 120
            while running["now"] < 2:  # both decode threads busy (held)
                assert time.monotonic() < deadline, f"{running['now']} decodes under way"
                time.sleep(0.01)
            health = client.get(f"{url}/health", timeout=60)
            assert health.status_code == 200 and health.json()["status"] == "ready"
        finally:
            gate.set()
            for t in threads:
                t.join(timeout=300)
        assert codes == [200] * 3 and running["most"] == 2


# ---------------------------------------------------------------------------------- sessions


def test_session_idle_past_its_timeout_is_closed_by_the_sweep_then_404_and_counted(planner):
    app = create_app(planner, ServerLimits(session_timeout_s=0.2))
    with BackgroundServer(app) as url, httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(20)))["session"]
        deadline = time.monotonic() + 60
        while client.get(f"{url}/metrics").json()["sessions_open"]:  # nothing touches the session: the sweep
            assert time.monotonic() < deadline, "the idle session was never closed"
            time.sleep(0.05)
        assert client.get(f"{url}/metrics").json()["sessions_expired"] == 1
        assert post_view(client, url, sid, png(np.random.default_rng(21))).status_code == 404


def test_20_concurrent_opens_against_a_cap_of_4_leave_exactly_4_open_and_16_get_503(planner):
    app = create_app(planner, ServerLimits(max_sessions=4))
    goal = base64.b64encode(png(np.random.default_rng(22))).decode()
    codes, start = [], threading.Barrier(20)

    def open_one():
        with httpx.Client(timeout=120) as c:
            start.wait(timeout=60)
            codes.append(c.post(f"{url}/sessions", json={"goal": goal}).status_code)

    with BackgroundServer(app) as url:
        threads = [threading.Thread(target=open_one) for _ in range(20)]
        for t in threads:
            t.start()
        for t in threads:
            t.join(timeout=180)
        assert sorted(codes) == [200] * 4 + [503] * 16
        assert httpx.get(f"{url}/health", timeout=60).json()["sessions"] == 4


@pytest.mark.parametrize("settings", [0, False, [], "fast", 1.5])
def test_settings_that_are_not_an_object_are_a_422_naming_the_field(server, settings):
    url, _ = server
    r = httpx.post(f"{url}/sessions", json={"goal": base64.b64encode(png(np.random.default_rng(23))).decode(),
                                            "settings": settings}, timeout=60)  # fmt: skip
    assert r.status_code == 422 and "'settings'" in r.json()["error"], r.text


def test_json_body_nested_200k_deep_is_a_400_not_a_500(roomy):
    url, _ = roomy
    deep = b"[" * 200_000
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, png(np.random.default_rng(25)))["session"]
        for path in ("/sessions", f"/sessions/{sid}/step"):
            r = client.post(f"{url}{path}", content=deep, headers={"content-type": "application/json"})
            assert r.status_code == 400 and "nested too deeply" in r.json()["error"], (path, r.text)


def test_step_whose_client_disconnected_before_the_answer_does_not_advance_the_session(server, planner):
    url, _ = server
    rng = np.random.default_rng(24)
    goal, view = png(rng), png(rng)
    route = "POST /sessions/{sid}/step"

    def step_counts():
        counts = httpx.get(f"{url}/metrics", timeout=60).json()["requests"]
        return sum(v for k, v in counts.items() if k.startswith(route)), counts.get(f"{route} 499", 0)

    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, goal, seed=5)["session"]
        before, abandoned = step_counts()
        host, port = url.removeprefix("http://").split(":")
        head = (f"POST /sessions/{sid}/step HTTP/1.1\r\nHost: {host}\r\nContent-Type: image/png\r\n"
                f"Content-Length: {len(view)}\r\n\r\n").encode()
        # Sent whole, then the connection closed at once: the batcher holds every step 0.5 s first.
        with socket.create_connection((host, int(port))) as sock:
            sock.sendall(head + view)
        deadline = time.monotonic() + 120
        while step_counts()[0] == before:  # the server has finished with that request
            assert time.monotonic() < deadline
            time.sleep(0.05)
        assert step_counts()[1] == abandoned + 1, httpx.get(f"{url}/metrics").json()
        got = post_view(client, url, sid, view).json()
        assert got["step"] == 0
        assert_same_answer(got, direct(planner, [view], goal, 5, 0), 0)


# --------------------------------------------------------------------------------- the flags


def _refuse_building(monkeypatch):
    built = []

    def spy(job):
        built.append(job)
        raise AssertionError("build_planner was called: the job should have been refused first")

    monkeypatch.setattr(serve_runner, "build_planner", spy)
    return built


@pytest.mark.parametrize("field,value,flag", [
    ("max_wait_ms", math.nan, "--max-wait-ms"), ("max_wait_ms", math.inf, "--max-wait-ms"),
    ("max_wait_ms", -1.0, "--max-wait-ms"), ("max_wait_ms", 1e9, "--max-wait-ms"),
    ("max_body_mb", 0.0, "--max-body-mb"), ("max_body_mb", math.nan, "--max-body-mb"),
    ("max_body_mb", -8.0, "--max-body-mb"), ("port", 70000, "--port"), ("port", -1, "--port"),
    ("max_sessions", 0, "--max-sessions"), ("session_timeout_s", 0.0, "--session-timeout-s"),
    ("session_timeout_s", math.nan, "--session-timeout-s"), ("max_batch", 0, "--max-batch"),
    ("max_image_side", 0, "--max-image-side"), ("max_image_pixels", 0, "--max-image-pixels"),
    ("decode_threads", 0, "--decode-threads"), ("limits", Limits(max_samples=1), "--max-samples"),
    ("limits", Limits(max_opt_steps=0), "--max-opt-steps"),
    ("limits", Limits(max_sampler_steps=0), "--max-sampler-steps"),
    ("cem", CEMConfig(num_samples=300, num_elites=2, horizon=2, trajectory="line"), "--samples"),
])
def test_out_of_range_serve_settings_are_refused_naming_the_flag_before_anything_is_built(
        folders, monkeypatch, field, value, flag):
    built = _refuse_building(monkeypatch)
    with pytest.raises(InvalidInputError, match=re.escape(flag)):
        run_serve(job(folders, **{field: value}))
    assert built == []


def test_cli_serve_flags_out_of_range_exit_2_naming_the_flag(folders, monkeypatch, capsys):
    built = _refuse_building(monkeypatch)
    base = ["serve", "--checkpoint", str(folders / "wm"), "--encoder", str(folders / "enc"), "--spacing", "0.25"]
    for flags in (["--max-body-mb", "0"], ["--port", "70000"], ["--max-wait-ms", "20000"]):
        assert main([*base, *flags]) == 2
        assert flags[0] in capsys.readouterr().err
    assert built == []


def test_taken_port_is_an_input_error_naming_host_and_port_before_anything_is_built_or_compiled(
        folders, monkeypatch, capsys):
    built = _refuse_building(monkeypatch)
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        assert main(["serve", "--checkpoint", str(folders / "wm"), "--encoder", str(folders / "enc"), "--spacing",
                     "0.25", "--port", str(port)]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert f"127.0.0.1:{port}" in err and "in use" in err, err
    assert built == []


def test_prepared_frame_size_is_the_training_configs_data_image_size_else_nwms_224(folders, tmp_path):
    step = tmp_path / "run" / "checkpoints" / "100"
    (step / "state").mkdir(parents=True)
    (step / "config").mkdir()
    (step / "config" / "metadata").write_text(json.dumps({"data": {"image_size": 56}}))
    assert frame_size_for(str(tmp_path / "run")) == 56
    assert frame_size_for(str(folders / "wm")) == 224


def test_serve_refuses_an_encoder_other_than_the_one_the_models_training_tokens_came_from(folders, tmp_path):
    """A world model records the encoder of its training tokens; serving (or exporting) it with
    another encoder of the same width would plan on meaningless tokens: refused naming what
    differs, before anything compiles; --ignore-encoder goes on; the same encoder copied elsewhere
    is accepted."""
    import shutil

    from rae_nwm_jax.api import EncoderMismatch
    from rae_nwm_jax.data.token_cache import encoder_identity
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import config_from_dict
    from rae_nwm_jax.configs import load_config

    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    trained_on = {**encoder_identity(folders / "enc"), "weights_sha256": "another encoder's weights"}
    save_world_model(tmp_path / "wm", wm, random_variables(wm, scale=0.1), tokens={"encoder": trained_on})
    with pytest.raises(EncoderMismatch, match=r"weights_sha256 differs.*--ignore-encoder"):
        build_planner(job(folders, checkpoint=str(tmp_path / "wm")))
    assert build_planner(job(folders, checkpoint=str(tmp_path / "wm"), ignore_encoder=True)).frame_size == 224
    shutil.copytree(folders / "enc", tmp_path / "enc_copy")
    save_world_model(tmp_path / "wm2", wm, random_variables(wm, scale=0.1),
                     tokens={"encoder": encoder_identity(folders / "enc")})
    build_planner(job(folders, checkpoint=str(tmp_path / "wm2"), encoder=str(tmp_path / "enc_copy")))


# ------------------------------------------------------------------------- the exported planner


EXPORT_FLAGS = ["--samples", "6", "--elites", "2", "--horizon", "2", "--trajectory", "line", "--sampler-steps", "1",
                "--ignore-normalization"]


@pytest.fixture(scope="module")
def exported(folders, tmp_path_factory):
    """The planner exported for 12 x 16 camera frames (cpu and cuda)."""
    out = tmp_path_factory.mktemp("exported") / "planner"
    assert main(["export", "planner", str(folders / "wm"), str(out), "--encoder", str(folders / "enc"), *EXPORT_FLAGS,
                 "--spacing", "0.25", "--platforms", "cpu", "cuda", "--view-size", "12", "16"]) == 0  # fmt: skip
    return out


def test_export_without_spacing_is_refused(folders, tmp_path, capsys):
    assert main(["export", "planner", str(folders / "wm"), str(tmp_path / "x"), "--encoder", str(folders / "enc"),
                 *EXPORT_FLAGS]) == 2  # fmt: skip
    assert "--spacing" in capsys.readouterr().err


@pytest.mark.parametrize("view", [["0", "0"], ["-4", "8"], ["8"], ["8", "8", "8"]])
def test_export_view_size_zero_negative_or_not_two_values_is_refused_naming_the_flag(
        folders, tmp_path, monkeypatch, capsys, view):
    built = _refuse_building(monkeypatch)
    assert main(["export", "planner", str(folders / "wm"), str(tmp_path / "x"), "--encoder", str(folders / "enc"),
                 "--spacing", "0.25", "--view-size", *view]) == 2  # fmt: skip
    assert "--view-size" in capsys.readouterr().err and built == []


@pytest.mark.cross_program
def test_exported_planner_takes_raw_camera_frames_without_flax_and_matches_the_live_planner(
        exported, planner, tmp_path):
    meta = json.loads((exported / "planner.json").read_text())
    assert meta["platforms"] == ["cpu", "cuda"] and meta["view_hw"] == [12, 16] and meta["frame_size"] == 224
    assert [r.split(">=")[0] for r in meta["requires"]] == ["jax", "numpy", "flatbuffers"]
    rng = np.random.default_rng(4)
    c = planner.context
    ctx = rng.integers(0, 256, (2, c, 12, 16, 3), dtype=np.uint8)  # raw camera frames, 4:3, not square
    goal = rng.integers(0, 256, (2, 12, 16, 3), dtype=np.uint8)
    keys = np.stack([step_key(s, 0) for s in (1, 2)])
    live = planner.plan_images(ctx, goal, keys)
    np.savez(tmp_path / "inputs.npz", ctx=ctx, goal=goal, keys=keys)
    script = f"""
import json, sys
sys.modules["flax"] = None; sys.modules["rae_nwm_jax"] = None  # any import of them now fails
sys.path.insert(0, {str(exported)!r})
import numpy as np
from load_planner import load_planner, step_key
z = np.load({str(tmp_path / "inputs.npz")!r})
plan = load_planner({str(exported)!r})
np.savez({str(tmp_path / "out.npz")!r}, *plan(z["ctx"], z["goal"], z["keys"]))
refused = {{}}
for name, args in {{"float frames in [0, 1]": (z["ctx"] / 255.0, z["goal"], z["keys"]),
                    "frames of another size": (z["ctx"][:, :, :, :12], z["goal"][:, :, :12], z["keys"]),
                    "int frames above 255": (z["ctx"].astype(np.int64) + 256, z["goal"], z["keys"]),
                    "goal of another size": (z["ctx"], z["goal"][:, :8], z["keys"]),
                    "int64 keys": (z["ctx"], z["goal"], z["keys"].astype(np.int64))}}.items():
    try:
        plan(*args)
        refused[name] = None
    except ValueError as e:
        refused[name] = str(e)
print(json.dumps({{"refused": refused, "keys": [step_key(s, k).tolist() for s in (0, 7) for k in (0, 3)],
                  "flatbuffers": "flatbuffers" in sys.modules}}))
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    report = json.loads(res.stdout.strip().splitlines()[-1])
    got = np.load(tmp_path / "out.npz")
    # One program (crop + resize + encoder + planner fused) against the live planner's several
    # (numpy preparation, encoder calls, planner call): the uint8 frames are equal bit for bit
    # (test_frames), the rest float32 rounding only, the same plan.
    np.testing.assert_allclose(got["arr_0"], live.actions, rtol=0, atol=ACROSS_PROGRAMS)
    np.testing.assert_allclose(got["arr_1"], live.actions_normalized, rtol=0, atol=ACROSS_PROGRAMS)
    np.testing.assert_allclose(got["arr_2"], live.score, rtol=0, atol=ACROSS_PROGRAMS)
    refused = report["refused"]
    for name in ("float frames in [0, 1]", "frames of another size", "int frames above 255"):
        assert refused[name] and f"uint8 [B, {c}, 12, 16, 3]" in refused[name], (name, refused[name])
    assert "uint8 [2, 12, 16, 3]" in refused["goal of another size"]
    assert "uint32 [2, 2]" in refused["int64 keys"]
    assert report["keys"] == [step_key(s, k).tolist() for s in (0, 7) for k in (0, 3)]
    assert report["flatbuffers"]  # jax.export.deserialize imported it: a real requirement


@pytest.mark.parametrize("damage", ["truncated", "one byte changed"])
def test_truncated_or_modified_planner_bin_is_a_clear_error_naming_the_file(exported, tmp_path, damage):
    import importlib.util
    import shutil

    folder = tmp_path / "planner"
    shutil.copytree(exported, folder)
    data = bytearray((folder / "planner.bin").read_bytes())
    if damage == "truncated":
        data = data[:len(data) // 2]
    else:
        data[len(data) // 2] ^= 0xFF
    (folder / "planner.bin").write_bytes(bytes(data))
    name = f"load_planner_{damage.replace(' ', '_')}"
    spec = importlib.util.spec_from_file_location(name, folder / "load_planner.py")
    loader = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(loader)
    with pytest.raises(ValueError, match=re.escape(str(folder / "planner.bin"))):
        loader.load_planner(folder)


# ------------------------------------------------------------------------------------ the CLI


def test_cli_serve_reports_ready_answers_and_stops_on_sigint(folders, tmp_path):
    """`rae-nwm serve` as a user starts it: it binds, compiles, says ready once it accepts requests
    (port 0: the ready line names the port), serves, stops cleanly. Its output goes to files, so a
    chatty log cannot fill a pipe and block it."""
    cmd = [sys.executable, "-m", "rae_nwm_jax.cli", "serve", "--checkpoint", str(folders / "wm"), "--encoder",
           str(folders / "enc"), "--spacing", "0.25", "--samples", "6", "--elites", "2", "--horizon", "2",
           "--trajectory", "line", "--sampler-steps", "1", "--max-batch", "1", "--ignore-normalization",
           "--port", "0"]  # fmt: skip
    out_path, err_path = tmp_path / "stdout.txt", tmp_path / "stderr.txt"
    with open(out_path, "w") as out, open(err_path, "w") as err:
        proc = subprocess.Popen(cmd, stdout=out, stderr=err, text=True)
    try:
        deadline = time.monotonic() + 600  # only bounds a hung start (42-178 s seen on a loaded machine)
        while (ready := re.search(r"ready on (http://127\.0\.0\.1:\d+)", out_path.read_text())) is None:
            assert proc.poll() is None, err_path.read_text()[-3000:]
            assert time.monotonic() < deadline, "no ready line: " + err_path.read_text()[-3000:]
            time.sleep(0.2)
        url = ready.group(1)
        health = httpx.get(f"{url}/health", timeout=60).json()  # no retry: ready means it accepts
        assert health["status"] == "ready" and health["max_batch"] == 1
        rng = np.random.default_rng(5)
        with httpx.Client(timeout=60) as client:
            sid = open_session(client, url, png(rng), seed=1)["session"]
            r = post_view(client, url, sid, png(rng))
            assert r.status_code == 200 and len(r.json()["actions"]) == 2
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGINT)
        try:
            proc.wait(timeout=120)
        except subprocess.TimeoutExpired:
            proc.kill()
            raise
    assert proc.returncode == 0, err_path.read_text()[-2000:]
    assert "stopped" in out_path.read_text()
