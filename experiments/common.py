"""Shared pieces of the studies of a finished demo (``experiments/*/run.py``): the demo's recorded jobs
and settings, the 95 % t-interval, the pixel-patch encoder.

Imported as ``experiments.common``: the studies run as modules from the repository root
(``python -m experiments.<name>.run``), which puts the root on the path, with ``rae_nwm_jax``
installed (``pip install -e .``). The machine line (:func:`machine`, :func:`print_machine`) is the
benchmarks' own (``bench/common.py``), imported from there, not repeated.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from bench.common import machine, print_machine

__all__ = ["demo_jobs", "demo_nav_prior", "demo_settings", "machine", "pixel_patches", "print_machine",
           "start_demo_bench", "t_interval"]


def start_demo_bench(demo, single_thread: bool = True):
    """The start of a study of a finished demo: XLA's CPU kernels single-threaded as the demo trains
    (before JAX starts), the machine printed; returns ``(machine, eval job, plan job, seeds)``."""
    if single_thread:
        from rae_nwm_jax.demo.training import single_thread_kernels

        single_thread_kernels()
    m = machine({"demo": str(demo)})
    print_machine(m)
    return (m, *demo_jobs(demo))


def demo_settings(demo) -> dict:
    """A finished demo's ``demo`` config section, as its evaluation ran (``eval/stage.json``)."""
    import json

    return json.loads((Path(demo) / "eval" / "stage.json").read_text())["inputs"]["demo"]


def demo_nav_prior(demo) -> str:
    """The CEM prior file a finished demo's navigation drew from: ``eval/nav_prior.json`` (since ea30dcf
    navigation keeps the one-spread prior while planning uses the per-point fit, ``eval/prior.json``);
    a demo from before has only the one, shared file."""
    ev = Path(demo) / "eval"
    return str(ev / "nav_prior.json" if (ev / "nav_prior.json").is_file() else ev / "prior.json")


def demo_jobs(demo):
    """A finished demo's recorded open-loop and planning jobs (``eval/jobs.json``, its paths resolved
    against the demo folder by ``runners.notebook.demo_jobs``) and its seeds."""
    import json

    from rae_nwm_jax.runners.notebook import demo_jobs as recorded_jobs

    demo = Path(demo)
    seeds = json.loads((demo / "metrics.json").read_text())["seeds"]
    return (*recorded_jobs(demo), seeds)


def t_interval(xs) -> tuple[float, float]:
    """Mean and half-width of the two-sided 95 % Student-t interval (NaN half-width below 2 values)."""
    from rae_nwm_jax.demo.claims import t95

    xs = np.asarray(xs, np.float64)
    if len(xs) < 2:
        return float(xs.mean()), float("nan")
    return float(xs.mean()), float(t95(len(xs) - 1) * xs.std(ddof=1) / np.sqrt(len(xs)))


def pixel_patches(images, grid: int = 4):
    """``[B, S, S, 3]`` in [0, 1] -> ``[B, grid * grid, F]``: average-pooled patches minus the frame's mean patch."""
    b, s = images.shape[0], images.shape[1]
    p = s // grid
    pool = 2 if p % 2 == 0 else 1
    x = np.asarray(images, np.float32)[:, : grid * p, : grid * p]
    x = x.reshape(b, grid, p // pool, pool, grid, p // pool, pool, 3).mean(axis=(3, 6))
    tokens = x.transpose(0, 1, 3, 2, 4, 5).reshape(b, grid * grid, -1)
    return tokens - tokens.mean(axis=1, keepdims=True)
