"""Data preparation jobs: raw RECON / ROS logs -> the NWM format, and train/test split files."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.options import count, finite, option, positive
from rae_nwm_jax.runners import RunResult, runner

MIN_LENGTH_HELP = ("trajectories with fewer frames are dropped and counted (8 = 2 s at 4 Hz; training also needs "
                   "context + horizon frames, which the loader checks; NoMaD keeps every piece: 2)")
POLICY_HELP = ("skip: cut the trajectory at a defect (corrupt image or message, gap, NaN pose) or skip an unusable "
               "file, and count it; error: stop at the first one, naming the file, topic and time")


@dataclasses.dataclass(frozen=True)
class PrepareReconJob:
    """``rae-nwm prepare recon``: RECON HDF5 files -> ``<out>/<traj>/`` (NoMaD's process_recon.py)."""

    raw: str = option(help="RECON download: a folder holding recon_release/*.hdf5 (or the .hdf5 files). Each file "
                      "is one trajectory read from jackal/position (T, 3) or (T, 2) metres, jackal/yaw (T,) or (T, 1) "
                      "radians and images/rgb_left (T JPEGs); frames are taken as recorded, not resampled, so they "
                      "must be at the NWM format's 4 Hz (NoMaD's process_recon.py resamples nothing either). Hidden "
                      "files (macOS ._*.hdf5) are skipped and counted", positional=True)
    out: str = option(help="dataset folder to write, e.g. data/recon (resumes: finished trajectories are kept)",
                      positional=True, path="dir")
    min_length: int = option(8, MIN_LENGTH_HELP)
    max_files: int | None = option(None, "process only the first N files (sorted by name)", type=count)
    on_bad_input: str = option("skip", POLICY_HELP, choices=("skip", "error"))


def _result(summary, out: str) -> RunResult:
    return RunResult(summary.results(), [Path(out), summary.path], summary.report(out) + f"\nsummary: {summary.path}")


@runner
def run_prepare_recon(job: PrepareReconJob) -> RunResult:
    from rae_nwm_jax.prepare.recon import prepare_recon

    summary = prepare_recon(job.raw, job.out, min_length=job.min_length, policy=job.on_bad_input,
                            max_files=job.max_files)
    return _result(summary, job.out)


@dataclasses.dataclass(frozen=True)
class PrepareRosbagJob:
    """``rae-nwm prepare rosbag``: ROS1 / ROS2 bags -> ``<out>/<traj>/`` at 4 Hz (NoMaD's process_bags.py)."""

    bags: tuple[str, ...] = option(help="bags: .bag (ROS1), ROS2 bag folders, .mcap / .db3 files, or folders "
                                   "searched for them", positional=True, nargs="+")
    out: str = option(help="dataset folder to write, e.g. data/scand (resumes: finished bags and trajectories are "
                      "kept)", positional=True, path="dir")
    dataset: str = option(help="topics, image processing and yaw offset of: scand, sacson, tartan_drive, go_stanford, "
                          "or custom (your own robot)")
    # One topic per flag, repeatable: a flag taking several values would swallow BAGS OUT after it.
    image_topic: tuple[str, ...] = option((), "image topic, replacing the dataset's (sensor_msgs/CompressedImage or "
                                          "Image); repeat the flag to list several, tried in order", nargs="append",
                                          metavar="TOPIC")
    odom_topic: tuple[str, ...] = option((), "odometry topic, replacing the dataset's (nav_msgs/Odometry, PoseStamped, "
                                         "PoseWithCovarianceStamped); repeat the flag to list several, tried in order",
                                         nargs="append", metavar="TOPIC")
    ang_offset: float | None = option(None, "radians added to every yaw (default: the dataset's; tartan_drive pi/2)",
                                      type=finite)
    rate: float = option(4.0, "sampling rate in Hz (the NWM format is 4 Hz)", type=positive)
    max_gap: float | None = option(None, "seconds a topic may be silent before the trajectory is cut (default: two "
                                   "sample periods, 0.5 s at 4 Hz)", type=positive)
    min_length: int = option(8, MIN_LENGTH_HELP)
    on_bad_input: str = option("skip", POLICY_HELP, choices=("skip", "error"))


@runner
def run_prepare_rosbag(job: PrepareRosbagJob) -> RunResult:
    from rae_nwm_jax.prepare.rosbag import prepare_bags

    summary = prepare_bags(job.bags, job.out, job.dataset, image_topics=job.image_topic, odom_topics=job.odom_topic,
                           ang_offset=job.ang_offset, rate=job.rate, max_gap=job.max_gap, min_length=job.min_length,
                           policy=job.on_bad_input)  # fmt: skip
    return _result(summary, job.out)


@dataclasses.dataclass(frozen=True)
class SplitJob:
    """``rae-nwm split``: ``data_splits/<dataset>/{train,test}/traj_names.txt`` (NoMaD's data_split.py),
    keeping each recording's pieces in one split."""

    data: str = option(help="data root holding <dataset>/<traj>/", positional=True)
    dataset: str = option(help="dataset folder under DATA, e.g. scand")
    train_fraction: float = option(0.8, "fraction of trajectories in train (--unit recording: whole recordings, the "
                                   "count closest to f * n; trajectory: the first int(f * n) after shuffling)")
    unit: str = option("recording", "what is shuffled and kept whole: recording (the pieces prepare cut one bag or "
                       "file into, from its records in DATA/DATASET/.prepare/, else the names <stem>_<k> grouped by "
                       "stem) or trajectory (each piece alone, as data_split.py: pieces of one drive can land in "
                       "train and test)", choices=("recording", "trajectory"))
    seed: int = option(0, "shuffle seed", any_int=True)
    split_root: str | None = option(None, "data_splits folder to write (default: the one the readers find beside "
                                    "DATA, else DATA/data_splits)", path="dir")
    force: bool = option(False, "replace existing split files of this dataset")


@runner
def run_split(job: SplitJob) -> RunResult:
    from rae_nwm_jax.prepare.split import write_dataset_split

    root, splits, recordings = write_dataset_split(job.data, job.dataset, train_fraction=job.train_fraction,
                                                   seed=job.seed, split_root=job.split_root, force=job.force,
                                                   unit=job.unit)  # fmt: skip
    paths = [root / job.dataset / s / "traj_names.txt" for s in splits]
    counts = {s: len(n) for s, n in splits.items()}
    whole = (f"whole recordings: {recordings['train']} train, {recordings['test']} test" if recordings
             else "split by trajectory")
    return RunResult({**counts, "recordings": recordings}, paths, f"{root / job.dataset}: {counts['train']} train, "
                     f"{counts['test']} test trajectories ({whole}; seed {job.seed})")
