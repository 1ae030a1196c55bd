"""`rae-nwm serve` and `rae-nwm export planner` on a tiny random encoder + world model.

The server runs on loopback and is driven with a real HTTP client (httpx). Answers are compared
with :meth:`Planner.plan` called directly on the same tokens and keys, bit for bit: the planner pads
every batch to a fixed size and gives each problem its own key, so a session's answer must not
depend on the sessions it was batched with (the test checks 1-problem calls against a 2-problem
batch). The exported planner runs in a fresh interpreter where importing flax or rae_nwm_jax fails.
"""

import base64
import io
import json
import subprocess
import sys
import threading

import numpy as np
import pytest
from PIL import Image

pytest.importorskip("fastapi")
httpx = pytest.importorskip("httpx")
# One worker for the module: the compiled planner fixture is built once, and the CLI test's
# subprocess finds the same programs in the persistent compilation cache.
pytestmark = pytest.mark.xdist_group("serve")

from rae_nwm_jax.planning.cem import CEMConfig  # noqa: E402
from rae_nwm_jax.runners.serve import ServeJob, build_planner  # noqa: E402
from rae_nwm_jax.serve.app import BackgroundServer, ServerLimits, create_app  # noqa: E402
from rae_nwm_jax.serve.planner import Limits, step_key  # noqa: E402

from helpers import random_variables  # noqa: E402

CEM = CEMConfig(num_samples=6, num_elites=2, horizon=2, sampler="line")


@pytest.fixture(scope="module")
def folders(tmp_path_factory):
    """A random 1-layer DINOv2 on 8x8 images with 2 px patches (4x4 grid of 32 channels, the tiny
    world model's tokens) and the tiny_cpu world model with random weights."""
    import jax
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import config_from_dict

    root = tmp_path_factory.mktemp("serve")
    hf = Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2, intermediate_size=64,
                                   patch_size=2, image_size=8, num_register_tokens=0)  # fmt: skip
    dinov2.save_converted(root / "enc", hf.to_json_string(), dinov2.init_params(dinov2.DinoV2Config.from_hf(hf),
                                                                                jax.random.key(0)))
    wm = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    save_world_model(root / "wm", wm, random_variables(wm, scale=0.1))
    return root


@pytest.fixture(scope="module")
def planner(folders):
    job = ServeJob(checkpoint=str(folders / "wm"), encoder=str(folders / "enc"), spacing=0.25, cem=CEM,
                   sampler_steps=1, max_batch=2, ignore_normalization=True)
    p = build_planner(job)
    assert p.warm_up() == [1, 2]
    return p


