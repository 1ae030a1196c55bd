"""Evaluation jobs: CEM planning (ATE / RPE), open-loop prediction (DINO distance vs horizon) and
the linear dynamics probe."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.eval.open_loop import PredictionConfig
from rae_nwm_jax.eval.probe import CONTROLS, ProbeConfig
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.options import count, option
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners import RunResult

CHECKPOINT_HELP = "converted world-model folder, training workdir, or the authors' .pth.tar"
TRUST_HELP = ("open a PyTorch checkpoint with the full unpickler, which runs any code the file carries; "
              "by default only tensors and plain containers are read")
CEM_FLAGS = {
    "num_samples": ("--samples", "CEM candidates per iteration"),
    "num_elites": ("--elites", "elites kept per iteration"),
    "opt_steps": ("--opt-steps", "CEM iterations"),
    "horizon": ("--horizon", "frames to the goal"),
    "sampler": ("--traj-sampler", "trajectory parameterisation: curve (3 control points) or line"),
    "rollout_stride": ("--stride", "frames per world-model step"),
    "num_repeat_eval": ("--repeats", "rollouts averaged per candidate"),
}


@dataclasses.dataclass(frozen=True)
class PlanJob:
    """``rae-nwm plan``: CEM planning evaluation on a split of cached tokens, with the world-model-free
    baselines on the same problems."""

    checkpoint: str = option(help=CHECKPOINT_HELP)
    cache: str = option(help="token cache written by `rae-nwm cache-tokens`")
    data: str = option(help="NWM-format data root (for the poses and splits)")
    dataset: str = option(help="dataset folder, e.g. recon")
    out: str = option(help="output directory for plan_metrics.{json,md}", path="dir")
    weights: str = option("ema", "ema | params (workdir) | model (PyTorch checkpoint)")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    split: str = option("test", "split to plan on")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override", type=float)
    prior: str | None = option(None, "CEM prior name (default: the dataset's, else 'default')")
    cem: CEMConfig = option(CEMConfig(), flags=CEM_FLAGS, sampler={"choices": ("curve", "line")})
    sampler_steps: int = option(49, "Euler steps per prediction (49 = reference)")
    every: int = option(8, "frames between planning starts")
    batch: int = option(8, "planning problems per compiled call")
    max_problems: int | None = option(None, "stop after this many problems", type=count)
    seed: int = option(0, "random seed", any_int=True)


def run_plan(job: PlanJob) -> RunResult:
    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.data.nwm_format import spacing_for
    from rae_nwm_jax.eval.open_loop import planning_baselines
    from rae_nwm_jax.eval.probe import load_token_split
    from rae_nwm_jax.eval.trajectory_metrics import evaluate_planning, summarize, write_planning_report
    from rae_nwm_jax.planning import PRIORS, WorldModelRollout, get_prior

    wm = load_world_model(job.checkpoint, weights=job.weights, trust_checkpoint=job.trust_checkpoint)
    cfg = job.cem
    prior = get_prior(job.prior or (job.dataset if job.dataset in PRIORS else "default"))
    trajs = load_token_split(job.cache, job.data, job.dataset, job.split, split_root=job.split_root)
    spacing = spacing_for(job.dataset, job.spacing)
    per = evaluate_planning(
        wm.variables, trajs, spacing,
        rollout_fn=WorldModelRollout(wm.apply_fn, SamplerConfig(num_steps=job.sampler_steps)),
        cfg=cfg, prior=prior.arrays(cfg.num_control_points), key=jax.random.key(job.seed),
        context=wm.cfg.context, every=job.every, batch_size=job.batch, max_problems=job.max_problems)
    rows = {job.dataset: summarize(per)}
    base = planning_baselines(trajs, spacing, cfg, prior, jax.random.key(job.seed + 1),
                              context=wm.cfg.context, every=job.every, max_problems=job.max_problems)
    rows.update({f"{job.dataset} {name}": {**summarize(v), "score": float("nan")} for name, v in base.items()})
    paths = write_planning_report(rows, job.out, meta={"problems": len(per["ate"]), "cem": dataclasses.asdict(cfg)})
    text = Path(paths["md"]).read_text() + "\nwrote " + ", ".join(paths.values())
    return RunResult(rows, [Path(p) for p in paths.values()], text)


@dataclasses.dataclass(frozen=True)
class EvalJob:
    """``rae-nwm eval``: open-loop prediction, DINO distance per horizon (direct and rollout) against
    the copy-last-frame baseline; with a decoder, also decoded-frame and pixel metrics."""

    checkpoint: str = option(help=CHECKPOINT_HELP)
    data: str = option(help="NWM-format data root (poses, splits, frames)")
    dataset: str = option(help="dataset folder, e.g. recon")
    out: str = option(help="output directory: open_loop.{json,md} and PNG curves", path="dir")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    cache: str | None = option(None, "token cache (`rae-nwm cache-tokens`); else frames are encoded with --encoder")
    encoder: str | None = option(None, "encoder folder: tokens without --cache, and re-encoding with --decoder")
    stats: str | None = option(None, "RAE latent statistics for --encoder")
    decoder: str | None = option(None, "RAE decoder folder: adds DINO distance of decoded, re-encoded frames")
    pixel_weights: str | None = option(
        None, "folder with torch/hub/checkpoints/*.pth and dreamsim/ (see eval.pixel_metrics); needs --decoder")
    pixel_metrics: tuple[str, ...] = option(("lpips", "dreamsim", "fid"), "pixel metrics to compute")
    prediction: PredictionConfig = option(PredictionConfig(), flags={
        "horizons": ("--horizons", "direct horizons, frames at 4 fps"),
        "rollout_lengths": ("--rollouts", "sequential rollout lengths, frames"),
        "stride": ("--stride", "frames between evaluation windows"),
        "max_windows": ("--max-windows", "windows per horizon"),
        "batch_size": ("--batch", "prediction problems per compiled call"),
    })
    sampler: str = option(SamplerConfig().method, "velocity sampler", choices=("euler", "heun", "dino_reg"))
    steps: int = option(SamplerConfig().num_steps, "sampler steps per prediction (49 = reference)")
    split: str = option("test", "split to evaluate")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    seed: int = option(0, "random seed", any_int=True)


def run_eval(job: EvalJob) -> RunResult:
    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.eval import open_loop as ol

    if job.cache is None and job.encoder is None:
        raise InputError("pass --cache (a token cache) or --encoder (to encode the frames)")
    if job.decoder and not job.encoder:
        raise InputError("--decoder needs --encoder to re-encode the decoded frames")
    if job.pixel_weights and not job.decoder:
        raise InputError("--pixel-weights needs --decoder (pixel metrics compare decoded frames)")
    encoder = decode_fn = None
    if job.encoder:
        from rae_nwm_jax.api import load_encoder

        encoder = load_encoder(job.encoder, stats=job.stats)
    if job.decoder:
        from rae_nwm_jax.encoders.rae_decoder import decode, load_rae_decoder

        dec_cfg, dec_vars = load_rae_decoder(job.decoder)
        decode_fn = lambda z: decode(dec_cfg, dec_vars, z)  # noqa: E731
    image_metrics = feature_fns = None
    if job.pixel_weights:
        from rae_nwm_jax.eval.pixel_metrics import load_metrics

        image_metrics, feature_fns = load_metrics(job.pixel_weights, job.pixel_metrics)
    wm = load_world_model(job.checkpoint, trust_checkpoint=job.trust_checkpoint)
    encode_fn = encoder.encode if encoder else None
    trajs = ol.load_trajectories(job.data, job.dataset, job.split, cache=job.cache, encode_fn=encode_fn,
                                 split_root=job.split_root)
    cfg = dataclasses.replace(job.prediction, context=wm.cfg.context, sampler=SamplerConfig(job.sampler, job.steps))
    res = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajs, jax.random.key(job.seed), cfg,
                                 decode_fn=decode_fn, encode_fn=encode_fn,
                                 image_metrics=image_metrics, feature_fns=feature_fns)
    rows = ol.prediction_rows(res)
    if not rows:
        raise InputError("no horizon fits the test trajectories: " + "; ".join(res["skipped"]))
    js, md = ol.write_results(res, rows, job.out, "open_loop",
                              f"Open-loop prediction, {job.dataset} {job.split} (DINO distance, token space)")
    pngs = ol.plot_prediction(res, job.out)
    text = md.read_text() + "".join(f"\nskipped: {s}" for s in res["skipped"])
    text += f"\nwrote {js}, {md} and {len(pngs)} plots"
    return RunResult(rows, [Path(js), Path(md), *map(Path, pngs)], text)


@dataclasses.dataclass(frozen=True)
class ProbeJob:
    """``rae-nwm probe``: linear dynamics probe on cached tokens, R^2 vs horizon k, with controls."""

    cache: str = option(help="token cache written by `rae-nwm cache-tokens`")
    data: str = option(help="NWM-format data root (for the poses and splits)")
    dataset: str = option(help="dataset folder, e.g. recon")
    out: str = option(help="output directory for probe_r2.{json,md,png}", path="dir")
    ks: tuple[int, ...] = option((1, 2, 4, 8, 16), "horizons k in frames")
    controls: tuple[str, ...] = option(CONTROLS, "controls to fit", choices=CONTROLS)
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override", type=float)
    probe: ProbeConfig = option(ProbeConfig(), flags={
        "epochs": ("--epochs", "training epochs"),
        "batch_size": ("--batch", "probe batch size"),
        "lr": ("--lr", "peak learning rate"),
        "weight_decay": ("--weight-decay", "AdamW weight decay"),
        "a_bias": ("--no-a-bias", "bias-free A (the paper's text) instead of the reference's"),
    })
    seed: int = option(0, "random seed", any_int=True)


def run_probe(job: ProbeJob) -> RunResult:
    from rae_nwm_jax.eval.probe import run_probe as probe

    paths = probe(job.cache, job.data, job.dataset, job.ks, job.out, cfg=job.probe, controls=job.controls,
                  split_root=job.split_root, spacing=job.spacing, seed=job.seed)
    results = json.loads(Path(paths["json"]).read_text())
    text = Path(paths["md"]).read_text() + "\nwrote " + ", ".join(paths.values())
    return RunResult(results, [Path(p) for p in paths.values()], text)
