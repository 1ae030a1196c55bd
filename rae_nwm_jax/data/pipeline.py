"""Training / evaluation samples through grain (docs/protocol.md#training-samples).

One *record* is an observation ``(trajectory, t)`` with ``t`` in ``[context-1, T-max_horizon-1]``
(``[3, T-65]`` for the reference). One *sample* is the record plus ``goals_per_obs`` goal offsets
``k`` drawn uniformly from ``[max(-H, -t), min(H, T-t-1)] \\ {0}`` (past goals allowed), all sharing
the context frames ``t-context+1 .. t``. Sample dict (numpy)::

    context    [C, L, D] tokens (token cache) or [C, H, W, 3] images in [-1, 1] (JPEGs)
    goals      [G, L, D] or [G, H, W, 3]
    actions    [G, 3]    goal pose in frame t, normalized (``actions.goal_actions``)
    rel_t      [G]       k / 128
    offsets    [G] int32 k;  dataset [] int32 index into the dataset list;  traj [] int32;  t [] int32

The stream is a pure function of ``(global index, seed)``: index ``i`` belongs to epoch
``i // epoch_len``; within an epoch each dataset contributes the smallest dataset's number of
records (balanced mixing), drawn and shuffled by a permutation seeded with ``(seed, epoch)``; the
goals of index ``i`` come from ``np.random.default_rng((seed, i))``. Hosts take indices
``process_index::process_count`` of the same stream, so resuming from an iterator's
``get_state()`` replays exactly the batches an uninterrupted run yields.
"""

from __future__ import annotations

import dataclasses
import sys
from typing import Protocol, Sequence

import grain
import numpy as np

from rae_nwm_jax.data import actions as actions_lib
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data import token_cache as token_cache_lib
from rae_nwm_jax.data.bad_input import BadInputLog, DataError
from rae_nwm_jax.errors import InvalidInputError


@dataclasses.dataclass(frozen=True)
class SamplingConfig:
    """The reference's sampling constants; shrink ``max_horizon`` for tiny test data."""

    context: int = 4
    goals_per_obs: int = 4
    max_horizon: int = 64
    image_size: int = nwm_format.IMAGE_SIZE

    @property
    def min_length(self) -> int:
        """Shortest trajectory with at least one record: context + max horizon frames."""
        return self.context + self.max_horizon


class FrameStore(Protocol):
    """Where frames come from: ``frames(traj, times [n]) -> [n, ...]`` (images or tokens)."""

    def frames(self, traj: nwm_format.Trajectory, times: np.ndarray) -> np.ndarray: ...


class JpegFrames:
    """Frames decoded from the trajectory's JPEGs: float32 ``[n, S, S, 3]`` in ``[-1, 1]``."""

    def __init__(self, image_size: int = nwm_format.IMAGE_SIZE):
        self.image_size = image_size

    def frames(self, traj, times):
        return nwm_format.to_model_range(
            np.stack([nwm_format.load_frame(traj.frame_path(int(t)), self.image_size) for t in times])
        )


@dataclasses.dataclass
class NavigationSource:
    """Trajectories of several datasets, their records, and where their frames come from.

    ``records[d]`` is ``[N_d, 2]`` int64 rows ``(trajectory index in trajs[d], t)``. ``skipped[d]``:
    dataset ``d``'s trajectories left out while indexing, by defect kind (``too_short``,
    ``missing_tokens``, ...), under the "skip" policy.
    """

    names: list[str]
    trajs: list[list[nwm_format.Trajectory]]
    spacings: list[float]
    store: FrameStore
    cfg: SamplingConfig
    log: BadInputLog
    skipped: list[dict[str, int]] = dataclasses.field(default_factory=list)
    records: list[np.ndarray] = dataclasses.field(init=False)

    def __post_init__(self):
        c, h = self.cfg.context, self.cfg.max_horizon
        self.records = []
        for d, trajs in enumerate(self.trajs):
            rows = [np.stack(np.broadcast_arrays(i, np.arange(c - 1, len(tr) - h)), axis=1)
                    for i, tr in enumerate(trajs)]
            if not rows:
                raise InvalidInputError(
                    f"dataset {self.names[d]!r} has no usable trajectory "
                    f"(each needs >= {self.cfg.min_length} frames){self._skips()}"
                )
            self.records.append(np.concatenate(rows).astype(np.int64))

    def _skips(self) -> str:
        return f"; skipped: {self.log.report()}" if self.log.total else ""

    def summary(self, split: str) -> str:
        """What this source reads, per dataset: trajectories used and skipped (how many, why) and the
        samples (observations) they hold; then one epoch of the balanced mixture."""
        c, h = self.cfg.context, self.cfg.max_horizon
        n = len(self.names)
        lines = [f"{split} data, {n} dataset{'s' if n != 1 else ''} (a trajectory of T >= {c + h} frames, context {c} + max "
                 f"horizon {h}, gives T - {c + h - 1} samples, i.e. observations):"]
        for d, name in enumerate(self.names):
            skips = self.skipped[d] if d < len(self.skipped) else {}
            why = ", ".join(f"{n} {kind}" for kind, n in sorted(skips.items()))
            lines.append(f"  {name}: {len(self.trajs[d])} trajectories used, {sum(skips.values())} skipped"
                         + (f" ({why})" if why else "") + f"; {len(self.records[d])} samples (observations); "
                         f"spacing {self.spacings[d]} m")
        lines.append(f"  one epoch of the balanced mixture: {epoch_length(self)} samples (the smallest dataset's "
                     f"{min(len(r) for r in self.records)} from each)")
        return "\n".join(lines)


