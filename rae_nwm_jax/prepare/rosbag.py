"""ROS1 bags and ROS2 bags / MCAP -> NWM-format trajectories, as NoMaD's ``process_bags.py``.

Read with the pure-Python ``rosbags`` library (no ROS install). Per bag, as NoMaD does:

- topics: the first of the dataset's image / odometry topics that has messages
  (``process_bags_config.yaml``; ``--image-topic`` / ``--odom-topic`` replace them). With no
  topics (go_stanford, custom) the one topic of an image / odometry type is used.
- 4 Hz sampling (``get_images_and_odom``): walking the two topics in time order, a sample is
  taken at each message arriving at least 1/rate after the previous sample point (the bag's start
  at first), pairing the latest image with the latest odometry.
- poses: ``pose.pose.position.{x, y}`` and the quaternion's yaw plus the dataset's ``ang_offset``.
- images: the dataset's style (:mod:`.images`).
- trajectories ``<parent folder>_<bag name>_<k>`` cut where the robot stops or backs up
  (:class:`.common.Cutter`).

Never bridged, each counted (or, with policy "error", the first one raised naming the bag, the
topic and the time): a sample whose image or odometry is older than ``max_gap`` (a gap in that
topic; the samples in the gap are dropped), samples more than ``max_gap`` apart (the log went
silent), a message that does not deserialize, an image that does not decode, a non-finite pose.
A bag that does not open or lacks a topic is skipped and counted; hidden files and folders met while
searching a folder (macOS ``._x.bag`` copies, ``.Trash``) are not read and are listed in the summary.
"""

from __future__ import annotations

import dataclasses
import math
import os
from pathlib import Path

import numpy as np
from tqdm import tqdm

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError
from rae_nwm_jax.prepare import images
from rae_nwm_jax.prepare.common import Cutter, Frame, Output, Summary, check_names, is_hidden, require

IMAGE_TYPES = ("sensor_msgs/msg/CompressedImage", "sensor_msgs/msg/Image")
ODOM_TYPES = ("nav_msgs/msg/Odometry", "geometry_msgs/msg/PoseWithCovarianceStamped", "geometry_msgs/msg/PoseStamped")
BAG_SUFFIXES = (".bag", ".mcap", ".db3")


@dataclasses.dataclass(frozen=True)
class Profile:
    """One dataset's row of NoMaD's ``process_bags_config.yaml``."""

    image_topics: tuple[str, ...]
    odom_topics: tuple[str, ...]
    ang_offset: float
    image_style: str  # images.STYLES
    note: str = ""


PROFILES = {
    "scand": Profile(("/image_raw/compressed", "/camera/rgb/image_raw/compressed"),
                     ("/odom", "/jackal_velocity_controller/odom"), 0.0, "scand"),
    "sacson": Profile(("/fisheye_image/compressed",), ("/odometry",), 0.0, "keep"),
    "tartan_drive": Profile(("/multisense/left/image_rect_color",), ("/odometry/filtered_odom",), math.pi / 2,
                            "tartan"),
    "go_stanford": Profile((), (), 0.0, "keep", "NoMaD's config has no go_stanford row (its GoStanford2 release "
                           "comes processed): topics are found by message type unless given"),
    "custom": Profile((), (), 0.0, "keep", "your own robot: give --image-topic / --odom-topic, or the one topic "
                      "of each type is used"),
}  # fmt: skip


def profile_for(dataset: str, image_topics=None, odom_topics=None, ang_offset=None) -> Profile:
    """The dataset's profile with the user's overrides (None keeps the dataset's value)."""
    if dataset not in PROFILES:
        raise UnknownKeyError(f"--dataset {dataset!r} is not known; choose one of {sorted(PROFILES)} "
                              "(custom: your own robot, with --image-topic and --odom-topic)")
    p = PROFILES[dataset]
    return dataclasses.replace(
        p, image_topics=tuple(image_topics) if image_topics else p.image_topics,
        odom_topics=tuple(odom_topics) if odom_topics else p.odom_topics,
        ang_offset=p.ang_offset if ang_offset is None else float(ang_offset))  # fmt: skip


