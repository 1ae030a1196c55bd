"""The settings of ``notebooks/evaluate_checkpoint.ipynb``: ``RAE_NWM_*`` variables -> runner jobs.

The notebook is a thin layer over ``run_eval`` and ``run_plan``; this module turns its environment
variables into their jobs. With ``RAE_NWM_DEMO`` (a ``rae-nwm demo`` output folder) the jobs are the
demo's own (``eval/jobs.json``: the same checkpoint, data, windows, sampler, CEM settings and seeds,
its paths relative to the demo folder, so a copied or moved demo folder's jobs point into the copy:
:func:`write_demo_jobs`, :func:`demo_jobs`), so the notebook's numbers are the demo report's; any
other variable that is set overrides one setting. Without it, ``RAE_NWM_CHECKPOINT`` and
``RAE_NWM_DATA`` are needed and the rest defaults to the authors' protocol or is read from the data
(the dataset folder, when there is one).
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
from pathlib import Path

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

# name -> what it sets (its default in brackets)
VARIABLES = {
    "RAE_NWM_DEMO": "a `rae-nwm demo` output folder: every setting defaults to the demo's [unset]",
    "RAE_NWM_OUT": "folder for the notebook's results (JSON) and figures (PNG) [notebook_out]",
    "RAE_NWM_CHECKPOINT": "world model: converted folder, training workdir or .pth.tar [the demo's train_flow]",
    "RAE_NWM_DATA": "NWM-format data root (poses, splits, frames) [the demo's data]",
    "RAE_NWM_DATASET": "dataset folder under the data root [the only one there]",
    "RAE_NWM_CACHE": "token cache; without one, frames are encoded with RAE_NWM_ENCODER [the demo's]",
    "RAE_NWM_ENCODER": "encoder folder, used at the model's grid x patch size [the demo's]",
    "RAE_NWM_STATS": "RAE latent statistics for the encoder [the folder's stats.npz]",
    "RAE_NWM_DECODER": "RAE decoder folder (an SD-VAE folder for an NWM model): decoded frames in the rollout strip "
                       "[none: retrieval]",
    "RAE_NWM_SPLIT": "evaluated split [test]",
    "RAE_NWM_SPACING": "metric_waypoint_spacing of the dataset, metres per frame (finite, > 0), needed for a dataset "
                       "of your own [the dataset's registered one]",
    "RAE_NWM_SAMPLER": "sampler: euler, heun, ab2 or dpm2m; ddpm or ddim for an NWM model [the model's: euler, NWM's ddpm]",
    "RAE_NWM_SAMPLER_STEPS": "sampler steps per prediction [the model's recorded sampler, else 49]",
    "RAE_NWM_SAMPLER_SHIFT": "time-grid shift of the sampler [the model's recorded one, else from the token shape]",
    "RAE_NWM_HORIZONS": "direct-prediction horizons, frames at 4 fps [4 8 16 32 64]",
    "RAE_NWM_ROLLOUT": "rollout length, frames [64]",
    "RAE_NWM_WINDOW_FRAMES": "future frames every evaluation window needs, the same windows for every horizon "
                             "(eval's --window-frames; lower it for short logs) [64, or the longest horizon]",
    "RAE_NWM_MAX_WINDOWS": "at most this many evaluation windows [all]",
    "RAE_NWM_CEM_SAMPLES": "CEM candidates per iteration [120]",
    "RAE_NWM_CEM_ITERATIONS": "CEM iterations [1]",
    "RAE_NWM_CEM_STRIDE": "frames per world-model step inside CEM [1]",
    "RAE_NWM_PLAN_HORIZON": "frames from the start to the goal [8]",
    "RAE_NWM_PLAN_EVERY": "frames between planning starts along a trajectory [8]",
    "RAE_NWM_PLAN_PROBLEMS": "at most this many planning problems [all]",
    "RAE_NWM_SEED": "random seed of the sampler and the planner [0]",
}


MODEL_STEPS = "the model's recorded (else 49)"


@dataclasses.dataclass(frozen=True)
class NotebookSettings:
    eval_job: object  # runners.evaluate.EvalJob
    plan_job: object | None  # runners.evaluate.PlanJob (None without a token cache)
    encoder: str | None
    decoder: str | None
    out: Path
    demo: Path | None

    def table(self) -> str:
        """Markdown: every setting the notebook runs with."""
        e, p = self.eval_job, self.plan_job
        rows = [("demo folder", self.demo or "none"), ("checkpoint", e.checkpoint),
                ("data / dataset / split", f"{e.data} / {e.dataset} / {e.split}"),
                ("spacing (m per frame)", e.spacing or "the dataset's registered one"), ("token cache", e.cache), ("encoder", self.encoder), ("decoder", self.decoder),
                ("sampler", f"{e.sampler}, {e.sampler_steps or MODEL_STEPS} steps"), ("horizons (frames)", e.prediction.horizons),
                ("rollout (frames)", e.prediction.rollout_lengths), ("window stride / max windows",
                                                                     f"{e.prediction.stride} / {e.prediction.max_windows}"),
                ("seed", e.seed), ("output", self.out)]  # fmt: skip
        if p is not None:
            rows += [("CEM", f"{p.cem.num_samples} samples, {p.cem.opt_steps} iterations, horizon {p.cem.horizon}, "
                             f"stride {p.cem.rollout_stride}, {p.sampler} x {p.sampler_steps or MODEL_STEPS} steps"),
                     ("planning problems", f"every {p.every} frames, at most {p.max_problems}"), ("prior", p.prior)]
        return "| setting | value |\n|---|---|\n" + "\n".join(f"| {k} | {v} |" for k, v in rows) + "\n"


def variables_table(env=None) -> str:
    """Markdown: every variable of :data:`VARIABLES`, what it sets [its default], and its value in ``env``
    (default ``os.environ``) or "unset"."""
    env = os.environ if env is None else env
    return ("| variable | sets [default] | here |\n|---|---|---|\n"
            + "\n".join(f"| `{k}` | {v} | {f'`{env[k]}`' if env.get(k) else 'unset'} |" for k, v in VARIABLES.items())
            + "\n")


def _get(env, name, convert=str):
    value = env.get(name)
    if value in (None, ""):
        return None
    try:
        return convert(value)
    except ValueError:
        raise InvalidInputError(f"{name}={value!r} is not a valid value ({VARIABLES[name]})") from None


def _ints(text: str) -> tuple[int, ...]:
    return tuple(int(v) for v in text.replace(",", " ").split())


def _spacing(text: str) -> float:
    value = float(text)
    if not (math.isfinite(value) and value > 0):
        raise ValueError(text)
    return value


def write_demo_jobs(path, jobs: dict, root) -> None:
    """Write the demo's runner jobs (``{"eval": asdict(EvalJob), "plan": asdict(PlanJob)}``) to ``path``
    with every path under ``root`` (the demo folder) relative to it, those fields listed under
    ``"relative"``: a copied or moved demo folder's jobs then point into the copy (:func:`demo_jobs`)."""
    root = Path(root).absolute()
    out: dict = {}
    relative: dict[str, list[str]] = {}
    for name, job in jobs.items():
        out[name] = dict(job)
        for field, value in job.items():
            if isinstance(value, str) and Path(value).is_absolute() and Path(value).is_relative_to(root):
                out[name][field] = Path(value).relative_to(root).as_posix()
                relative.setdefault(name, []).append(field)
    Path(path).write_text(json.dumps({**out, "relative": relative}, indent=1))


