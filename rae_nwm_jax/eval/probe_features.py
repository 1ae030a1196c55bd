"""What the linear dynamics probe reads per frame (docs/protocol.md#linear-probe).

``tokens``: the RAE token cache (``rae-nwm cache-tokens``), ``[L, D]`` per frame.
``cls``: the DINOv2 CLS token, ``[1, D]`` per frame, as the authors' ``dinov2_cls`` encoder: the
frame as the world model sees it (4:3 centre crop, 224x224), ImageNet-normalized, the final
LayerNorm (with its affine) of the CLS row (``x_norm_clstoken``), from a user-given converted
encoder folder (the paper's is DINOv2 ViT-B/14 without registers). The authors view it as a 1x1 map,
so the probe's positions collapse to one.
``pixels``: the frames themselves, as the authors' ``pixel`` encoder without ``pixel_size``: the
224x224 frame in ``[-1, 1]`` with the 3 colours as channels and every pixel a position,
``[224 * 224, 3]``; read from disk when a batch needs them (kept whole they would not fit in memory).

SD-VAE latents and ResNet-50 features (also in the paper's comparison) need their pretrained weights
and are not offered here.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.bad_input import DataError
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.eval.trajectories import Trajectory, load_trajectories

ENCODERS = ("tokens", "cls", "pixels")
AUTHORS_DATASETS = ("recon", "sacson", "scand")  # config/probe.yaml's datasets, in its order


class FramePixels:
    """One trajectory's frames as probe tokens ``[T][S * S, 3]`` float32 in ``[-1, 1]``, decoded when
    indexed (``pixels[t]`` or ``pixels[times]``); a missing or corrupt frame raises ``DataError``
    naming the file. ``ProbePairs.batch`` reads such frames on a thread pool (``decodes_frames``)."""

    decodes_frames = True

    def __init__(self, traj: nwm_format.Trajectory, size: int = nwm_format.IMAGE_SIZE):
        self.traj, self.size = traj, size

    def __len__(self) -> int:
        return len(self.traj)

    @property
    def shape(self) -> tuple[int, int, int]:
        return (len(self.traj), self.size * self.size, 3)

    def _frame(self, t: int) -> np.ndarray:
        u8 = nwm_format.load_frame(self.traj.frame_path(int(t)), self.size)
        return nwm_format.to_model_range(u8).reshape(self.size * self.size, 3)

    def __getitem__(self, t):
        if np.ndim(t) == 0:
            return self._frame(t)
        return np.stack([self._frame(i) for i in np.asarray(t)])


def check_datasets(data_root, datasets: Sequence[str]) -> None:
    """Every dataset folder must exist under ``data_root``; the error names the missing ones."""
    if not datasets:
        raise InvalidInputError("no datasets to probe: pass --datasets")
    missing = [d for d in datasets if not (Path(data_root) / d).is_dir()]
    if missing:
        present = [d for d in datasets if d not in missing]
        hint = f" (e.g. --datasets {' '.join(present)})" if present else ""
        raise InputFileNotFoundError(
            f"{data_root} has no dataset folder {', '.join(map(repr, missing))}: the authors' probe pools "
            f"{', '.join(AUTHORS_DATASETS)}; pass --datasets with the datasets you have{hint}")


def _check_frames(trajs: Sequence[nwm_format.Trajectory]) -> None:
    # Up front, so a missing frame stops the run before training rather than in the middle of it.
    for tr in trajs:
        for t in range(len(tr)):
            if not tr.frame_path(t).is_file():
                raise DataError("missing_image", tr.frame_path(t), "frame image is missing")


def encode_cls(encoder, trajs: Sequence[nwm_format.Trajectory], *, batch_size: int = 32,
               progress: bool = True) -> list[np.ndarray]:
    """DINOv2 CLS tokens ``[T, 1, D]`` float32 of every frame of each trajectory (``encoder``: an
    ``encoders.encoder.Encoder``). Frames go in batches of ``batch_size`` (the last one padded, so
    one program serves all)."""
    out = []
    size = nwm_format.IMAGE_SIZE
    with tqdm(total=sum(len(tr) for tr in trajs), unit="frame", desc="probe: CLS tokens", disable=not progress) as bar:
        for tr in trajs:
            chunks = []
            for s in range(0, len(tr), batch_size):
                times = range(s, min(s + batch_size, len(tr)))
                batch = np.zeros((batch_size, size, size, 3), np.float32)
                batch[:len(times)] = [nwm_format.load_frame(tr.frame_path(t), size) for t in times]
                cls = np.asarray(encoder.encode(batch / 255.0, mode="cls"), np.float32)
                chunks.append(cls[:len(times), None, :])
                bar.update(len(times))
            tokens = np.concatenate(chunks)
            if not np.isfinite(tokens).all():
                raise DataError("nonfinite_tokens", tr.path, "the encoder gives NaN/inf CLS tokens for this trajectory")
            out.append(tokens)
    return out


def load_probe_split(data_root, datasets: Sequence[str], split: str, *, encoder: str = "tokens", cache=None,
                     cls_encoder=None, split_root=None, spacing: float | None = None, batch_size: int = 32,
                     progress: bool = True) -> list[Trajectory]:
    """The ``split`` trajectories of every dataset in ``datasets`` (pooled, in that order), each with
    the probe features of ``encoder`` as its ``tokens`` (module docstring)."""
    if encoder not in ENCODERS:
        raise InvalidInputError(f"probe encoder {encoder!r} is not one of {ENCODERS}")
    if spacing is not None and len(datasets) > 1:
        raise InvalidInputError(f"--spacing overrides one dataset's spacing, but {len(datasets)} datasets are "
                                "pooled; probe one dataset (--datasets NAME) to override it")
    check_datasets(data_root, datasets)
    if encoder == "tokens":
        if cache is None:
            raise InvalidInputError("--encoder tokens reads a token cache: pass --cache (see `rae-nwm cache-tokens`)")
        return [tr for ds in datasets for tr in load_trajectories(data_root, ds, split, cache=cache,
                                                                  split_root=split_root, spacing=spacing, dtype=None)]
    if encoder == "cls" and cls_encoder is None:
        raise InvalidInputError("--encoder cls needs a DINOv2 encoder folder: pass --encoder-dir")
    trajs, spacings = [], []
    for ds in datasets:
        found = nwm_format.load_split(data_root, ds, split, split_root=split_root)
        if not found:
            raise InvalidInputError(f"no {split} trajectories for dataset {ds!r} under {data_root}")
        _check_frames(found)
        trajs += found
        spacings += [nwm_format.spacing_for(ds, spacing)] * len(found)
    if encoder == "pixels":
        feats: list = [FramePixels(tr) for tr in trajs]
    else:
        feats = encode_cls(cls_encoder, trajs, batch_size=batch_size, progress=progress)
    return [Trajectory(tr.name, f, tr.positions, tr.yaws, sp, tr.path) for tr, f, sp in zip(trajs, feats, spacings)]
