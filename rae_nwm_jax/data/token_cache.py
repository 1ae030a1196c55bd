"""Encode every frame once; train and evaluate from stored tokens, never JPEGs.

Layout::

    <cache>/index.json                  encoder identity, image size, dtype, token shape [L, D],
                                        and {dataset: {trajectory: number of frames}} done so far
    <cache>/<dataset>/<traj>.npy        [T, L, D] tokens of frames 0..T-1 (memory-mapped on read)
    <cache>/<dataset>/<traj>.done       completion marker, written after the .npy is complete

Dtypes: ``bfloat16`` (stored as its uint16 bit pattern, since ``.npy`` cannot name it; read back
as ``ml_dtypes.bfloat16``), ``float16`` or ``float32``. Caching is resumable: a trajectory without
a marker is redone from scratch; one with a marker is checked (its ``.npy`` opens, holds the indexed
frames of the cache's token shape and dtype, and every token is finite: one full read of the cache
per run) and re-encoded if not, counted in ``CacheLog.redone``. The encoder is known by content (the
digests of its config, weights and statistics), not by its folder. Frames reach ``encode_fn``
exactly as in the image pipeline (``nwm_format.load_frame`` -> ``[-1, 1]`` -> ``x * 0.5 + 0.5``).
"""

from __future__ import annotations

import collections
import hashlib
import json
import logging
import os
from pathlib import Path
from typing import Callable, Sequence

import ml_dtypes
import numpy as np
from tqdm import tqdm

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.bad_input import BadInputLog, DataError
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

INDEX = "index.json"
DTYPES = {"bfloat16": np.uint16, "float16": np.float16, "float32": np.float32}
_CHECK_BYTES = 1 << 26  # tokens read per finiteness check of a cached file
# What each digest of encoder_identity covers, for the message refusing another encoder's cache.
_IDENTITY_FIELDS = {"config_sha256": "its config.json", "weights_sha256": "its weights",
                    "stats_sha256": "its latent statistics"}

_log = logging.getLogger(__name__)


def encoder_identity(encoder_dir, stats=None) -> dict:
    """Identity of an encoder for the index: sha256 digests of its config.json, of its weights (every
    other file under the folder, by relative path) and of its stats, and the folder path, which is
    recorded to name it but not compared (:func:`encoder_difference`).

    ``stats``: the RAE latent statistics file used (default: the folder's ``stats.npz``, if any).
    """
    d = Path(encoder_dir)

    def digest(path):
        return hashlib.sha256(Path(path).read_bytes()).hexdigest() if path and Path(path).is_file() else None

    weights = hashlib.sha256()
    for f in sorted(p for p in d.rglob("*") if p.is_file() and p.name not in ("config.json", "stats.npz")):
        weights.update(str(f.relative_to(d)).encode() + b"\0")
        with open(f, "rb") as fh:
            for chunk in iter(lambda: fh.read(1 << 24), b""):
                weights.update(chunk)
    stats = stats if stats is not None else d / "stats.npz"
    return {"path": str(d.resolve()), "config_sha256": digest(d / "config.json"), "weights_sha256": weights.hexdigest(),
            "stats_sha256": digest(stats)}


def encoder_difference(saved, want) -> str | None:
    """Why the encoder identity ``want`` is not the cache's ``saved`` one (the first field that differs,
    with both folders), or None when they are the same encoder.

    Identity is by content: every field but ``path`` must agree, so the same encoder copied or moved
    elsewhere resumes the cache. A cache indexed before the weights digest existed carries no
    ``weights_sha256``; there the folder path stands in for the weights, as it did then.
    """
    if not isinstance(saved, dict) or not isinstance(want, dict):
        return None if saved == want else f"the encoder differs: cache built with {saved!r}, this one {want!r}"
    keys = [k for k in want if k != "path" and (k in saved or k != "weights_sha256")]
    if "weights_sha256" not in saved and "weights_sha256" in want:
        keys.append("path")
    for key in keys:
        if saved.get(key) != want.get(key):
            what = f" ({_IDENTITY_FIELDS[key]})" if key in _IDENTITY_FIELDS else ""
            if not (saved.get("path") or want.get("path")):
                where = f"cache: {saved.get(key)!r}, now: {want.get(key)!r}"
            elif saved.get("path") == want.get("path"):
                where = f"the encoder folder {want['path']} has changed since the cache was built"
            else:
                where = f"cache built from {saved.get('path')}, this encoder {want.get('path')}"
            return f"{key} differs{what}: {where}"
    return None


