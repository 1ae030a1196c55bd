"""Reader for the NWM / NoMaD processed navigation format (docs/data.md#nwm-format; frames:
docs/protocol.md#frames-and-images).

On disk::

    <data_root>/<dataset>/<traj>/{0..T-1}.jpg
    <data_root>/<dataset>/<traj>/traj_data.pkl      {"position": (T, 2) metres, "yaw": (T,) radians}
    <split_root>/<dataset>/{train,test}/traj_names.txt   one trajectory name per line

NWM reads each dataset's ``data_folder`` from its config and the split folders
``data_splits/<name>/{train,test}`` relative to the working directory (the repository), so the
splits usually sit beside the data, not inside it. ``default_split_root`` therefore looks for
``<data_root>/data_splits`` and then ``<data_root>/../data_splits``; pass ``split_root`` to choose.
Yaw is counter-clockwise with the robot's forward along +x of its own frame; frames are 4 Hz.
Matterport3D / Habitat-format trajectories (the dataset folder ``mp3d``, recognised by that name as
the authors' ``datasets.py`` does) store positions as ``(y, x)`` and yaw unwrapped: on load the two
position columns are swapped and yaw is wrapped to ``[-pi, pi)`` (:func:`habitat_to_nwm`).

Images (``load_frame``): exactly NWM's ``CenterCropAR`` (4:3, torchvision ``center_crop``
rounding, zero padding when the crop exceeds the image) then ``transforms.Resize((224, 224))``.
NWM applies both to PIL images, for which torchvision calls PIL's ``Image.resize(BILINEAR)``
(bilinear with PIL's built-in antialiasing support scaling), so using PIL here matches the reference
bit for bit (uint8). torchvision's tensor path, ``F.interpolate(bilinear, antialias=True)``, is not what NWM
runs; against it this resize differs by at most 1 uint8 level after rounding
(``tests/test_nwm_format.py::test_resize_close_to_torch_antialiased_bilinear``). Model inputs are ``x * 2 - 1`` in ``[-1, 1]``; the encoder gets ``x * 0.5 + 0.5``.
"""

from __future__ import annotations

import dataclasses
import math
import os
import pickle
from pathlib import Path

import numpy as np
from PIL import Image

from rae_nwm_jax.data import frames
from rae_nwm_jax.data.bad_input import BadInputLog, DataError
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError


@dataclasses.dataclass(frozen=True)
class DatasetSpec:
    """Per-dataset constants. ``metric_waypoint_spacing``: mean distance between 4 Hz frames (m)."""

    metric_waypoint_spacing: float
    note: str = ""


DATASETS: dict[str, DatasetSpec] = {
    "recon": DatasetSpec(0.25),
    # The authors' RAE-NWM config/data_config.yaml and the paper's supplement: 0.36 (NWM's and NoMaD's
    # configs say 0.38, which puts SCAND actions 5 % off for RAE-NWM checkpoints).
    "scand": DatasetSpec(0.36, "RAE-NWM's data_config.yaml and the paper's supplement; NWM/NoMaD say 0.38"),
    "sacson": DatasetSpec(0.255),
    "tartan_drive": DatasetSpec(0.72),
    "go_stanford": DatasetSpec(0.12),
    # rae_nwm_jax.data.miniworld.collect drives at this nominal step per 4 Hz frame.
    "miniworld": DatasetSpec(0.25, "collector's nominal forward step per frame"),
}

IMAGE_ASPECT_RATIO = 4 / 3
IMAGE_SIZE = 224
TRAJ_DATA = "traj_data.pkl"
SPLITS_DIR = "data_splits"


def spacing_for(dataset: str, spacing: float | None = None, *, what: str = "spacing") -> float:
    """The dataset's ``metric_waypoint_spacing`` (m); ``spacing`` overrides / serves unknown datasets.

    Every command takes its metres per action unit from here, so ``spacing`` must be a finite number
    > 0 (a negative one flips dx, dy; nan makes every action NaN): else ``InvalidInputError`` naming
    ``what`` (the flag or config key it came from), the value and the dataset.
    """
    if spacing is not None:
        number = isinstance(spacing, (int, float, np.integer, np.floating)) and not isinstance(spacing, bool)
        if not (number and math.isfinite(spacing) and spacing > 0):
            raise InvalidInputError(f"{what}={spacing!r} for dataset {dataset!r}: a metric_waypoint_spacing must "
                                    "be a finite number of metres > 0 (the mean distance between 4 Hz frames)")
        return float(spacing)
    if dataset not in DATASETS:
        raise UnknownKeyError(
            f"no metric_waypoint_spacing known for dataset {dataset!r} (known: {sorted(DATASETS)}); "
            "pass spacing= for it"
        )
    return DATASETS[dataset].metric_waypoint_spacing


