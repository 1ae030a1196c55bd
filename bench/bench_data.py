"""Data throughput: training samples/s read from JPEGs and from the token cache.

Command (from the repository root)::

    .venv/bin/python bench/bench_data.py                       # synthetic 320x240 data in a temp dir
    .venv/bin/python bench/bench_data.py --threads 0 2 --batches 30
    .venv/bin/python bench/bench_data.py --data ROOT --datasets recon --cache CACHE   # real data

A sample is one observation with 4 context frames and 4 goals (8 frames), as in training. Without
``--data`` the script writes ``--trajectories`` synthetic trajectories of ``--length`` textured
320x240 JPEGs, and (without ``--cache``) a bfloat16 token cache of ``[256, 768]`` tokens per
frame from a stand-in encoder (random tokens: the benchmark measures reading, not encoding).
Rows: ``jpeg`` (decode + crop + resize to 224, float32 in [-1, 1]), ``tokens`` (cache read and cast
to float32, the default), ``tokens_bf16`` (cache read, stored dtype kept: ``TokenCache(out_dtype=None)``).
Prints a table and one machine-readable summary line ``BENCH_DATA {...}``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path

import numpy as np

from rae_nwm_jax.data import nwm_format, pipeline, token_cache


def write_textured_dataset(root: Path, dataset: str, num_trajs: int, length: int, seed: int = 0) -> None:
    """Smooth random textures plus noise (JPEG cost closer to real frames than flat images)."""
    rng = np.random.default_rng(seed)
    names = []
    for i in range(num_trajs):
        yaws = np.cumsum(rng.normal(0, 0.2, length))
        pos = np.cumsum(0.25 * np.stack([np.cos(yaws), np.sin(yaws)], 1), 0)
        base = rng.integers(0, 255, (length, 15, 20, 3), dtype=np.uint8)
        frames = np.repeat(np.repeat(base, 16, axis=1), 16, axis=2)
        frames = np.clip(frames + rng.normal(0, 12, frames.shape), 0, 255).astype(np.uint8)
        names.append(f"traj_{i}")
        nwm_format.write_trajectory(root / dataset / names[-1], frames, pos, np.angle(np.exp(1j * yaws)))
    nwm_format.write_splits(root / nwm_format.SPLITS_DIR, dataset, {"train": names, "test": []})


def fake_encoder(images: np.ndarray) -> np.ndarray:
    """Stand-in for DINOv2: random tokens ``[B, 256, 768]`` (reading speed does not depend on values)."""
    rng = np.random.default_rng(int(images.sum() * 1000) % 2**32)
    return rng.normal(size=(len(images), 256, 768)).astype(np.float32)


def measure(source, batch: int, batches: int, threads: int) -> float:
    it = pipeline.make_iterator(source, batch, seed=0, shard_index=0, shard_count=1,
                                num_threads=threads, prefetch=2 * batch if threads else 0)
    for _ in range(2):  # warm-up: page cache, thread start
        next(it)
    t0 = time.perf_counter()
    for _ in range(batches):
        next(it)
    return batches * batch / (time.perf_counter() - t0)


def main(argv=None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", default=None, help="NWM-format data root (default: synthetic in a temp dir)")
    p.add_argument("--datasets", nargs="+", default=["recon"])
    p.add_argument("--split", default="train")
    p.add_argument("--cache", default=None, help="token cache for --data (default: build one with random tokens)")
    p.add_argument("--trajectories", type=int, default=4)
    p.add_argument("--length", type=int, default=100)
    p.add_argument("--batch", type=int, default=16)
    p.add_argument("--batches", type=int, default=20)
    p.add_argument("--threads", type=int, nargs="+", default=[0, 4])
    a = p.parse_args(argv)

    with tempfile.TemporaryDirectory() as tmp:
        root = Path(a.data) if a.data else Path(tmp) / "data"
        if a.data is None:
            for d in a.datasets:
                write_textured_dataset(root, d, a.trajectories, a.length)
        cache = Path(a.cache) if a.cache else Path(tmp) / "cache"
        if a.cache is None:
            token_cache.cache_tokens(root, cache, fake_encoder, encoder_id={"path": "random"},
                                     datasets=a.datasets, batch_size=32, progress=False)
        rows = []
        stores = {"jpeg": None, "tokens": token_cache.TokenCache(cache),
                  "tokens_bf16": token_cache.TokenCache(cache, out_dtype=None)}
        for kind, store in stores.items():
            source = pipeline.open_source(root, a.datasets, a.split, token_cache=store)
            for threads in a.threads:
                rows.append((kind, threads, measure(source, a.batch, a.batches, threads)))

    print(f"{'source':12s} {'threads':>7s} {'samples/s':>10s} {'frames/s':>9s}")
    for kind, threads, sps in rows:
        print(f"{kind:12s} {threads:7d} {sps:10.1f} {8 * sps:9.0f}")
    summary = {
        "machine": f"{platform.machine()} {os.cpu_count()} cpus",
        "batch": a.batch,
        **{f"{kind}_t{threads}_samples_per_s": round(sps, 1) for kind, threads, sps in rows},
    }
    print("BENCH_DATA " + json.dumps(summary))


if __name__ == "__main__":
    main()
