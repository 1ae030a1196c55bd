"""Linear dynamics probe (paper Section 3.2, supplement B; REFERENCE.md section 10).

``z_hat_{i+k} = z_i + A z_i + B a_{i->i+k}``: ``A`` a per-position linear map over channels (a 1x1
conv; bias optional: the reference has one, the paper's text has none), ``B`` a bias-free
``Linear(3 -> D)`` broadcast over positions, both zero-initialized (so the untrained probe predicts
"nothing moves"). Trained with a Huber loss and AdamW (linear warmup + cosine decay), scored by the
global R^2 over every flattened element of the held-out pairs. Controls: spatially shuffled input
tokens (a fresh permutation of the L positions per sample, as in the reference) and actions shuffled
across pairs.

Tokens are ``[L, D]`` per frame, channels-last. Actions follow the training convention
(``rae_nwm_jax.data.actions``): goal pose in the current frame, dxy / spacing min-max normalized by
[-64, 64], yaw in radians. Pairs are gathered per batch, so memory-mapped token caches work.
"""

from __future__ import annotations

import dataclasses
import functools
from collections.abc import Sequence
from pathlib import Path

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax

from rae_nwm_jax import geometry
from rae_nwm_jax.data.actions import normalize_action
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import plots
from rae_nwm_jax.eval.trajectories import Trajectory, load_trajectories

CONTROLS = ("tokens", "spatial_shuffle", "action_shuffle")


class LinearDynamicsProbe(nn.Module):
    """``z [N, L, D], a [N, 3] -> z + A z + B a`` (Eq. linear probe), zero-initialized."""

    dim: int
    a_bias: bool = True

    @nn.compact
    def __call__(self, z, a):
        az = nn.Dense(self.dim, use_bias=self.a_bias, kernel_init=nn.initializers.zeros, name="A")(z)
        ba = nn.Dense(self.dim, use_bias=False, kernel_init=nn.initializers.zeros, name="B")(a)
        return z + az + ba[:, None, :]


@functools.lru_cache(maxsize=None)
def _probe_model(dim: int, a_bias: bool) -> LinearDynamicsProbe:
    # One instance per shape: Flax modules compare by identity, so reusing it keeps the jitted
    # train/predict steps compiled once across horizons and controls.
    return LinearDynamicsProbe(dim, a_bias)


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """Probe training. Defaults: the reference (batch 256, 5 epochs, k=2) and the paper (wd 1e-4)."""

    epochs: int = 5
    batch_size: int = 256
    lr: float = 1e-3
    weight_decay: float = 1e-4
    warmup_frac: float = 0.05  # of all steps, then cosine decay to 0
    huber_delta: float = 1.0
    a_bias: bool = True  # reference code; the paper's text says bias-free


@dataclasses.dataclass
class ProbePairs:
    """Pairs ``(z_src, a, z_dst)``: pair j takes ``tokens[traj[j]][src[j]] -> [dst[j]]`` with ``actions[j]``."""

    tokens: list
    traj: np.ndarray  # [N] int
    src: np.ndarray  # [N] int
    dst: np.ndarray  # [N] int
    actions: np.ndarray  # [N, 3] float32

    def __len__(self) -> int:
        return len(self.src)

    def batch(self, idx):
        """``(z [B, L, D], a [B, 3], z_next [B, L, D])`` float32 for pair indices ``idx [B]``."""
        tr, s, d = self.traj[idx], self.src[idx], self.dst[idx]
        if len(self.tokens) == 1:
            z, zn = self.tokens[0][s], self.tokens[0][d]
        else:
            z = np.stack([self.tokens[i][t] for i, t in zip(tr, s)])
            zn = np.stack([self.tokens[i][t] for i, t in zip(tr, d)])
        return (np.asarray(z, np.float32), self.actions[idx].astype(np.float32),
                np.asarray(zn, np.float32))

    def with_shuffled_actions(self, rng: np.random.Generator) -> "ProbePairs":
        """The action-shuffle control: actions permuted across pairs."""
        return dataclasses.replace(self, actions=self.actions[rng.permutation(len(self))])