def demo_jobs(demo) -> tuple:
    """``(EvalJob, PlanJob)`` of a demo folder's ``eval/jobs.json``, its relative paths resolved against
    ``demo`` (:func:`write_demo_jobs`); the absolute paths of a jobs.json from before are kept."""
    from rae_nwm_jax.options import job_from_dict
    from rae_nwm_jax.runners.evaluate import EvalJob, PlanJob

    demo = Path(demo)
    jobs_file = demo / "eval" / "jobs.json"
    if not jobs_file.is_file():
        raise InputFileNotFoundError(f"RAE_NWM_DEMO={demo}: {jobs_file} is missing (run or resume `rae-nwm demo "
                                     f"--out {demo}` with this version)")  # fmt: skip
    jobs = json.loads(jobs_file.read_text())
    relative = jobs.get("relative", {})

    def resolved(name):
        return {**jobs[name], **{f: str(demo / jobs[name][f]) for f in relative.get(name, ())}}

    return job_from_dict(EvalJob, resolved("eval")), job_from_dict(PlanJob, resolved("plan"))


def _only_dataset(data: str) -> str:
    root = Path(data)
    if not root.is_dir():
        raise InputFileNotFoundError(f"RAE_NWM_DATA={data}: no such folder")
    names = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != "data_splits")
    if len(names) != 1:
        raise InvalidInputError(f"RAE_NWM_DATA={data} holds the datasets {names}: set RAE_NWM_DATASET to one of them")
    return names[0]