class CacheLog(BadInputLog):
    """The ``BadInputLog`` of a ``cache_tokens`` run, plus the finished trajectories it re-encoded because
    their cached tokens were unusable: ``redone`` counts them by reason (``unreadable_tokens``,
    ``wrong_shape``, ``nonfinite_tokens``), ``redone_examples`` names up to 5 files per reason."""

    def __init__(self, policy="error"):
        super().__init__(policy)
        self.redone: collections.Counter[str] = collections.Counter()
        self.redone_examples: dict[str, list[str]] = collections.defaultdict(list)

    def redo(self, reason: str, message: str) -> None:
        self.redone[reason] += 1
        if len(self.redone_examples[reason]) < 5:
            self.redone_examples[reason].append(message)
        _log.warning("re-encoding (%s): %s", reason, message)

    def redone_report(self) -> str:
        """One line: how many finished trajectories were re-encoded and why; "" when none was."""
        if not self.redone:
            return ""
        return (f"re-encoded {sum(self.redone.values())} finished trajectories whose cached tokens were unusable: "
                + "; ".join(f"{n} x {why}, e.g. {', '.join(self.redone_examples[why])}"
                            for why, n in sorted(self.redone.items())))


def _write_json(path: Path, obj) -> None:
    tmp = path.with_suffix(".json.tmp")
    tmp.write_text(json.dumps(obj, indent=1, sort_keys=True))
    os.replace(tmp, path)


def _to_storage(tokens: np.ndarray, dtype: str) -> np.ndarray:
    if dtype == "bfloat16":
        return np.asarray(tokens, np.float32).astype(ml_dtypes.bfloat16).view(np.uint16)
    return np.asarray(tokens).astype(DTYPES[dtype])


def _from_storage(stored: np.ndarray, dtype: str) -> np.ndarray:
    return stored.view(ml_dtypes.bfloat16) if dtype == "bfloat16" else stored


def _datasets_under(data_root: Path) -> list[str]:
    return sorted(p.name for p in data_root.iterdir()
                  if p.is_dir() and p.name != nwm_format.SPLITS_DIR and nwm_format.list_trajectories(data_root, p.name))


def cache_tokens(
    data_root,
    out,
    encode_fn: Callable[[np.ndarray], np.ndarray],
    *,
    encoder_id: dict,
    datasets: Sequence[str] | None = None,
    image_size: int = nwm_format.IMAGE_SIZE,
    dtype: str = "float32",
    batch_size: int = 32,
    policy: str = "error",
    progress: bool = True,
) -> CacheLog:
    """Encode every frame of every trajectory under ``data_root`` into the cache at ``out``.

    The index records whether the tokens are RAE-normalized: ``encoder_id["stats_sha256"]`` (as
    ``encoder_identity`` gives it) set means normalized, None means raw tokens.

    Args:
      encode_fn: ``images float32 [B, S, S, 3] in [0, 1] -> tokens [B, L, D]``; always called
        with ``B = batch_size`` (the last batch is padded) so a jitted encoder compiles once.
      encoder_id: JSON-able identity of the encoder (``encoder_identity``); resuming into a cache
        built with another encoder (:func:`encoder_difference`), image size or dtype is refused.
      datasets: dataset folders to cache (default: every folder holding trajectories).
      policy: "error" or "skip" for defective trajectories (``errors``); skipped ones are left out
        of the cache and counted in the returned log.
    Returns: the ``CacheLog`` of what was skipped and what was re-encoded.
    """
    if dtype not in DTYPES:
        raise InvalidInputError(f"token dtype must be one of {sorted(DTYPES)}, got {dtype!r}")
    data_root, out = Path(data_root), Path(out)
    out.mkdir(parents=True, exist_ok=True)
    log = CacheLog(policy)
    meta = {"encoder": encoder_id, "image_size": image_size, "dtype": dtype}
    if "stats_sha256" in encoder_id:
        meta["normalized"] = encoder_id["stats_sha256"] is not None
    index_path = out / INDEX
    index = json.loads(index_path.read_text()) if index_path.is_file() else {**meta, "datasets": {}}
    index.setdefault("normalized", meta.get("normalized"))  # caches from before the field: the stats digest decides
    for key, want in meta.items():
        if key == "encoder":
            why = encoder_difference(index.get(key), want)
            if why is not None:
                raise InvalidInputError(f"{index_path} was built by another encoder: {why}; use a new --out "
                                        "directory or delete this cache")
        elif index.get(key) != want:
            raise InvalidInputError(
                f"{index_path} was built with {key}={index.get(key)!r}, not {want!r}; "
                "use a new --out directory or delete this cache"
            )
    names = list(datasets) if datasets is not None else _datasets_under(data_root)
    todo = []
    for ds in names:
        for folder in sorted(p for p in (data_root / ds).iterdir() if p.is_dir()):
            if not (folder / nwm_format.TRAJ_DATA).is_file():
                if any(folder.glob("*.jpg")):  # frames without poses: a trajectory that cannot be used
                    log.handle(DataError("missing_traj_data", folder / nwm_format.TRAJ_DATA, "traj_data.pkl is missing"))
                continue
            name = folder.name
            if (out / ds / f"{name}.done").is_file():
                npy = out / ds / f"{name}.npy"
                why = _unusable(npy, index, ds, name, dtype)
                if why is None:
                    continue
                log.redo(why[0], f"{npy}: {why[1]}")
            try:
                todo.append(nwm_format.load_trajectory(data_root, ds, name))
            except DataError as e:
                log.handle(e)
    bar = tqdm(total=sum(len(tr) for tr in todo), unit="frame", desc="cache-tokens", disable=not progress)
    for traj in todo:
        try:
            n = _cache_trajectory(traj, out, encode_fn, index, image_size, dtype, batch_size, bar)
        except DataError as e:
            log.handle(e)
            continue
        index["datasets"].setdefault(traj.dataset, {})[traj.name] = n
        _write_json(index_path, index)
    bar.close()
    _write_json(index_path, index)
    return log


