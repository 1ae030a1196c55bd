"""Data jobs: collect MiniWorld trajectories, encode images, decode tokens, cache a dataset's tokens."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.options import option
from rae_nwm_jax.runners import RunResult, runner


def require_statistics(encoder, unnormalized: bool, how: str, where: str = "") -> None:
    """RAE tokens without latent statistics are raw DINOv2 features, which a model trained on
    normalized tokens (the authors' all are) silently mis-reads: an error unless asked for."""
    if encoder.raw_stats is None and not unnormalized:
        raise InputError(f"the encoder{where} has no RAE latent statistics: pass {how}, or --unnormalized "
                         "for raw (un-normalized) tokens")
    if encoder.raw_stats is not None and unnormalized:
        raise InputError("--unnormalized asks for raw tokens, but latent statistics were given (--stats or the "
                         "encoder folder's stats.npz)")


@dataclasses.dataclass(frozen=True)
class CollectMiniworldJob:
    """``rae-nwm collect miniworld``: drive an exploring agent and write NWM-format trajectories."""

    out: str = option(help="data root: writes <out>/miniworld/<traj>/ and <out>/data_splits/", path="dir")
    env: str = option("OneRoom", "MiniWorld environment, e.g. OneRoom, FourRooms, Maze")
    trajectories: int = option(10, "trajectories to collect")
    seed: int = option(0, "first layout seed", any_int=True)
    steps: int = option(200, "frames per trajectory (4 Hz equivalent)")
    width: int = option(320, "render width")
    height: int = option(240, "render height")


@runner
def run_collect_miniworld(job: CollectMiniworldJob) -> RunResult:
    from rae_nwm_jax.data.miniworld import collect

    names = collect(job.out, job.env, job.trajectories, job.seed, job.steps, job.width, job.height)
    return RunResult({"trajectories": names}, [Path(job.out) / "miniworld"],
                     f"{job.out}/miniworld: wrote {len(names)} trajectories of {job.steps} frames")


@dataclasses.dataclass(frozen=True)
class EncodeJob:
    """``rae-nwm encode``: images -> DINOv2 tokens in one ``.npy``."""

    encoder_dir: str = option(help="converted encoder folder or Hugging Face DINOv2 folder", positional=True)
    images: tuple[str, ...] = option(help="RGB image files", positional=True, nargs="+")
    out: str = option(help="output .npy: [N, L, D] (rae), [N, 1+R+L, D] (hf) or [N, D] (cls)", path="file")
    mode: str = option("rae", "token layout", choices=("rae", "hf", "cls"))
    stats: str | None = option(None, "RAE latent statistics (stat.pt or .npz); rae mode only")
    unnormalized: bool = option(False, "rae mode without RAE latent statistics: raw tokens (by default an error)")
    no_resize: bool = option(False, "keep each image's size (must be a multiple of 14)")
    batch_size: int = option(16, "images per encoder call")


@runner
def run_encode(job: EncodeJob) -> RunResult:
    import numpy as np

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.encoders.dinov2 import RAE_IMAGE_SIZE
    from rae_nwm_jax.encoders.encoder import encode_image_files

    if job.stats and job.mode != "rae":
        raise InputError(f"--stats normalizes rae tokens; it cannot be used with --mode {job.mode}")
    encoder = load_encoder(job.encoder_dir, stats=job.stats, image_size=None if job.no_resize else RAE_IMAGE_SIZE)
    if job.mode == "rae":
        require_statistics(encoder, job.unnormalized, "--stats stat.pt (or stats.npz in the encoder folder)",
                           f" {job.encoder_dir}")
    tokens = encode_image_files(encoder, job.images, mode=job.mode, batch_size=job.batch_size)
    with open(job.out, "wb") as f:  # np.save(path) would append ".npy" to another suffix
        np.save(f, tokens)
    return RunResult({"shape": list(tokens.shape), "dtype": str(tokens.dtype)}, [Path(job.out)],
                     f"{job.out}: {tokens.shape} {tokens.dtype}")


@dataclasses.dataclass(frozen=True)
class DecodeJob:
    """``rae-nwm decode``: (normalised) DINOv2 tokens ``.npy`` -> PNG images with the RAE decoder."""

    decoder_dir: str = option(help="folder written by `rae-nwm convert rae-decoder`", positional=True)
    tokens: str = option(help=".npy of tokens [N, L, D] (or [L, D])", positional=True)
    out: str = option(help="output folder for 00000.png, 00001.png, ...", path="dir")
    batch_size: int = option(8, "token frames per decoder call")


@runner
def run_decode(job: DecodeJob) -> RunResult:
    from rae_nwm_jax.encoders.rae_decoder import decode_token_file

    paths = decode_token_file(job.decoder_dir, job.tokens, job.out, batch_size=job.batch_size)
    return RunResult({"images": len(paths)}, [Path(p) for p in paths], f"{job.out}: wrote {len(paths)} images")


@dataclasses.dataclass(frozen=True)
class CacheTokensJob:
    """``rae-nwm cache-tokens``: encode every frame of an NWM-format data root once (resumable)."""

    data: str = option(help="data root holding <dataset>/<traj>/{t}.jpg")
    encoder: str = option(help="converted encoder folder or Hugging Face DINOv2 folder")
    out: str = option(help="cache directory (resumes if it already holds a partial cache)", path="dir")
    stats: str | None = option(None, "RAE latent statistics (stat.pt or .npz) to normalize tokens")
    datasets: tuple[str, ...] | None = option(None, "dataset folders (default: all under --data)", nargs="+")
    dtype: str = option("float32", "storage dtype (float32: the authors' latents; bfloat16 halves the disk)",
                        choices=("bfloat16", "float16", "float32"))
    batch: int = option(32, "frames per encoder call")
    image_size: int = option(224, "frames are resized to this before encoding")
    on_bad_input: str = option("error", "stop at the first defective trajectory, or skip it and report the count "
                               "at the end", choices=("error", "skip"))
    unnormalized: bool = option(False, "cache raw tokens without RAE latent statistics (the authors' checkpoints "
                                "expect normalized ones; by default missing statistics are an error)")


@runner
def run_cache_tokens(job: CacheTokensJob) -> RunResult:
    from rae_nwm_jax.data import token_cache
    from rae_nwm_jax.api import load_encoder

    encoder = load_encoder(job.encoder, stats=job.stats, image_size=job.image_size)
    require_statistics(encoder, job.unnormalized, "--stats stat.pt (or stats.npz in the encoder folder)",
                       f" {job.encoder}")
    log = token_cache.cache_tokens(
        job.data, job.out, encoder.encode, encoder_id=token_cache.encoder_identity(job.encoder, job.stats),
        datasets=job.datasets, image_size=job.image_size, dtype=job.dtype, batch_size=job.batch,
        policy=job.on_bad_input,
    )
    lines = [log.redone_report(), log.report(), f"{job.out}: token cache complete ({log.total} trajectories skipped)"]
    return RunResult({"skipped": dict(log.counts), "redone": dict(log.redone)}, [Path(job.out)],
                     "\n".join(line for line in lines if line))
