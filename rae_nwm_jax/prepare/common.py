"""What every raw-log converter shares: frames in, trajectories cut and written, a summary out.

A converter feeds :class:`Cutter` one :class:`Frame` at a time (an encoded JPEG and its pose) and
calls ``cut()`` where the log has a defect (a corrupt image, a gap), so a trajectory never bridges
one. With ``cut_backwards`` a trajectory also ends where the robot stops or backs up (NoMaD's
``filter_backwards``: a step is forward when its displacement along the previous heading is at
least ``FORWARD_EPS``); a frame with no forward step on either side belongs to no trajectory.

Writing is resumable: a trajectory is written into ``<out>/.prepare/tmp/<name>/`` and renamed to
``<out>/<name>/`` once complete, so ``<out>/<name>/`` existing means finished; a finished source
(a file or a bag) leaves ``<out>/.prepare/sources/<name>.json`` listing its trajectories and is not
read again; ``split`` reads these records (:func:`source_records`) to keep one source's pieces together.
"""

from __future__ import annotations

import collections
import json
import os
import pickle
import shutil
from pathlib import Path
from typing import Callable, NamedTuple

import numpy as np

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.data.bad_input import BadInputLog, DataError
from rae_nwm_jax.errors import InputError, InvalidInputError

FORWARD_EPS = 1e-5  # metres along the heading; NoMaD's is_backwards threshold
WORK_DIR = ".prepare"
SOURCES = "sources"  # <out>/.prepare/sources/<source>.json: {"source": path, "trajectories": [names]}
SUMMARY = "prepare_summary.json"
# How far (relative) the measured mean step may sit from the dataset's registered spacing before the
# summary warns. The registered values are the authors' constants and a few percent between them is
# normal (SCAND's published 0.36 and 0.38 m differ by 5 %); a step a quarter off scales every action
# the model sees by a quarter against what that spacing means: another robot, speed or frame rate.
SPACING_TOLERANCE = 0.25


class Frame(NamedTuple):
    """One output frame: ``jpeg`` bytes as written to ``{i}.jpg``, ``position [2]`` metres, ``yaw`` radians."""

    jpeg: bytes
    position: np.ndarray
    yaw: float


def is_forward(p0: np.ndarray, yaw0: float, p1: np.ndarray, eps: float = FORWARD_EPS) -> bool:
    """The step ``p0 -> p1`` moves at least ``eps`` along the heading ``yaw0`` (not stopped, not backing up)."""
    d = np.asarray(p1, np.float64) - np.asarray(p0, np.float64)
    return float(d[0] * np.cos(yaw0) + d[1] * np.sin(yaw0)) >= eps


