"""Checkpoint jobs: outside checkpoints (Hugging Face DINOv2, the RAE decoder, the authors' RAE-NWM)
into this package's folders, the world model back to the authors' layout, and parameter counts."""

from __future__ import annotations

import dataclasses
from pathlib import Path

from rae_nwm_jax.options import count, option
from rae_nwm_jax.runners import RunResult, runner
from rae_nwm_jax.runners.evaluate import TRUST_HELP

LICENSE_HELP = ("license field of the model card (a Hugging Face identifier, e.g. apache-2.0, mit); default: the "
                "source's model card's, else 'other' with the license stated as unknown")


@dataclasses.dataclass(frozen=True)
class ParamsJob:
    """``rae-nwm params``: the parameter count of a world-model config, by part."""

    config: str = option("rae_nwm_b", "config name (rae_nwm_jax/configs) or a path to a .py file")
    overrides: tuple[str, ...] = option((), "override a config entry, e.g. --set model.in_dim=768 (repeatable)",
                                        flag="--set", nargs="append")


@runner
def run_params(job: ParamsJob) -> RunResult:
    import contextlib
    import io

    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.model.family import print_param_count

    buf = io.StringIO()
    with contextlib.redirect_stdout(buf):
        print_param_count(job.config, apply_overrides(load_config(job.config), job.overrides))
    return RunResult({}, [], buf.getvalue().rstrip("\n"))


def _with_notes(notes: list[str], out: str, first: str) -> RunResult:
    """A conversion's result: its notes (what was skipped or inferred) under the first line."""
    return RunResult({"notes": notes}, [Path(out)], "\n".join([first, *(f"note: {n}" for n in notes)]))


@dataclasses.dataclass(frozen=True)
class ConvertDinov2Job:
    """``rae-nwm convert dinov2``: Hugging Face DINOv2 folder -> Flax encoder folder."""

    src: str = option(help="HF DINOv2 folder (config.json + model.safetensors or pytorch_model.bin): a local path, "
                           "a repo id (facebook/dinov2-with-registers-base) or hf://org/name[@revision][/path]",
                      positional=True)
    out: str = option(help="output folder (with a model card README.md)", positional=True, path="dir")
    stats: str | None = option(None, "RAE latent statistics (stat.pt or .npz with mean, var) to bundle")
    license: str | None = option(None, LICENSE_HELP)


@runner
def run_convert_dinov2(job: ConvertDinov2Job) -> RunResult:
    from rae_nwm_jax.convert.hf_dinov2 import convert_dinov2

    out = convert_dinov2(job.src, job.out, stats=job.stats, license=job.license)
    return RunResult({"out": str(out)}, [Path(out)], str(out))


@dataclasses.dataclass(frozen=True)
class ConvertDecoderJob:
    """``rae-nwm convert rae-decoder``: the RAE decoder's PyTorch state_dict -> Flax decoder folder."""

    src: str = option(help="decoder state_dict (model.pt): a local file or hf://org/name[@revision]/path", positional=True)
    out: str = option(help="output folder (config.json + orbax variables/)", positional=True, path="dir")
    config: str | None = option(None, "decoder_config.json (HF ViTMAEConfig); default: released ViT-XL")
    stats: str | None = option(None, "RAE latent statistics stat.pt {mean, var} used to un-normalise")
    license: str | None = option(None, LICENSE_HELP)
    trust_checkpoint: bool = option(False, TRUST_HELP)


@runner
def run_convert_decoder(job: ConvertDecoderJob) -> RunResult:
    from rae_nwm_jax.convert.torch_rae_decoder import convert_rae_decoder_to_dir

    conv = convert_rae_decoder_to_dir(job.src, job.out, config_json=job.config, stats=job.stats,
                                      trust=job.trust_checkpoint, license=job.license)
    return _with_notes(conv.notes, job.out, f"{job.out}: {conv.cfg}")


@dataclasses.dataclass(frozen=True)
class ConvertRaenwmJob:
    """``rae-nwm convert raenwm``: the authors' PyTorch CDiT-DH checkpoint -> world-model folder."""

    src: str = option(help="training checkpoint (*.pth.tar: model, ema, args, ...) or a bare state_dict: a local "
                           "file or hf://org/name[@revision]/path", positional=True)
    out: str = option(help="output folder (config.json + orbax variables/)", positional=True, path="dir")
    weights: str | None = option(None, "which weights (default: ema if present)", choices=("ema", "model"))
    heads: int | None = option(None, "backbone heads when the file does not record them", type=count)
    head_heads: int | None = option(None, "DDT-head heads when the file does not record them", type=count)
    license: str | None = option(None, LICENSE_HELP)
    trust_checkpoint: bool = option(False, TRUST_HELP)


