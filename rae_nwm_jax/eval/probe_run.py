"""The probe job end to end: features of the pooled datasets, one fit per horizon (or per control),
the controls, and the report that names its recipe (``probe_r2.{json,md,png}``). The probe, its
training and its R^2 are ``eval.probe``; the features ``eval.probe_features``."""

from __future__ import annotations

import dataclasses
from collections.abc import Sequence
from pathlib import Path

import jax
import numpy as np

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import plots
from rae_nwm_jax.eval.probe import (
    CONTROLS,
    ProbeConfig,
    ProbeFit,
    evaluate_probe,
    fit_probe,
    probe_pairs,
)
from rae_nwm_jax.eval.probe_features import AUTHORS_DATASETS, load_probe_split
from rae_nwm_jax.eval.trajectories import Trajectory

ENCODER_NAMES = {"tokens": "RAE tokens (token cache)", "cls": "DINOv2 CLS tokens", "pixels": "224x224 pixels"}


def probe_r2_curve(train: Sequence[Trajectory], test: Sequence[Trajectory], ks: Sequence[int],
                   cfg: ProbeConfig = ProbeConfig(), key=None, controls: Sequence[str] = CONTROLS,
                   progress: bool = True) -> tuple[dict[int, dict[str, float]], dict[int, dict[str, ProbeFit]]]:
    """Held-out global R^2 for each horizon ``k`` and control, and the fits behind them:
    ``({k: {control: r2}}, {k: {trained_control: ProbeFit}})``.

    ``test_time`` (default): one probe per k, trained plainly and selected on ``test``; each control
    scores that probe. ``per_control``: a probe trained (and selected) per control, with the actions
    shuffled across all train and test pairs for ``action_shuffle``. ``train`` and ``test`` are
    different trajectories (the paper's trajectory-level split).
    """
    bad = set(controls) - set(CONTROLS)
    if bad:
        raise InvalidInputError(f"unknown probe controls {sorted(bad)}; choose from {CONTROLS}")
    key = jax.random.key(0) if key is None else key
    results: dict[int, dict[str, float]] = {}
    fits: dict[int, dict[str, ProbeFit]] = {}
    for k in ks:
        tr_pairs, te_pairs = probe_pairs(train, k, cfg.len_traj_pred), probe_pairs(test, k, cfg.len_traj_pred)
        kk = jax.random.fold_in(key, k)
        results[int(k)], fits[int(k)] = {}, {}
        if cfg.controls_training == "test_time":
            fit = fit_probe(tr_pairs, cfg, kk, eval_pairs=te_pairs, progress=progress)
            fits[int(k)]["plain"] = fit
        for c, control in enumerate(controls):
            ck = jax.random.fold_in(kk, c + 1)
            shuffle = control == "spatial_shuffle"
            te = te_pairs
            if cfg.controls_training == "per_control":
                tr = tr_pairs
                if control == "action_shuffle":
                    rng = np.random.default_rng(np.asarray(jax.random.key_data(ck)).ravel())
                    tr, te = tr.with_shuffled_actions(rng), te.with_shuffled_actions(rng)
                fit = fit_probe(tr, cfg, ck, spatial_shuffle=shuffle, eval_pairs=te, progress=progress)
                fits[int(k)][control] = fit
            results[int(k)][control] = evaluate_probe(
                fit.params, te, jax.random.fold_in(ck, 1), batch_size=cfg.batch_size, spatial_shuffle=shuffle,
                action_shuffle=control == "action_shuffle" and cfg.controls_training == "test_time")
    return results, fits


def _recipe_text(recipe: dict, fits: dict[int, dict[str, ProbeFit]]) -> str:
    r = recipe
    ltp = f"i <= T - 1 - {r['len_traj_pred']}" if r["len_traj_pred"] else "every i with a frame k ahead"
    sched = "constant" if r["schedule"] == "constant" else f"warmup ({r['warmup_frac']:g} of the steps) + cosine"
    clip = f"grad clip {r['grad_clip']:g}" if r["grad_clip"] else "no grad clipping"
    features = ENCODER_NAMES.get(r["encoder"], r["encoder"])
    lines = [(f"- Recipe: {features} of {', '.join(r['datasets'])} (pooled); pairs start at {ltp}; AdamW lr "
              f"{r['lr']:g} {sched}, weight decay {r['weight_decay']:g}, {clip}, Huber loss, batch {r['batch_size']}, "
              f"{r['epochs']} epochs.")]
    if r.get("tokens_rae_normalized") is False:
        lines.append("- Note: the token cache is not RAE-normalized; the authors' probe reads RAE-normalized tokens "
                     "(cache them with the encoder's stats).")
    if r["eval_every"] and r["selection"] == "best":
        picked = "; ".join(f"k={k} {c}: " + (f"step {f.best_step} of {f.steps}" if f.best_step is not None else
                                              f"no evaluation in {f.steps} steps, so the final parameters")
                           for k, fk in fits.items() for c, f in fk.items())
        lines.append(f"- Model selection: r2_z every {r['eval_every']} steps on the first {r['eval_batches']} test "
                     f"batches; the best step's parameters are tested ({picked}).")
    else:
        lines.append("- Model selection: none; the final parameters are tested.")
    if r["controls_training"] == "test_time":
        lines.append("- Controls are test-time: the one trained probe, no further training, scored on spatially "
                     "shuffled input positions (spatial_shuffle) and on actions shuffled within each test batch "
                     "(action_shuffle).")
    else:
        lines.append("- Controls are trained: a probe per control (spatial_shuffle trained and tested on shuffled "
                     "positions, action_shuffle on actions shuffled across all pairs).")
    return "\n".join(lines)