def find_bags(paths) -> tuple[list[Path], list[Path]]:
    """Bags named or found (recursively) under ``paths``: ``.bag``, ``.mcap``, ``.db3`` and ROS2 bag folders.

    Returns ``(bags, hidden)``: a folder search passes over hidden files and folders (``common.is_hidden``)
    and returns them apart; a hidden path named in ``paths`` is read like any other.
    """
    found: list[Path] = []
    hidden: list[Path] = []
    for p in map(Path, paths):
        if not p.exists():
            raise InputFileNotFoundError(f"bag {p} does not exist")
        if p.is_file():
            if p.suffix not in BAG_SUFFIXES:
                raise InvalidInputError(f"{p} is not a bag (expected .bag, .mcap, .db3 or a ROS2 bag folder)")
            found.append(p)
        elif (p / "metadata.yaml").is_file():
            found.append(p)
        else:
            for root, dirs, files in os.walk(p):
                if "metadata.yaml" in files:
                    found.append(Path(root))
                    dirs.clear()
                    continue
                hidden.extend(Path(root) / d for d in sorted(dirs) if is_hidden(d))
                dirs[:] = sorted(d for d in dirs if not is_hidden(d))
                bags = [Path(root) / f for f in sorted(files) if f.endswith((".bag", ".mcap"))]
                found.extend(b for b in bags if not is_hidden(b))
                hidden.extend(b for b in bags if is_hidden(b))
    if not found:
        also = f" ({len(hidden)} hidden files or folders passed over, e.g. {hidden[0]})" if hidden else ""
        raise InputFileNotFoundError(f"no bags (.bag, .mcap, ROS2 bag folders) under {', '.join(map(str, paths))}"
                                     + also)
    return list(dict.fromkeys(found)), sorted(set(hidden))


def bag_name(path: Path) -> str:
    """NoMaD's trajectory stem: ``<parent folder>_<bag name without suffix>``."""
    path = Path(path).resolve()
    stem = path.name if path.is_dir() else path.stem
    return f"{path.parent.name}_{stem}"


def quat_to_yaw(x: float, y: float, z: float, w: float) -> float:
    """Rotation about z (counter-clockwise, radians) of a unit quaternion."""
    return math.atan2(2.0 * (w * z + x * y), 1.0 - 2.0 * (y * y + z * z))


def _pose(msg, msgtype: str, ang_offset: float) -> tuple[np.ndarray, float]:
    pose = msg.pose if msgtype.endswith("PoseStamped") else msg.pose.pose
    p, q = pose.position, pose.orientation
    return np.array([p.x, p.y], np.float64), quat_to_yaw(q.x, q.y, q.z, q.w) + ang_offset


def _choose_topic(reader, candidates, types, what: str) -> tuple[str | None, str]:
    """The topic to read, or None and why (naming the bag's topics of that kind)."""
    topics = reader.topics
    for t in candidates:
        if t in topics and topics[t].msgcount > 0:
            return t, ""
    typed = sorted(t for t, info in topics.items() if info.msgtype in types and info.msgcount > 0)
    listing = ", ".join(f"{t} ({topics[t].msgtype})" for t in typed) or "none"
    if candidates:
        return None, f"none of the {what} topics {list(candidates)} has messages; {what} topics here: {listing}"
    if len(typed) == 1:
        return typed[0], ""
    return None, f"{len(typed)} {what} topics ({listing}): name one with --{what.split()[0]}-topic"


