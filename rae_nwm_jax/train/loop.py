"""The training loop: config in, checkpoints + metrics out; resumable and preemption-safe.

``train(config, workdir)`` builds the mesh, the model, the sharded state and the data iterator,
restores the newest readable checkpoint in ``<workdir>/checkpoints`` (if any), compiles the step
ahead of time, then runs to ``train.num_steps``. It stops early, always with a consistent checkpoint
on disk, when
  * SIGTERM arrives (cluster preemption): the current step is saved, status ``"preempted"``;
  * a step's loss or gradient norm is not finite and ``train.on_nonfinite = "stop"``: nothing more is
    saved, status ``"nonfinite"`` (the step leaves the state untouched, so the last checkpoint is the
    last good state). With ``"skip"`` (the default, the authors' behaviour) such a step updates no
    parameter or moment, the step counter, LR schedule and EMA advance, and training goes on; the
    skipped steps are logged, counted in the metrics (``nonfinite_skipped``) and returned.

Config sections (see ``configs/tiny_cpu.py``): ``model`` (WorldModelConfig fields), ``train``,
``mesh`` (``sharding.make_mesh`` and the fsdp rules) and ``data``.
"""

from __future__ import annotations

import contextlib
import logging
import math
import os
import signal
import sys
import time
from typing import Callable, Iterable

import grain
import jax
import numpy as np
from jax.experimental import multihost_utils
from tqdm import tqdm

from rae_nwm_jax.configs import check_train_config
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.locks import FolderLockedError, folder_lock
from rae_nwm_jax.outputs import check_free
from rae_nwm_jax.train import sharding as shd
from rae_nwm_jax.train.checkpoint import Checkpointer
from rae_nwm_jax.train.metrics import MetricWriter
from rae_nwm_jax.train.optim import make_optimizer
from rae_nwm_jax.train.state import create_train_state
from rae_nwm_jax.train.step import make_train_step, make_world_model_loss, nonfinite_policy

log = logging.getLogger(__name__)


# ------------------------------------------------------------------------------------------- data


def _synthetic_sample(seed: int, index: int, grid: int, dim: int, context: int, goals: int) -> dict:
    rng = np.random.default_rng([seed, index])
    length = grid * grid
    return {
        "context": rng.standard_normal((context, length, dim), np.float32),
        "goals": rng.standard_normal((goals, length, dim), np.float32),
        "actions": rng.uniform(-1.0, 1.0, (goals, 3)).astype(np.float32),
        "rel_t": (rng.integers(1, 65, (goals,)) / 128.0).astype(np.float32),
    }


def synthetic_iterator(config: dict, process_index: int, process_count: int, split: str = "train"):
    """Random tokens in the pipeline's batch format (``data.pipeline``), as a grain iterator of per-host batches.

    Global batch ``i`` is samples ``[i*B, (i+1)*B)``; host ``p`` yields its contiguous ``B/P`` rows, so
    any process count sees the same global batches in the same row order. For tests and smoke runs.
    """
    m, d, t = config["model"], config["data"], config["train"]
    per_host = _per_host_batch(t["global_batch"], process_count)
    seed = int(d["seed"]) + (0 if split == "train" else 1_000_003)
    ds = grain.MapDataset.range(1 << 40)  # effectively endless; samples are generated on access
    ds = ds.map(lambda i: _synthetic_sample(seed, int(i), m["grid"], m["in_dim"], m["context"], d["goals_per_obs"]))
    ds = ds.batch(per_host, drop_remainder=True)[process_index::process_count]
    return iter(ds.to_iter_dataset())


def _per_host_batch(global_batch: int, process_count: int) -> int:
    if global_batch % process_count:
        raise InvalidInputError(f"train.global_batch={global_batch} is not divisible by the {process_count} processes")
    return global_batch // process_count


def _nwm_source(config: dict, split: str):
    from rae_nwm_jax.data import pipeline

    m, d = config["model"], config["data"]
    if d["token_cache"] is None:
        raise InvalidInputError("data.token_cache is required for training: build it with the token-cache command "
                         "(the model is trained on encoder tokens, not images)")
    sampling = pipeline.SamplingConfig(context=m["context"], goals_per_obs=d["goals_per_obs"],
                                       max_horizon=d["max_horizon"], image_size=d["image_size"])
    return pipeline.open_source(d["root"], d["datasets"], d["split"] if split == "train" else d["eval_split"],
                                cfg=sampling, split_root=d["split_root"], token_cache=d["token_cache"],
                                spacings=d["spacings"], policy=d["policy"])