class Summary:
    """This run's record: trajectories written / already there / dropped, and every defect by kind.

    Defects go through a ``BadInputLog``: under policy "error" the first one raises a ``DataError``
    naming the file and the message; under "skip" it is counted with up to 5 examples.
    """

    def __init__(self, policy: str = "skip", dataset: str | None = None):
        """``dataset``: the output folder's name, the name training and evaluation look its spacing up by
        (its registered ``metric_waypoint_spacing``, if any, is checked against the measured mean step)."""
        self.dataset = dataset
        self.log = BadInputLog(policy)
        self.written: list[str] = []
        self.present: list[str] = []
        self.too_short: list[str] = []
        self.hidden: list[str] = []  # hidden files and folders met in a folder search (macOS ._ files), never read
        self.frames_written = 0
        self.frames_stopped = 0  # frames with no forward step on either side (stops, backing up)
        self.sources = collections.Counter()  # processed / already_done / skipped
        self.step_sum = 0.0
        self.step_count = 0
        self.path: Path | None = None  # the summary JSON, once written

    def defect(self, kind: str, where, message: str) -> None:
        self.log.handle(DataError(kind, where, message))

    @property
    def mean_step(self) -> float | None:
        """Mean distance between consecutive written frames (m): the data's ``metric_waypoint_spacing``."""
        return self.step_sum / self.step_count if self.step_count else None

    @property
    def registered_spacing(self) -> float | None:
        """The dataset's registered ``metric_waypoint_spacing`` (m), None for a dataset of one's own."""
        spec = nwm_format.DATASETS.get(self.dataset)
        return None if spec is None else spec.metric_waypoint_spacing

    def spacing_warning(self) -> str | None:
        """A warning when the mean step is more than :data:`SPACING_TOLERANCE` away from the registered
        spacing (the actions would be scaled by the wrong metres per unit), else None."""
        step, known = self.mean_step, self.registered_spacing
        if step is None or known is None or abs(step - known) <= SPACING_TOLERANCE * known:
            return None
        off = abs(step - known) / known
        return (f"warning: the mean step between frames, {step:.3f} m, is {off:.0%} "
                f"{'below' if step < known else 'above'} {self.dataset}'s registered metric_waypoint_spacing "
                f"{known} m (more than {SPACING_TOLERANCE:.0%}); training and evaluation divide this data's "
                f"actions by {known} m. If it is not the authors' {self.dataset} data (another robot, speed or "
                f"frame rate), give the measured spacing: --set \"data.spacings={{'{self.dataset}': {step:.3f}}}\" "
                f"for train, --spacing {step:.3f} for eval, plan and serve (or prepare it into a folder of its own "
                "name, a dataset of your own)")

    def results(self) -> dict:
        return {
            "written": len(self.written), "frames_written": self.frames_written, "already_present": len(self.present),
            "dropped_too_short": len(self.too_short), "frames_stopped_or_reversing": self.frames_stopped,
            "defects": dict(self.log.counts), "defect_examples": dict(self.log.examples),
            "sources": dict(self.sources), "hidden_files_skipped": self.hidden, "mean_step_m": self.mean_step,
            "registered_spacing_m": self.registered_spacing, "spacing_warning": self.spacing_warning(),
            "trajectories": self.written,
        }  # fmt: skip

    def report(self, out) -> str:
        lines = [f"{out}: wrote {len(self.written)} trajectories ({self.frames_written} frames); "
                 f"{len(self.present)} already present (skipped, not rewritten)",
                 "sources: " + ", ".join(f"{n} {k}" for k, n in sorted(self.sources.items()))]  # fmt: skip
        if self.hidden:
            lines.append(f"skipped {len(self.hidden)} hidden files or folders (names starting with '.': macOS ._ "
                         "copies, .Trash), e.g. " + ", ".join(self.hidden[:5]))
        if self.too_short:
            lines.append(f"dropped {len(self.too_short)} pieces shorter than --min-length, e.g. "
                         + ", ".join(self.too_short[:5]))
        if self.frames_stopped:
            lines.append(f"dropped {self.frames_stopped} frames where the robot stood still or backed up")
        if self.log.total:
            lines.append(self.log.report())
        if self.mean_step is not None and self.registered_spacing is None:
            name = self.dataset or "NAME"
            lines.append(f"mean step between frames: {self.mean_step:.3f} m (this data's metric_waypoint_spacing; "
                         f"{name!r} is a dataset of your own, not in rae_nwm_jax.data.nwm_format.DATASETS, so it "
                         f"needs it: --set \"data.spacings={{'{name}': {self.mean_step:.3f}}}\" for train, "
                         f"--spacing {self.mean_step:.3f} for eval, plan and serve)")
        elif self.mean_step is not None:
            lines.append(f"mean step between frames: {self.mean_step:.3f} m ({self.dataset}'s registered "
                         f"metric_waypoint_spacing: {self.registered_spacing} m)")
            if self.spacing_warning():
                lines.append(self.spacing_warning())
        return "\n".join(lines)


class Output:
    """The output dataset folder ``<out>/<traj>/`` and its resume records under ``<out>/.prepare/``."""

    def __init__(self, out, settings: dict):
        """``settings``: what decides the trajectories (topics, rate, ...); resuming with others is refused."""
        self.root = Path(out)
        self.tmp = self.root / WORK_DIR / "tmp"
        self.records = self.root / WORK_DIR / SOURCES
        saved = self.root / WORK_DIR / "settings.json"
        settings = json.loads(json.dumps(settings))  # tuples -> lists, as read back
        before = json.loads(saved.read_text()) if saved.is_file() else settings
        if before != settings:
            differ = "; ".join(f"{k} was {json.dumps(before.get(k, '(unset)'))}, now {json.dumps(settings.get(k, '(unset)'))}"
                               for k in sorted(set(before) | set(settings)) if before.get(k) != settings.get(k))
            raise InvalidInputError(f"{self.root} was prepared with other settings ({differ}; recorded in {saved}): "
                                    "finished trajectories would not be redone: run with the recorded settings, use "
                                    "a new output folder or delete this one")
        if self.tmp.is_dir():  # pieces of an interrupted run: never renamed, so never finished
            shutil.rmtree(self.tmp)
        self.tmp.mkdir(parents=True)
        self.records.mkdir(parents=True, exist_ok=True)
        saved.write_text(json.dumps(settings))

    def finished(self, name: str) -> bool:
        return (self.root / name / nwm_format.TRAJ_DATA).is_file()

    def source_done(self, source: str) -> list[str] | None:
        """The trajectories of a finished source (all still present), else None."""
        path = self.records / f"{source}.json"
        if not path.is_file():
            return None
        names = json.loads(path.read_text())["trajectories"]
        return names if all(self.finished(n) for n in names) else None

    def finish_source(self, source: str, record: dict) -> None:
        path = self.records / f"{source}.json"
        path.with_suffix(".tmp").write_text(json.dumps(record, indent=1))
        os.replace(path.with_suffix(".tmp"), path)

    def write_summary(self, summary: Summary, settings: dict) -> Path:
        """``<out>/prepare_summary.json``: this run's settings and summary, and the folder's trajectory count."""
        summary.path = self.root / SUMMARY
        total = sum(1 for p in self.root.iterdir() if (p / nwm_format.TRAJ_DATA).is_file())
        summary.path.write_text(json.dumps({"settings": settings, **summary.results(), "trajectories_in_folder": total},
                                           indent=1, default=str))
        return summary.path

    def close(self) -> None:
        shutil.rmtree(self.tmp, ignore_errors=True)


