"""The one trajectory record every token-space evaluation reads (prediction, planning, the probe).

A :class:`Trajectory` is a logged trajectory with its tokens: ``tokens [T, L, D]`` (channels-last;
may be a memory map of a token cache), ``positions [T, 2]`` in metres, ``yaws [T]`` in radians,
the dataset's ``spacing`` (``metric_waypoint_spacing``, m) and, when known, the folder of its
frames ``{t}.jpg``. :func:`load_trajectories` builds them from an NWM-format data root, with the
tokens from a token cache (``rae-nwm cache-tokens``) or encoded on the fly.
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Callable

import numpy as np

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.bad_input import DataError
from rae_nwm_jax.errors import InvalidInputError

EncodeFn = Callable[[np.ndarray], np.ndarray]  # images [B, H, W, 3] in [0, 1] -> tokens [B, L, D]


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One logged trajectory with its tokens (see the module docstring for the units)."""

    name: str
    tokens: np.ndarray
    positions: np.ndarray
    yaws: np.ndarray
    spacing: float = 1.0
    frames_dir: Path | None = None

    def __post_init__(self):
        n = len(self.yaws)
        if len(self.tokens) != n or len(self.positions) != n:
            raise InvalidInputError(f"trajectory {self.name!r}: {len(self.tokens)} token frames, "
                                    f"{len(self.positions)} positions and {n} yaws; they must match")

    def __len__(self) -> int:
        return len(self.yaws)


def load_trajectories(data_root, dataset: str, split: str = "test", *, cache=None,
                      encode_fn: EncodeFn | None = None, image_size: int = nwm_format.IMAGE_SIZE,
                      split_root=None, spacing: float | None = None, dtype=np.float32,
                      batch_size: int = 16, max_trajectories: int | None = None) -> list[Trajectory]:
    """The ``split`` trajectories of ``dataset``, with tokens from ``cache`` or ``encode_fn``.

    Poses always come from ``data_root`` (``traj_data.pkl``); tokens from the token cache folder
    ``cache`` when given (a trajectory missing from it is an error naming it), else every frame is
    encoded with ``encode_fn`` exactly as the cache would (``load_frame`` -> [0, 1]). ``dtype``:
    the tokens' dtype in memory (float32, checked finite); ``None`` keeps a cache's memory maps in
    their stored dtype (for large splits read a batch at a time, as the probe does). ``spacing``
    overrides the dataset's ``metric_waypoint_spacing``.
    """
    from rae_nwm_jax.data.token_cache import TokenCache

    if cache is None and encode_fn is None:
        raise InvalidInputError("load_trajectories needs a token cache (cache=) or an encoder (encode_fn=)")
    store = TokenCache(cache, out_dtype=None) if cache is not None else None
    spacing = nwm_format.spacing_for(dataset, spacing)
    trajs = nwm_format.load_split(data_root, dataset, split, split_root=split_root)
    if not trajs:
        raise InvalidInputError(f"no {split} trajectories for dataset {dataset!r} under {data_root}")
    out = []
    for tr in trajs[:max_trajectories]:
        if store is not None:
            store.check(tr)
            tokens = store.tokens(dataset, tr.name)
            source = store.root / dataset / f"{tr.name}.npy"
        else:
            chunks = []
            for s in range(0, len(tr), batch_size):
                frames = np.stack([nwm_format.load_frame(tr.frame_path(t), image_size)
                                   for t in range(s, min(s + batch_size, len(tr)))])
                chunks.append(np.asarray(encode_fn(frames.astype(np.float32) / 255.0)))
            tokens, source = np.concatenate(chunks), tr.path
        if dtype is not None:
            tokens = np.asarray(tokens, dtype)
            if not np.isfinite(tokens).all():
                raise DataError("nonfinite_tokens", source, "the trajectory's tokens hold NaN/inf; re-encode it")
        out.append(Trajectory(tr.name, tokens, tr.positions, tr.yaws, spacing, tr.path))
    return out