@runner
def run_convert_raenwm(job: ConvertRaenwmJob) -> RunResult:
    from rae_nwm_jax.convert.torch_raenwm import convert_raenwm_to_dir

    conv = convert_raenwm_to_dir(job.src, job.out, weights=job.weights, heads=job.heads, head_heads=job.head_heads,
                                 trust=job.trust_checkpoint, license=job.license)
    return _with_notes(conv.notes, job.out, f"{job.out}: converted {job.src}")


@dataclasses.dataclass(frozen=True)
class ConvertNwmJob:
    """``rae-nwm convert nwm``: NWM's PyTorch CDiT checkpoint (facebookresearch/nwm) -> world-model folder."""

    src: str = option(help="NWM training checkpoint (*.pth.tar: model, ema, opt, ...) or a bare state_dict: a local "
                           "file or hf://org/name[@revision]/path", positional=True)
    out: str = option(help="output folder (config.json with model.family 'nwm' + orbax variables/)", positional=True,
                      path="dir")
    weights: str = option("ema", "which weights of a training checkpoint", choices=("ema", "model"))
    heads: int | None = option(None, "attention heads when neither the file nor NWM's sizes (S/B/L/XL) tell them",
                               type=count)
    license: str | None = option(None, LICENSE_HELP)
    trust_checkpoint: bool = option(False, TRUST_HELP)


@runner
def run_convert_nwm(job: ConvertNwmJob) -> RunResult:
    from rae_nwm_jax.convert.torch_nwm import convert_nwm_to_dir

    cfg = convert_nwm_to_dir(job.src, job.out, weights=job.weights, trust=job.trust_checkpoint, heads=job.heads,
                             license=job.license)
    return RunResult({"out": job.out}, [Path(job.out)], f"{job.out}: NWM CDiT hidden {cfg.hidden}, depth {cfg.depth}, "
                     f"latents {cfg.grid}x{cfg.grid}x{cfg.in_dim}, context {cfg.context} ({job.weights} weights of {job.src})")


@dataclasses.dataclass(frozen=True)
class ConvertSdVaeJob:
    """``rae-nwm convert sd-vae``: a diffusers AutoencoderKL folder (NWM's stabilityai/sd-vae-ft-ema) -> Flax folder."""

    src: str = option(help="diffusers folder (config.json + diffusion_pytorch_model.safetensors, or a pipeline's vae/): "
                           "a local path, a repo id (stabilityai/sd-vae-ft-ema) or hf://org/name[@revision][/path]",
                      positional=True)
    out: str = option(help="output folder, usable as cache-tokens --encoder and eval --decoder", positional=True,
                      path="dir")
    license: str | None = option(None, LICENSE_HELP)


@runner
def run_convert_sd_vae(job: ConvertSdVaeJob) -> RunResult:
    from rae_nwm_jax.convert.diffusers_vae import convert_sd_vae

    out = convert_sd_vae(job.src, job.out, license=job.license)
    return RunResult({"out": str(out)}, [Path(out)], f"{out}: SD-VAE converted from {job.src}")


@dataclasses.dataclass(frozen=True)
class ExportRaenwmJob:
    """``rae-nwm export raenwm``: world model -> PyTorch state_dict in the reference layout."""

    ckpt_dir: str = option(help="`convert raenwm` folder (local, repo id or hf://), or a training workdir / "
                                "checkpoints/<step> (newest step)",
                           positional=True)
    out: str = option(help="output .pt (torch.save of the state_dict)", positional=True, path="file")
    weights: str = option("ema", "training checkpoints: EMA or raw params", choices=("ema", "model"))
    trust_checkpoint: bool = option(False, TRUST_HELP)


@runner
def run_export_raenwm(job: ExportRaenwmJob) -> RunResult:
    from rae_nwm_jax.api import load_world_model
    from rae_nwm_jax.convert.torch_raenwm import export_raenwm

    wm = load_world_model(job.ckpt_dir, weights=job.weights, trust_checkpoint=job.trust_checkpoint)
    out = export_raenwm(wm.cfg, wm.variables, job.out)
    return RunResult({"out": str(out)}, [Path(out)], f"wrote {out}")