def source_records(dataset_dir) -> dict[str, str]:
    """``{trajectory: source}`` from the records of finished sources under ``<dataset_dir>/.prepare/sources/``
    (the source is the record's name: ``<folder>_<bag>`` or the RECON file's); ``{}`` for a folder
    that ``rae-nwm prepare`` did not write. A record that does not parse raises ``InvalidInputError``."""
    folder = Path(dataset_dir) / WORK_DIR / SOURCES
    found: dict[str, str] = {}
    for path in sorted(folder.glob("*.json")) if folder.is_dir() else []:
        try:
            names = json.loads(path.read_text())["trajectories"]
            found.update((str(n), path.stem) for n in names)
        except (ValueError, KeyError, TypeError) as e:
            raise InvalidInputError(f"{path}: not a prepare record ({type(e).__name__}: {e}); delete it (the "
                                    "source is then read again by the next prepare run)") from None
    return found


class _Piece:
    def __init__(self):
        self.frames: list[Frame] = []  # only until the piece is named (then frames go to disk)
        self.poses: list[tuple[np.ndarray, float]] = []
        self.name: str | None = None
        self.dir: Path | None = None  # None once named: the trajectory is already finished


class Cutter:
    """Frames of one source in, trajectories ``name_of(k)`` out (k = 0, 1, ... in time order).

    A piece gets its index when it becomes a trajectory (its first forward step with
    ``cut_backwards``, else its first frame), so NoMaD's numbering is kept; pieces shorter than
    ``min_length`` keep their index but are dropped and counted.
    """

    def __init__(self, output: Output, summary: Summary, name_of: Callable[[int], str], *, cut_backwards: bool,
                 min_length: int):  # fmt: skip
        self.output, self.summary, self.name_of = output, summary, name_of
        self.cut_backwards, self.min_length = cut_backwards, min_length
        self.count = 0
        self.names: list[str] = []  # trajectories of this source, written now or before
        self.piece: _Piece | None = None

    def add(self, frame: Frame) -> None:
        p = self.piece
        if p is not None and self.cut_backwards:
            last_pos, last_yaw = p.poses[-1]
            if not is_forward(last_pos, last_yaw, frame.position):
                self.cut()
                p = None
        if p is None:
            p = self.piece = _Piece()
        p.poses.append((np.asarray(frame.position, np.float64), float(frame.yaw)))
        if p.name is None:
            p.frames.append(frame)
            if len(p.frames) >= (2 if self.cut_backwards else 1):
                self._name(p)
        elif p.dir is not None:
            (p.dir / f"{len(p.poses) - 1}.jpg").write_bytes(frame.jpeg)

    def _name(self, p: _Piece) -> None:
        p.name = self.name_of(self.count)
        self.count += 1
        if not self.output.finished(p.name):
            p.dir = self.output.tmp / p.name
            p.dir.mkdir()
            for i, f in enumerate(p.frames):
                (p.dir / f"{i}.jpg").write_bytes(f.jpeg)
        p.frames = []

    def cut(self) -> None:
        """End the current trajectory here (a defect, a stop, or the end of the source)."""
        p, self.piece = self.piece, None
        if p is None:
            return
        if p.name is None:  # a lone frame: no forward step before or after it
            self.summary.frames_stopped += len(p.poses)
            return
        if len(p.poses) < self.min_length:
            self.summary.too_short.append(p.name)
            if p.dir is not None:
                shutil.rmtree(p.dir)
            return
        self.names.append(p.name)
        if p.dir is None:
            self.summary.present.append(p.name)
            return
        positions = np.stack([q for q, _ in p.poses])
        with open(p.dir / nwm_format.TRAJ_DATA, "wb") as f:
            pickle.dump({"position": positions, "yaw": np.array([y for _, y in p.poses], np.float64)}, f)
        os.replace(p.dir, self.output.root / p.name)
        self.summary.written.append(p.name)
        self.summary.frames_written += len(p.poses)
        self.summary.step_sum += float(np.linalg.norm(np.diff(positions, axis=0), axis=1).sum())
        self.summary.step_count += len(positions) - 1


def require(module: str):
    """Import an optional dependency of ``rae-nwm prepare``, or say how to install it."""
    import importlib

    try:
        return importlib.import_module(module)
    except ImportError:
        raise InputError(f"rae-nwm prepare needs {module!r}: pip install 'rae-nwm-jax[prepare]' "
                         "(h5py and rosbags)") from None


def is_hidden(path) -> bool:
    """A hidden file or folder (name starting with "."): macOS AppleDouble ``._x`` copies, ``.Trash``;
    a folder search passes over them (counted in ``Summary.hidden``) instead of reading them as data."""
    return Path(path).name.startswith(".")


def check_names(sources: list[tuple[str, Path]]) -> None:
    """Refuse two sources (``(name, path)``) that would write the same trajectory names."""
    seen: dict[str, Path] = {}
    for name, path in sources:
        if name in seen:
            raise DataError("duplicate_name", path, f"gives the same trajectory name {name!r} as {seen[name]}; "
                            "rename one or prepare them into separate folders")
        seen[name] = path
