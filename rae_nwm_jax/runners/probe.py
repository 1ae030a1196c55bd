"""``rae-nwm probe``: the linear dynamics probe (paper section 3.2; the authors' recipe:
docs/protocol.md#linear-probe)."""

from __future__ import annotations

import dataclasses

from rae_nwm_jax.eval.probe import (
    CONTROL_TRAINING,
    CONTROLS,
    SCHEDULES,
    SELECTIONS,
    ProbeConfig,
)
from rae_nwm_jax.eval.probe_features import AUTHORS_DATASETS, ENCODERS
from rae_nwm_jax.options import option, positive
from rae_nwm_jax.runners import RunResult, runner
from rae_nwm_jax.runners.evaluate import report_text


@dataclasses.dataclass(frozen=True)
class ProbeJob:
    """``rae-nwm probe``: linear dynamics probe, R^2 vs horizon k, with controls. Defaults follow the
    authors' train_probe.py (docs/protocol.md#linear-probe); this project's variants are options."""

    data: str = option(help="NWM-format data root (poses, splits and, for cls / pixels, the frames)")
    out: str = option(help="output directory for probe_r2.{json,md,png}", path="dir")
    datasets: tuple[str, ...] = option(AUTHORS_DATASETS, "datasets pooled for training and testing (the authors': "
                                       "recon sacson scand)")
    encoder: str = option("tokens", "what the probe reads per frame: tokens (the RAE token cache), cls (DINOv2 CLS "
                          "token, --encoder-dir) or pixels (the 224x224 frame)", choices=ENCODERS)
    cache: str | None = option(None, "token cache written by `rae-nwm cache-tokens` (--encoder tokens)", type=str)
    encoder_dir: str | None = option(None, "converted DINOv2 encoder folder for --encoder cls (the paper: ViT-B/14 "
                                     "without registers)", type=str)
    ks: tuple[int, ...] = option((2,), "horizons k in frames (the authors: 2)")
    controls: tuple[str, ...] = option(CONTROLS, "controls to score", choices=CONTROLS)
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override (one dataset only)", type=positive)
    probe: ProbeConfig = option(ProbeConfig(), flags={
        "epochs": ("--epochs", "training epochs"),
        "batch_size": ("--batch", "probe batch size"),
        "lr": ("--lr", "learning rate (the peak for warmup_cosine)"),
        "schedule": ("--schedule", "lr schedule: constant (the authors') or warmup_cosine"),
        "warmup_frac": ("--warmup-frac", "warmup share of the steps (warmup_cosine)"),
        "weight_decay": ("--weight-decay", "AdamW weight decay"),
        "grad_clip": ("--grad-clip", "gradient global-norm clip (0: none)"),
        "a_bias": ("--no-a-bias", "bias-free A (the paper's text) instead of the authors' code's"),
        "len_traj_pred": ("--len-traj-pred", "pairs start at i <= T-1-len_traj_pred, k <= it (0: every pair)"),
        "eval_every": ("--eval-every", "steps between model-selection evaluations (0: none)"),
        "eval_batches": ("--eval-batches", "test batches per model-selection evaluation"),
        "selection": ("--selection", "test the best-r2_z evaluation's parameters or the final ones"),
        "controls_training": ("--controls-training", "test_time: controls score the one trained probe; "
                              "per_control: a probe trained per control"),
    }, schedule={"choices": SCHEDULES}, selection={"choices": SELECTIONS},
        controls_training={"choices": CONTROL_TRAINING}, len_traj_pred={"any_int": True},
        eval_every={"any_int": True})
    encode_batch: int = option(32, "frames per encoder call (--encoder cls)")
    seed: int = option(0, "random seed", any_int=True)


@runner
def run_probe(job: ProbeJob) -> RunResult:
    from rae_nwm_jax.eval.probe_run import run_probe as probe

    results, fits, paths = probe(job.data, job.out, datasets=job.datasets, ks=job.ks, encoder=job.encoder,
                                 cache=job.cache, encoder_dir=job.encoder_dir, cfg=job.probe, controls=job.controls,
                                 split_root=job.split_root, spacing=job.spacing, seed=job.seed,
                                 encode_batch=job.encode_batch)
    res = {str(k): {"r2": v, "training": {c: f.summary() for c, f in fits[k].items()}} for k, v in results.items()}
    return RunResult(res, list(paths.values()), report_text(paths), {"fits": fits})
