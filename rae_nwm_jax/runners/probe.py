"""``rae-nwm probe``: the linear dynamics probe on cached tokens (paper section 3.2)."""

from __future__ import annotations

import dataclasses

from rae_nwm_jax.eval.probe import CONTROLS, ProbeConfig
from rae_nwm_jax.options import option
from rae_nwm_jax.runners import RunResult
from rae_nwm_jax.runners.evaluate import _text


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

    results, paths = probe(job.cache, job.data, job.dataset, job.ks, job.out, cfg=job.probe, controls=job.controls,
                           split_root=job.split_root, spacing=job.spacing, seed=job.seed)
    return RunResult({str(k): v for k, v in results.items()}, list(paths.values()), _text(paths))
