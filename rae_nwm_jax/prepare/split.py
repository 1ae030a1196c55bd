"""Train/test split files that keep each recording whole, in the files NoMaD's ``data_split.py`` writes.

``data_split.py`` lists the folders of a dataset holding ``traj_data.pkl``, shuffles them, puts the
first ``int(split * n)`` in train and the rest in test, and writes one name per line to
``<data_splits>/<dataset>/{train,test}/traj_names.txt``. Shuffling trajectories leaks, though: a bag
cut at its stops gives pieces ``<folder>_<bag>_<k>`` of one drive, and neighbouring pieces would sit
in train and test. Here the unit is the recording (``unit="recording"``, the default): the pieces of
one bag or file, as the prepare records list them (``common.source_records``), else, for folders
prepared before or elsewhere, the names with their final ``_<k>`` removed. Whole recordings are
shuffled (seeded, after sorting, so the split depends only on the seed and the names) and train
takes the first ones, as many as bring its trajectory count closest to ``train_fraction * n``.
``unit="trajectory"`` is ``data_split.py``'s rule, seeded. Existing split files are replaced only when
asked: the authors' ``data_splits/`` folders are read as they are (``nwm_format.read_split``), and
silently replacing one would change a test set.
"""

from __future__ import annotations

import collections
import random
import re
from pathlib import Path

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.prepare.common import source_records

SPLITS = ("train", "test")
UNITS = ("recording", "trajectory")
_PIECE = re.compile(r"_\d+$")  # NoMaD's piece suffix: <folder>_<bag>_<k>, <recon file>_<k>


def _check_fraction(train_fraction: float) -> None:
    if not 0.0 < train_fraction <= 1.0:
        raise InvalidInputError(f"--train-fraction must be in (0, 1], got {train_fraction}")


def split_names(names, train_fraction: float = 0.8, seed: int = 0) -> dict[str, list[str]]:
    """``{"train": [...], "test": [...]}``: ``sorted(names)`` shuffled with ``seed``, the first
    ``int(train_fraction * n)`` in train (``data_split.py``; pieces of one recording may straddle)."""
    _check_fraction(train_fraction)
    order = sorted(names)
    random.Random(seed).shuffle(order)
    k = int(train_fraction * len(order))
    return {"train": order[:k], "test": order[k:]}


def split_recordings(data_root, dataset: str, names) -> dict[str, str]:
    """``{trajectory: recording}`` for ``names`` of ``<data_root>/<dataset>/``: the source (bag or file)
    whose prepare record lists it, else the name without a final ``_<k>`` (NoMaD's piece numbering;
    names that merely end in a number group together, which only makes the split coarser)."""
    recorded = source_records(Path(data_root) / dataset)
    return {n: recorded.get(n) or _PIECE.sub("", n) for n in names}


def split_by_recording(recording_of: dict[str, str], train_fraction: float = 0.8,
                       seed: int = 0) -> dict[str, list[str]]:  # fmt: skip
    """``{"train": [...], "test": [...]}`` with every recording of ``recording_of`` (``{trajectory:
    recording}``) wholly in one split: the sorted recordings shuffled with ``seed``; train takes the first
    k of them, k >= 1 chosen so its trajectory count comes closest to ``train_fraction * n`` (ties: the
    smaller k), and test keeps at least one recording unless ``train_fraction`` is 1."""
    _check_fraction(train_fraction)
    members: dict[str, list[str]] = collections.defaultdict(list)
    for name in sorted(recording_of):
        members[recording_of[name]].append(name)
    order = sorted(members)
    if train_fraction < 1 and len(order) < 2:
        raise InvalidInputError(
            f"the {len(recording_of)} trajectories come from {len(order)} recording ({', '.join(order) or 'none'}): "
            "whole recordings cannot be split into train and test. Prepare more bags or files, or pass --unit "
            "trajectory to split the pieces themselves (their test set is then not held out: test pieces are "
            "neighbours of training pieces)")  # fmt: skip
    random.Random(seed).shuffle(order)
    target, counts = train_fraction * len(recording_of), [0]
    for rec in order:
        counts.append(counts[-1] + len(members[rec]))
    choices = range(1, len(order)) if train_fraction < 1 else [len(order)]
    k = min(choices, key=lambda j: (abs(counts[j] - target), j))
    return {"train": [n for rec in order[:k] for n in members[rec]],
            "test": [n for rec in order[k:] for n in members[rec]]}  # fmt: skip


def default_split_root(data_root) -> Path:
    """Where ``split`` writes: the split folder the readers already find (``<data>/data_splits`` or
    ``<data>/../data_splits``), else a new ``<data>/data_splits``."""
    try:
        return nwm_format.default_split_root(data_root)
    except InputFileNotFoundError:
        return Path(data_root) / nwm_format.SPLITS_DIR


def write_dataset_split(data_root, dataset: str, *, train_fraction: float = 0.8, seed: int = 0, split_root=None,
                        force: bool = False, unit: str = "recording"):  # fmt: skip
    """Split every trajectory of ``<data_root>/<dataset>/`` by ``unit`` (``UNITS``) and write the two
    ``traj_names.txt``.

    Returns ``(split_root, {"train": names, "test": names}, {"train": recordings, "test": recordings})``,
    the last the number of whole recordings per split (None for ``unit="trajectory"``).
    """
    if unit not in UNITS:
        raise InvalidInputError(f"--unit must be one of {UNITS}, got {unit!r}")
    names = nwm_format.list_trajectories(data_root, dataset)
    if not names:
        raise InputFileNotFoundError(f"{Path(data_root) / dataset} holds no trajectory folders (each needs "
                                     f"{nwm_format.TRAJ_DATA}); run `rae-nwm prepare` first")
    root = Path(split_root) if split_root is not None else default_split_root(data_root)
    existing = [root / dataset / s / "traj_names.txt" for s in SPLITS]
    existing = [p for p in existing if p.exists()]
    if existing and not force:
        raise InvalidInputError(f"split files exist already: {', '.join(map(str, existing))}; pass --force to "
                                "replace them (that changes which trajectories are held out)")
    recordings = None
    if unit == "trajectory":
        splits = split_names(names, train_fraction, seed)
    else:
        recording_of = split_recordings(data_root, dataset, names)
        try:
            splits = split_by_recording(recording_of, train_fraction, seed)
        except InvalidInputError as e:
            raise InvalidInputError(f"{Path(data_root) / dataset}: {e}") from None
        recordings = {s: len({recording_of[n] for n in splits[s]}) for s in SPLITS}
    nwm_format.write_splits(root, dataset, splits)
    return root, splits, recordings
