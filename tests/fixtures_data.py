"""Raw recordings the data-preparation tests share (imported as ``fixtures_data``; pytest puts tests/
on the path): the drive inside both test bags, stripe-coded frames, and RECON-layout HDF5 files.

``write_bag`` needs ``rosbags`` and ``write_recon`` needs ``h5py`` (the ``prepare`` extra; the tests
that call them skip without them).
"""

import io
import math

import numpy as np
from PIL import Image

# ---------------------------------------------------------------------- the drive inside both bags
# 1 m/s on a circle of radius 1/TURN, standing still from 5 s to 7 s; odometry at 20 Hz (none
# strictly between 11 s and 12 s: the gap), images at 10 Hz 10 ms after each 0.1 s (image 92, at
# 9.21 s, is corrupt); 16 s in all.
TURN, MS = 0.05, 1_000_000
ODOM_TIMES = [j * 50 * MS for j in range(321) if not 220 < j < 240]
IMAGE_TIMES = [k * 100 * MS + 10 * MS for k in range(160)]
CORRUPT = 92


def true_pose(t_s: float):
    """The drive's ``(position [2] in m, yaw in rad)`` at ``t_s`` seconds."""
    s = min(t_s, 5.0) + max(t_s - 7.0, 0.0)  # time spent moving
    return np.array([math.sin(TURN * s) / TURN, (1 - math.cos(TURN * s)) / TURN]), TURN * s


def stripes(k: int, on=(255, 255, 255)) -> np.ndarray:
    """A 32x24 image whose 8 vertical stripes spell ``k`` in binary (survives JPEG and resizing)."""
    img = np.zeros((24, 32, 3), np.uint8)
    for b in range(8):
        if k >> b & 1:
            img[:, 4 * b: 4 * b + 4] = on
    return img


def read_stripes(path, channel=0) -> int:
    """The number a :func:`stripes` image file spells, read on colour ``channel``."""
    arr = np.asarray(Image.open(path).convert("RGB"), np.float32)
    w = arr.shape[1]
    return sum(1 << b for b in range(8) if arr[:, int((b + 0.5) * w / 8), channel].mean() > 128)


def jpeg(arr) -> bytes:
    """``arr`` (uint8 RGB) as JPEG bytes, quality 95."""
    buf = io.BytesIO()
    Image.fromarray(arr).save(buf, format="JPEG", quality=95)
    return buf.getvalue()


def write_bag(path, ros2: bool, topics: dict | None = None, compressed: bool | None = None, scale: int = 1):
    """ROS1: CompressedImage on SCAND's /image_raw/compressed; ROS2 (MCAP): raw bgr8 Image, red stripes.

    ``topics``: ``{"odom": name, "image": name}`` instead of those; ``compressed``: CompressedImage
    (JPEG) frames in either format (default: ROS1 only); ``scale``: frames ``scale`` times larger
    (32x24 by default; 5 gives a 160x120 camera)."""
    from rosbags.typesys import Stores, get_typestore

    ts = get_typestore(Stores.ROS2_HUMBLE if ros2 else Stores.ROS1_NOETIC)
    T = ts.types
    stamp = lambda t: T["builtin_interfaces/msg/Time"](sec=t // 10**9, nanosec=t % 10**9)  # noqa: E731
    header = lambda t: T["std_msgs/msg/Header"](**({} if ros2 else {"seq": 0}), stamp=stamp(t), frame_id="base")  # noqa: E731
    vec = lambda: T["geometry_msgs/msg/Vector3"](x=0.0, y=0.0, z=0.0)  # noqa: E731
    compressed = not ros2 if compressed is None else compressed
    odom_t, image_t = "nav_msgs/msg/Odometry", "sensor_msgs/msg/CompressedImage" if compressed else "sensor_msgs/msg/Image"
    serialize = ts.serialize_cdr if ros2 else ts.serialize_ros1
    msgs = []
    for t in ODOM_TIMES:
        (x, y), yaw = true_pose(t / 1e9)
        pose = T["geometry_msgs/msg/Pose"](position=T["geometry_msgs/msg/Point"](x=x, y=y, z=0.0),
                                           orientation=T["geometry_msgs/msg/Quaternion"](
                                               x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        msg = T[odom_t](header=header(t), child_frame_id="base", pose=T["geometry_msgs/msg/PoseWithCovariance"](
            pose=pose, covariance=np.zeros(36)), twist=T["geometry_msgs/msg/TwistWithCovariance"](
            twist=T["geometry_msgs/msg/Twist"](linear=vec(), angular=vec()), covariance=np.zeros(36)))
        msgs.append((t, "odom", serialize(msg, odom_t)))
    for k, t in enumerate(IMAGE_TIMES):
        if not compressed:  # bgr8 bytes (0, 0, 255): red stripes once decoded to RGB; the corrupt one is truncated
            data = stripes(k, on=(0, 0, 255)).reshape(-1)[: 100 if k == CORRUPT else None]
            msg = T[image_t](header=header(t), height=24, width=32, encoding="bgr8", is_bigendian=0, step=96,
                             data=data)
        else:
            big = stripes(k).repeat(scale, 0).repeat(scale, 1)
            data = b"\xff\xd8 not a jpeg" if k == CORRUPT else jpeg(big)
            msg = T[image_t](header=header(t), format="jpeg", data=np.frombuffer(data, np.uint8))
        msgs.append((t, "image", serialize(msg, image_t)))
    if ros2:
        from rosbags.rosbag2 import StoragePlugin, Writer

        writer = Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)
    else:
        from rosbags.rosbag1 import Writer

        writer = Writer(path)
    topics = topics or {"odom": "/wheel/odom" if ros2 else "/odom", "image": "/front/image_raw" if ros2 else
                        "/image_raw/compressed"}
    with writer:
        conns = {k: writer.add_connection(topics[k], {"odom": odom_t, "image": image_t}[k], typestore=ts)
                 for k in topics}
        for t, kind, raw in sorted(msgs, key=lambda m: m[0]):
            writer.write(conns[kind], t, raw)


def write_recon(path, n: int, seed: int, corrupt=(), nan=()):
    """A RECON-layout HDF5 file: jackal/position (T, 3), jackal/yaw (T,), images/rgb_left (JPEG bytes)."""
    import h5py

    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.normal(0, 0.2, n))
    pos = np.cumsum(0.25 * np.stack([np.cos(yaw), np.sin(yaw), np.full(n, 0.01)], 1), 0)
    pos[list(nan)] = np.nan
    frames = [b"corrupt bytes" if i in corrupt else jpeg(stripes(i + seed)) for i in range(n)]
    with h5py.File(path, "w") as f:
        f["jackal/position"] = pos
        f["jackal/yaw"] = yaw
        f["images/rgb_left"] = np.array(frames)  # fixed-length bytes, as numpy stores a list of bytes
    return pos, yaw, frames