def write_probe_report(results: dict[int, dict[str, float]], out_dir, *, recipe: dict | None = None,
                       fits: dict[int, dict[str, ProbeFit]] | None = None, title: str = "",
                       frames_per_second: float = 4.0) -> dict[str, Path]:
    """``probe_r2.{json,md}`` (the R^2-vs-k table, the recipe and each fit's record) and
    ``probe_r2.png``; returns the paths."""
    title = title or "Linear dynamics probe"
    fits = fits or {}
    rows = {f"{k} ({k / frames_per_second:g} s)": v for k, v in results.items()}
    intro = "Global R^2 (r2_z) of the linear dynamics probe on the test split."
    if recipe is not None:
        intro += "\n\n" + _recipe_text(recipe, fits)
    saved = {"title": title, "recipe": recipe, "r2": {str(k): v for k, v in results.items()},
             "training": {str(k): {c: f.summary() for c, f in fk.items()} for k, fk in fits.items()}}
    paths = plots.write_report(out_dir, "probe_r2", saved, rows, title=title, intro=intro, first_col="k (frames)")
    ks = sorted(results)
    paths["png"] = Path(out_dir) / "probe_r2.png"
    sub = ""
    if recipe is not None:
        controls = "test-time" if recipe["controls_training"] == "test_time" else "trained"
        sub = f"\n{recipe['encoder']}, lr {recipe['schedule']}, {controls} controls"
    plots.plot_curves(paths["png"], ks, {c: {"y": [results[k][c] for k in ks]} for c in results[ks[0]]},
                      xlabel="k (frames)", ylabel="global R$^2$", title=title + sub)
    return paths


def run_probe(data_root, out_dir, *, datasets: Sequence[str] = AUTHORS_DATASETS, ks: Sequence[int] = (2,),
              encoder: str = "tokens", cache=None, encoder_dir=None, cfg: ProbeConfig = ProbeConfig(),
              controls: Sequence[str] = CONTROLS, split_root=None, spacing: float | None = None, seed: int = 0,
              encode_batch: int = 32, progress: bool = True):
    """Train on the pooled train splits, select and score on the pooled test splits, write the
    report; returns ``(results {k: {control: r2}}, fits, paths)``."""
    if cache is not None and encoder != "tokens":
        raise InvalidInputError(f"--cache is read by --encoder tokens only; --encoder {encoder} reads the frames "
                                "under --data (drop --cache)")
    if encoder_dir is not None and encoder != "cls":
        raise InvalidInputError("--encoder-dir serves --encoder cls only")
    cls_encoder = None
    if encoder == "cls" and encoder_dir is not None:
        from rae_nwm_jax.encoders.dinov2 import torch_hub_config
        from rae_nwm_jax.encoders.encoder import Encoder

        cls_encoder = Encoder.load(encoder_dir)
        cls_encoder.cfg = torch_hub_config(cls_encoder.cfg)  # the authors load torch.hub's dinov2_vitb14
    split = {s: load_probe_split(data_root, datasets, s, encoder=encoder, cache=cache, cls_encoder=cls_encoder,
                                 split_root=split_root, spacing=spacing, batch_size=encode_batch, progress=progress)
             for s in ("train", "test")}
    results, fits = probe_r2_curve(split["train"], split["test"], ks, cfg, jax.random.key(seed), controls,
                                   progress=progress)
    recipe = {**dataclasses.asdict(cfg), "encoder": encoder, "datasets": list(datasets), "ks": list(ks),
              "controls": list(controls), "seed": seed}
    if encoder == "tokens":
        from rae_nwm_jax.data.token_cache import TokenCache

        # The authors' probe reads RAE-normalized tokens (their RAE config's stat.pt).
        recipe["tokens_rae_normalized"] = TokenCache(cache).normalized
    if cls_encoder is not None:
        recipe["cls_encoder"] = {"folder": str(encoder_dir), "model_type": cls_encoder.cfg.model_type}
    paths = write_probe_report(results, out_dir, recipe=recipe, fits=fits,
                               title=f"{'+'.join(datasets)}: linear dynamics probe ({encoder})")
    return results, fits, paths