def notebook_settings(env=None) -> NotebookSettings:
    """The jobs the notebook runs, from ``env`` (default ``os.environ``); see :data:`VARIABLES`."""
    from rae_nwm_jax.runners.evaluate import EvalJob, PlanJob

    env = os.environ if env is None else env
    unknown = sorted(k for k in env if k.startswith("RAE_NWM_") and k not in VARIABLES and k != "RAE_NWM_JAX_KERNELS")
    if unknown:
        raise InvalidInputError(f"unknown notebook variables {unknown}; known: {sorted(VARIABLES)}")
    out = Path(_get(env, "RAE_NWM_OUT") or "notebook_out")
    demo = _get(env, "RAE_NWM_DEMO", Path)
    encoder = _get(env, "RAE_NWM_ENCODER")
    if demo is not None:
        ev, plan = demo_jobs(demo)
        encoder = encoder or str(demo / "encoder" / "dinov2")
    else:
        ckpt, data = _get(env, "RAE_NWM_CHECKPOINT"), _get(env, "RAE_NWM_DATA")
        if ckpt is None or data is None:
            raise InvalidInputError("set RAE_NWM_DEMO (a demo output folder), or RAE_NWM_CHECKPOINT and RAE_NWM_DATA")
        dataset = _get(env, "RAE_NWM_DATASET") or _only_dataset(data)
        common = dict(checkpoint=ckpt, data=data, dataset=dataset, out=str(out))
        ev = EvalJob(**common, cache=_get(env, "RAE_NWM_CACHE"), encoder=encoder)
        plan = PlanJob(**common, cache=ev.cache) if ev.cache else None
    # Any variable that is set overrides the setting it names.
    def pick(name, convert, current):
        value = _get(env, name, convert)
        return current if value is None else value

    pred = ev.prediction
    horizons = pick("RAE_NWM_HORIZONS", _ints, pred.horizons)
    rollout = pick("RAE_NWM_ROLLOUT", int, pred.rollout_lengths[0] if pred.rollout_lengths else 64)
    # The same windows serve every horizon: by default as many future frames as the authors' 64 (or the
    # longest horizon); RAE_NWM_WINDOW_FRAMES lowers it for short logs (eval's --window-frames).
    window = pick("RAE_NWM_WINDOW_FRAMES", int, max(pred.window_frames or 0, *horizons, rollout))
    pred = dataclasses.replace(pred, horizons=horizons, rollout_lengths=(rollout,), window_frames=window,
                               max_windows=pick("RAE_NWM_MAX_WINDOWS", int, pred.max_windows))
    seed = pick("RAE_NWM_SEED", int, ev.seed)
    split = pick("RAE_NWM_SPLIT", str, ev.split)
    spacing = pick("RAE_NWM_SPACING", _spacing, ev.spacing)
    for name, field in (("RAE_NWM_CHECKPOINT", "checkpoint"), ("RAE_NWM_DATA", "data"), ("RAE_NWM_DATASET", "dataset"),
                        ("RAE_NWM_CACHE", "cache")):
        value = _get(env, name) if demo is not None else None
        if value is not None:
            ev, plan = (dataclasses.replace(job, **{field: value}) for job in (ev, plan))
    decoder = _get(env, "RAE_NWM_DECODER")
    stats = _get(env, "RAE_NWM_STATS")
    ev = dataclasses.replace(ev, out=str(out / "open_loop"), prediction=pred, seed=seed, split=split, spacing=spacing,
                             sampler=pick("RAE_NWM_SAMPLER", str, ev.sampler),
                             sampler_steps=pick("RAE_NWM_SAMPLER_STEPS", int, ev.sampler_steps),
                             sampler_shift=pick("RAE_NWM_SAMPLER_SHIFT", float, ev.sampler_shift),
                             stats=stats or ev.stats)
    if plan is not None:
        cem, samples = plan.cem, pick("RAE_NWM_CEM_SAMPLES", int, plan.cem.num_samples)
        cem = dataclasses.replace(cem, num_samples=samples, num_elites=min(cem.num_elites, samples),
                                  opt_steps=pick("RAE_NWM_CEM_ITERATIONS", int, cem.opt_steps),
                                  rollout_stride=pick("RAE_NWM_CEM_STRIDE", int, cem.rollout_stride),
                                  horizon=pick("RAE_NWM_PLAN_HORIZON", int, cem.horizon))
        plan = dataclasses.replace(plan, out=str(out / "planning"), cem=cem, seed=pick("RAE_NWM_SEED", int, plan.seed),
                                   split=split, spacing=spacing,
                                   sampler=pick("RAE_NWM_SAMPLER", str, plan.sampler),
                                   sampler_steps=pick("RAE_NWM_SAMPLER_STEPS", int, plan.sampler_steps),
                                   sampler_shift=pick("RAE_NWM_SAMPLER_SHIFT", float, plan.sampler_shift),
                                   every=pick("RAE_NWM_PLAN_EVERY", int, plan.every),
                                   max_problems=pick("RAE_NWM_PLAN_PROBLEMS", int, plan.max_problems))
    return NotebookSettings(ev, plan, encoder, decoder, out, demo)