# ---------------------------------------------------------------------------------------- images


def center_crop_aspect(img: Image.Image, ar: float = IMAGE_ASPECT_RATIO) -> Image.Image:
    """NWM's ``CenterCropAR``: center-crop a PIL image to aspect ``ar`` (w/h), torchvision rounding,
    zero columns where the window is wider than the image (``frames.crop_window``; PIL's ``crop``
    fills outside the image with zeros)."""
    w, h = img.size
    top, left, th, tw = frames.crop_window(h, w, ar)
    return img.crop((left, top, left + tw, top + th))


def preprocess_pil(img: Image.Image, size: int = IMAGE_SIZE) -> np.ndarray:
    """4:3 center crop, then PIL's bilinear (antialiased) resize to ``size x size``: uint8 ``[size, size, 3]``,
    computed by :func:`rae_nwm_jax.data.frames.prepare_frames` (bit for bit PIL's ``Image.resize(BILINEAR)``
    of :func:`center_crop_aspect`)."""
    return frames.prepare_frames(np.asarray(img.convert("RGB")), size)


def load_frame(path, size: int = IMAGE_SIZE) -> np.ndarray:
    """Decode and preprocess one JPEG: uint8 ``[size, size, 3]``.

    Raises ``DataError`` (kind ``missing_image`` / ``corrupt_image``) naming the file.
    """
    try:
        with Image.open(path) as img:
            img.load()
            return preprocess_pil(img, size)
    except FileNotFoundError:
        raise DataError("missing_image", path, "frame image is missing") from None
    except (OSError, SyntaxError, ValueError) as e:  # PIL reports undecodable/truncated files as these
        raise DataError("corrupt_image", path, f"cannot decode image ({e}); re-extract this frame") from None


def to_model_range(frames_u8: np.ndarray) -> np.ndarray:
    """uint8 ``[..., H, W, 3]`` -> float32 in ``[-1, 1]`` (``x * 2 - 1`` with ``x = u8 / 255``)."""
    return frames_u8.astype(np.float32) * (2.0 / 255.0) - 1.0


def to_encoder_range(frames):
    """Model-range images ``[..., H, W, 3]`` in ``[-1, 1]`` -> ``[0, 1]`` for the encoder (``x * 0.5 + 0.5``)."""
    return frames * 0.5 + 0.5


# ---------------------------------------------------------------------------------- trajectories


@dataclasses.dataclass(frozen=True)
class Trajectory:
    """One trajectory: ``positions [T, 2]`` metres and ``yaws [T]`` radians, frames ``path/{t}.jpg``."""

    dataset: str
    name: str
    path: Path
    positions: np.ndarray
    yaws: np.ndarray

    def __len__(self) -> int:
        return len(self.yaws)

    def frame_path(self, t: int) -> Path:
        return self.path / f"{t}.jpg"


MATTERPORT_DATASETS = ("mp3d",)  # the authors' datasets.py: `if self.dataset_name == "mp3d"`


