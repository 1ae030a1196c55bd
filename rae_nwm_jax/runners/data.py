"""Data jobs: collect MiniWorld trajectories, encode images, decode tokens, cache a dataset's tokens, compute an
encoder's RAE latent statistics."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.errors import InputError
from rae_nwm_jax.options import count, option
from rae_nwm_jax.runners import RunResult, runner


def require_statistics(encoder, unnormalized: bool, how: str, where: str = "") -> None:
    """RAE tokens without latent statistics are raw DINOv2 features, which a model trained on
    normalized tokens (the authors' all are) silently mis-reads: an error unless asked for. An SD-VAE
    (NWM's latents) has no RAE statistics to give: its scaling factor is its normalization."""
    from rae_nwm_jax.encoders.vae_tokens import VAETokenEncoder

    if isinstance(encoder, VAETokenEncoder):
        if unnormalized:
            raise InputError("--unnormalized is about RAE statistics; the SD-VAE's latents have none (they are "
                             "scaled by its scaling factor, 0.18215, as NWM's)")
        return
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
    encoder: str = option(help="converted encoder folder or Hugging Face DINOv2 folder; for NWM, an SD-VAE folder "
                               "(`rae-nwm convert sd-vae`, or a diffusers AutoencoderKL folder): its latents")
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


@dataclasses.dataclass(frozen=True)
class StatsJob:
    """``rae-nwm stats``: the RAE latent statistics of an encoder, computed on a data root's frames."""

    data: str = option(help="NWM-format data root holding <dataset>/<traj>/{t}.jpg and its split files")
    encoder: str = option(help="converted encoder folder or Hugging Face DINOv2 folder (a stats.npz in it is not "
                          "applied: the statistics are of its raw tokens)")
    out: str = option(help="output .npz (mean, var in the authors' [D, h, w] layout) for --stats of cache-tokens, "
                      "convert dinov2, convert rae-decoder, encode, eval, serve", path="file")
    datasets: tuple[str, ...] | None = option(None, "dataset folders (default: all under --data)", nargs="+")
    split: str = option("train", "split whose frames are encoded (the training split: the frames the model learns "
                        "from, no test frame)")
    split_root: str | None = option(None, "data_splits folder (default: found beside --data)")
    max_frames: int | None = option(None, "encode at most this many frames, evenly spaced over the split's frames "
                                    "(default: all)", type=count)
    image_size: int = option(224, "frames are resized to this before encoding: cache-tokens' --image-size")
    batch: int = option(32, "frames per encoder call")
    on_bad_input: str = option("error", "stop at the first defective trajectory or frame, or skip it and report the "
                               "count at the end", choices=("error", "skip"))


def stats_frames(job: StatsJob, log) -> list[tuple]:
    """``(trajectory, t)`` of every frame the job encodes: each dataset's ``job.split`` trajectories in
    split-file order, frames in time order, then (``max_frames``) the frames at
    ``round(linspace(0, N - 1, max_frames))`` of those N."""
    import numpy as np

    from rae_nwm_jax.data import nwm_format

    root = Path(job.data)
    if job.datasets is not None:
        datasets = list(job.datasets)
    else:
        if not root.is_dir():
            raise InputError(f"--data {root} is not a folder")
        datasets = sorted(p.name for p in root.iterdir() if p.is_dir() and p.name != nwm_format.SPLITS_DIR
                          and nwm_format.list_trajectories(root, p.name))
    split_root = job.split_root if job.split_root is not None else nwm_format.default_split_root(root)
    frames = [(tr, t) for ds in datasets
              for tr in nwm_format.load_split(root, ds, job.split, split_root=split_root, log=log)
              for t in range(len(tr))]
    if not frames:
        raise InputError(f"no frames to encode: the {job.split} split of {datasets or 'no dataset'} under {root} "
                         "holds no usable trajectory")
    if job.max_frames is not None and job.max_frames < len(frames):
        frames = [frames[i] for i in np.round(np.linspace(0, len(frames) - 1, job.max_frames)).astype(int)]
    return frames


@runner
def run_stats(job: StatsJob) -> RunResult:
    """Encode the frames of :func:`stats_frames` with the encoder's raw (un-normalized) ``rae`` tokens,
    prepared exactly as ``cache-tokens`` prepares them (``nwm_format.load_frame`` at ``image_size``, then
    ``[-1, 1]`` and ``x * 0.5 + 0.5``; full batches, the last padded), accumulate the per-position,
    per-channel mean and variance (``encoders.latent_stats.StatsAccumulator``: float64, one pass) and
    write them with ``latent_stats.save_stats`` for ``latent_stats.load_stats``
    (docs/protocol.md#latent-normalization)."""
    import numpy as np
    from tqdm import tqdm

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.data import nwm_format
    from rae_nwm_jax.data.bad_input import BadInputLog, DataError
    from rae_nwm_jax.encoders import latent_stats
    from rae_nwm_jax.encoders.encoder import Encoder

    if Path(job.out).suffix != ".npz":
        raise InputError(f"--out {job.out}: the statistics are written as an .npz (name it e.g. stats.npz)")
    log = BadInputLog(job.on_bad_input)
    frames = stats_frames(job, log)
    loaded = load_encoder(job.encoder, image_size=job.image_size)
    # The raw tokens: statistics of already normalized ones would be ~(0, 1) and normalize nothing.
    encoder = Encoder(loaded.cfg, loaded.params, None, job.image_size, loaded.matmul_precision)
    acc = latent_stats.StatsAccumulator()
    for start in tqdm(range(0, len(frames), job.batch), desc="stats", unit="batch", dynamic_ncols=True):
        images = []
        for tr, t in frames[start:start + job.batch]:
            try:
                images.append(nwm_format.load_frame(tr.frame_path(t), job.image_size))
            except DataError as e:
                log.handle(e)
        if not images:
            continue
        images = nwm_format.to_encoder_range(nwm_format.to_model_range(np.stack(images)))
        pad = job.batch - len(images)
        if pad:  # one program for every batch, as cache-tokens
            images = np.concatenate([images, np.zeros((pad, *images.shape[1:]), images.dtype)])
        tokens = np.asarray(encoder.encode(images))[:job.batch - pad]
        if not np.isfinite(tokens).all():
            raise InputError(f"the encoder {job.encoder} returned NaN/inf tokens for frames from "
                             f"{frames[start][0].frame_path(frames[start][1])} on")
        acc.update(tokens)
    grid = (job.image_size // encoder.patch_size,) * 2
    mean, var = acc.result(grid)
    latent_stats.save_stats(job.out, mean, var)
    text = [log.report(),
            f"{job.out}: RAE latent statistics (mean, var {list(var.shape)}) of {acc.count} frames of the {job.split} "
            f"split, encoder {job.encoder} at {job.image_size} px; per-element variance "
            f"{float(var.min()):.4g} .. {float(var.max()):.4g}. Use them with cache-tokens --stats {job.out} "
            f"(and convert dinov2 / convert rae-decoder --stats {job.out})"]
    return RunResult({"frames": acc.count, "shape": list(var.shape), "skipped": dict(log.counts)}, [Path(job.out)],
                     "\n".join(line for line in text if line))