# The --set lines naming each data key the nwm source cannot train without (README's own-robot recipe).
_REQUIRED_DATA = {"root": "--set data.root=DATA", "token_cache": "--set data.token_cache=CACHE",
                  "datasets": "--set \"data.datasets=('mybot',)\""}


def resolve_token_cache(config: dict) -> dict:
    """``config`` with what the token cache decides: ``model.in_dim`` / ``model.grid`` left None take the
    cache's token shape ``[L, D]`` (``L = grid^2``), a ``data.image_size`` of None the cache's frame size,
    and ``data.normalized_tokens`` / ``data.encoder`` record the cache's normalization and encoder (eval,
    plan, navigate and serve check their tokens against both). A ``data.source`` of ``nwm`` needs
    ``data.root``, ``data.token_cache`` and ``data.datasets``; a set in_dim or grid that disagrees with
    the cache, or a cache whose L is not a square, is an ``InvalidInputError`` naming both.
    """
    m, d = config["model"], config["data"]
    unset = [k for k in ("in_dim", "grid") if m.get(k) is None]
    if d.get("source") != "nwm":
        if unset:
            raise InvalidInputError(f"model.{' and model.'.join(unset)} None means \"from the token cache\", but "
                                    f"data.source={d.get('source')!r} reads none: set them (--set model.in_dim=768 "
                                    "--set model.grid=16) or train on a token cache (data.source='nwm')")
        return config
    missing = [k for k in _REQUIRED_DATA if not d.get(k)]
    if missing:
        raise InvalidInputError(f"data.{', data.'.join(missing)} not set: training on NWM-format data reads the data "
                                "root, its token cache (`rae-nwm cache-tokens`) and the datasets to mix; add "
                                + " ".join(_REQUIRED_DATA[k] for k in missing)
                                + " (and --set \"data.spacings={'mybot': 0.31}\" for a dataset of your own)")
    from rae_nwm_jax.data.token_cache import TokenCache

    cache = TokenCache(d["token_cache"])
    if "token_shape" not in cache.index:
        raise InvalidInputError(f"token cache {cache.root} holds no tokens yet: run `rae-nwm cache-tokens --out "
                                f"{cache.root}` to the end")
    length, dim = cache.token_shape
    grid = math.isqrt(length)
    if grid * grid != length:
        raise InvalidInputError(f"token cache {cache.root} holds {length} tokens of {dim} channels per frame, not a "
                                f"square grid x grid (model.grid={m.get('grid')}): the world model takes a square "
                                "patch grid; encode with a square --image-size")
    for key, value, what in (("in_dim", dim, f"tokens of {dim} channels"),
                             ("grid", grid, f"a {grid} x {grid} token grid ({length} tokens)")):
        if m.get(key) is not None and m[key] != value:
            raise InvalidInputError(f"model.{key}={m[key]} but token cache {cache.root} holds {what} per frame "
                                    f"(token shape [{length}, {dim}]): set --set model.{key}=None (the cache's) or "
                                    "train on a cache of the encoder this model is sized for")
    size = d.get("image_size")
    return {**config, "model": {**m, "in_dim": dim, "grid": grid},
            # Recorded in every checkpoint's config: eval/plan/navigate/serve check their tokens against
            # both (the RAE normalization, and the encoder the tokens came from).
            "data": {**d, "image_size": cache.index["image_size"] if size is None else size,
                     "normalized_tokens": cache.normalized, "encoder": cache.encoder}}


def resolve_epochs(config: dict) -> dict:
    """With ``train.epochs`` set, ``num_steps`` (and a ``decay_steps`` of None) become ``epochs`` times
    the steps of one epoch of the training mixture, as the authors define their schedule
    (``epochs x len(loader)``); otherwise ``config`` unchanged."""
    epochs = config["train"].get("epochs")
    if epochs is None:
        return config
    from rae_nwm_jax.data import pipeline

    if config["data"]["source"] != "nwm":
        raise InvalidInputError("train.epochs needs data.source='nwm' (a synthetic stream has no epochs); "
                                "set train.num_steps instead")
    per_epoch = pipeline.epoch_length(_nwm_source(config, "train")) // int(config["train"]["global_batch"])
    if per_epoch < 1:
        raise InvalidInputError(f"one epoch of the training mixture is smaller than train.global_batch="
                                f"{config['train']['global_batch']}")
    t = dict(config["train"], num_steps=int(epochs) * per_epoch)
    if t["decay_steps"] is None:
        t["decay_steps"] = t["num_steps"]
    _say(f"train.epochs={epochs}: {per_epoch} steps per epoch, {t['num_steps']} steps")
    return {**config, "train": t}


