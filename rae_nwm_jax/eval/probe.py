"""Linear dynamics probe (paper Section 3.2, supplement B; docs/protocol.md#linear-probe).

``z_hat_{i+k} = z_i + A z_i + B a_{i->i+k}``: ``A`` a per-position linear map over channels (a 1x1
conv; bias optional: the authors' code has one, the paper's text has none), ``B`` a bias-free
``Linear(3 -> D)`` broadcast over positions, both zero-initialized (so the untrained probe predicts
"nothing moves"). Trained with a Huber loss and AdamW, scored by the global R^2 (``r2_z``) over
every flattened element of the held-out pairs.

The default recipe is the authors' ``train_probe.py`` with ``config/probe.yaml`` and their README
command (docs/protocol.md#linear-probe): pairs start at ``i <= T - 1 - len_traj_pred`` (context 1, ``len_traj_pred``
10), target ``k = 2``; AdamW at a constant lr 1e-4, weight decay 0.01, gradient norm clipped to
1.0, batch 256, 5 epochs; every 1000 steps ``r2_z`` on the first 30 test batches, and the best of
those parameters is the probe that is tested. The controls are test-time scores of that one probe:
spatially shuffled input tokens (a fresh permutation of the L positions per sample) and actions
shuffled within each test batch. This project's earlier recipe stays reachable:
``schedule="warmup_cosine"``, ``selection="final"``, ``controls_training="per_control"`` (a probe
trained per control, actions shuffled across all pairs), ``len_traj_pred=0`` (every pair).

Tokens are ``[L, D]`` per frame, channels-last. Actions follow the training convention
(``rae_nwm_jax.data.actions``): goal pose in the current frame, dxy / spacing min-max normalized by
[-64, 64], yaw in radians; the authors compose the k one-step deltas, which gives the same pose.
Pairs are gathered per batch, so memory-mapped token caches and lazily read frames work.
"""

from __future__ import annotations

import dataclasses
import functools
import os
from collections.abc import Sequence
from concurrent.futures import ThreadPoolExecutor

import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np
import optax
from tqdm import tqdm

from rae_nwm_jax import geometry
from rae_nwm_jax.data.actions import normalize_action
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval.trajectories import Trajectory

CONTROLS = ("plain", "spatial_shuffle", "action_shuffle")
SCHEDULES = ("constant", "warmup_cosine")
SELECTIONS = ("best", "final")
CONTROL_TRAINING = ("test_time", "per_control")


class LinearDynamicsProbe(nn.Module):
    """``z [N, L, D], a [N, 3] -> z + A z + B a`` (Eq. linear probe), zero-initialized."""

    dim: int
    a_bias: bool = True

    @nn.compact
    def __call__(self, z, a):
        az = nn.Dense(self.dim, use_bias=self.a_bias, kernel_init=nn.initializers.zeros, name="A")(z)
        ba = nn.Dense(self.dim, use_bias=False, kernel_init=nn.initializers.zeros, name="B")(a)
        return z + az + ba[:, None, :]


@functools.cache
def _probe_model(dim: int, a_bias: bool) -> LinearDynamicsProbe:
    # One instance per shape: Flax modules compare by identity, so reusing it keeps the jitted
    # train/predict steps compiled once across horizons and controls.
    return LinearDynamicsProbe(dim, a_bias)


@dataclasses.dataclass(frozen=True)
class ProbeConfig:
    """The probe recipe; defaults are the authors' (``config/probe.yaml`` + README command).

    ``epochs``: the README passes ``--epochs 5``, which sets ``max_steps = 5 x len(loader)`` (the
    yaml's ``max_steps: 60000`` applies only without it), so training is exactly 5 epochs of full
    batches (the last partial batch of an epoch is dropped). ``eval_every`` 0 never evaluates
    (then the final parameters are tested); ``grad_clip`` 0 does not clip; ``len_traj_pred`` 0
    takes every start with a frame k ahead; ``warmup_frac`` only serves ``warmup_cosine``.
    """

    epochs: int = 5
    batch_size: int = 256
    lr: float = 1e-4
    schedule: str = "constant"  # or "warmup_cosine": linear warmup, cosine decay to 0
    warmup_frac: float = 0.05
    weight_decay: float = 0.01
    grad_clip: float = 1.0
    huber_delta: float = 1.0
    a_bias: bool = True  # the authors' code; the paper's text says bias-free
    len_traj_pred: int = 10
    eval_every: int = 1000
    eval_batches: int = 30
    selection: str = "best"  # or "final"
    controls_training: str = "test_time"  # or "per_control"

    def __post_init__(self):
        for name, value, allowed in (("schedule", self.schedule, SCHEDULES), ("selection", self.selection, SELECTIONS),
                                     ("controls_training", self.controls_training, CONTROL_TRAINING)):
            if value not in allowed:
                raise InvalidInputError(f"probe {name} {value!r} is not one of {allowed}")
        if self.len_traj_pred < 0 or self.eval_every < 0 or self.grad_clip < 0:
            raise InvalidInputError("probe len_traj_pred, eval_every and grad_clip must be >= 0")


