"""Open-loop evaluation against logged test trajectories (docs/protocol.md#rollouts, docs/protocol.md#metrics).

Nothing here acts in an environment: predictions are compared with what the logged trajectory
did.

* :func:`evaluate_prediction` -- direct ("time") prediction at horizons 1/2/4/8/16 s and
  sequential rollouts (16 s, 32 s) at 4 fps, scored by the DINO distance in token space (mean and
  std per horizon) next to the "copy the last context frame" baseline; optionally the DINO
  distance of decoded-then-re-encoded predictions and pixel metrics (``pixel_metrics``).

Planning on the same logged trajectories is ``eval.planning``; both read
``eval.trajectories.Trajectory``.

Tokens are channels-last: a trajectory's tokens are ``[T, L, D]``, contexts ``[N, C, L, D]``.
Horizons are counted in frames (4 fps: 4 frames = 1 s); one rollout step advances one frame.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable, Mapping, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data import actions as actions_lib
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import frechet, plots
from rae_nwm_jax.eval.trajectories import EncodeFn, Trajectory
from rae_nwm_jax.flow.rollout import predict, rel_time, rollout
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.planning.scores import dino_distance

FPS = 4
DecodeFn = Callable[[np.ndarray], np.ndarray]  # tokens [B, L, D] -> images [B, H, W, 3] in [0, 1]


def windows(trajs: Sequence[Trajectory], context: int, frames: int, *, stride: int,
            max_windows: int | None = None) -> list[tuple[int, int]]:
    """Start points ``(trajectory index, t)``: context ``t-C+1..t`` and ``frames`` future frames.

    ``t`` runs from ``C-1`` to ``T-1-frames`` every ``stride`` frames; with ``max_windows`` an
    evenly spaced subset is kept (deterministic). Empty when no trajectory is long enough.
    """
    out = [(i, t) for i, tr in enumerate(trajs) for t in range(context - 1, len(tr) - frames, stride)]
    if max_windows is not None and len(out) > max_windows:
        out = [out[j] for j in np.linspace(0, len(out) - 1, max_windows).round().astype(int)]
    return out


def window_digest(trajs: Sequence[Trajectory], wins) -> str:
    """SHA-256 of the windows as ``(trajectory name, t)`` pairs: two evaluations scored the same windows
    iff their digests agree (``compare_predictions``, e.g. RAE-NWM's and NWM's rows of one table)."""
    import hashlib
    import json

    return hashlib.sha256(json.dumps([(trajs[i].name, int(t)) for i, t in wins]).encode()).hexdigest()


def step_actions_at(tr: Trajectory, t: int, frames: int) -> np.ndarray:
    """Logged per-step actions ``[frames, 3]`` from frame ``t`` on (normalized, docs/protocol.md#actions)."""
    sl = slice(t, t + frames + 1)
    return np.asarray(actions_lib.step_deltas(tr.positions[sl], tr.yaws[sl], tr.spacing), np.float32)


def _gather(trajs, wins, context, frames):
    """Contexts ``[N, C, L, D]``, futures ``[N, frames, L, D]`` and step actions ``[N, frames, 3]``."""
    ctx = np.stack([trajs[i].tokens[t - context + 1: t + 1] for i, t in wins])
    fut = np.stack([trajs[i].tokens[t + 1: t + frames + 1] for i, t in wins])
    acts = np.stack([step_actions_at(trajs[i], t, frames) for i, t in wins])
    return ctx, fut, acts


def _batches(n: int, batch_size: int):
    """Index arrays of ``batch_size`` covering ``range(n)``; the last is padded by repetition."""
    for s in range(0, n, batch_size):
        idx = np.arange(s, min(s + batch_size, n))
        yield idx, np.concatenate([idx, np.full(batch_size - len(idx), idx[-1])])


def _mean_std(x, keep: bool = False) -> dict:
    x = np.asarray(x, np.float64)
    out = {"mean": float(x.mean()), "std": float(x.std()), "n": int(x.size)}
    return out | ({"values": x.tolist()} if keep else {})


@dataclasses.dataclass(frozen=True)
class PredictionConfig:
    """What :func:`evaluate_prediction` measures. Horizons and rollout lengths are in frames (4 fps).

    Defaults are the authors' protocol (docs/protocol.md#evaluation-windows): windows every 8 frames, each needing
    64 future frames, the same windows for every horizon; direct prediction at 1, 2, 4, 8, 16 s; a
    64-frame rollout at 4 fps (``rollout_fps`` 1 adds the 1 fps rollout with 4-step actions composed
    in SE(2)); Euler with the 50-point grid (49 evaluations).
    """

    horizons: tuple[int, ...] = (4, 8, 16, 32, 64)  # direct prediction: 1, 2, 4, 8, 16 s
    rollout_lengths: tuple[int, ...] = (64,)  # sequential rollouts, frames (16 s)
    rollout_fps: tuple[int, ...] = (4,)  # 4: one frame per step; 1: four frames per step
    context: int = 4
    stride: int = 8  # frames between evaluation windows along a trajectory
    window_frames: int | None = 64  # future frames every window needs (None: each horizon its own windows)
    max_windows: int | None = None  # keep an evenly spaced subset of at most this many
    batch_size: int = 8
    sampler: SamplerConfig = SamplerConfig()
    metric_size: int = 224  # image metrics compare decoded predictions and real frames at this size
    per_window: bool = False  # keep each window's DINO distance (and copy-last's) as "values", for paired intervals


def rollout_report_steps(length: int, fps: int) -> list[int]:
    """Steps ahead at which a rollout is reported (the authors' ``evaluate.py``): at 4 fps the 0-based
    frames 0-3, every 4th from 4, and the last (steps 1-5, 9, 13, ..., ``length``); at 1 fps every step."""
    steps = length * fps // FPS
    if fps != FPS:
        return list(range(1, steps + 1))
    return sorted({i + 1 for i in range(min(4, steps))} | {i + 1 for i in range(4, steps, 4)} | {steps})


def saved_prediction(images, size: int, mode: str = "time") -> np.ndarray:
    """Decoded frames ``[B, H, W, 3]`` in [0, 1] as the authors score them, at ``size``.

    ``mode="time"`` (direct prediction, their ``infer.py`` ``generate_time``): resized to ``size``
    (torch bicubic, no antialias) when they differ, clamped, stored as a uint8 PNG (``x * 255``
    truncated), read back. ``mode="rollout"`` (``generate_rollout``): the decode is clamped and
    stored as a PNG at its own size (256 px for the RAE decoder), read back, and resized to ``size``
    with torch bicubic **with** antialias when scored (their ``evaluate.py`` resizes a prediction
    of another size than the logged frame that way), not re-quantized after that resize.
    """
    from rae_nwm_jax.encoders.resize import resize_bicubic

    if mode not in ("time", "rollout"):
        raise InvalidInputError(f"saved_prediction: mode must be 'time' or 'rollout', got {mode!r}")
    x = np.asarray(images, np.float32)
    if mode == "time" and x.shape[1:3] != (size, size):
        x = np.asarray(resize_bicubic(jnp.asarray(x), (size, size)))
    x = (np.clip(np.nan_to_num(x), 0.0, 1.0) * 255).astype(np.uint8).astype(np.float32) / 255.0
    if mode == "rollout" and x.shape[1:3] != (size, size):
        x = np.asarray(resize_bicubic(jnp.asarray(x), (size, size), antialias=True))
    return x


def saved_truth(frames_u8) -> np.ndarray:
    """Real frames as the authors score them: ToTensor, Normalize(0.5, 0.5), ``x * 0.5 + 0.5``, saved as
    uint8 PNG, read back (in float32, so the rare value that rounds below its level truncates as theirs)."""
    x = np.asarray(frames_u8, np.float32) / np.float32(255)
    x = ((x - np.float32(0.5)) / np.float32(0.5)) * np.float32(0.5) + np.float32(0.5)
    return (np.clip(x, 0.0, 1.0) * np.float32(255)).astype(np.uint8).astype(np.float32) / 255.0


class _Decoded:
    """Accumulates the metrics of decoded predictions for one horizon. The token-space
    ``dino_decoded`` reads the decoder's output as it is; image metrics compare it with the real
    frame at ``metric_size`` after both pass the authors' PNG round trip."""

    def __init__(self, decode_fn, encode_fn, image_metrics, feature_fns, metric_size: int = 224,
                 mode: str = "time"):
        self.metric_size, self.mode = metric_size, mode  # mode: saved_prediction's (direct or rollout)
        self.decode_fn, self.encode_fn = decode_fn, encode_fn
        self.image_metrics, self.feature_fns = image_metrics or {}, feature_fns or {}
        self.values: dict[str, list] = {"dino_decoded": []}
        self.feats: dict[str, tuple[list, list]] = {k: ([], []) for k in self.feature_fns}

    def add(self, pred_tokens, gt_tokens, load_gt_frames):
        """``load_gt_frames(size)``: the real frames, uint8 at ``size``, or None when not on disk."""
        images = np.asarray(self.decode_fn(pred_tokens), np.float32)
        self.values["dino_decoded"].append(np.asarray(dino_distance(self.encode_fn(images), gt_tokens)))
        if not (self.image_metrics or self.feature_fns):
            return
        frames = load_gt_frames(self.metric_size)
        if frames is None:
            return
        images, gt_images = saved_prediction(images, self.metric_size, self.mode), saved_truth(frames)
        for name, fn in self.image_metrics.items():
            self.values.setdefault(name, []).append(np.asarray(fn(images, gt_images)))
        for name, fn in self.feature_fns.items():
            self.feats[name][0].append(np.asarray(fn(images)))
            self.feats[name][1].append(np.asarray(fn(gt_images)))

    def summary(self) -> dict:
        out = {k: _mean_std(np.concatenate(v)) for k, v in self.values.items() if v}
        for name, (pred, gt) in self.feats.items():
            if pred:
                # a feature function may carry its own formula (FID: torcheval's, eval.nets.inception)
                distance = getattr(self.feature_fns[name], "distance", frechet.frechet_distance_from_features)
                out[name] = {"value": distance(np.concatenate(pred), np.concatenate(gt)),
                             "n": int(sum(len(p) for p in pred))}
        return out


def truth_frame_loader(trajs, wins, offset: int):
    """The logged frames ``offset`` ahead of windows ``wins`` (``(trajectory index, t)`` pairs into
    ``trajs``), read lazily: ``load(size) -> uint8 [N, size, size, 3]`` (``nwm_format.load_frame``),
    or None when a trajectory has no frames on disk."""

    def load(size):
        if any(trajs[i].frames_dir is None for i, _ in wins):
            return None
        return np.stack([nwm_format.load_frame(trajs[i].frames_dir / f"{t + offset}.jpg", size) for i, t in wins])

    return load


def evaluate_prediction(apply_fn, variables, trajs: Sequence[Trajectory], key,
                        cfg: PredictionConfig = PredictionConfig(), *,
                        decode_fn: DecodeFn | None = None, encode_fn: EncodeFn | None = None,
                        image_metrics: Mapping[str, Callable] | None = None,
                        feature_fns: Mapping[str, Callable] | None = None, journal=None) -> dict:
    """Direct prediction and sequential rollouts on ``trajs`` (docs/protocol.md#rollouts).

    Direct: for each horizon ``h`` the logged per-step actions are composed in SE(2) into one
    action and ``rel_t = h / 128``; the prediction is compared with the frame ``h`` ahead.
    Rollout: one logged action per step (at 1 fps, four composed) fed back through the context; the
    distance is read at every step and reported at :func:`rollout_report_steps`. Windows follow
    ``cfg`` (by default the same windows, with 64 future frames, for every horizon); a horizon no
    trajectory is long enough for is listed under ``"skipped"``.

    Token-space metrics only (``dino``: the distance in the model's RAE-normalized token space).

    Optional decoded metrics (all per horizon): with ``decode_fn`` and ``encode_fn``,
    ``dino_decoded`` = token-space distance between ``encode_fn(decode_fn(pred))`` and the logged tokens;
    with the real frames on disk, ``image_metrics`` (``fn(pred, gt) -> [B]``, e.g. LPIPS) and
    ``feature_fns`` (``fn(images) -> [B, F]``, e.g. FID's Inception features; the Frechet
    distance is taken over all windows of the horizon).

    Returns a JSON-able dict ``{"direct": {frames: metrics}, "rollout_<fps>fps": {frames ahead: metrics,
    per-step curves}, "windows": {mode: count}, "skipped": [...]}`` (``rollout_<R>_<fps>fps`` with
    several rollout lengths). ``journal``: an ``eval.journal.Journal`` that keeps each finished
    horizon and rollout on disk (and gives back those a stopped run with the same settings finished).
    """
    if decode_fn is not None and encode_fn is None:
        raise InvalidInputError("evaluate_prediction: decode_fn needs encode_fn to re-encode the decoded frames")
    make_dec = None if decode_fn is None else (lambda mode="time": _Decoded(decode_fn, encode_fn, image_metrics,
                                                                            feature_fns, cfg.metric_size, mode))
    c, bs = cfg.context, cfg.batch_size
    longest = max((*cfg.horizons, *cfg.rollout_lengths), default=0)
    if cfg.window_frames is not None and cfg.window_frames < longest:
        raise InvalidInputError(f"window_frames={cfg.window_frames} is shorter than the longest horizon or "
                                f"rollout ({longest} frames)")
    for fps in cfg.rollout_fps:
        bad = [r for r in cfg.rollout_lengths if fps not in (1, FPS) or r % (FPS // fps)]
        if bad:
            raise InvalidInputError(f"rollout_fps {fps}: must be 1 or {FPS}, with lengths a multiple of "
                                    f"{FPS // max(fps, 1)} frames (got {bad})")

    def windows_for(frames):
        need = frames if cfg.window_frames is None else cfg.window_frames
        wins = windows(trajs, c, need, stride=cfg.stride, max_windows=cfg.max_windows)
        return wins, need

    modes = (*cfg.horizons, *cfg.rollout_lengths)
    if modes and not any(windows_for(n)[0] for n in modes):
        raise InvalidInputError(_nothing_fits(trajs, cfg))
    results: dict = {"direct": {}, "skipped": [], "windows": {}, "window_digests": {}}
    for hi, h in enumerate(cfg.horizons):
        wins, need = windows_for(h)
        if not wins:
            results["skipped"].append(f"direct {h} frames: no trajectory has {c + need} frames")
            continue
        results["windows"][f"direct {h}"] = len(wins)
        results["window_digests"][f"direct {h}"] = window_digest(trajs, wins)
        done = journal.get(f"direct {h}") if journal is not None else None
        if done is not None:
            results["direct"][h] = done
            continue
        ctx, fut, acts = _gather(trajs, wins, c, h)
        direct = np.asarray(actions_lib.compose_deltas(acts), np.float32)
        gt = fut[:, -1]
        dists = np.zeros(len(wins), np.float32)
        dec = make_dec() if make_dec else None
        for b, (idx, pad) in enumerate(_batches(len(wins), bs)):
            k = jax.random.fold_in(jax.random.fold_in(key, hi), b)
            pred = predict(apply_fn, variables, k, jnp.asarray(ctx[pad]), jnp.asarray(direct[pad]),
                           rel_time(h), cfg.sampler)[: len(idx)]
            dists[idx] = np.asarray(dino_distance(pred, gt[idx]))
            if dec is not None:
                dec.add(np.asarray(pred), gt[idx], truth_frame_loader(trajs, [wins[j] for j in idx], h))
        results["direct"][h] = {"seconds": h / FPS, "dino": _mean_std(dists, cfg.per_window),
                                "copy_last": _mean_std(dino_distance(ctx[:, -1], gt), cfg.per_window),
                                **(dec.summary() if dec is not None else {})}
        if journal is not None:
            journal.put(f"direct {h}", results["direct"][h])
    for ri, r in enumerate(cfg.rollout_lengths):
        wins, need = windows_for(r)
        for fi, fps in enumerate(cfg.rollout_fps):
            name = f"rollout_{fps}fps" if len(cfg.rollout_lengths) == 1 else f"rollout_{r}_{fps}fps"
            if not wins:
                results["skipped"].append(f"{name} ({r} frames): no trajectory has {c + need} frames")
                continue
            results["windows"][name] = len(wins)
            results["window_digests"][name] = window_digest(trajs, wins)
            done = journal.get(name) if journal is not None else None
            results[name] = done if done is not None else _evaluate_rollout(
                apply_fn, variables, trajs, wins, r, fps, cfg, jax.random.fold_in(key, 1000 + 10 * ri + fi), make_dec)
            if journal is not None and done is None:
                journal.put(name, results[name])
    return results


def _nothing_fits(trajs, cfg: PredictionConfig) -> str:
    """Why no horizon or rollout of ``cfg`` has a window on ``trajs``, what would fit, and the flags to change."""
    c, longest = cfg.context, max((len(tr) for tr in trajs), default=0)
    room = longest - c  # future frames a window on the longest trajectory can hold after its context
    need = f"--window-frames {cfg.window_frames}" if cfg.window_frames is not None else "its own horizon"
    least = cfg.window_frames if cfg.window_frames is not None else min((*cfg.horizons, *cfg.rollout_lengths))
    text = (f"no horizon fits the test trajectories: every window needs the context ({c} frame{'s' * (c != 1)}) + "
            f"{need} (horizons {list(cfg.horizons)}, rollouts {list(cfg.rollout_lengths)}) and no trajectory has "
            f"{c + least} frames ({len(trajs)} test trajector{'ies' if len(trajs) != 1 else 'y'}, the longest "
            f"{longest} frames)")
    if room < 1:
        return text + ", which leaves no future frame after the context: evaluate longer trajectories"
    step = FPS if 1 in cfg.rollout_fps else 1  # a 1 fps rollout composes 4 frames per step
    horizons = [h for h in cfg.horizons if h <= room] or [h for h in (1, 2, 4, 8, 16, 32, 64) if h <= room]
    rollouts = [r for r in cfg.rollout_lengths if r <= room] or ([room - room % step] if room >= step else [])
    frames = max([*horizons, *rollouts])
    return (text + f". What fits: horizons and rollouts of at most {room} frames, e.g. horizons {horizons}, rollouts "
            f"{rollouts}. Set them with --horizons, --rollouts and --window-frames (future frames every window "
            f"needs, the same windows for every horizon), e.g. rae-nwm eval ... --window-frames {frames} --horizons "
            f"{' '.join(map(str, horizons))}" + (f" --rollouts {' '.join(map(str, rollouts))}" if rollouts else ""))


def _evaluate_rollout(apply_fn, variables, trajs, wins, r, fps, cfg, key, make_dec):
    """One sequential rollout over ``r`` frames per window at ``fps`` (1 fps: the 4 per-frame actions of
    each step composed in SE(2), as the authors' ``generate_rollout``); metrics at the reported steps,
    decoded frames scored as the authors score rollouts (``saved_prediction(mode="rollout")``).
    Entries are keyed by frames ahead (1, 2, ...); each also carries ``"authors_key"``, the name of
    that step in the authors' ``evaluate.py`` logs (``frame{i}``, the rollout step counted from 0)."""
    c, bs, per = cfg.context, cfg.batch_size, FPS // fps
    ctx, fut, acts = _gather(trajs, wins, c, r)
    if per > 1:
        acts = np.asarray(actions_lib.compose_deltas(acts.reshape(len(wins), r // per, per, 3)), np.float32)
        fut = fut[:, per - 1::per]
    steps = fut.shape[1]
    dists = np.zeros((len(wins), steps), np.float32)
    report = rollout_report_steps(r, fps)
    decs = {s: make_dec("rollout") if make_dec else None for s in report}
    for b, (idx, pad) in enumerate(_batches(len(wins), bs)):
        pred = rollout(apply_fn, variables, jax.random.fold_in(key, b), jnp.asarray(ctx[pad]),
                       jnp.asarray(acts[pad]), per, cfg.sampler)[: len(idx)]
        dists[idx] = np.asarray(dino_distance(pred, fut[idx]))
        for s, d in decs.items():
            if d is not None:
                d.add(np.asarray(pred[:, s - 1]), fut[idx, s - 1],
                      truth_frame_loader(trajs, [wins[j] for j in idx], s * per))
    copy = np.asarray(dino_distance(ctx[:, -1:], fut))  # [N, steps]
    out = {s * per: {"seconds": s * per / FPS, "authors_key": f"frame{s - 1}",
                     "dino": _mean_std(dists[:, s - 1], cfg.per_window),
                     "copy_last": _mean_std(copy[:, s - 1], cfg.per_window), **(decs[s].summary() if decs[s] is not None else {})}
           for s in report}
    out["per_step_dino_mean"] = dists.mean(axis=0).tolist()
    out["per_step_copy_mean"] = copy.mean(axis=0).tolist()
    out["seconds_per_step"] = per / FPS
    return out


def _modes(results: dict):
    """``(mode, {frames: metrics})`` of the direct prediction and each rollout."""
    return [(mode, v) for mode, v in results.items() if mode == "direct" or mode.startswith("rollout_")]


def prediction_rows(results: dict) -> dict[str, dict[str, float]]:
    """Table rows ``"<mode> <seconds>s"`` -> DINO mean and std, the copy baseline, other metrics.

    Per-window metrics give their mean; set metrics (FID-like) their value; NaN where absent.
    """
    rows = {}
    for mode, per_h in _modes(results):
        for m in per_h.values():
            if not isinstance(m, dict):
                continue
            row = {"dino (tokens)": m["dino"]["mean"], "dino (tokens) std": m["dino"]["std"],
                   "copy last (tokens)": m["copy_last"]["mean"]}
            row.update({name: v.get("mean", v.get("value")) for name, v in m.items()
                        if isinstance(v, dict) and name not in ("dino", "copy_last")})
            rows[f"{mode} {m['seconds']:g}s" + (f" ({m['authors_key']})" if "authors_key" in m else "")] = row
    cols = list(dict.fromkeys(c for r in rows.values() for c in r))
    return {k: {c: r.get(c, float("nan")) for c in cols} for k, r in rows.items()}


TABLE_METRICS = ("lpips", "dreamsim", "dino_image", "fid", "dino", "dino_decoded")  # Table 1's first


def compare_predictions(runs: Mapping[str, dict]) -> tuple[dict, str]:
    """Several ``eval`` results (``open_loop.json``, e.g. RAE-NWM's and NWM's) side by side, as the paper's
    Table 1: ``{model: {"<metric> <seconds>s": value}}`` and its markdown, over the direct horizons all
    runs share. Refused unless every shared mode was scored on the same windows (``window_digests``):
    a table of two models on different windows is the drift this is meant to prevent."""
    names = list(runs)
    if len(names) < 2:
        raise InvalidInputError(f"compare needs at least two eval results, got {len(names)}")
    for name, res in runs.items():
        if "window_digests" not in res:
            raise InvalidInputError(f"{name}: open_loop.json records no window digests (written before they "
                                    "existed): rerun its eval")
    shared = set.intersection(*(set(r["window_digests"]) for r in runs.values()))
    if not shared:
        raise InvalidInputError(f"the eval results share no mode (horizon or rollout): {', '.join(names)}")
    for mode in sorted(shared):
        digests = {n: runs[n]["window_digests"][mode] for n in names}
        if len(set(digests.values())) > 1:
            counts = ", ".join(f"{n}: {runs[n]['windows'][mode]} windows" for n in names)
            raise InvalidInputError(f"{mode}: the runs scored different windows ({counts}); evaluate every model "
                                    "on the same data, split, --stride, --window-frames and --max-windows (and the "
                                    "same context length)")
    horizons = sorted((int(h) for h in set.intersection(*(set(r["direct"]) for r in runs.values()))), key=int)
    table: dict[str, dict[str, float]] = {}
    for name, res in runs.items():
        row = {}
        for h in horizons:
            m = res["direct"][str(h)] if str(h) in res["direct"] else res["direct"][h]
            for metric in TABLE_METRICS:
                if isinstance(m.get(metric), dict):
                    v = m[metric]
                    row[f"{metric} {m['seconds']:g}s"] = v.get("mean", v.get("value"))
        table[name] = row
    cols = [c for c in dict.fromkeys(c for r in table.values() for c in r) if all(c in r for r in table.values())]
    lines = ["| model | " + " | ".join(cols) + " |", "|---|" + "---|" * len(cols)]
    lines += [f"| {name} | " + " | ".join(f"{table[name][c]:.4f}" for c in cols) + " |" for name in names]
    windows = ", ".join(f"{mode}: {runs[names[0]]['windows'][mode]}" for mode in sorted(shared))
    md = ("# Open-loop prediction, side by side\n\nDirect prediction, lower is better; every model scored on the "
          f"same windows ({windows}).\n\n" + "\n".join(lines) + "\n")
    return {name: {c: table[name][c] for c in cols} for name in names}, md


def _ci95(m: dict) -> float:
    """Half-width of the normal 95 % interval of a per-window mean (``{"std", "n"}``)."""
    return 1.96 * m["std"] / np.sqrt(m["n"]) if m.get("n", 0) > 1 else float("nan")


def _mode_label(mode: str, per_h: dict) -> str:
    if mode == "direct":
        return "direct prediction"
    fps = round(1 / per_h["seconds_per_step"]) if "seconds_per_step" in per_h else FPS
    return f"sequential rollout, {fps} fps"


def horizon_figure(results: dict, metric: str = "dino"):
    """``metric`` vs horizon (s) for direct prediction and each rollout, mean with 95 % intervals
    over windows, the copy-last-frame baseline on the same windows, window counts in the legend."""
    label = {"dino": "DINO distance (token space)", "dino_decoded": "DINO distance (decoded, re-encoded)",
             "dino_image": "image DINO distance (224 px)"}.get(metric, metric)
    curves = {}
    for mode, per_h in _modes(results):
        ms = [m for m in per_h.values() if isinstance(m, dict) and metric in m]
        if not ms:
            continue
        n = results.get("windows", {}).get(mode if mode != "direct" else f"direct {next(iter(per_h))}")
        name = _mode_label(mode, per_h) + (f" ({n} windows)" if n else "")
        per_window = "std" in ms[0][metric]
        curves[name] = {"x": [m["seconds"] for m in ms], "y": [m[metric].get("mean", m[metric].get("value")) for m in ms],
                        **({"err": [_ci95(m[metric]) for m in ms]} if per_window else {})}
        if metric == "dino":
            curves[f"copy last frame ({_mode_label(mode, per_h)})"] = {
                "x": [m["seconds"] for m in ms], "y": [m["copy_last"]["mean"] for m in ms],
                "err": [_ci95(m["copy_last"]) for m in ms]}
    fig = plots.curves_figure([], curves, xlabel="horizon (s)", ylabel=label,
                              title=f"{label} vs horizon, mean and 95 % interval over windows")
    fig.axes[0].title.set_fontsize(8)
    return fig


def rollout_figure(results: dict, mode: str):
    """A rollout's DINO distance at every step (mean over its windows) against copy-last-frame."""
    per_h = results[mode]
    steps = np.arange(1, len(per_h["per_step_dino_mean"]) + 1) * per_h["seconds_per_step"]
    n = results.get("windows", {}).get(mode)
    return plots.curves_figure(steps, {"rollout": {"y": per_h["per_step_dino_mean"]},
                                       "copy last frame": {"y": per_h["per_step_copy_mean"]}},
                               xlabel="time (s)", ylabel="DINO distance (token space)",
                               title=f"{_mode_label(mode, per_h).capitalize()}: every step"
                                     + (f" ({n} windows)" if n else ""))  # fmt: skip


def plot_prediction(results: dict, out_dir) -> list[Path]:
    """One PNG per metric (:func:`horizon_figure`) and one per rollout (:func:`rollout_figure`)."""
    out_dir = Path(out_dir)
    metrics = sorted({name for mode, per_h in _modes(results)
                      for m in per_h.values() if isinstance(m, dict)
                      for name, v in m.items() if isinstance(v, dict) and name != "copy_last"})
    paths = [plots.save(horizon_figure(results, metric), out_dir / f"{metric}_vs_horizon.png") for metric in metrics]
    for mode in results:
        if mode.startswith("rollout_"):
            paths.append(plots.save(rollout_figure(results, mode), out_dir / f"{mode}_dino_per_step.png"))
    return paths


def write_prediction_report(results: dict, out_dir, *, title: str) -> dict[str, Path]:
    """``open_loop.{json,md}`` (everything; the :func:`prediction_rows` table) and the PNG curves of
    :func:`plot_prediction`. The header says what the tokens are from ``results["tokens_normalized"]``
    (True: RAE-normalized, False: raw; absent or None: nothing is said)."""
    rows = prediction_rows(results)
    if not rows:
        raise InvalidInputError("no horizon fits the test trajectories: " + "; ".join(results["skipped"]))
    space = {True: " in the RAE-normalized token space", False: " in the raw (un-normalized) token space"}
    intro = (f"dino (tokens): the distance between predicted and logged tokens"
             f"{space.get(results.get('tokens_normalized'), '')}; dino_decoded: the same "
             "on re-encoded decoded frames; dino_image: the authors' image-space DINO (ViT-B/14 without "
             "registers) between decoded and real frames at 224 px.")
    paths = plots.write_report(out_dir, "open_loop", results, rows, title=title,
                               intro="\n".join([intro, *(f"skipped: {s}" for s in results["skipped"])]))
    return paths | {p.stem: p for p in plot_prediction(results, out_dir)}