def open_source(
    data_root,
    datasets: Sequence[str],
    split: str,
    *,
    cfg: SamplingConfig = SamplingConfig(),
    split_root=None,
    token_cache=None,
    spacings: dict[str, float] | None = None,
    policy: str = "error",
) -> NavigationSource:
    """Index ``datasets`` of ``split`` under ``data_root``; frames from ``token_cache`` when given.

    ``split_root``: where ``<dataset>/<split>/traj_names.txt`` live (default
    ``nwm_format.default_split_root``). ``token_cache``: a ``token_cache.TokenCache`` (or its
    directory); trajectories missing from it are bad input (kind ``missing_tokens``).
    ``spacings``: ``metric_waypoint_spacing`` overrides per dataset (metres, finite and > 0). ``policy``:
    "error" or "skip" (``errors``); skips while indexing and while reading frames are counted in ``source.log``.
    """
    spacings = spacings or {}
    if not isinstance(spacings, dict):
        raise InvalidInputError(f"data.spacings must map dataset names to metres, e.g. {{'mybot': 0.25}}; "
                                f"got {spacings!r}")
    spacing_list = [nwm_format.spacing_for(n, spacings.get(n), what=f"data.spacings[{n!r}]")
                    for n in datasets]  # fail before indexing
    log = BadInputLog(policy)
    store: FrameStore
    if token_cache is None:
        store = JpegFrames(cfg.image_size)
    else:
        store = token_cache if isinstance(token_cache, token_cache_lib.TokenCache) \
            else token_cache_lib.TokenCache(token_cache)
        if store.index["image_size"] != cfg.image_size:
            size = store.index["image_size"]
            raise InvalidInputError(
                f"token cache {store.root} was encoded from {size} px frames (cache-tokens --image-size {size}) but "
                f"data.image_size is {cfg.image_size}: set --set data.image_size={size}, or rebuild the cache with "
                f"cache-tokens --image-size {cfg.image_size} into a new --out"
            )
    all_trajs, skipped = [], []
    for name in datasets:
        before = dict(log.counts)
        trajs = nwm_format.load_split(
            data_root, name, split, split_root=split_root, min_length=cfg.min_length, log=log
        )
        if token_cache is not None:
            kept = []
            for tr in trajs:
                try:
                    store.check(tr)
                    kept.append(tr)
                except DataError as e:
                    log.handle(e)
            trajs = kept
        all_trajs.append(trajs)
        skipped.append({k: n - before.get(k, 0) for k, n in log.counts.items() if n > before.get(k, 0)})
    return NavigationSource(list(datasets), all_trajs, spacing_list, store, cfg, log, skipped)


def goal_offsets(rng: np.random.Generator, t: int, length: int, count: int, max_horizon: int) -> np.ndarray:
    """``count`` offsets uniform on ``[max(-H, -t), min(H, T-t-1)]`` without 0: int ``[count]``
    (docs/protocol.md#training-samples).

    Drawn without replacement, as the authors' dataset does (``np.random.choice(allowed, replace=False)``),
    unless fewer offsets than ``count`` are allowed.
    """
    lo, hi = max(-max_horizon, -t), min(max_horizon, length - t - 1)
    u = rng.choice(hi - lo, size=count, replace=count > hi - lo) + lo  # hi - lo values; shift past 0
    return (u + (u >= 0)).astype(np.int64)


def make_sample(source: NavigationSource, index: int, dataset: int, row: int, seed: int) -> dict | None:
    """The sample at stream ``index`` for record ``row`` of ``dataset`` (module docstring), or None if skipped."""
    cfg = source.cfg
    traj_i, t = (int(v) for v in source.records[dataset][row])
    traj = source.trajs[dataset][traj_i]
    k = goal_offsets(np.random.default_rng((seed, index)), t, len(traj), cfg.goals_per_obs, cfg.max_horizon)
    times = np.concatenate([np.arange(t - cfg.context + 1, t + 1), t + k])
    try:
        frames = source.store.frames(traj, times)
    except DataError as e:
        source.log.handle(e)
        return None
    return {
        "context": frames[: cfg.context],
        "goals": frames[cfg.context:],
        "actions": actions_lib.goal_actions(traj.positions, traj.yaws, t, t + k, source.spacings[dataset]),
        "rel_t": actions_lib.rel_time(k),
        "offsets": k.astype(np.int32),
        "dataset": np.int32(dataset),
        "traj": np.int32(traj_i),
        "t": np.int32(t),
    }


