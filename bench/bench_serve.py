"""Latency and throughput of `rae-nwm serve` against concurrent sessions, on loopback.

Command (from the repository root)::

    .venv/bin/python bench/bench_serve.py                                  # tiny model, CPU
    .venv/bin/python bench/bench_serve.py --size paper --evals 4 49        # paper size (a GPU)

For each sampler setting (velocity evaluations per prediction) the planner is built from random
weights (a random DINOv2 + CDiT-DH of the chosen size, saved and loaded through the same folders
and `runners.serve.build_planner` as the CLI), compiled and warmed, then served by uvicorn on a
thread. For each concurrency level S, S client threads each open a session and send R steps one
after another (a robot waits for its answer before its next view); every step is one planning
decision. Reported: client-side latency per decision (p50, p95), decisions/s over the level's wall
time, and the planner batch sizes the server formed (from its /metrics). The load is bounded: S x R
requests per level, each client stops by itself. Prints a table and a ``BENCH_SERVE {json}`` line.
"""

from __future__ import annotations

import argparse
import base64
import io
import json
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

import common


def build_folders(root: Path, size: str) -> tuple[Path, Path]:
    """Random encoder + world model folders: ``tiny`` (8 px, 2 px patches, tiny_cpu) or ``paper``
    (DINOv2-B/14 with registers at 224 px, CDiT-B/2 + DDT head)."""
    import jax
    from transformers import Dinov2WithRegistersConfig

    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.encoders import dinov2
    from rae_nwm_jax.encoders.encoder import save_converted
    from rae_nwm_jax.model.store import save_world_model
    from rae_nwm_jax.model.world_model import abstract_variables, config_from_dict

    if size == "tiny":
        hf = Dinov2WithRegistersConfig(hidden_size=32, num_hidden_layers=1, num_attention_heads=2,
                                       intermediate_size=64, patch_size=2, image_size=8, num_register_tokens=0)
        preset = "tiny_cpu"
    else:
        hf = Dinov2WithRegistersConfig(image_size=224)  # ViT-B/14, 4 registers
        preset = "rae_nwm_b"
    save_converted(root / "enc", hf.to_json_string(), dinov2.init_params(dinov2.DinoV2Config.from_hf(hf),
                                                                         jax.random.key(0)))
    config = load_config(preset)
    if size == "tiny":
        config["model"]["depth"] = 2  # as docs/results.md#serving was measured
    wm = config_from_dict(config, preset)
    rng = np.random.default_rng(0)
    variables = jax.tree.map(lambda s: 0.02 * rng.normal(size=s.shape).astype(np.float32), abstract_variables(wm))
    save_world_model(root / "wm", wm, variables)
    return root / "enc", root / "wm"


def png(rng, side: int) -> bytes:
    from PIL import Image

    buf = io.BytesIO()
    Image.fromarray(rng.integers(0, 256, (side, side, 3), dtype=np.uint8)).save(buf, "PNG")
    return buf.getvalue()


def run_level(url: str, sessions: int, requests: int, side: int) -> dict:
    import httpx

    rng = np.random.default_rng(sessions)
    latencies: list[float] = []
    errors: list[str] = []
    lock = threading.Lock()

    def client(i):
        with httpx.Client(timeout=600) as c:
            r = c.post(f"{url}/sessions", json={"goal": base64.b64encode(png(rng, side)).decode(), "seed": i})
            sid = r.json()["session"]
            for _ in range(requests):
                view = png(rng, side)
                t = time.perf_counter()
                r = c.post(f"{url}/sessions/{sid}/step", content=view, headers={"content-type": "image/png"})
                took = time.perf_counter() - t
                with lock:
                    (latencies.append(took) if r.status_code == 200 else errors.append(r.text))
            c.delete(f"{url}/sessions/{sid}")

    with httpx.Client() as c:
        before = c.get(f"{url}/metrics").json()["batch_sizes"]
    start = time.perf_counter()
    threads = [threading.Thread(target=client, args=(i,)) for i in range(sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    wall = time.perf_counter() - start
    with httpx.Client() as c:
        after = c.get(f"{url}/metrics").json()["batch_sizes"]
    batches = {k: v - before.get(k, 0) for k, v in after.items() if v - before.get(k, 0)}
    lat = np.asarray(latencies)
    return {"sessions": sessions, "requests": sessions * requests, "answered": len(lat), "errors": len(errors),
            "p50_s": float(np.percentile(lat, 50)), "p95_s": float(np.percentile(lat, 95)),
            "decisions_per_s": len(lat) / wall, "wall_s": wall, "batch_sizes": batches}  # fmt: skip


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--size", choices=("tiny", "paper"), default="tiny")
    ap.add_argument("--evals", type=int, nargs="+", default=[4, 49], help="Euler steps per prediction")
    ap.add_argument("--sessions", type=int, nargs="+", default=[1, 4, 16])
    ap.add_argument("--requests", type=int, default=6, help="steps per session and level")
    ap.add_argument("--samples", type=int, default=120)
    ap.add_argument("--horizon", type=int, default=8)
    ap.add_argument("--max-batch", type=int, default=16)
    ap.add_argument("--max-wait-ms", type=float, default=10.0)
    args = ap.parse_args()

    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.runners.serve import ServeJob, build_planner
    from rae_nwm_jax.serve.app import BackgroundServer, ServerLimits, create_app

    m = common.machine({"size": args.size})
    common.print_machine(m)
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        enc, wm = build_folders(Path(tmp), args.size)
        for evals in args.evals:
            job = ServeJob(checkpoint=str(wm), encoder=str(enc), spacing=0.25, sampler_steps=evals,
                           cem=CEMConfig(num_samples=args.samples, horizon=args.horizon), max_batch=args.max_batch,
                           ignore_normalization=True)  # fmt: skip
            planner = build_planner(job)
            t = time.perf_counter()
            planner.warm_up()
            warm = time.perf_counter() - t
            app = create_app(planner, ServerLimits(max_wait_s=args.max_wait_ms / 1000))
            with BackgroundServer(app) as url:
                for s in args.sessions:
                    row = {"evals": evals, "warm_up_s": warm, **run_level(url, s, args.requests, planner.image_size)}
                    rows.append(row)
                    print(f"  done evals={evals} sessions={s}", flush=True)
    print(f"\n{args.size} model, CEM {args.samples} samples x horizon {args.horizon}, 1 iteration; "
          f"max batch {args.max_batch}, wait {args.max_wait_ms} ms; {args.requests} steps per session\n")
    print("| evals | sessions | answered / sent | p50 s | p95 s | decisions/s | planner batches (size: count) |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        print(f"| {r['evals']} | {r['sessions']} | {r['answered']} / {r['requests']} | {r['p50_s']:.3f} | "
              f"{r['p95_s']:.3f} | {r['decisions_per_s']:.2f} | {r['batch_sizes']} |")
    print("BENCH_SERVE " + json.dumps({"machine": m, "args": vars(args), "rows": rows}))


if __name__ == "__main__":
    main()