def nwm_iterator(config: dict, process_index: int, process_count: int, split: str = "train"):
    """Token-cache batches of the NWM-format datasets (``data.pipeline``), this host's shard."""
    from rae_nwm_jax.data import pipeline

    d, t = config["data"], config["train"]
    source = _nwm_source(config, split)
    if split == "train":
        _say(source.summary(f"training ({d['split']} split)"))
    return pipeline.make_iterator(source, _per_host_batch(t["global_batch"], process_count), seed=int(d["seed"]),
                                  shuffle=split == "train", shard_index=process_index, shard_count=process_count,
                                  num_threads=int(d["num_threads"]), prefetch=int(d["prefetch"]),
                                  num_workers=int(d["num_workers"]))


_SOURCES = {"synthetic": synthetic_iterator, "nwm": nwm_iterator}


def make_data_iterator(config: dict, split: str = "train"):
    """This host's checkpointable iterator of per-host batches, per ``data.source``.

    Batches: ``{"context" [b,C,L,D], "goals" [b,G,L,D], "actions" [b,G,3], "rel_t" [b,G]}`` with
    ``b = train.global_batch / process_count`` observations and ``G = data.goals_per_obs``.
    """
    source = config["data"]["source"]
    if source not in _SOURCES:
        raise InvalidInputError(f"data.source must be one of {sorted(_SOURCES)}, got {source!r}")
    return _SOURCES[source](config, jax.process_index(), jax.process_count(), split)


# ------------------------------------------------------------------------------------------ model


def build_world_model(config: dict, teacher: tuple | None = None) -> tuple[Callable, Callable, Callable]:
    """The config's world model (either family, ``model.family``) as ``(init_fn(key) -> variables,
    apply_fn(variables, x_t, t, y, x_cond, rel_t), condition_fn(variables, t, y, rel_t) -> GlobalCondition)``
    (``condition_fn`` None for NWM, which has no dynamics gate).

    ``teacher``: ``(WorldModelConfig, {"params", "constants"})`` of ``train.distill.teacher``, needed
    by the ``reflow`` objective (the student starts as the teacher); the caller loads it
    (``runners.train.distillation_teacher``), so training never reads model folders itself."""
    from rae_nwm_jax.errors import ConfigError
    from rae_nwm_jax.model import family
    from rae_nwm_jax.model.world_model import CDiTDH, init_world_model

    cfg = family.config_from_dict(config)
    if family.family_of(cfg) == "nwm":  # NWM's CDiT (model.family "nwm"): no dynamics gate to report
        if config["train"].get("objective") != "diffusion":
            raise ConfigError(f"model.family 'nwm' is NWM's diffusion network: train.objective must be 'diffusion', "
                              f"got {config['train'].get('objective')!r}")  # fmt: skip
        return (lambda key: family.init_variables(cfg, key)), family.module_for(cfg).apply, None
    if config["train"].get("objective") == "diffusion":
        raise ConfigError("train.objective 'diffusion' trains NWM's network: set model.family 'nwm' (configs/nwm_cdit_xl.py)")
    module = CDiTDH(cfg)

    def condition_fn(variables, t, y, rel_t):
        return module.apply(variables, t, y, rel_t, method=CDiTDH.condition)

    def init_fn(key):
        return init_world_model(cfg, key)

    if config["train"].get("objective") == "reflow":  # distillation: the student starts as the teacher
        where = config["train"]["distill"]["teacher"]
        if teacher is None:
            raise ConfigError(f"train.objective 'reflow' starts from the teacher's weights ({where}): run it with "
                              "`rae-nwm distill` or `rae-nwm train`, which load train.distill.teacher, or pass "
                              "train(..., teacher=(cfg, variables))")  # fmt: skip
        teacher_cfg, variables = teacher
        if teacher_cfg != cfg:
            raise ConfigError(f"train.distill.teacher {where} is a {teacher_cfg}, not this config's "
                              f"model {cfg}: the student has the teacher's architecture")  # fmt: skip
        params, constants = variables["params"], variables["constants"]

        def init_fn(key):  # noqa: F811 -- the teacher's weights, and a frozen copy among the constants
            return {"params": params, "constants": {**constants, "teacher": params}}

    return init_fn, module.apply, condition_fn