def synced_samples(reader, image_topic: str, odom_topic: str, rate: float, on_message=None):
    """NoMaD's 4 Hz sampling: ``(t, (t_img, conn, raw), (t_odom, conn, raw))`` per sample, times in ns."""
    period, current = 1e9 / rate, reader.start_time
    conns = [c for c in reader.connections if c.topic in (image_topic, odom_topic)]
    latest = {image_topic: None, odom_topic: None}
    for conn, t, raw in reader.messages(connections=conns):
        latest[conn.topic] = (t, conn, raw)
        if on_message is not None:
            on_message()
        if t - current >= period:
            if latest[image_topic] is not None and latest[odom_topic] is not None:
                yield t, latest[image_topic], latest[odom_topic]
            current = t


def _image(reader, conn, raw, style: str) -> bytes:
    msg = reader.deserialize(raw, conn.msgtype)
    if conn.msgtype == "sensor_msgs/msg/CompressedImage":
        data = bytes(np.asarray(msg.data, np.uint8))
        return images.processed_jpeg(images.decode_bytes(data), style, data)
    return images.processed_jpeg(images.decode_raw(msg), style)


def _prepare_bag(path: Path, base: str, profile: Profile, output: Output, summary: Summary, *, rate: float,
                 max_gap: float, min_length: int, progress: bool) -> list[str] | None:  # fmt: skip
    AnyReader = require("rosbags.highlevel").AnyReader
    typesys = require("rosbags.typesys")
    Stores = typesys.Stores
    store = typesys.get_typestore(Stores.ROS1_NOETIC if path.suffix == ".bag" else Stores.ROS2_HUMBLE)
    try:
        reader = AnyReader([path], default_typestore=store)
        reader.open()
    except Exception as e:  # rosbags' reader errors, a truncated or foreign file
        summary.defect("unreadable_bag", path, f"cannot open the bag ({type(e).__name__}: {e})")
        return None
    cutter = Cutter(output, summary, lambda k: f"{base}_{k}", cut_backwards=True, min_length=min_length)
    try:
        topics = {}
        for what, cands, types, kind in (("image", profile.image_topics, IMAGE_TYPES, "missing_images"),
                                         ("odometry", profile.odom_topics, ODOM_TYPES, "missing_odometry")):
            topics[what], why = _choose_topic(reader, cands, types, what)
            if topics[what] is None:
                summary.defect(kind, path, why)
                return None
        info = reader.topics
        bar = tqdm(total=info[topics["image"]].msgcount + info[topics["odometry"]].msgcount, unit="msg",
                   desc=path.name, leave=False, disable=not progress)
        gap_ns, start, prev, open_gaps = max_gap * 1e9, reader.start_time, None, set()
        at = lambda t, topic: f"{topic} at t={(t - start) / 1e9:.3f} s"  # noqa: E731
        t = start
        try:
            for t, (ti, ci, ri), (to, co, ro) in synced_samples(reader, topics["image"], topics["odometry"], rate,
                                                                bar.update):
                if prev is not None and t - prev > gap_ns:
                    summary.defect("time_gap", path, f"no sample for {(t - prev) / 1e9:.3f} s before "
                                   f"t={(t - start) / 1e9:.3f} s (more than --max-gap {max_gap} s); cut here")
                    cutter.cut()
                prev = t
                stale = [(k, tp, tt) for k, tp, tt in (("odometry_gap", topics["odometry"], to),
                                                       ("image_gap", topics["image"], ti)) if t - tt > gap_ns]
                if stale:
                    kind, topic, tt = stale[0]
                    if kind not in open_gaps:
                        summary.defect(kind, path, f"{at(tt, topic)} is the last message {(t - tt) / 1e9:.3f} s "
                                       f"before the sample at t={(t - start) / 1e9:.3f} s (more than --max-gap "
                                       f"{max_gap} s); cut here, the samples in the gap are dropped")
                    open_gaps = {k for k, _, _ in stale}
                    cutter.cut()
                    continue
                open_gaps = set()
                try:
                    pos, yaw = _pose(reader.deserialize(ro, co.msgtype), co.msgtype, profile.ang_offset)
                except Exception as e:  # a truncated / malformed message
                    summary.defect("corrupt_message", path, f"{at(to, co.topic)}: cannot deserialize ({e}); cut here")
                    cutter.cut()
                    continue
                if not (np.isfinite(pos).all() and np.isfinite(yaw)):
                    summary.defect("nan_pose", path, f"{at(to, co.topic)}: non-finite pose; cut here")
                    cutter.cut()
                    continue
                try:
                    jpeg = _image(reader, ci, ri, profile.image_style)
                except images.BadImage as e:
                    summary.defect("corrupt_image", path, f"{at(ti, ci.topic)}: {e}; cut here")
                    cutter.cut()
                    continue
                except images.UnsupportedImage as e:
                    summary.defect("unsupported_image", path, f"{ci.topic}: {e}; bag skipped from here")
                    break
                except Exception as e:  # the message itself does not deserialize
                    summary.defect("corrupt_message", path, f"{at(ti, ci.topic)}: cannot deserialize ({e}); cut here")
                    cutter.cut()
                    continue
                cutter.add(Frame(jpeg, pos, yaw))
        except Exception as e:
            if isinstance(e, InvalidInputError):  # policy "error": the defect itself
                raise
            summary.defect("corrupt_bag", path, f"reading stopped after t={(t - start) / 1e9:.3f} s "
                           f"({type(e).__name__}: {e}); the trajectories before it are kept")
        finally:
            bar.close()
        cutter.cut()
        return cutter.names
    finally:
        reader.close()