def png(rng, size=(8, 8)) -> bytes:
    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (*size, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def as_float(data: bytes) -> np.ndarray:
    return np.asarray(Image.open(io.BytesIO(data)).convert("RGB"), np.float32) / 255.0


def direct(planner, views, goal, seed, step):
    """What the server must answer for a session's decision ``step`` after ``views`` (raw PNGs)."""
    tokens = planner.encode(np.stack([as_float(v) for v in views]))
    ctx = np.concatenate([np.repeat(tokens[:1], planner.context, axis=0), tokens[1:]])[-planner.context:]
    return planner.plan(ctx[None], planner.encode(as_float(goal)[None]), step_key(seed, step)[None])


@pytest.fixture(scope="module")
def server(planner):
    # A long wait (for loopback) and batches of 2: two concurrent steps share one planner call.
    app = create_app(planner, ServerLimits(Limits(max_samples=8), max_body_bytes=32 << 10, max_wait_s=0.5))
    with BackgroundServer(app) as url:
        yield url, app


def open_session(client, url, goal, **fields):
    r = client.post(f"{url}/sessions", json={"goal": base64.b64encode(goal).decode(), **fields})
    assert r.status_code == 200, r.text
    return r.json()


def test_concurrent_sessions_are_batched_and_equal_the_direct_planner(server, planner):
    url, app = server
    rng = np.random.default_rng(1)
    goals, first, second = [png(rng) for _ in range(2)], [png(rng) for _ in range(2)], [png(rng) for _ in range(2)]
    with httpx.Client(timeout=60) as client:
        assert client.get(f"{url}/health").json()["status"] == "ready"
        sessions = [open_session(client, url, goals[i], seed=10 + i) for i in range(2)]
        answers = [None, None]

        def step(i, view):
            with httpx.Client(timeout=60) as c:
                answers[i] = c.post(f"{url}/sessions/{sessions[i]['session']}/step", content=view,
                                    headers={"content-type": "image/png"})  # fmt: skip

        threads = [threading.Thread(target=step, args=(i, first[i])) for i in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        for i in range(2):
            got = answers[i].json()
            assert answers[i].status_code == 200, got
            want = direct(planner, first[i:i + 1], goals[i], 10 + i, 0)
            assert got["batch_size"] == 2 and got["step"] == 0
            np.testing.assert_array_equal(np.asarray(got["actions"], np.float32), want.actions[0])
            np.testing.assert_array_equal(np.asarray(got["actions_normalized"], np.float32), want.actions_normalized[0])
            assert got["score"] == float(want.score[0])
        # The second decision: context = first view (repeated) + the new view, key of step 1; the JSON form.
        got = client.post(f"{url}/sessions/{sessions[0]['session']}/step",
                          json={"image": base64.b64encode(second[0]).decode()}).json()
        want = direct(planner, [first[0], second[0]], goals[0], 10, 1)
        np.testing.assert_array_equal(np.asarray(got["actions"], np.float32), want.actions[0])
        assert got["step"] == 1 and got["batch_size"] == 1 and got["timing"]["total_s"] > 0
        metrics = client.get(f"{url}/metrics").json()
        assert metrics["batch_sizes"].get("2", 0) >= 1 and metrics["decisions"] >= 3
        assert metrics["step_latency_s"]["count"] >= 3 and metrics["step_latency_s"]["p95"] > 0


def test_bad_requests_get_4xx_and_the_good_session_goes_on(server, planner):
    url, app = server
    rng = np.random.default_rng(2)
    goal, views = png(rng), [png(rng, (12, 16)) for _ in range(2)]  # another size: the encoder resizes it
    with httpx.Client(timeout=60) as client:
        sid = open_session(client, url, goal, seed=7)["session"]
        assert client.post(f"{url}/sessions/{sid}/step", content=views[0],
                           headers={"content-type": "image/png"}).status_code == 200  # fmt: skip
        bad = {
            "not an image": client.post(f"{url}/sessions/{sid}/step", content=b"GIF89a-not-really",
                                        headers={"content-type": "image/png"}),  # fmt: skip
            "truncated PNG": client.post(f"{url}/sessions/{sid}/step", content=views[1][:60],
                                         headers={"content-type": "image/png"}),  # fmt: skip
            "bad base64": client.post(f"{url}/sessions/{sid}/step", json={"image": "%%%"}),
            "not JSON": client.post(f"{url}/sessions", content=b"{goal", headers={"content-type": "application/json"}),
            "wrong content type": client.post(f"{url}/sessions/{sid}/step", content=b"x",
                                              headers={"content-type": "text/plain"}),  # fmt: skip
            "unknown session": client.post(f"{url}/sessions/nope/step", content=views[1],
                                           headers={"content-type": "image/png"}),  # fmt: skip
            "settings out of range": client.post(f"{url}/sessions", json={
                "goal": base64.b64encode(goal).decode(), "settings": {"num_samples": 9}}),
            "unknown setting": client.post(f"{url}/sessions", json={
                "goal": base64.b64encode(goal).decode(), "settings": {"temperature": 1}}),
            "missing goal": client.post(f"{url}/sessions", json={"seed": 3}),
            "body too large": client.post(f"{url}/sessions/{sid}/step", content=b"\0" * (40 << 10),
                                          headers={"content-type": "image/png"}),  # fmt: skip
        }
        want = {"not an image": 400, "truncated PNG": 400, "bad base64": 400, "not JSON": 400,
                "wrong content type": 415, "unknown session": 404, "settings out of range": 422,
                "unknown setting": 422, "missing goal": 422, "body too large": 413}  # fmt: skip
        assert {k: r.status_code for k, r in bad.items()} == want
        assert all(r.json()["error"] for r in bad.values())
        assert "num_samples=9" in bad["settings out of range"].json()["error"]
        # Nothing of the session was lost or advanced by the bad requests.
        got = client.post(f"{url}/sessions/{sid}/step", content=views[1], headers={"content-type": "image/png"}).json()
        assert got["step"] == 1
        np.testing.assert_array_equal(np.asarray(got["actions"], np.float32),
                                      direct(planner, views, goal, 7, 1).actions[0])
        # Two steps of one session at once: the batcher holds the first for its wait, the second is refused.
        codes = []

        def step():
            with httpx.Client(timeout=60) as c:
                codes.append(c.post(f"{url}/sessions/{sid}/step", content=views[0],
                                    headers={"content-type": "image/png"}).status_code)  # fmt: skip

        threads = [threading.Thread(target=step) for _ in range(2)]
        for t in threads:
            t.start()
        for t in threads:
            t.join()
        assert sorted(codes) == [200, 409]
        assert client.delete(f"{url}/sessions/{sid}").json() == {"closed": sid, "steps": 3}
        assert client.post(f"{url}/sessions/{sid}/step", content=views[1],
                           headers={"content-type": "image/png"}).status_code == 404  # fmt: skip
        counts = client.get(f"{url}/metrics").json()["requests"]
        assert counts["POST /sessions/{sid}/step 415"] == 1 and counts["POST /sessions 422"] >= 3


def test_bounded_load_every_request_answered(server):
    """3 clients x 4 steps each, on loopback: every request answered with 200 (figures: bench/)."""
    url, _ = server
    rng = np.random.default_rng(3)
    images = [png(rng) for _ in range(4)]
    codes = []

    def client_run(i):
        with httpx.Client(timeout=60) as c:
            sid = open_session(c, url, images[i])["session"]
            codes.extend(c.post(f"{url}/sessions/{sid}/step", content=images[(i + k) % 4],
                                headers={"content-type": "image/png"}).status_code for k in range(4))  # fmt: skip
            codes.append(c.delete(f"{url}/sessions/{sid}").status_code)

    threads = [threading.Thread(target=client_run, args=(i,)) for i in range(3)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=120)
    assert codes == [200] * 15


def test_exported_planner_runs_without_flax_and_matches_the_live_planner(folders, planner, tmp_path, capsys):
    from rae_nwm_jax.cli import main

    out = tmp_path / "exported"
    base = ["--encoder", str(folders / "enc"), "--samples", "6", "--elites", "2", "--horizon", "2",
            "--traj-sampler", "line", "--sampler-steps", "1", "--ignore-normalization"]
    assert main(["export", "planner", str(folders / "wm"), str(out), *base]) == 2  # no spacing: actions in metres?
    assert "--spacing" in capsys.readouterr().err
    assert main(["export", "planner", str(folders / "wm"), str(out), *base, "--spacing", "0.25",
                 "--platforms", "cpu", "cuda", "--view-size", "8", "8"]) == 0  # fmt: skip
    assert json.loads((out / "planner.json").read_text())["platforms"] == ["cpu", "cuda"]
    rng = np.random.default_rng(4)
    ctx = rng.integers(0, 256, (3, planner.context, 8, 8, 3), dtype=np.uint8)
    goal = rng.integers(0, 256, (3, 8, 8, 3), dtype=np.uint8)
    keys = np.stack([step_key(s, 0) for s in (1, 2, 3)])
    live = planner.plan_images(ctx[:2], goal[:2], keys[:2])
    np.savez(tmp_path / "inputs.npz", ctx=ctx[:2], goal=goal[:2], keys=keys[:2])
    script = f"""
import sys
sys.modules["flax"] = None; sys.modules["rae_nwm_jax"] = None  # any import of them now fails
sys.path.insert(0, {str(out)!r})
import numpy as np
from load_planner import load_planner
z = np.load({str(tmp_path / "inputs.npz")!r})
np.savez({str(tmp_path / "out.npz")!r}, *load_planner({str(out)!r})(z["ctx"], z["goal"], z["keys"]))
"""
    res = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr[-3000:]
    got = np.load(tmp_path / "out.npz")
    # One program (encoder + planner fused) against two: float32 rounding only, the same plan.
    np.testing.assert_allclose(got["arr_0"], live.actions, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["arr_1"], live.actions_normalized, rtol=0, atol=1e-5)
    np.testing.assert_allclose(got["arr_2"], live.score, rtol=0, atol=1e-5)


def test_cli_serve_reports_ready_answers_and_stops_on_sigint(folders):
    """`rae-nwm serve` as a user starts it: compiled before it says ready, serves, stops cleanly."""
    import signal
    import socket
    import time

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    cmd = [sys.executable, "-m", "rae_nwm_jax.cli", "serve", "--checkpoint", str(folders / "wm"), "--encoder",
           str(folders / "enc"), "--spacing", "0.25", "--samples", "6", "--elites", "2", "--horizon", "2",
           "--traj-sampler", "line", "--sampler-steps", "1", "--max-batch", "1", "--ignore-normalization",
           "--port", str(port)]  # fmt: skip
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 240
        while True:
            assert proc.poll() is None and time.monotonic() < deadline, proc.communicate(timeout=5)
            try:
                health = httpx.get(f"http://127.0.0.1:{port}/health", timeout=5).json()
                break
            except httpx.TransportError:
                time.sleep(0.2)
        assert health["status"] == "ready" and health["max_batch"] == 1
        rng = np.random.default_rng(5)
        with httpx.Client(timeout=60) as client:
            sid = open_session(client, f"http://127.0.0.1:{port}", png(rng), seed=1)["session"]
            r = client.post(f"http://127.0.0.1:{port}/sessions/{sid}/step", content=png(rng),
                            headers={"content-type": "image/png"})  # fmt: skip
            assert r.status_code == 200 and len(r.json()["actions"]) == 2
    finally:
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=60)
    assert proc.returncode == 0, err[-2000:]
    assert "ready on http://127.0.0.1" in out and "stopped" in out