# ------------------------------------------------------------------------------------------- loop


class _Preemption:
    """SIGTERM sets a flag; the loop saves and exits at the next step boundary."""

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self):
        self._previous = signal.signal(signal.SIGTERM, self._handle)
        return self

    def _handle(self, signum, frame):
        log.warning("SIGTERM received: saving a checkpoint at the end of this step, then exiting")
        self.requested = True

    def any_process(self) -> bool:
        if jax.process_count() == 1:
            return self.requested
        # Every process must take the same branch (the save is collective).
        return bool(np.max(multihost_utils.process_allgather(np.int32(self.requested))))

    def __exit__(self, *exc):
        signal.signal(signal.SIGTERM, self._previous)


def _close_all(closers, quiet: bool) -> None:
    """Call every closer; the first error is raised after all were tried, or, with ``quiet`` (an
    exception is already on its way out), logged instead."""
    first = None
    for close in closers:
        try:
            close()
        except Exception as e:  # noqa: BLE001 -- re-raised below, or logged beside the error in flight
            if quiet:
                log.warning("while stopping after an error: %s: %s", type(e).__name__, e)
            elif first is None:
                first = e
    if first is not None:
        raise first


def _say(message: str) -> None:
    """A line the user should always see (process 0), whatever the logging configuration."""
    if jax.process_index() == 0:
        print(message, flush=True)


def _host_metrics(pending: list[tuple[int, dict]]) -> list[tuple[int, dict]]:
    """The pending steps' metrics as floats, in one device-to-host transfer (the loop's only sync)."""
    values = jax.device_get([m for _, m in pending])
    return [(s, {k: float(v) for k, v in m.items()}) for (s, _), m in zip(pending, values)]


def make_eval_fn(config: dict, loss_fn, mesh, data_fn) -> Callable:
    """Periodic evaluation: the training objective with the EMA params on ``train.eval_batches`` held-out
    batches (fixed keys, so numbers are comparable across evaluations). Returns ``eval_fn(state) -> dict``."""
    tcfg = config["train"]
    replicated = jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec())

    def eval_loss(ema_params, constants, batch, key):
        return loss_fn(ema_params, constants, batch, key)[0]

    compiled = None
    key = jax.random.PRNGKey(int(tcfg["seed"]) + 1)

    def eval_fn(state) -> dict:
        nonlocal compiled
        if compiled is None:
            compiled = jax.jit(eval_loss, out_shardings=replicated)
        it = data_fn(config, "eval")
        losses = [float(compiled(state.ema_params, state.constants, shd.make_global_batch(next(it), mesh),
                                 jax.random.fold_in(key, i))) for i in range(int(tcfg["eval_batches"]))]
        return {"eval/loss_ema": float(np.mean(losses))}

    return eval_fn


def _check_grad_accum(tcfg: dict, mesh) -> None:
    """Each of the ``train.grad_accum`` micro-batches must split evenly over the batch shards."""
    k, batch = int(tcfg.get("grad_accum", 1)), int(tcfg["global_batch"])
    shards = mesh.shape["data"] * mesh.shape["fsdp"]
    if batch % (k * shards):
        raise InvalidInputError(f"train.global_batch={batch} is not divisible by train.grad_accum={k} x the {shards} "
                                f"data x fsdp shards: each micro-batch of global_batch / grad_accum observations "
                                "is split over every shard; change train.global_batch, train.grad_accum or the mesh")


def train(config: dict, workdir: str, *, model: tuple | None = None, teacher: tuple | None = None,
          data_fn: Callable | None = None, devices=None, hooks: Iterable[Callable] = (),
          eval_fn: Callable | None = None) -> dict:
    """Train (or resume) per ``config``, writing checkpoints and metrics under ``workdir``.

    ``model``: optional ``(init_fn, apply_fn, condition_fn or None)`` replacing CDiT-DH (tests use stand-ins).
    ``teacher``: the reflow objective's teacher ``(cfg, variables)`` (:func:`build_world_model`).
    ``data_fn(config, split) -> grain iterator``: optional replacement of ``make_data_iterator``.
    ``devices``: devices for the mesh (default all). ``hooks``: ``hook(step, metrics)`` called after
    each step on every process. ``eval_fn(state) -> dict`` overrides the default EMA eval.
    Returns ``{"status": "done"|"preempted"|"nonfinite", "step": int, "losses": [float, ...] (this call's
    steps), "state": TrainState, "skipped": [non-finite steps skipped]}``.

    One training per workdir at a time: the run holds ``<workdir>/.rae-nwm.lock`` (``locks``) and a
    second one is refused before anything is read, built or written, naming the process that holds it.
    """
    check_train_config(config)
    config = resolve_token_cache(config)  # before the model is built: its token width and grid may come from here
    with _workdir_lock(workdir):
        return _train(config, workdir, model=model, teacher=teacher, data_fn=data_fn, devices=devices, hooks=hooks,
                      eval_fn=eval_fn)


