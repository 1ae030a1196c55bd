"""RECON HDF5 files -> NWM-format trajectories, as NoMaD's ``process_recon.py``.

Each ``<raw>/recon_release/<name>.hdf5`` (or ``<raw>/<name>.hdf5``) is one trajectory named
``<name>`` (the file name up to its first dot): ``jackal/position`` ``(T, 3)`` (RECON's x, y, z) or
``(T, 2)`` metres, of which ``[:, :2]`` is kept, and ``jackal/yaw`` ``(T,)`` or ``(T, 1)`` radians are
the poses, ``images/rgb_left[i]`` the JPEG of frame i, kept as recorded (no resampling, no cutting,
the bytes written unchanged, as ``process_recon.py`` does: the frames must already be at the NWM
format's 4 Hz). A corrupt frame or a non-finite pose ends the trajectory there and
the pieces are named ``<name>_0``, ``<name>_1``, ...; an unreadable file, missing datasets, arrays
of another shape (``malformed_odometry``) or pose and image counts that differ skip the file. Each
is counted in the summary. Hidden files (``._<name>.hdf5`` AppleDouble copies that macOS leaves
beside each file, whose trajectory name would be empty) are not read and are counted apart.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from tqdm import tqdm

from rae_nwm_jax.data.bad_input import DataError
from rae_nwm_jax.errors import InputFileNotFoundError
from rae_nwm_jax.prepare import images
from rae_nwm_jax.prepare.common import Cutter, Frame, Output, Summary, check_names, is_hidden, require

POSITION, YAW, RGB = "jackal/position", "jackal/yaw", "images/rgb_left"
SUFFIXES = (".hdf5", ".h5")


def find_files(raw_dir) -> tuple[list[Path], list[Path]]:
    """The HDF5 files of a RECON download, under ``recon_release/`` if present (NoMaD's layout), sorted:
    ``(files, hidden)``, the hidden ones (``common.is_hidden``) apart and never read."""
    raw = Path(raw_dir)
    if not raw.is_dir():
        raise InputFileNotFoundError(f"RECON folder {raw} does not exist")
    folder = raw / "recon_release" if (raw / "recon_release").is_dir() else raw
    found = sorted(p for p in folder.iterdir() if p.is_file() and p.suffix in SUFFIXES)
    files, hidden = [p for p in found if not is_hidden(p)], [p for p in found if is_hidden(p)]
    if not files:
        also = f" (only {len(hidden)} hidden files such as {hidden[0].name}, which are not data)" if hidden else ""
        raise InputFileNotFoundError(f"no .hdf5 files in {folder}{also}; expected RECON's recon_release/*.hdf5")
    return files, hidden


def _frame_bytes(value) -> bytes:
    """One ``images/rgb_left`` entry (fixed-length bytes, variable-length uint8 or an opaque blob) as bytes."""
    if isinstance(value, (bytes, np.bytes_)):
        return bytes(value)
    return np.asarray(value).tobytes()


def _shape_defect(positions: np.ndarray, yaws: np.ndarray) -> str | None:
    """Why the pose arrays are not RECON's (position ``(T, 2|3)``, yaw ``(T,)`` or ``(T, 1)``), or None."""
    if positions.ndim != 2 or positions.shape[1] not in (2, 3):
        return f"{POSITION} has shape {positions.shape}; expected (T, 3) (x, y, z) or (T, 2) metres"
    if not (yaws.ndim == 1 or (yaws.ndim == 2 and yaws.shape[1] == 1)):
        return f"{YAW} has shape {yaws.shape}; expected (T,) or (T, 1) radians"
    return None


def _read(path: Path, summary: Summary):
    """``(positions [T, 2], yaws [T], jpeg entries)`` of one file, or None (counted) when it cannot be used."""
    h5py = require("h5py")
    try:
        with h5py.File(path, "r") as f:
            missing = [k for k in (POSITION, YAW, RGB) if k not in f]
            if missing:
                kind = "missing_images" if missing == [RGB] else "missing_odometry"
                summary.defect(kind, path, f"no {', '.join(missing)} in this file (RECON layout: {POSITION}, "
                               f"{YAW}, {RGB})")
                return None
            positions, yaws = np.asarray(f[POSITION][()], np.float64), np.asarray(f[YAW][()], np.float64)
            why = _shape_defect(positions, yaws)
            if why is not None:
                summary.defect("malformed_odometry", path, why)
                return None
            positions, yaws = positions[:, :2], yaws.reshape(len(yaws))
            frames = [_frame_bytes(v) for v in f[RGB][()]]
    except DataError:
        raise
    except Exception as e:  # h5py raises OSError (and others) for truncated or non-HDF5 files
        summary.defect("unreadable_file", path, f"cannot read the HDF5 file ({type(e).__name__}: {e})")
        return None
    if not (len(positions) == len(yaws) == len(frames)):
        summary.defect("length_mismatch", path, f"{len(positions)} positions, {len(yaws)} yaws and {len(frames)} "
                       "images; they must match frame for frame")
        return None
    return positions, yaws, frames


def prepare_recon(raw_dir, out, *, min_length: int = 8, policy: str = "skip", max_files: int | None = None,
                  progress: bool = True) -> Summary:  # fmt: skip
    """Write every RECON file under ``raw_dir`` into ``out/<name>/`` (resumable); returns the summary."""
    files, hidden = find_files(raw_dir)
    sources = [(p.name.split(".")[0], p) for p in files[:max_files]]
    check_names(sources)
    output, summary = Output(out, {"source": "recon", "min_length": min_length}), Summary(policy, Path(out).name)
    summary.hidden = [p.name for p in hidden]
    for base, path in tqdm(sources, desc="prepare recon", unit="file", disable=not progress):
        done = output.source_done(base)
        if done is not None:
            summary.present.extend(done)
            summary.sources["already_done"] += 1
            continue
        read = _read(path, summary)
        if read is None:
            summary.sources["skipped"] += 1
            continue
        positions, yaws, jpegs = read
        frames: list[Frame | None] = []
        for i, (data, pos, yaw) in enumerate(zip(jpegs, positions, yaws)):
            if not (np.isfinite(pos).all() and np.isfinite(yaw)):
                summary.defect("nan_pose", path, f"frame {i}: non-finite pose {pos.tolist()}, {yaw}; the "
                               "trajectory is cut here")
                frames.append(None)
                continue
            try:
                frames.append(Frame(images.processed_jpeg(images.decode_bytes(data), "keep", data), pos, float(yaw)))
            except images.BadImage as e:
                summary.defect("corrupt_image", path, f"{RGB}[{i}]: {e}; the trajectory is cut here")
                frames.append(None)
        whole = all(f is not None for f in frames)
        cutter = Cutter(output, summary, (lambda k: base) if whole else (lambda k: f"{base}_{k}"),
                        cut_backwards=False, min_length=min_length)
        for frame in frames:
            cutter.add(frame) if frame is not None else cutter.cut()
        cutter.cut()
        output.finish_source(base, {"source": str(path), "trajectories": cutter.names})
        summary.sources["processed"] += 1
    output.close()
    output.write_summary(summary, {"source": "recon", "raw": str(raw_dir), "min_length": min_length, "policy": policy,
                                   "max_files": max_files})
    return summary