def probe_pairs(trajectories: Sequence[Trajectory], k: int) -> ProbePairs:
    """All pairs ``(i, i + k)`` within each trajectory, with the training-convention action.

    ``a = normalize(relative_pose(pose_i, pose_{i+k}) / spacing)``: goal pose in frame i (section 7),
    with each trajectory's ``spacing``.
    """
    if k < 1:
        raise InvalidInputError(f"probe horizon k must be >= 1, got {k}")
    trajs, srcs, acts = [], [], []
    for j, tr in enumerate(trajectories):
        n = len(tr)
        if n <= k:
            continue
        rel = geometry.relative_pose(tr.positions[:-k], tr.yaws[:-k], tr.positions[k:], tr.yaws[k:])
        rel = np.concatenate([rel[:, :2] / tr.spacing, rel[:, 2:]], axis=-1)
        trajs.append(np.full(n - k, j))
        srcs.append(np.arange(n - k))
        acts.append(normalize_action(rel))
    if not trajs:
        raise InvalidInputError(f"no trajectory is longer than k={k} frames: nothing to probe")
    src = np.concatenate(srcs)
    return ProbePairs(list(tr.tokens for tr in trajectories), np.concatenate(trajs), src, src + k,
                      np.concatenate(acts).astype(np.float32))


def r2_from_sums(sse: float, sum_y: float, sum_y2: float, count: int) -> float:
    """Global ``R^2 = 1 - SSE / SST`` with ``SST = sum y^2 - (sum y)^2 / n`` (supplement B)."""
    sst = sum_y2 - sum_y * sum_y / count
    return float(1.0 - sse / sst)


def global_r2(pred, target) -> float:
    """Global R^2 over all flattened elements of ``pred`` and ``target`` (any equal shapes)."""
    y = np.asarray(target, np.float64).ravel()
    e = y - np.asarray(pred, np.float64).ravel()
    return r2_from_sums(float(e @ e), float(y.sum()), float(y @ y), y.size)


def _permute_positions(z, key):
    """A fresh random permutation of the L positions of each sample ``z [B, L, D]``."""
    keys = jax.random.split(key, z.shape[0])
    return jax.vmap(lambda k, x: jax.random.permutation(k, x, axis=0))(keys, z)


def _adamw_core(weight_decay: float):
    # AdamW without the lr factor (optax.adamw = this + scale_by_learning_rate): the lr is an
    # argument of the step, so one compiled step serves any schedule.
    return optax.chain(optax.scale_by_adam(), optax.add_decayed_weights(weight_decay))


@functools.partial(jax.jit, static_argnames=("model", "weight_decay", "delta", "shuffle"))
def _train_step(params, opt_state, z, a, z_next, lr, key, *, model, weight_decay, delta, shuffle):
    z_in = _permute_positions(z, key) if shuffle else z

    def loss_fn(p):
        return optax.huber_loss(model.apply({"params": p}, z_in, a), z_next, delta=delta).mean()

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = _adamw_core(weight_decay).update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state, loss


@functools.partial(jax.jit, static_argnames=("model", "shuffle"))
def _predict(params, z, a, key, *, model, shuffle):
    z_in = _permute_positions(z, key) if shuffle else z
    return model.apply({"params": params}, z_in, a)


def fit_probe(pairs: ProbePairs, cfg: ProbeConfig, key, *, spatial_shuffle: bool = False):
    """Train a probe on ``pairs``; returns its params. The last partial batch of an epoch is dropped."""
    dim = np.shape(pairs.tokens[0])[-1]
    model = _probe_model(dim, cfg.a_bias)
    bs = min(cfg.batch_size, len(pairs))
    steps_per_epoch = len(pairs) // bs
    total = steps_per_epoch * cfg.epochs
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(1, int(cfg.warmup_frac * total)),
                                                  max(2, total))
    k_init, k_data, k_step = jax.random.split(key, 3)
    z0, a0, _ = pairs.batch(np.arange(1))
    params = model.init(k_init, z0, a0)["params"]
    opt_state = _adamw_core(cfg.weight_decay).init(params)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_data)).ravel())
    step = 0
    for _ in range(cfg.epochs):
        order = rng.permutation(len(pairs))
        for b in range(steps_per_epoch):
            z, a, zn = pairs.batch(order[b * bs:(b + 1) * bs])
            params, opt_state, _ = _train_step(
                params, opt_state, z, a, zn, jnp.float32(schedule(step)), jax.random.fold_in(k_step, step),
                model=model, weight_decay=cfg.weight_decay, delta=cfg.huber_delta, shuffle=spatial_shuffle)
            step += 1
    return params