@functools.cache
def _reader_pool() -> ThreadPoolExecutor:
    return ThreadPoolExecutor(max_workers=min(16, os.cpu_count() or 1), thread_name_prefix="probe-frames")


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

    @property
    def dim(self) -> int:
        return int(self.tokens[0].shape[-1])

    def batch(self, idx):
        """``(z [B, L, D], a [B, 3], z_next [B, L, D])`` float32 for pair indices ``idx [B]``."""
        tr, s, d = self.traj[idx], self.src[idx], self.dst[idx]
        if len(self.tokens) == 1 and not getattr(self.tokens[0], "decodes_frames", False):
            z, zn = self.tokens[0][s], self.tokens[0][d]
        else:
            items = [(i, t) for i, t in zip(np.concatenate([tr, tr]), np.concatenate([s, d]))]
            if getattr(self.tokens[0], "decodes_frames", False):  # JPEG decoding releases the GIL
                rows = list(_reader_pool().map(lambda it: self.tokens[it[0]][it[1]], items))
            else:
                rows = [self.tokens[i][t] for i, t in items]
            z, zn = np.stack(rows[:len(idx)]), np.stack(rows[len(idx):])
        return (np.asarray(z, np.float32), self.actions[idx].astype(np.float32),
                np.asarray(zn, np.float32))

    def subset(self, idx) -> ProbePairs:
        return dataclasses.replace(self, traj=self.traj[idx], src=self.src[idx], dst=self.dst[idx],
                                   actions=self.actions[idx])

    def with_shuffled_actions(self, rng: np.random.Generator) -> ProbePairs:
        """Actions permuted across all pairs (the ``per_control`` action control)."""
        return dataclasses.replace(self, actions=self.actions[rng.permutation(len(self))])