def habitat_to_nwm(positions: np.ndarray, yaws: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Matterport3D / Habitat poses -> this format: ``positions [T, 2]`` with the columns swapped
    (``[:, [1, 0]]``) and ``yaws [T]`` wrapped to ``[-pi, pi)`` as ``(yaw + pi) % (2 pi) - pi``
    (the authors' ``datasets.py``, ``_compute_actions``)."""
    return positions[:, [1, 0]], (yaws + np.pi) % (2 * np.pi) - np.pi


# What a pickle read here may reference: numpy arrays, dtypes and scalars (both numpy module
# layouts, pickle protocols 2-5), and plain containers. Anything else would let a crafted file run
# code when read.
_PICKLE_ALLOWED = {
    (mod, name)
    for mod in ("numpy.core.multiarray", "numpy._core.multiarray")
    for name in ("_reconstruct", "scalar")
} | {(mod, "_frombuffer") for mod in ("numpy.core.numeric", "numpy._core.numeric")} | {
    ("numpy", "ndarray"), ("numpy", "dtype"), ("collections", "OrderedDict"), ("builtins", "list"),
    ("builtins", "dict"), ("builtins", "tuple"), ("builtins", "float"), ("builtins", "int"),
    ("_codecs", "encode")}


class _ArraysOnlyUnpickler(pickle.Unpickler):
    what = "this file"

    def find_class(self, module, name):
        if (module, name) in _PICKLE_ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(
            f"refused to load {module}.{name}: {self.what} may hold only numpy arrays and plain containers"
        )


def load_plain_pickle(path, what: str):
    """Unpickle ``path`` admitting only numpy arrays and plain containers (no other global is ever
    imported or called). A refused global raises ``pickle.UnpicklingError`` naming it and ``what``."""
    with open(path, "rb") as f:
        unpickler = _ArraysOnlyUnpickler(f)
        unpickler.what = what
        return unpickler.load()


def read_traj_data(traj_dir) -> tuple[np.ndarray, np.ndarray]:
    """Load and validate ``traj_dir/traj_data.pkl``: ``(positions [T, 2] float64, yaws [T] float64)``.

    Raises ``DataError`` for a missing or malformed file, a position/yaw length mismatch, or
    non-finite poses, naming the file.
    """
    path = Path(traj_dir) / TRAJ_DATA
    if not path.is_file():
        raise DataError("missing_traj_data", path, "traj_data.pkl is missing")
    try:
        data = load_plain_pickle(path, TRAJ_DATA)
        positions = np.asarray(data["position"], np.float64)
        yaws = np.asarray(data["yaw"], np.float64)
    except Exception as e:  # unpickling arbitrary bytes can raise nearly anything
        raise DataError(
            "malformed_traj_data", path,
            f"cannot read a dict with 'position' and 'yaw' ({type(e).__name__}: {e})",
        ) from None
    if yaws.ndim == 2 and yaws.shape[1] == 1:  # some converters store yaw as (T, 1)
        yaws = yaws[:, 0]
    if positions.ndim != 2 or positions.shape[1] != 2 or yaws.ndim != 1:
        raise DataError(
            "malformed_traj_data", path,
            f"expected position (T, 2) and yaw (T,), got {positions.shape} and {yaws.shape}",
        )
    if len(positions) != len(yaws):
        raise DataError(
            "length_mismatch", path, f"position has {len(positions)} rows but yaw has {len(yaws)}"
        )
    bad = ~(np.isfinite(positions).all(axis=1) & np.isfinite(yaws))
    if bad.any():
        raise DataError(
            "nan_pose", path, f"{int(bad.sum())} non-finite poses, first at frame {int(np.argmax(bad))}"
        )
    return positions, yaws


def load_trajectory(data_root, dataset: str, name: str, min_length: int = 1) -> Trajectory:
    """Read one trajectory and check it is usable: poses valid, ``>= min_length`` frames, all JPEGs present.
    A Matterport3D dataset's poses are converted (:func:`habitat_to_nwm`).

    Raises ``DataError``: ``missing_trajectory``, the ``read_traj_data`` kinds, ``too_short``
    (fewer than ``min_length`` = context + max horizon frames), ``missing_image``.
    """
    path = Path(data_root) / dataset / name
    if not path.is_dir():
        raise DataError("missing_trajectory", path, "trajectory directory does not exist")
    positions, yaws = read_traj_data(path)
    if dataset in MATTERPORT_DATASETS:
        positions, yaws = habitat_to_nwm(positions, yaws)
    if len(yaws) < min_length:
        raise DataError(
            "too_short", path / TRAJ_DATA,
            f"{len(yaws)} frames, fewer than the {min_length} needed (context + max horizon)",
        )
    present = set(os.listdir(path))
    for t in range(len(yaws)):
        if f"{t}.jpg" not in present:
            raise DataError("missing_image", path / f"{t}.jpg", f"frame {t} of {len(yaws)} is missing")
    return Trajectory(dataset, name, path, positions, yaws)


def has_split_root(data_root) -> bool:
    """Whether :func:`default_split_root` finds a ``data_splits`` folder for ``data_root``."""
    return any((cand / SPLITS_DIR).is_dir() for cand in (Path(data_root), Path(data_root).parent))


def default_split_root(data_root) -> Path:
    """``<data_root>/data_splits`` if present, else ``<data_root>/../data_splits`` (NWM's layout)."""
    root = Path(data_root)
    for cand in (root / SPLITS_DIR, root.parent / SPLITS_DIR):
        if cand.is_dir():
            return cand
    raise InputFileNotFoundError(
        f"no {SPLITS_DIR}/ found in {root} or {root.parent}; pass the split root explicitly"
    )


def read_split(split_root, dataset: str, split: str) -> list[str]:
    """Trajectory names in ``<split_root>/<dataset>/<split>/traj_names.txt`` (blank lines ignored)."""
    path = Path(split_root) / dataset / split / "traj_names.txt"
    if not path.is_file():
        raise InputFileNotFoundError(f"split file {path} is missing (expected one trajectory name per line)")
    return [line.strip() for line in path.read_text().splitlines() if line.strip()]


def load_split(
    data_root,
    dataset: str,
    split: str,
    *,
    split_root=None,
    min_length: int = 1,
    log: BadInputLog | None = None,
) -> list[Trajectory]:
    """Every usable trajectory of ``dataset``'s ``split``, in split-file order.

    A defective trajectory raises (policy "error") or is counted in ``log`` and left out ("skip").
    """
    log = log or BadInputLog("error")
    names = read_split(split_root if split_root is not None else default_split_root(data_root), dataset, split)
    trajs = []
    for name in names:
        try:
            trajs.append(load_trajectory(data_root, dataset, name, min_length))
        except DataError as e:
            log.handle(e)
    return trajs


def list_trajectories(data_root, dataset: str) -> list[str]:
    """Names of all trajectory directories (those holding ``traj_data.pkl``) of ``dataset``, sorted."""
    d = Path(data_root) / dataset
    if not d.is_dir():
        raise InputFileNotFoundError(f"dataset directory {d} does not exist")
    return sorted(p.name for p in d.iterdir() if (p / TRAJ_DATA).is_file())


def write_trajectory(traj_dir, frames_u8, positions, yaws) -> None:
    """Write one trajectory in the NWM format: ``{t}.jpg`` (quality 95) and ``traj_data.pkl``."""
    traj_dir = Path(traj_dir)
    traj_dir.mkdir(parents=True, exist_ok=True)
    for t, frame in enumerate(frames_u8):
        Image.fromarray(np.asarray(frame, np.uint8)).save(traj_dir / f"{t}.jpg", quality=95)
    with open(traj_dir / TRAJ_DATA, "wb") as f:
        pickle.dump({"position": np.asarray(positions, np.float64), "yaw": np.asarray(yaws, np.float64)}, f)


def write_splits(split_root, dataset: str, splits: dict[str, list[str]]) -> None:
    """Write ``<split_root>/<dataset>/<split>/traj_names.txt`` for each ``split -> names``."""
    for split, names in splits.items():
        d = Path(split_root) / dataset / split
        d.mkdir(parents=True, exist_ok=True)
        (d / "traj_names.txt").write_text("".join(f"{n}\n" for n in names))


def synthetic_level(traj_index: int, t: int) -> int:
    """Grey level of frame ``t`` of synthetic trajectory ``traj_index`` (so tests can tell frames apart)."""
    return (37 * traj_index + 5 * t) % 200 + 20


def write_synthetic_dataset(
    data_root, dataset: str, num_trajs: int, length: int, *, image_hw=(60, 80), seed: int = 0,
    num_test: int = 1,
) -> list[str]:
    """A small random-walk dataset in the NWM format, for tests and benchmarks.

    Trajectory ``i`` is named ``traj_{i}``; its frame ``t`` is a uniform grey image of level
    ``synthetic_level(i, t)``; poses are a smooth random walk (about 0.3 m per frame). The last
    ``num_test`` trajectories form the test split, the rest train; splits go to
    ``<data_root>/data_splits``. Returns the names.
    """
    rng = np.random.default_rng(seed)
    names = [f"traj_{i}" for i in range(num_trajs)]
    h, w = image_hw
    for i, name in enumerate(names):
        yaws = np.cumsum(rng.normal(0, 0.3, length)) + rng.uniform(-np.pi, np.pi)
        steps = 0.3 * np.stack([np.cos(yaws), np.sin(yaws)], axis=1)
        positions = np.cumsum(steps, axis=0) + rng.normal(0, 5, 2)
        frames = np.stack([np.full((h, w, 3), synthetic_level(i, t), np.uint8) for t in range(length)])
        write_trajectory(Path(data_root) / dataset / name, frames, positions, np.angle(np.exp(1j * yaws)))
    write_splits(Path(data_root) / SPLITS_DIR, dataset,
                 {"train": names[: num_trajs - num_test], "test": names[num_trajs - num_test:]})
    return names