def _unusable(path: Path, index: dict, dataset: str, name: str, dtype: str) -> tuple[str, str] | None:
    """Why a marked trajectory's ``.npy`` must be re-encoded, as ``(reason, message)`` (``CacheLog``), or
    None when it is whole: it opens, holds the indexed number of frames of the cache's token shape and
    dtype, and every token is finite (read in chunks of about ``_CHECK_BYTES``)."""
    try:
        arr = np.load(path, mmap_mode="r")
    except (ValueError, OSError) as e:
        return "unreadable_tokens", f"does not open ({type(e).__name__}: {e})"
    n = index.get("datasets", {}).get(dataset, {}).get(name)
    want = (n, *index.get("token_shape", arr.shape[1:]))
    if arr.shape != want or arr.dtype != DTYPES[dtype]:
        return "wrong_shape", f"holds {arr.dtype} {list(arr.shape)}, the cache's index says {dtype} {list(want)}"
    step = max(1, _CHECK_BYTES // max(1, arr[:1].nbytes))
    for start in range(0, len(arr), step):
        chunk = np.asarray(_from_storage(arr[start:start + step], dtype), np.float32)
        bad = ~np.isfinite(chunk).all(axis=tuple(range(1, chunk.ndim)))
        if bad.any():
            return "nonfinite_tokens", f"NaN/inf tokens from frame {start + int(np.argmax(bad))}"
    return None


def _cache_trajectory(traj, out, encode_fn, index, image_size, dtype, batch_size, bar) -> int:
    """Encode one trajectory to ``<out>/<dataset>/<traj>.npy`` then mark it done; returns T."""
    d = out / traj.dataset
    d.mkdir(exist_ok=True)
    partial = d / f"{traj.name}.npy.partial"
    arr = None
    try:
        for start in range(0, len(traj), batch_size):
            times = range(start, min(start + batch_size, len(traj)))
            frames = np.stack([nwm_format.load_frame(traj.frame_path(t), image_size) for t in times])
            images = nwm_format.to_encoder_range(nwm_format.to_model_range(frames))
            pad = batch_size - len(images)
            if pad:
                images = np.concatenate([images, np.zeros((pad, *images.shape[1:]), images.dtype)])
            tokens = np.asarray(encode_fn(images))[: len(times)]
            if tokens.ndim != 3:
                raise InvalidInputError(f"encode_fn must return tokens [B, L, D], got shape {tokens.shape}")
            if not np.isfinite(tokens).all():
                bad = [t for t, ok in zip(times, np.isfinite(tokens).all(axis=(1, 2))) if not ok]
                raise DataError("nonfinite_tokens", traj.frame_path(bad[0]),
                                f"the encoder returned NaN/inf tokens for frames {bad}")
            shape = list(tokens.shape[1:])
            if index.setdefault("token_shape", shape) != shape:
                raise InvalidInputError(f"encode_fn returned tokens [B, {shape}] but the cache holds {index['token_shape']}")
            if arr is None:
                arr = np.lib.format.open_memmap(partial, mode="w+", dtype=DTYPES[dtype], shape=(len(traj), *shape))
            arr[start:start + len(times)] = _to_storage(tokens, dtype)
            bar.update(len(times))
        arr.flush()
        del arr
        os.replace(partial, d / f"{traj.name}.npy")
        (d / f"{traj.name}.done").write_text(f"{len(traj)}\n")
    finally:
        if partial.exists():  # interrupted or failed: nothing half-written survives
            partial.unlink()
    return len(traj)


class TokenCache:
    """Reads a finished (or partial) cache; a ``pipeline.FrameStore`` of ``[n, L, D]`` tokens.

    ``out_dtype``: the dtype ``frames`` returns (default float32; None keeps the stored dtype).
    Memory maps open lazily per process, so the object pickles cheaply into grain workers.
    """

    def __init__(self, root, out_dtype=np.float32):
        self.root = Path(root)
        index_path = self.root / INDEX
        if not index_path.is_file():
            raise InputFileNotFoundError(f"{index_path} is missing: build the cache with `rae-nwm cache-tokens`")
        self.index = json.loads(index_path.read_text())
        self.dtype = self.index["dtype"]
        self.out_dtype = out_dtype
        self._maps: dict[tuple[str, str], np.ndarray] = {}

    def __getstate__(self):
        return {**self.__dict__, "_maps": {}}

    @property
    def normalized(self) -> bool | None:
        """Whether the tokens are RAE-normalized (None: the index does not say, e.g. a test encoder)."""
        if "normalized" in self.index:  # null: built without a statistics digest (e.g. a test encoder), unknown
            return None if self.index["normalized"] is None else bool(self.index["normalized"])
        stats = self.index.get("encoder", {}).get("stats_sha256", ...)
        return None if stats is ... else stats is not None

    @property
    def encoder(self) -> dict | None:
        """The identity of the encoder the tokens came from (:func:`encoder_identity`), as indexed."""
        return self.index.get("encoder")

    @property
    def token_shape(self) -> tuple[int, int]:
        return tuple(self.index["token_shape"])

    def check(self, traj: nwm_format.Trajectory) -> None:
        """Raise ``DataError("missing_tokens")`` unless ``traj`` is fully cached with matching length."""
        n = self.index["datasets"].get(traj.dataset, {}).get(traj.name)
        path = self.root / traj.dataset / f"{traj.name}.npy"
        if n is None or not (self.root / traj.dataset / f"{traj.name}.done").is_file():
            raise DataError("missing_tokens", path, "trajectory is not in the token cache; run cache-tokens again")
        if n != len(traj):
            raise DataError("missing_tokens", path, f"cache holds {n} frames but the trajectory has {len(traj)}")

    def tokens(self, dataset: str, name: str) -> np.ndarray:
        """All tokens ``[T, L, D]`` of one trajectory (memory-mapped, stored dtype)."""
        key = (dataset, name)
        if key not in self._maps:
            path = self.root / dataset / f"{name}.npy"
            if not path.is_file():
                raise DataError("missing_tokens", path, "token file is missing; run cache-tokens again")
            try:
                self._maps[key] = _from_storage(np.load(path, mmap_mode="r"), self.dtype)
            except (ValueError, OSError) as e:
                raise DataError("corrupt_tokens", path, f"token file is unreadable or truncated ({e}); run "
                                "cache-tokens again to re-encode it") from None
        return self._maps[key]

    def frames(self, traj, times) -> np.ndarray:
        out = np.asarray(self.tokens(traj.dataset, traj.name)[np.asarray(times)])
        if self.out_dtype is not None:
            out = out.astype(self.out_dtype)
        # One conversion per read: the check looks at the returned array (float32 by default).
        if not np.isfinite(out if self.out_dtype is not None else out.astype(np.float32)).all():
            raise DataError("nonfinite_tokens", self.root / traj.dataset / f"{traj.name}.npy",
                            f"frames {list(np.asarray(times).ravel())} hold NaN/inf tokens; run cache-tokens again, "
                            "which re-encodes it")
        return out