def probe_pairs(trajectories: Sequence[Trajectory], k: int, len_traj_pred: int = 10) -> ProbePairs:
    """Pairs ``(i, i + k)`` within each trajectory, with the training-convention action.

    Starts: ``0 <= i <= T - 1 - len_traj_pred`` (the authors' ``EvalDataset`` with context 1:
    ``range(0, T - len_traj_pred)``), the same starts for every ``k <= len_traj_pred``;
    ``len_traj_pred=0``: every ``i <= T - 1 - k``. ``a = normalize(relative_pose(pose_i,
    pose_{i+k}) / spacing)``: goal pose in frame i (docs/protocol.md#actions), with each trajectory's ``spacing``.
    """
    if k < 1:
        raise InvalidInputError(f"probe horizon k must be >= 1, got {k}")
    if len_traj_pred and k > len_traj_pred:
        raise InvalidInputError(f"probe horizon k={k} exceeds len_traj_pred {len_traj_pred}; raise "
                                "--len-traj-pred, or pass 0 to take every pair")
    span = len_traj_pred or k
    trajs, srcs, acts = [], [], []
    for j, tr in enumerate(trajectories):
        n_src = len(tr) - span
        if n_src <= 0:
            continue
        src = np.arange(n_src)
        rel = geometry.relative_pose(tr.positions[src], tr.yaws[src], tr.positions[src + k], tr.yaws[src + k])
        rel = np.concatenate([rel[:, :2] / tr.spacing, rel[:, 2:]], axis=-1)
        trajs.append(np.full(n_src, j))
        srcs.append(src)
        acts.append(normalize_action(rel))
    if not trajs:
        raise InvalidInputError(f"no trajectory is longer than {span} frames (k={k}, len_traj_pred "
                                f"{len_traj_pred}): nothing to probe")
    src = np.concatenate(srcs)
    return ProbePairs([tr.tokens for tr in trajectories], np.concatenate(trajs), src, src + k,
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


def _position_perms(rng: np.random.Generator, batch: int, length: int) -> np.ndarray:
    """``[batch, length]`` int32: a fresh random permutation of the L positions for each sample
    (drawn on the host: a permutation inside the program costs seconds of compile per shape)."""
    return rng.permuted(np.tile(np.arange(length, dtype=np.int32), (batch, 1)), axis=1)


def _apply_perm(z, perm):
    """``z [B, L, D]`` with sample b's positions reordered by ``perm[b]``; ``perm=None`` keeps them."""
    return z if perm is None else jnp.take_along_axis(z, perm[..., None], axis=1)


def _optimizer_core(weight_decay: float, grad_clip: float):
    # torch's clip_grad_norm_ then AdamW, without the lr factor (optax.adamw = adam + decay + lr):
    # the lr is an argument of the step, so one compiled step serves any schedule.
    clip = [optax.clip_by_global_norm(grad_clip)] if grad_clip else []
    return optax.chain(*clip, optax.scale_by_adam(), optax.add_decayed_weights(weight_decay))


def _zero_state(model: LinearDynamicsProbe, cfg: ProbeConfig, z, a):
    """``(params, opt_state)`` at step 0 without running anything: the probe is zero-initialized
    (``tests/test_probe.py`` checks the module's own init) and Adam starts from zero moments."""
    def zeros(tree):
        return jax.tree.map(lambda s: np.zeros(s.shape, s.dtype), tree)

    params = zeros(jax.eval_shape(model.init, jax.random.key(0), z, a)["params"])
    return params, zeros(jax.eval_shape(_optimizer_core(cfg.weight_decay, cfg.grad_clip).init, params))


@functools.partial(jax.jit, static_argnames=("model", "weight_decay", "grad_clip", "delta"))
def _train_step(params, opt_state, z, a, z_next, lr, perm, *, model, weight_decay, grad_clip, delta):
    z_in = _apply_perm(z, perm)

    def loss_fn(p):
        return optax.huber_loss(model.apply({"params": p}, z_in, a), z_next, delta=delta).mean()

    loss, grads = jax.value_and_grad(loss_fn)(params)
    updates, opt_state = _optimizer_core(weight_decay, grad_clip).update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state, loss


@functools.partial(jax.jit, static_argnames=("model",))
def _predict(params, z, a, perm, *, model):
    return model.apply({"params": params}, _apply_perm(z, perm), a)


def lr_schedule(cfg: ProbeConfig, total_steps: int) -> np.ndarray:
    """The lr of each of ``total_steps`` steps: constant ``cfg.lr`` (the authors' lr = min_lr =
    1e-4, no warmup), or linear warmup over ``warmup_frac`` of the steps then cosine decay to 0
    (``warmup_cosine``)."""
    if cfg.schedule == "constant":
        return np.full(total_steps, cfg.lr)
    schedule = optax.warmup_cosine_decay_schedule(0.0, cfg.lr, max(1, int(cfg.warmup_frac * total_steps)),
                                                  max(2, total_steps))
    return np.asarray(schedule(np.arange(total_steps)), np.float64)


@dataclasses.dataclass
class ProbeFit:
    """A trained probe and its record: ``lrs [steps]`` the lr of each step, ``evaluations`` the
    ``(step, r2_z)`` model-selection scores on ``selection_pairs`` held-out pairs, ``best_step``
    the step whose parameters were kept (None: the final ones)."""

    params: dict
    steps: int
    lrs: np.ndarray
    evaluations: list
    best_step: int | None
    train_pairs: int = 0
    selection_pairs: int = 0

    def summary(self) -> dict:
        return {"steps": self.steps, "best_step": self.best_step, "train_pairs": self.train_pairs,
                "selection_pairs": self.selection_pairs,
                "lr": {"min": float(self.lrs.min()), "max": float(self.lrs.max())} if self.steps else None,
                "evaluations": [{"step": s, "r2_z": r} for s, r in self.evaluations]}


def fit_probe(pairs: ProbePairs, cfg: ProbeConfig, key, *, spatial_shuffle: bool = False,
              eval_pairs: ProbePairs | None = None, progress: bool = True) -> ProbeFit:
    """Train a probe on ``pairs`` for ``cfg.epochs`` epochs of full batches (reshuffled each epoch;
    fewer pairs than a batch make one batch of all of them, where the authors' loader would run no step).

    With ``eval_pairs``, every ``cfg.eval_every`` steps ``r2_z`` is scored on their first
    ``cfg.eval_batches`` batches (in order, as the authors' unshuffled test loader) under the same
    control; ``selection="best"`` then returns the best-scoring parameters (ties keep the earlier).
    """
    model = _probe_model(pairs.dim, cfg.a_bias)
    bs = min(cfg.batch_size, len(pairs))
    steps_per_epoch = len(pairs) // bs
    total = steps_per_epoch * cfg.epochs
    lrs = lr_schedule(cfg, total)
    k_data, k_eval = jax.random.split(key)
    z0, a0, _ = pairs.batch(np.arange(1))
    params, opt_state = _zero_state(model, cfg, z0, a0)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(k_data)).ravel())
    held_out = None
    if eval_pairs is not None and cfg.eval_every:
        held_out = eval_pairs.subset(np.arange(min(len(eval_pairs), cfg.eval_batches * cfg.batch_size)))
    evaluations, best, best_params, best_step = [], -np.inf, None, None
    step = 0
    with tqdm(total=total, unit="step", desc="probe", disable=not progress, leave=False) as bar:
        for _ in range(cfg.epochs):
            order = rng.permutation(len(pairs))
            for b in range(steps_per_epoch):
                z, a, zn = pairs.batch(order[b * bs:(b + 1) * bs])
                perm = _position_perms(rng, *z.shape[:2]) if spatial_shuffle else None
                params, opt_state, _ = _train_step(params, opt_state, z, a, zn, np.float32(lrs[step]), perm,
                                                   model=model, weight_decay=cfg.weight_decay,
                                                   grad_clip=cfg.grad_clip, delta=cfg.huber_delta)
                step += 1
                bar.update()
                if held_out is not None and step % cfg.eval_every == 0:
                    r2 = evaluate_probe(params, held_out, jax.random.fold_in(k_eval, step), batch_size=cfg.batch_size,
                                        spatial_shuffle=spatial_shuffle)
                    evaluations.append((step, r2))
                    bar.set_postfix(r2_z=f"{r2:.4f}")
                    if r2 > best:
                        best, best_params, best_step = r2, params, step
    n_sel = 0 if held_out is None else len(held_out)
    if cfg.selection == "best" and best_params is not None:
        return ProbeFit(best_params, total, lrs, evaluations, best_step, len(pairs), n_sel)
    return ProbeFit(params, total, lrs, evaluations, None, len(pairs), n_sel)