def evaluate_probe(params, pairs: ProbePairs, key, *, batch_size: int = 256,
                   spatial_shuffle: bool = False) -> float:
    """Global R^2 of the probe on ``pairs`` (float64 sums over batches; the last batch is padded)."""
    model = _probe_model(np.shape(pairs.tokens[0])[-1], "bias" in params["A"])
    n = len(pairs)
    bs = min(batch_size, n)
    sse = sum_y = sum_y2 = 0.0
    count = 0
    for i, b in enumerate(range(0, n, bs)):
        idx = np.arange(b, min(b + bs, n))
        m = len(idx)
        z, a, zn = pairs.batch(np.pad(idx, (0, bs - m), mode="edge"))
        pred = np.asarray(_predict(params, z, a, jax.random.fold_in(key, i), model=model,
                                   shuffle=spatial_shuffle), np.float64)[:m]
        y = zn[:m].astype(np.float64)
        sse += float(np.sum((y - pred) ** 2))
        sum_y += float(y.sum())
        sum_y2 += float(np.sum(y * y))
        count += y.size
    return r2_from_sums(sse, sum_y, sum_y2, count)


def probe_r2_curve(train: Sequence[Trajectory], test: Sequence[Trajectory],
                   ks: Sequence[int], cfg: ProbeConfig = ProbeConfig(), key=None,
                   controls: Sequence[str] = CONTROLS) -> dict[int, dict[str, float]]:
    """Held-out global R^2 for each horizon ``k`` and control: ``{k: {control: r2}}``.

    ``train`` and ``test`` are different trajectories (the paper's trajectory-level split).
    """
    bad = set(controls) - set(CONTROLS)
    if bad:
        raise InvalidInputError(f"unknown probe controls {sorted(bad)}; choose from {CONTROLS}")
    key = jax.random.key(0) if key is None else key
    results: dict[int, dict[str, float]] = {}
    for k in ks:
        tr_pairs, te_pairs = probe_pairs(train, k), probe_pairs(test, k)
        results[int(k)] = {}
        for c, control in enumerate(controls):
            ck = jax.random.fold_in(jax.random.fold_in(key, k), c)
            tr, te = tr_pairs, te_pairs
            if control == "action_shuffle":
                rng = np.random.default_rng(np.asarray(jax.random.key_data(ck)).ravel())
                tr, te = tr.with_shuffled_actions(rng), te.with_shuffled_actions(rng)
            shuffle = control == "spatial_shuffle"
            params = fit_probe(tr, cfg, ck, spatial_shuffle=shuffle)
            results[int(k)][control] = evaluate_probe(
                params, te, jax.random.fold_in(ck, 1), batch_size=cfg.batch_size, spatial_shuffle=shuffle)
    return results


def write_probe_report(results: dict[int, dict[str, float]], out_dir, *, title: str = "",
                       frames_per_second: float = 4.0) -> dict[str, Path]:
    """``probe_r2.{json,md}`` (the R^2-vs-k table) and ``probe_r2.png``; returns the paths."""
    title = title or "Linear dynamics probe"
    rows = {f"{k} ({k / frames_per_second:g} s)": v for k, v in results.items()}
    paths = plots.write_report(out_dir, "probe_r2", {"title": title, "r2": {str(k): v for k, v in results.items()}},
                               rows, title=title, intro="Global R^2 of the linear dynamics probe.",
                               first_col="k (frames)")
    ks = sorted(results)
    paths["png"] = Path(out_dir) / "probe_r2.png"
    plots.plot_curves(paths["png"], ks, {c: {"y": [results[k][c] for k in ks]} for c in results[ks[0]]},
                      xlabel="k (frames)", ylabel="global R$^2$", title=title)
    return paths


def run_probe(cache_dir, data_root, dataset: str, ks: Sequence[int], out_dir, *,
              cfg: ProbeConfig = ProbeConfig(), controls: Sequence[str] = CONTROLS,
              split_root=None, spacing: float | None = None, seed: int = 0) -> tuple[dict, dict[str, Path]]:
    """Train on the train split, score on the test split (tokens read a batch at a time from the
    cache), write the R^2-vs-k report; returns the results and the written paths."""
    split = {s: load_trajectories(data_root, dataset, s, cache=cache_dir, split_root=split_root, spacing=spacing,
                                  dtype=None) for s in ("train", "test")}
    results = probe_r2_curve(split["train"], split["test"], ks, cfg, jax.random.key(seed), controls)
    return results, write_probe_report(results, out_dir, title=f"{dataset}: linear dynamics probe")