def prepare_bags(bags, out, dataset: str, *, image_topics=None, odom_topics=None, ang_offset=None, rate: float = 4.0,
                 max_gap: float | None = None, min_length: int = 8, policy: str = "skip",
                 progress: bool = True) -> Summary:  # fmt: skip
    """Write every bag in ``bags`` (files, ROS2 bag folders, or folders searched recursively) into
    ``out/<traj>/`` with ``dataset``'s profile (resumable); returns the summary.

    ``rate`` (Hz) and ``max_gap`` (s, the longest a topic may be silent before the trajectory is cut;
    default two sample periods, 0.5 s at 4 Hz) must be finite and > 0, ``max_gap`` above one sample
    period; ``ang_offset`` (radians, default the dataset's) finite.
    """
    if not (math.isfinite(rate) and rate > 0):
        raise InvalidInputError(f"--rate must be a finite number of Hz > 0, got {rate}")
    max_gap = 2.0 / rate if max_gap is None else float(max_gap)
    if not (math.isfinite(max_gap) and max_gap > 1.0 / rate):
        raise InvalidInputError(f"--max-gap {max_gap} s must be finite and exceed one sample period (1/{rate} Hz)")
    if ang_offset is not None and not math.isfinite(ang_offset):
        raise InvalidInputError(f"--ang-offset must be a finite number of radians, got {ang_offset}")
    profile = profile_for(dataset, image_topics, odom_topics, ang_offset)
    found, hidden = find_bags(bags)
    sources = [(bag_name(p), p) for p in found]
    check_names(sources)
    settings = {"source": "rosbag", "dataset": dataset, **dataclasses.asdict(profile), "rate": rate,
                "max_gap": max_gap, "min_length": min_length}
    output, summary = Output(out, settings), Summary(policy, Path(out).name)
    summary.hidden = [str(p) for p in hidden]
    for base, path in tqdm(sources, desc=f"prepare {dataset}", unit="bag", disable=not progress):
        done = output.source_done(base)
        if done is not None:
            summary.present.extend(done)
            summary.sources["already_done"] += 1
            continue
        names = _prepare_bag(path, base, profile, output, summary, rate=rate, max_gap=max_gap, min_length=min_length,
                             progress=progress)  # fmt: skip
        if names is None:
            summary.sources["skipped"] += 1
            continue
        output.finish_source(base, {"source": str(path), "trajectories": names})
        summary.sources["processed"] += 1
    output.close()
    output.write_summary(summary, {**settings, "bags": [str(b) for b in bags], "policy": policy})
    return summary