@contextlib.contextmanager
def _workdir_lock(workdir: str):
    """Process 0 holds the workdir's lock; every process learns whether it got it (so a refused
    multi-process run stops on every process, not only on process 0)."""
    with contextlib.ExitStack() as stack:
        refused = None
        if jax.process_index() == 0:
            try:
                stack.enter_context(folder_lock(workdir, "training"))
            except FolderLockedError as e:
                refused = e
        if jax.process_count() > 1:
            held = bool(multihost_utils.broadcast_one_to_all(np.int32(refused is None)))
            if not held:
                raise refused or FolderLockedError(f"{workdir} is in use by another training (process 0 of this run "
                                                   "could not take its lock)")  # fmt: skip
        elif refused is not None:
            raise refused
        yield


def _train(config: dict, workdir: str, *, model, teacher, data_fn, devices, hooks, eval_fn) -> dict:
    config = resolve_epochs(config)
    tcfg, mcfg = config["train"], config["mesh"]
    mesh = shd.make_mesh(mcfg, devices)
    _check_grad_accum(tcfg, mesh)
    init_fn, apply_fn, condition_fn = model or build_world_model(config, teacher)
    optimizer = make_optimizer(tcfg)
    loss_fn = make_world_model_loss(apply_fn, tcfg, condition_fn)
    step_fn = make_train_step(loss_fn, optimizer, tcfg)
    init_key, train_key = jax.random.split(jax.random.PRNGKey(int(tcfg["seed"])))

    def init_state(key):
        return create_train_state(init_fn(key), optimizer)

    abstract = jax.eval_shape(init_state, init_key)
    if jax.process_index() == 0:
        # One checkpoint must fit beside the ones kept (orbax writes the new one, then deletes the oldest).
        state_bytes = sum(x.size * x.dtype.itemsize for x in jax.tree.leaves(abstract))
        check_free(workdir, int(1.2 * state_bytes) + (1 << 20), f"workdir (a checkpoint of this run is "
                   f"{state_bytes / (1 << 20):.1f} MiB)")
    state_sh = shd.train_state_shardings(abstract, mesh, mcfg, optimizer)
    data_fn = data_fn or make_data_iterator
    data_iter = data_fn(config, "train")
    ckpt = Checkpointer(os.path.join(workdir, "checkpoints"), keep=int(tcfg["keep_checkpoints"]),
                        async_save=bool(tcfg["async_checkpointing"]))
    restored = ckpt.restore(shd.with_shardings(abstract, state_sh), data_iter, config=config)
    history = os.path.exists(os.path.join(workdir, "metrics.jsonl"))
    if restored is None:
        state = jax.jit(init_state, out_shardings=state_sh)(init_key)
        start = 0
        if history:
            _say(f"{workdir} holds metrics.jsonl from an earlier run but no checkpoint: starting a new run at "
                 "step 0 (its old records move to metrics.dropped.jsonl)")
    else:
        start, state = restored
        _say(f"resumed from {ckpt.directory}/{start}")

    num_steps = int(tcfg["num_steps"])
    writer = MetricWriter(workdir, tensorboard=bool(tcfg["tensorboard"]), resume_step=start if history else None,
                          wandb=tcfg.get("wandb"), config=config)
    if writer.dropped and restored is not None:
        _say(f"moved {writer.dropped} metrics records after step {start} (written after that checkpoint, about "
             "to be replayed) to metrics.dropped.jsonl")
    losses, status, skipped = [], "done", []
    skip_nonfinite = nonfinite_policy(tcfg) == "skip"
    if start >= num_steps:
        ckpt.close()
        writer.close()
        return {"status": status, "step": start, "losses": losses, "state": state}

    batch = next(data_iter)
    abstract_batch = shd.abstract_global_batch(batch, mesh)
    t0 = time.perf_counter()
    compiled = shd.jit_train_step(step_fn, state_sh, mesh, abstract, abstract_batch)
    log.info("compiled the train step in %.1fs", time.perf_counter() - t0)
    if eval_fn is None and int(tcfg["eval_every"]) > 0:
        eval_fn = make_eval_fn(config, loss_fn, mesh, data_fn)
    train_key = jax.device_put(train_key, jax.sharding.NamedSharding(mesh, jax.sharding.PartitionSpec()))

    log_every, ckpt_every = int(tcfg["log_every"]), int(tcfg["checkpoint_every"])
    eval_every = int(tcfg["eval_every"])
    progress = tqdm(total=num_steps, initial=start, disable=jax.process_index() != 0 or not tcfg["progress"],
                    desc="train", dynamic_ncols=True)
    try:
        with _Preemption() as preemption:
            # Metrics stay on the device until a step needs them on the host (a log, eval or checkpoint
            # step, the last step, a preemption, or per-step hooks), so steps dispatch asynchronously.
            pending: list[tuple[int, dict]] = []
            t_log, steps_since = time.perf_counter(), 0
            for step in range(start + 1, num_steps + 1):
                if step > start + 1:
                    batch = next(data_iter)
                state, metrics = compiled(state, shd.make_global_batch(batch, mesh), train_key)
                pending.append((step, metrics))
                steps_since += 1
                progress.update(1)
                preempted = preemption.any_process()
                is_log = step % log_every == 0 or step == num_steps
                is_eval = eval_fn is not None and eval_every and step % eval_every == 0
                if not (hooks or is_log or is_eval or preempted or step % ckpt_every == 0 or step == num_steps):
                    continue
                host, pending = _host_metrics(pending), []
                if skip_nonfinite:
                    for s, m in host:
                        if not m["finite"]:
                            skipped.append(s)
                            log.warning("step %d: loss=%s grad_norm=%s is not finite; skipped (no update, "
                                        "train.on_nonfinite='skip'); %d skipped so far", s, m["loss"],
                                        m["grad_norm"], len(skipped))  # fmt: skip
                    bad = None
                else:
                    bad = next(((s, m) for s, m in host if not m["finite"]), None)
                for s, m in host if bad is None else host[: [s for s, _ in host].index(bad[0])]:
                    losses.append(m["loss"])
                    for hook in hooks:
                        hook(s, {k: v for k, v in m.items() if k != "finite"})
                if bad is not None:
                    bad_step, m = bad
                    ckpt.wait()
                    good = ckpt.all_steps()
                    where = (f"checkpoint {ckpt.directory}/{good[-1]} is the last good state" if good else
                             "no checkpoint was written yet")
                    log.error("step %d: loss=%s grad_norm=%s is not finite; stopping (%s). Look for NaN or inf in "
                              "the data (e.g. the token cache) before resuming.", bad_step, m["loss"], m["grad_norm"],
                              where)  # fmt: skip
                    writer.write(bad_step, {k: v for k, v in m.items() if k != "finite"})
                    status = "nonfinite"
                    break
                preempted = preempted or preemption.any_process()  # a hook may have been the signal's source
                m = {k: v for k, v in host[-1][1].items() if k != "finite"}
                if skipped:
                    m["nonfinite_skipped"] = len(skipped)  # so far in this call
                if is_log:
                    now = time.perf_counter()
                    m["observations_per_s"] = steps_since * int(tcfg["global_batch"]) / (now - t_log)
                    t_log, steps_since = now, 0
                    progress.set_postfix(loss=f"{m['loss']:.4f}")
                    writer.write(step, m)
                if is_eval:
                    writer.write(step, eval_fn(state))
                if preempted or step % ckpt_every == 0 or step == num_steps:
                    ckpt.save(step, state, data_iter, config, force=preempted)
                if preempted:
                    status = "preempted"
                    break
    finally:
        # Also on an exception: a pending async save is a good state, let it land. On an exception,
        # a failure to close (the same full disk, say) must not hide the error that stopped the run.
        progress.close()
        _close_all((ckpt.close, writer.close), quiet=sys.exc_info()[1] is not None)
    if skipped:
        _say(f"{len(skipped)} non-finite steps were skipped (no update; train.on_nonfinite='skip'): {skipped[:10]}"
             + (" ..." if len(skipped) > 10 else ""))
    return {"status": status, "step": int(jax.device_get(state.step)), "losses": losses, "state": state,
            "skipped": skipped}