def evaluate_probe(params, pairs: ProbePairs, key, *, batch_size: int = 256, spatial_shuffle: bool = False,
                   action_shuffle: bool = False) -> float:
    """Global R^2 of the probe on ``pairs`` in batches of ``batch_size`` taken in order (float64
    sums; the last batch is padded). ``action_shuffle`` permutes the actions within each batch
    (the authors' test-time control); ``spatial_shuffle`` permutes each sample's input positions."""
    model = _probe_model(pairs.dim, "bias" in params["A"])
    n = len(pairs)
    bs = min(batch_size, n)
    rng = np.random.default_rng(np.asarray(jax.random.key_data(key)).ravel())
    sse = sum_y = sum_y2 = 0.0
    count = 0
    for b in range(0, n, bs):
        idx = np.arange(b, min(b + bs, n))
        m = len(idx)
        z, a, zn = pairs.batch(np.pad(idx, (0, bs - m), mode="edge"))
        if action_shuffle:
            a[:m] = a[rng.permutation(m)]
        perm = _position_perms(rng, *z.shape[:2]) if spatial_shuffle else None
        pred = np.asarray(_predict(params, z, a, perm, model=model), np.float64)[:m]
        y = zn[:m].astype(np.float64)
        sse += float(np.sum((y - pred) ** 2))
        sum_y += float(y.sum())
        sum_y2 += float(np.sum(y * y))
        count += y.size
    return r2_from_sums(sse, sum_y, sum_y2, count)