class MixedRecords(grain.MapDataset):
    """Stream index -> ``(index, dataset, row)``: epochs of balanced or concatenated records.

    ``balanced``: each epoch takes ``min_d N_d`` records from every dataset (a fresh random subset
    per epoch when shuffling); otherwise every record of every dataset once per epoch.
    ``shuffle``: permute within each epoch with a permutation seeded by ``(seed, epoch)``.
    """

    def __init__(self, sizes: Sequence[int], *, seed: int, shuffle: bool, balanced: bool,
                 num_epochs: int | None):
        super().__init__()
        self._sizes = np.asarray(sizes, np.int64)
        self._seed, self._shuffle, self._balanced = seed, shuffle, balanced
        self._take = np.full_like(self._sizes, self._sizes.min()) if balanced else self._sizes
        self._starts = np.concatenate([[0], np.cumsum(self._take)])
        self.epoch_len = int(self._starts[-1])
        self._num_epochs = num_epochs if num_epochs is not None else sys.maxsize // self.epoch_len
        self._cached: tuple[int, list[np.ndarray] | None, np.ndarray | None] = (-1, None, None)

    def __len__(self) -> int:
        return self._num_epochs * self.epoch_len

    def __str__(self) -> str:
        return f"MixedRecords(sizes={self._sizes.tolist()}, balanced={self._balanced})"

    def _epoch(self, epoch: int):
        cached_epoch, rows, order = self._cached
        if cached_epoch != epoch:
            rng = np.random.default_rng((self._seed, epoch))
            if self._shuffle:
                rows = [rng.permutation(n)[:m] for n, m in zip(self._sizes, self._take)]
                order = rng.permutation(self.epoch_len)
            else:
                rows, order = [np.arange(m) for m in self._take], None
            self._cached = (epoch, rows, order)
        return rows, order

    def __getitem__(self, index):
        if isinstance(index, slice):
            return self.slice(index)
        epoch, pos = divmod(int(index), self.epoch_len)
        rows, order = self._epoch(epoch)
        if order is not None:
            pos = int(order[pos])
        d = int(np.searchsorted(self._starts, pos, side="right") - 1)
        return int(index), d, int(rows[d][pos - self._starts[d]])


def epoch_length(source: NavigationSource, balanced: bool = True) -> int:
    """Samples in one epoch of the mixed stream (balanced: datasets x the smallest dataset's records)."""
    return MixedRecords([len(r) for r in source.records], seed=0, shuffle=False, balanced=balanced,
                        num_epochs=1).epoch_len


def make_dataset(
    source: NavigationSource,
    *,
    seed: int,
    shuffle: bool = True,
    balanced: bool = True,
    num_epochs: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
) -> grain.MapDataset:
    """The sample stream (random access) of this host's shard; defaults shard by ``jax.process_index()``."""
    if shard_index is None or shard_count is None:
        import jax

        shard_index, shard_count = jax.process_index(), jax.process_count()
    mixed = MixedRecords([len(r) for r in source.records], seed=seed, shuffle=shuffle,
                         balanced=balanced, num_epochs=num_epochs)
    return mixed[shard_index::shard_count].map(lambda rec: make_sample(source, *rec, seed))


def make_iterator(
    source: NavigationSource,
    batch_size: int,
    *,
    seed: int,
    shuffle: bool = True,
    balanced: bool = True,
    num_epochs: int | None = None,
    shard_index: int | None = None,
    shard_count: int | None = None,
    num_threads: int = 0,
    prefetch: int = 0,
    num_workers: int = 0,
):
    """A checkpointable iterator of per-host batches (dicts of ``[batch_size, ...]`` numpy arrays).

    ``batch_size`` is per host. Skipped samples (policy "skip") are dropped and the batch filled
    from the following indices. ``num_threads``/``prefetch``: grain read threads and buffer;
    ``num_workers > 0`` adds grain multiprocessing workers. ``it.get_state()`` /
    ``it.set_state(state)`` save and restore the exact position.
    """
    ds = make_dataset(source, seed=seed, shuffle=shuffle, balanced=balanced, num_epochs=num_epochs,
                      shard_index=shard_index, shard_count=shard_count)
    it_ds = ds.to_iter_dataset(grain.ReadOptions(num_threads=num_threads, prefetch_buffer_size=prefetch))
    it_ds = it_ds.batch(batch_size, drop_remainder=True)
    if num_workers > 0:
        from absl import flags

        if not flags.FLAGS.is_parsed():  # grain's workers read absl flags; outside an absl app use defaults
            flags.FLAGS.mark_as_parsed()
        it_ds = it_ds.mp_prefetch(grain.MultiprocessingOptions(num_workers=num_workers))
    return iter(it_ds)
