"""Predefined planning problem lists, in the two formats of the authors' evaluation
(docs/protocol.md#planning-problems; ``planning_eval.py`` ``get_dataset_eval`` and ``datasets.py``):

- ``rollout_traj_names.txt``: trajectory names, one per line (blank lines ignored). The problems are
  every start of those trajectories, exactly as without a list (``t = C-1, C-1+every, ...``).
- ``navigation_eval.pkl``: a pickled list of ``(trajectory name, t, min goal offset, max goal offset)``,
  one problem each, used by the authors as the evaluation index (NWM ships these, every entry with
  offsets 8, 8). It is read with a restricted unpickler (plain containers and numpy arrays only).

Without an explicit list the authors' order applies to the split folder
``<split_root>/<dataset>/<split>/``: its ``navigation_eval.pkl``, else its ``rollout_traj_names.txt``,
else every start of every trajectory of ``traj_names.txt`` (:func:`find_problem_list`).
"""

from __future__ import annotations

import dataclasses
import pickle
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rae_nwm_jax.data.nwm_format import load_plain_pickle
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

NAVIGATION_EVAL = "navigation_eval.pkl"
ROLLOUT_NAMES = "rollout_traj_names.txt"
EVERY_START = "all"  # `--problems all`: ignore any list in the split folder


@dataclasses.dataclass(frozen=True)
class ProblemList:
    """A problem list read from ``source``: ``names``, the trajectories it names (first-listed order,
    each once); ``listed``, the names as listed (a name list may repeat one); for a
    ``navigation_eval.pkl``, its ``entries`` ``(name, t, min_goal, max_goal)``, one per problem (None
    for a name list: every start of each listed trajectory, in list order)."""

    source: Path
    names: tuple[str, ...]
    listed: tuple[str, ...]
    entries: tuple[tuple[str, int, int, int], ...] | None = None


def find_problem_list(split_dir) -> Path | None:
    """The split folder's ``navigation_eval.pkl``, else its ``rollout_traj_names.txt``, else None."""
    for name in (NAVIGATION_EVAL, ROLLOUT_NAMES):
        if (Path(split_dir) / name).is_file():
            return Path(split_dir) / name
    return None


def resolve_problem_list(problems: str | None, split_dir) -> Path | None:
    """``--problems``: None -> :func:`find_problem_list`; ``"all"`` -> None; else the file, which must exist."""
    if problems is None:
        return find_problem_list(split_dir)
    if problems == EVERY_START:
        return None
    if not Path(problems).is_file():
        raise InputFileNotFoundError(f"problem list {problems} does not exist (pass a {NAVIGATION_EVAL}, a "
                                     f"{ROLLOUT_NAMES}-style name list, or '{EVERY_START}')")
    return Path(problems)


def _entry(path: Path, i: int, item) -> tuple[str, int, int, int]:
    ok = isinstance(item, (tuple, list)) and len(item) == 4 and isinstance(item[0], str)
    try:
        nums = [int(v) for v in item[1:]] if ok else []
        ok = ok and all(float(v) == n for v, n in zip(item[1:], nums))
    except (TypeError, ValueError):
        ok = False
    if not ok:
        raise InvalidInputError(f"{path}: entry {i} is {item!r}; expected (trajectory name, t, min goal offset, "
                                "max goal offset) with integer t and offsets")
    return (item[0], *nums)


def read_problem_list(path) -> ProblemList:
    """Read a ``.pkl`` (``navigation_eval.pkl`` structure) or a text list of trajectory names."""
    path = Path(path)
    if not path.is_file():
        raise InputFileNotFoundError(f"problem list {path} does not exist")
    if path.suffix == ".pkl":
        try:
            data = load_plain_pickle(path, f"a problem list ({NAVIGATION_EVAL})")
        except pickle.UnpicklingError as e:
            raise InvalidInputError(f"{path}: {e}") from None
        except Exception as e:  # unpickling arbitrary bytes can raise nearly anything
            raise InvalidInputError(f"{path}: not a readable pickle ({type(e).__name__}: {e})") from None
        if not isinstance(data, (list, tuple)) or not data:
            raise InvalidInputError(f"{path}: expected a non-empty list of (trajectory name, t, min goal offset, "
                                    f"max goal offset) tuples, got {type(data).__name__}")
        entries = tuple(_entry(path, i, item) for i, item in enumerate(data))
        listed = tuple(e[0] for e in entries)
    else:
        try:
            listed = tuple(line.strip() for line in path.read_text().splitlines() if line.strip())
        except UnicodeDecodeError:
            raise InvalidInputError(f"{path}: not a text file of trajectory names (one per line)") from None
        if not listed:
            raise InvalidInputError(f"{path}: no trajectory names in it (one per line)")
        entries = None
    return ProblemList(path, tuple(dict.fromkeys(listed)), listed, entries)


def problem_starts(problems: ProblemList, names: Sequence[str], lengths: Sequence[int], *, horizon: int,
                   context: int, every: int) -> np.ndarray:
    """``[M, 2]`` (trajectory index, t) problems of ``problems`` over the trajectories ``names`` (with
    ``lengths`` frames), for goals ``horizon`` frames ahead and ``context`` context frames.

    Entries of a ``navigation_eval.pkl`` must have both goal offsets equal to ``horizon`` (the plan's
    goal is that frame) and ``context - 1 <= t <= T - 1 - horizon``; a name list gives every start
    ``every`` frames apart. Unknown names and out-of-range entries are errors naming them.
    """
    index = {n: j for j, n in enumerate(names)}
    unknown = [n for n in problems.names if n not in index]
    if unknown:
        raise InvalidInputError(f"{problems.source}: {len(unknown)} trajectories are not among the loaded ones: "
                                f"{unknown[:5]}{' ...' if len(unknown) > 5 else ''}")
    if problems.entries is None:
        starts = [(index[n], t) for n in problems.listed for t in range(context - 1, lengths[index[n]] - horizon, every)]
        if not starts:
            raise InvalidInputError(f"{problems.source}: no listed trajectory has the {context + horizon} frames a "
                                    f"planning problem needs (context {context} + horizon {horizon})")
        return np.asarray(starts)
    starts = []
    for i, (name, t, lo, hi) in enumerate(problems.entries):
        n = lengths[index[name]]
        if lo != horizon or hi != horizon:
            raise InvalidInputError(f"{problems.source}: entry {i} ({name}, t={t}) has goal offsets {lo}..{hi}, "
                                    f"but the plans reach the frame --horizon={horizon} ahead; pass --horizon {lo} "
                                    "or a list made for this horizon")
        if not context - 1 <= t <= n - 1 - horizon:
            raise InvalidInputError(f"{problems.source}: entry {i} ({name}, t={t}) is out of range: trajectory "
                                    f"{name} has {n} frames, so t must be in [{context - 1}, {n - 1 - horizon}] "
                                    f"(context {context}, horizon {horizon})")
        starts.append((index[name], t))
    return np.asarray(starts)
