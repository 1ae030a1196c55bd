"""`rae-nwm demo`: the whole system end to end on the embedded MiniWorld default, on a CPU.

Stages (each writes under ``OUT/<stage>/`` and is reused on a re-run when its inputs are unchanged,
so an interrupted demo resumes instead of starting over; training resumes from its checkpoints):

1. ``data``: collect MiniWorld exploration trajectories in the NWM format.
2. ``encoder``: the DINOv2 interface: a converted pretrained encoder (``--encoder``) or a randomly
   initialised small DINOv2 with registers (said plainly in the output and the report).
3. ``tokens``: the token cache of every frame.
4. ``train_flow`` / ``train_dino_reg``: the small CDiT-DH through the real training loop (mesh and
   sharding code path, orbax checkpoints, progress bar), flow matching and the DINO-Reg baseline.
5. ``eval``: open-loop direct prediction and rollouts vs "copy the last context frame" and DINO-Reg;
   CEM planning (ATE/RPE) vs world-model-free plans; closed-loop navigation (SR/SPL) vs random and
   goal-greedy policies.
6. ``report.md``: every comparison's verdict with its 95 % interval (``demo.claims``), the metrics
   tables, PNG plots, the machine the evaluation ran on and the exact configs used.

``rae-nwm demo`` is :func:`rae_nwm_jax.demo.command.run_demo_job`.
"""

from __future__ import annotations

import copy
import json
import shutil
from pathlib import Path

from rae_nwm_jax.demo.evaluation import EVAL_VERSION, evaluate
from rae_nwm_jax.demo.report import machine_record, write_report
from rae_nwm_jax.demo.stages import Stage, cache_tokens, collect_data, make_encoder, progress, train_config
from rae_nwm_jax.demo.training import single_thread_kernels, train_models

__all__ = ["Stage", "run_demo"]


def _compilation_cache(out: Path) -> None:
    """XLA's persistent compilation cache under ``OUT/xla_cache`` unless one is configured: the seeds'
    training runs and evaluations compile the same programs, and a resumed demo compiles nothing twice."""
    import jax

    if not jax.config.jax_compilation_cache_dir:
        jax.config.update("jax_compilation_cache_dir", str(out / "xla_cache"))


def training_stage(objective: str, seed: int, seeds) -> str:
    """The folder of a demo training run: the first seed's keep the one-seed demo's names
    (``train_flow``, ``train_dino_reg``), the others ``train_<objective>_seed<s>``."""
    return f"train_{objective}" + ("" if seed == tuple(seeds)[0] else f"_seed{seed}")


def run_demo(out: str | Path, encoder: str | None = None, config: str | dict = "demo", overrides=()) -> dict:
    """Run (or resume) the demo under ``out``; returns the metrics written to ``out/metrics.json``."""
    from rae_nwm_jax.configs import apply_overrides, load_config

    out = Path(out).absolute()
    out.mkdir(parents=True, exist_ok=True)
    cfg = apply_overrides(load_config(config) if isinstance(config, str) else copy.deepcopy(config), overrides)
    d = cfg["demo"]
    if d["single_thread_kernels"]:
        single_thread_kernels()
    _compilation_cache(out)
    data = collect_data(out, d)
    encoder_dir, random_encoder = make_encoder(out, d, encoder)
    tokens = cache_tokens(out, d, data, encoder_dir)
    seeds = tuple(d["seeds"])
    names = {(objective, s): training_stage(objective, s, seeds) for s in seeds for objective in ("flow", "dino_reg")}
    runs = {}
    for (objective, s), name in names.items():  # seed s: initialisation, noise and batches
        runs[name] = train_config(cfg, data, tokens, objective)
        runs[name]["train"]["seed"] = runs[name]["data"]["seed"] = s
    trained = train_models(out, runs)
    flows = {s: trained[names["flow", s]] for s in seeds}
    regs = {s: trained[names["dino_reg", s]] for s in seeds}
    stages = {"collect data": data, "token cache": tokens, **{f"train {n}": st for n, st in trained.items()}}

    ev = Stage(out, "eval", {"flow": [st.key for st in flows.values()], "reg": [st.key for st in regs.values()],
                             "tokens": tokens.key, "demo": d, "version": EVAL_VERSION})
    if not ev.done:
        metrics, figures, timings = evaluate(ev, d, data, tokens, encoder_dir, flows, regs)
        metrics["random_encoder"] = random_encoder
        (ev.dir / "metrics.json").write_text(json.dumps(metrics, indent=1, default=float))
        ev.finish({"figures": figures, "timings": timings, "machine": machine_record()})
    metrics = json.loads((ev.dir / "metrics.json").read_text())
    # Seconds of the run that completed each stage (a reused stage keeps its original time).
    timings = {name: st.result["seconds"] for name, st in stages.items() if "seconds" in st.result}
    timings |= ev.result["timings"]
    for name in ev.result["figures"].values():
        shutil.copy(ev.dir / name, out / name)
    shutil.copy(ev.dir / "metrics.json", out / "metrics.json")
    report = write_report(out, config={**cfg, "encoder_dir": str(encoder_dir)}, random_encoder=random_encoder,
                          metrics=metrics, figures=ev.result["figures"], timings=timings,
                          machine=ev.result.get("machine"))
    progress(f"wrote {report}")
    print(report.read_text().split("## Training")[0])
    return metrics
