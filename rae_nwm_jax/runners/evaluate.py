"""Evaluation jobs: CEM planning (ATE / RPE) and open-loop prediction (DINO distance vs horizon).
The linear dynamics probe is ``runners.probe``."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.eval.open_loop import PredictionConfig
from rae_nwm_jax.flow.samplers import SAMPLER_METHODS
from rae_nwm_jax.options import count, option, positive, renamed_fields
from rae_nwm_jax.planning.cem import CEMConfig
from rae_nwm_jax.runners import RunResult, runner

RECORDED = "(default: the model's recorded sampler, e.g. a DINO-Reg model's dino_reg, else euler)"
SAMPLER_HELP = "sampler of each prediction " + RECORDED
STEPS_HELP = "sampler steps per prediction (default: the model's recorded sampler, else 49 = reference)"
SHIFT_HELP = ("time-grid shift of the sampler (default: the model's recorded one, else sqrt(tokens x channels / "
              "4096)); docs/results.md#few-step-samplers has a search, e.g. dpm2m 8 steps at shift 3")
CHECKPOINT_HELP = "converted world-model folder, training workdir, or the authors' .pth.tar"
ENCODER_HELP = ("go on when the tokens come from another encoder (config, weights or statistics) than the one the "
                "world model's training tokens came from (by default an error when both are recorded)")
NORM_HELP = ("go on when the tokens' RAE normalization differs from the one the world model was trained on "
             "(by default an error)")
DECODER_NORM_HELP = ("go on when the decoder reads tokens normalized otherwise than the tokens (RAE-normalized "
                     "tokens and a decoder converted without --stats, or raw tokens and one converted with them; "
                     "by default an error, as every decoded frame would be wrong)")
TRUST_HELP = ("open a PyTorch checkpoint with the full unpickler, which runs any code the file carries; "
              "by default only tensors and plain containers are read")
TRAJECTORY_OPTIONS = {"choices": ("curve", "line"), "aliases": ("--traj-sampler",)}
CEM_FLAGS = {
    "num_samples": ("--samples", "CEM candidates per iteration"),
    "num_elites": ("--elites", "elites kept per iteration"),
    "opt_steps": ("--opt-steps", "CEM iterations"),
    "horizon": ("--horizon", "frames to the goal"),
    "trajectory": ("--trajectory", "CEM's trajectory parametrisation: curve (3 control points) or line (1)"),
    "rollout_stride": ("--stride", "frames per world-model step"),
    "num_repeat_eval": ("--repeats", "rollouts averaged per candidate"),
    "prior_mix": ("--prior-mix", "motion prior weight in [0, 1]; 0 = off (the authors' default)"),
    "backtrack_allow": ("--backtrack-allow", "motion prior: how far a step may go back along the travel "
                        "direction, normalized units"),
    "prior_beta": ("--prior-beta", "motion prior: memory of the travel direction in [0, 1]"),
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
    ignore_normalization: bool = option(False, NORM_HELP)
    ignore_encoder: bool = option(False, ENCODER_HELP)
    split: str = option("test", "split to plan on")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override", type=positive)
    prior: str | None = option(None, "CEM prior: a name (recon, scand, sacson, default) or a prior .json "
                                                "(default: the dataset's, else 'default')")
    cem: CEMConfig = option(CEMConfig(), flags=CEM_FLAGS, trajectory=TRAJECTORY_OPTIONS)
    sampler: str | None = option(None, SAMPLER_HELP, choices=SAMPLER_METHODS)
    sampler_steps: int | None = option(None, STEPS_HELP, type=count)
    sampler_shift: float | None = option(None, SHIFT_HELP, type=positive)
    problems: str | None = option(None, "predefined problems: a navigation_eval.pkl ((trajectory, t, min goal, "
                                  "max goal) tuples) or a rollout_traj_names.txt-style list of trajectories; "
                                  "'all': every start of traj_names.txt (default: the split folder's "
                                  "navigation_eval.pkl, else its rollout_traj_names.txt, else all, as the authors)")
    every: int = option(8, "frames between planning starts (without a navigation_eval.pkl)")
    score: str = option("dino", "CEM score of a candidate's final predicted frame: dino (token-space DINO distance "
                        "to the goal's tokens, the authors' default) or lpips (the decoded frame vs the logged goal "
                        "image, AlexNet LPIPS; needs --decoder and --pixel-weights)", choices=("dino", "lpips"))
    decoder: str | None = option(None, "RAE decoder folder, or for NWM its SD-VAE folder (for --score lpips)")
    pixel_weights: str | None = option(None, "folder with torch/hub/checkpoints/alexnet-owt-7be5be79.pth and "
                                       "lpips/weights/v0.1/alex.pth (for --score lpips)")
    ignore_decoder_normalization: bool = option(False, DECODER_NORM_HELP)
    batch: int = option(8, "planning problems per compiled call")
    max_problems: int | None = option(None, "stop after this many problems", type=count)
    seed: int = option(0, "random seed", any_int=True)


@runner
def run_plan(job: PlanJob) -> RunResult:
    if job.score == "lpips" and not (job.decoder and job.pixel_weights):
        raise InputError("--score lpips needs --decoder (to decode predictions) and --pixel-weights (the LPIPS files)")
    if job.score == "dino" and (job.decoder or job.pixel_weights):
        raise InputError("--decoder / --pixel-weights are only used by --score lpips")
    import jax

    from rae_nwm_jax.api import check_encoder, check_token_normalization, load_world_model
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.token_cache import TokenCache
    from rae_nwm_jax.encoders.rae_decoder import check_decoder_normalization
    from rae_nwm_jax.eval.journal import Journal, variables_digest
    from rae_nwm_jax.eval.planning import (compare_planners, load_problem_trajectories, lpips_planning_score,
                                          per_problem, write_planning_report)
    from rae_nwm_jax.eval.trajectories import load_trajectories
    from rae_nwm_jax.planning import DATASET_PRIORS, WorldModelRollout, get_prior
    from rae_nwm_jax.planning import problems as pl

    # The problem list is read (and refused if bad) before the world model is loaded.
    split_root = job.split_root
    if split_root is None and (job.problems in (None, pl.EVERY_START) or nwm_format.has_split_root(job.data)):
        split_root = nwm_format.default_split_root(job.data)  # an explicit list needs no split folder
    split_dir = Path(split_root or ".") / job.dataset / job.split
    source, problems, outside = pl.resolve_problem_list(job.problems, split_dir), None, 0
    if source is not None:
        problems = pl.read_problem_list(source)
        if split_root is not None and (split_dir / "traj_names.txt").is_file():
            outside = len(set(problems.names) - set(nwm_format.read_split(split_root, job.dataset, job.split)))
    spacing = nwm_format.spacing_for(job.dataset, job.spacing, what="--spacing")
    # The prior (a name or a fitted .json) is read, and fitted to the trajectory's control points, before
    # anything is loaded.
    prior = get_prior(job.prior or (job.dataset if job.dataset in DATASET_PRIORS else "default"))
    prior.arrays(job.cem.num_control_points)
    score = lpips_planning_score(job.decoder, job.pixel_weights) if job.score == "lpips" else None
    wm = load_world_model(job.checkpoint, weights=job.weights, trust_checkpoint=job.trust_checkpoint)
    cache = TokenCache(job.cache)
    if not job.ignore_normalization:
        check_token_normalization(wm, cache.normalized, f"token cache {job.cache}")
    if not job.ignore_encoder:
        check_encoder(wm, cache.encoder, f"token cache {job.cache}")
    # An SD-VAE (NWM's decoder) carries no latent statistics, so it passes for NWM's raw latent tokens.
    if score is not None and not job.ignore_decoder_normalization:
        check_decoder_normalization(score.variables["decoder"], *tokens_normalization(wm, cache.normalized,
                                    f"token cache {job.cache}", job.checkpoint), job.decoder)
    if problems is None:
        starts = None
        trajs = load_trajectories(job.data, job.dataset, job.split, cache=job.cache, split_root=split_root,
                                  spacing=job.spacing, dtype=None)
    else:
        trajs = load_problem_trajectories(job.data, job.dataset, problems, cache=job.cache, spacing=job.spacing)
        starts = pl.problem_starts(problems, [tr.name for tr in trajs], [len(tr) for tr in trajs],
                                   horizon=job.cem.horizon, context=wm.cfg.context, every=job.every)
    sampler = wm.sampler_for(job.sampler, job.sampler_steps, job.sampler_shift)
    # Each finished batch is on disk at once (a failure late in the run keeps them; a rerun of the same
    # job on the same model and cache resumes there).
    journal = Journal(job.out, "plan_metrics", {"job": {k: v for k, v in dataclasses.asdict(job).items() if k != "out"},
                                                "model": variables_digest(wm.variables), "cache": cache.index})
    rows, run = compare_planners(
        wm.variables, trajs, rollout_fn=WorldModelRollout(wm.apply_fn, sampler),
        cfg=job.cem, prior=prior, key=jax.random.key(job.seed), context=wm.cfg.context, every=job.every,
        batch_size=job.batch, max_problems=job.max_problems, starts=starts, score=score, journal=journal)
    meta = {"problems": len(run.starts), "score": job.score, "problem_list": str(source) if source else None,
            # Trajectories of the problem list that the split's traj_names.txt does not list (e.g. NWM's
            # sacson navigation_eval.pkl names RAE-NWM training trajectories).
            "problem_trajectories_outside_split": outside,
            "dataset": job.dataset, "split": job.split, "cem": dataclasses.asdict(job.cem),
            "prior": dataclasses.asdict(prior), "sampler": sampler.method, "sampler_steps": sampler.num_steps,
            "sampler_shift": sampler.shift, "spacing": spacing,
            "seed": job.seed, "per_problem": per_problem(run)}
    paths = write_planning_report(rows, job.out, title=f"Planning (CEM), {job.dataset} {job.split}: "
                                  f"{len(run.starts)} problems", run=run, meta=meta, spacing=spacing)
    journal.finish()
    objects = {"run": run, "trajectories": trajs, "world_model": wm}
    return RunResult({"metrics": rows, **meta}, list(paths.values()), report_text(paths), objects)


def tokens_normalization(wm, normalized: bool | None, source: str, checkpoint: str) -> tuple[bool | None, str]:
    """``(normalized, name)`` of the tokens a decoder decodes (the world model's predictions): those of
    ``source`` (a token cache or an encoder) when known, else the model's training tokens', else
    ``(None, source)`` (unknown)."""
    if normalized is None and wm.normalized_tokens is not None:
        return wm.normalized_tokens, f"world model {checkpoint} (its training tokens)"
    return normalized, source


def report_text(paths: dict) -> str:
    """What a report-writing runner (plan, eval, navigate, probe) prints: its markdown report
    (``paths["md"]``) and the files it wrote."""
    return paths["md"].read_text() + "\nwrote " + ", ".join(map(str, paths.values()))


@renamed_fields(steps="sampler_steps")
@dataclasses.dataclass(frozen=True)
class EvalJob:
    """``rae-nwm eval``: open-loop prediction, DINO distance per horizon (direct and rollout) against
    the copy-last-frame baseline; with a decoder, also decoded-frame and pixel metrics."""

    checkpoint: str = option(help=CHECKPOINT_HELP)
    data: str = option(help="NWM-format data root (poses, splits, frames)")
    dataset: str = option(help="dataset folder, e.g. recon")
    out: str = option(help="output directory: open_loop.{json,md} and PNG curves", path="dir")
    trust_checkpoint: bool = option(False, TRUST_HELP)
    ignore_normalization: bool = option(False, NORM_HELP)
    ignore_encoder: bool = option(False, ENCODER_HELP)
    cache: str | None = option(None, "token cache (`rae-nwm cache-tokens`); else frames are encoded with --encoder")
    encoder: str | None = option(None, "encoder folder: tokens without --cache, and re-encoding with --decoder")
    stats: str | None = option(None, "RAE latent statistics for --encoder")
    decoder: str | None = option(None, "RAE decoder folder (an SD-VAE folder for NWM): adds DINO distance of decoded, "
                                 "re-encoded frames")
    ignore_decoder_normalization: bool = option(False, DECODER_NORM_HELP)
    pixel_weights: str | None = option(
        None, "folder with torch/hub/checkpoints/*.pth (AlexNet, Inception-v3, MiDaS dpt_large_384.pt), "
        "lpips/weights/v0.1/alex.pth, dreamsim/ and dinov2_vitb14/ (see eval.pixel_metrics); needs --decoder")
    pixel_metrics: tuple[str, ...] = option(("lpips", "dreamsim", "fid", "dino_image", "depth_l1"),
                                            "image metrics of decoded frames, the authors' five by default "
                                            "(dino_image: their image DINO; depth_l1: MiDaS depth consistency; "
                                            "fid_pytorch_fid: pytorch-fid's weights, not theirs)")
    prediction: PredictionConfig = option(PredictionConfig(), flags={
        "horizons": ("--horizons", "direct horizons, frames at 4 fps"),
        "rollout_lengths": ("--rollouts", "sequential rollout lengths, frames"),
        "rollout_fps": ("--rollout-fps", "rollout rates: 4 (a frame per step) and/or 1 (4 composed actions per step)"),
        "stride": ("--stride", "frames between evaluation windows"),
        "window_frames": ("--window-frames", "future frames every window needs; the same windows serve every horizon"),
        "max_windows": ("--max-windows", "keep at most this many windows (evenly spaced)"),
        "batch_size": ("--batch", "prediction problems per compiled call"),
    }, max_windows={"type": count})
    sampler: str | None = option(None, "velocity sampler (ab2, dpm2m: 2nd-order multistep, one "
                                 "evaluation per step; dino_reg: a DINO-Reg model's) " + RECORDED,
                                 choices=SAMPLER_METHODS)
    sampler_steps: int | None = option(None, STEPS_HELP, type=count, aliases=("--steps",))
    sampler_shift: float | None = option(None, SHIFT_HELP, type=positive)
    split: str = option("test", "split to evaluate")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    spacing: float | None = option(None, "metric_waypoint_spacing (m) override (required for a dataset of your own)",
                                   type=positive)
    seed: int = option(0, "random seed", any_int=True)


@runner
def run_eval(job: EvalJob) -> RunResult:
    import jax

    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.eval import open_loop as ol
    from rae_nwm_jax.eval.trajectories import load_trajectories

    if job.cache is None and job.encoder is None:
        raise InputError("pass --cache (a token cache) or --encoder (to encode the frames)")
    if job.decoder and not job.encoder:
        raise InputError("--decoder needs --encoder to re-encode the decoded frames")
    if job.pixel_weights and not job.decoder:
        raise InputError("--pixel-weights needs --decoder (pixel metrics compare decoded frames)")
    encoder = decode_fn = dec_vars = None
    wm = load_world_model(job.checkpoint, trust_checkpoint=job.trust_checkpoint)
    if job.encoder:
        from rae_nwm_jax.api import encoder_for

        encoder = encoder_for(wm, job.encoder, stats=job.stats)  # at the model's token grid
    if job.decoder:
        from rae_nwm_jax.api import load_decoder

        decode_fn, dec_vars = load_decoder(job.decoder)  # the RAE decoder, or the SD-VAE for NWM's latents
    from rae_nwm_jax.api import check_encoder, check_token_normalization
    from rae_nwm_jax.data.token_cache import TokenCache, encoder_identity
    from rae_nwm_jax.hub import resolve

    if job.cache is not None:
        cache = TokenCache(job.cache)
        tokens = cache.index  # what the journal's results depend on
        normalized, source, identity = cache.normalized, f"token cache {job.cache}", cache.encoder
    else:
        tokens = identity = encoder_identity(resolve(job.encoder, "encoder"), job.stats)
        normalized, source = encoder.raw_stats is not None, f"encoder {job.encoder}"
    if not job.ignore_normalization:
        check_token_normalization(wm, normalized, source)
    if not job.ignore_encoder:
        check_encoder(wm, identity, source)
    if dec_vars is not None and not job.ignore_decoder_normalization:
        from rae_nwm_jax.encoders.rae_decoder import check_decoder_normalization

        check_decoder_normalization(dec_vars, *tokens_normalization(wm, normalized, source, job.checkpoint), job.decoder)
    image_metrics = feature_fns = None
    if job.pixel_weights:
        from rae_nwm_jax.api import load_encoder
        from rae_nwm_jax.eval.pixel_metrics import load_metrics

        image_metrics, feature_fns = load_metrics(job.pixel_weights, job.pixel_metrics, load_encoder=load_encoder)
    encode_fn = encoder.encode if encoder else None
    trajs = load_trajectories(job.data, job.dataset, job.split, cache=job.cache, encode_fn=encode_fn,
                              split_root=job.split_root, spacing=job.spacing)
    sampler = wm.sampler_for(job.sampler, job.sampler_steps, job.sampler_shift)
    cfg = dataclasses.replace(job.prediction, context=wm.cfg.context, sampler=sampler)
    from rae_nwm_jax.eval.journal import Journal, variables_digest

    journal = Journal(job.out, "open_loop", {"job": {k: v for k, v in dataclasses.asdict(job).items() if k != "out"},
                                             "model": variables_digest(wm.variables), "tokens": tokens})
    res = ol.evaluate_prediction(wm.apply_fn, wm.variables, trajs, jax.random.key(job.seed), cfg,
                                 decode_fn=decode_fn, encode_fn=encode_fn,
                                 image_metrics=image_metrics, feature_fns=feature_fns, journal=journal)
    res["tokens_normalized"] = normalized  # what the report's header says the tokens are (None: unknown)
    paths = ol.write_prediction_report(res, job.out, title=f"Open-loop prediction, {job.dataset} {job.split} "
                                       "(DINO distance, token space)")
    journal.finish()
    return RunResult(res, list(paths.values()), report_text(paths), {"world_model": wm, "trajectories": trajs})


@dataclasses.dataclass(frozen=True)
class CompareJob:
    """``rae-nwm compare``: several ``eval`` outputs side by side (the paper's Table 1 rows, e.g. RAE-NWM
    and NWM), refused unless they scored the same windows."""

    runs: tuple[str, ...] = option(help="eval output folders (each with open_loop.json)", positional=True, nargs="+")
    out: str = option(help="output folder: compare.{md,json}", path="dir")
    names: tuple[str, ...] | None = option(None, "a row name per run (default: the folders' names)", nargs="+")


@runner
def run_compare(job: CompareJob) -> RunResult:
    import json

    from rae_nwm_jax.eval.open_loop import compare_predictions

    names = list(job.names) if job.names else [Path(r).name for r in job.runs]
    if len(names) != len(job.runs) or len(set(names)) != len(names):
        raise InputError(f"--names must give {len(job.runs)} distinct names, one per run (got {names})")
    runs = {}
    for name, folder in zip(names, job.runs):
        path = Path(folder) / "open_loop.json"
        if not path.is_file():
            raise InputError(f"{path}: no open_loop.json (run `rae-nwm eval ... --out {folder}` first)")
        runs[name] = json.loads(path.read_text())
    table, md = compare_predictions(runs)
    out = Path(job.out)
    out.mkdir(parents=True, exist_ok=True)
    (out / "compare.md").write_text(md)
    (out / "compare.json").write_text(json.dumps({"runs": dict(zip(names, job.runs)), "table": table}, indent=1))
    return RunResult({"table": table}, [out / "compare.md", out / "compare.json"], md)
