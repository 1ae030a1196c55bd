"""diffusers ``AutoencoderKL`` folders (``stabilityai/sd-vae-ft-ema``) -> ``rae_nwm_jax.encoders.sd_vae``.

Reads ``config.json`` + ``diffusion_pytorch_model.safetensors`` (else ``diffusion_pytorch_model.bin``,
opened weights-only) from the folder, or from its ``vae/`` subfolder when the folder is a whole
pipeline. Names and layouts only:

    encoder.down_blocks.I.resnets.J.{norm1,conv1,norm2,conv2,conv_shortcut}  -> encoder/down_blocks_I_resnets_J/...
    encoder.down_blocks.I.downsamplers.0.conv                                -> encoder/down_blocks_I_downsample
    decoder.up_blocks.I.resnets.J.*, decoder.up_blocks.I.upsamplers.0.conv   -> decoder/up_blocks_I_resnets_J, _upsample
    {encoder,decoder}.mid_block.resnets.{0,1}                                -> .../mid_block/resnets_{0,1}
    {encoder,decoder}.mid_block.attentions.0.{group_norm,to_q,to_k,to_v,to_out.0} -> .../mid_block/attention/...
    {encoder,decoder}.{conv_in,conv_norm_out,conv_out}, quant_conv, post_quant_conv

    conv weight [O, I, kh, kw] -> kernel [kh, kw, I, O]; Linear weight [out, in] -> kernel [in, out];
    GroupNorm weight -> scale; biases unchanged.

Older folders name the attention ``query``/``key``/``value``/``proj_attn`` (diffusers' former
``AttentionBlock``), and checkpoints converted from the original LDM code store its projections as
1x1 convs ``[C, C, 1, 1]``; both read as the current names. Every checkpoint tensor must be used and
every parameter filled: anything else is an error listing the offenders.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from rae_nwm_jax.convert.provenance import UNMEASURED, label, provenance
from rae_nwm_jax.encoders.sd_vae import SDVAEConfig, check_variables, save_sd_vae
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError, UnknownKeyError
from rae_nwm_jax.hub import locate
from rae_nwm_jax.torch_io import load_torch_file, to_numpy

WEIGHT_FILES = ("diffusion_pytorch_model.safetensors", "diffusion_pytorch_model.bin")
_LEGACY_ATTENTION = {"query": "to_q", "key": "to_k", "value": "to_v", "proj_attn": "to_out.0"}
_ATTENTION_LINEARS = ("to_q", "to_k", "to_v", "to_out.0")
_MAX_LISTED = 10


def vae_folder(src: str | Path) -> Path:
    """The diffusers VAE folder at ``src``: ``src`` itself when it has a ``config.json``, else its
    ``vae/`` subfolder (a pipeline folder such as ``stable-diffusion-v1-5``)."""
    src = Path(src)
    if not src.is_dir():
        raise InputFileNotFoundError(f"diffusers VAE folder {src} does not exist")
    if (src / "config.json").is_file():
        return src
    if (src / "vae" / "config.json").is_file():
        return src / "vae"
    raise InputFileNotFoundError(f"{src} has no config.json (nor vae/config.json): not a diffusers AutoencoderKL "
                                 "folder; give the folder `AutoencoderKL.save_pretrained` wrote")


def weight_file(folder: Path) -> Path:
    """The weights of a diffusers model folder: safetensors first, else the ``.bin`` pickle."""
    for name in WEIGHT_FILES:
        if (folder / name).is_file():
            return folder / name
    present = sorted(p.name for p in folder.iterdir())
    raise InputFileNotFoundError(f"{folder} has no weights: expected {' or '.join(WEIGHT_FILES)}; found {present}")


def read_tensors(path: Path) -> dict[str, np.ndarray]:
    """Every tensor of a safetensors or ``torch.save`` file as float32 numpy, keyed by name."""
    if path.suffix == ".safetensors":
        from safetensors import SafetensorError
        from safetensors.numpy import load_file

        try:
            return {k: np.asarray(v, np.float32) for k, v in load_file(path).items()}
        except SafetensorError as e:
            raise InvalidInputError(f"could not read {path} as safetensors ({e}); the file may be truncated "
                                    "(download it again)") from e
        except TypeError:  # a dtype numpy lacks (bfloat16): read through torch
            from safetensors.torch import load_file as load_torch

            return {k: to_numpy(v) for k, v in load_torch(path).items()}
    state = load_torch_file(path, "diffusers VAE weights")
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise InvalidInputError(f"{path}: expected a state_dict (a dict of tensors), got {type(state).__name__}")
    return {k: to_numpy(v) for k, v in state.items() if hasattr(v, "shape")}


def expected_tensors(cfg: SDVAEConfig) -> dict[str, tuple[tuple[str, ...], str, tuple[int, ...]]]:
    """Every tensor of a diffusers ``AutoencoderKL`` state dict for ``cfg``: name -> (Flax path under
    ``params``, layout ``"conv"``/``"linear"``/``"vector"``, torch shape)."""
    out: dict = {}

    def conv(key, path, cin, cout, k):
        out[f"{key}.weight"] = (path + ("kernel",), "conv", (cout, cin, k, k))
        out[f"{key}.bias"] = (path + ("bias",), "vector", (cout,))

    def norm(key, path, c):
        out[f"{key}.weight"] = (path + ("scale",), "vector", (c,))
        out[f"{key}.bias"] = (path + ("bias",), "vector", (c,))

    def resnet(key, path, cin, cout):
        norm(f"{key}.norm1", path + ("norm1",), cin)
        conv(f"{key}.conv1", path + ("conv1",), cin, cout, 3)
        norm(f"{key}.norm2", path + ("norm2",), cout)
        conv(f"{key}.conv2", path + ("conv2",), cout, cout, 3)
        if cin != cout:
            conv(f"{key}.conv_shortcut", path + ("conv_shortcut",), cin, cout, 1)

    def mid(key, path, c):
        resnet(f"{key}.resnets.0", path + ("resnets_0",), c, c)
        norm(f"{key}.attentions.0.group_norm", path + ("attention", "group_norm"), c)
        for name in _ATTENTION_LINEARS:
            leaf = path + ("attention", name.split(".")[0])
            out[f"{key}.attentions.0.{name}.weight"] = (leaf + ("kernel",), "linear", (c, c))
            out[f"{key}.attentions.0.{name}.bias"] = (leaf + ("bias",), "vector", (c,))
        resnet(f"{key}.resnets.1", path + ("resnets_1",), c, c)

    widths, lat, n = cfg.block_out_channels, cfg.latent_channels, len(cfg.block_out_channels)
    enc = ("encoder",)
    conv("encoder.conv_in", enc + ("conv_in",), cfg.in_channels, widths[0], 3)
    cin = widths[0]
    for i, w in enumerate(widths):
        for j in range(cfg.layers_per_block):
            resnet(f"encoder.down_blocks.{i}.resnets.{j}", enc + (f"down_blocks_{i}_resnets_{j}",), cin, w)
            cin = w
        if i < n - 1:
            conv(f"encoder.down_blocks.{i}.downsamplers.0.conv", enc + (f"down_blocks_{i}_downsample",), w, w, 3)
    mid("encoder.mid_block", enc + ("mid_block",), widths[-1])
    norm("encoder.conv_norm_out", enc + ("conv_norm_out",), widths[-1])
    conv("encoder.conv_out", enc + ("conv_out",), widths[-1], 2 * lat, 3)
    conv("quant_conv", ("quant_conv",), 2 * lat, 2 * lat, 1)

    conv("post_quant_conv", ("post_quant_conv",), lat, lat, 1)
    dec, rev = ("decoder",), widths[::-1]
    conv("decoder.conv_in", dec + ("conv_in",), lat, rev[0], 3)
    mid("decoder.mid_block", dec + ("mid_block",), rev[0])
    cin = rev[0]
    for i, w in enumerate(rev):
        for j in range(cfg.layers_per_block + 1):
            resnet(f"decoder.up_blocks.{i}.resnets.{j}", dec + (f"up_blocks_{i}_resnets_{j}",), cin, w)
            cin = w
        if i < n - 1:
            conv(f"decoder.up_blocks.{i}.upsamplers.0.conv", dec + (f"up_blocks_{i}_upsample",), w, w, 3)
    norm("decoder.conv_norm_out", dec + ("conv_norm_out",), rev[-1])
    conv("decoder.conv_out", dec + ("conv_out",), rev[-1], cfg.out_channels, 3)
    return out


def current_names(state: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Rename the legacy mid-block attention tensors (``attentions.0.{query,key,value,proj_attn}``) to
    diffusers' current names (``to_q``, ``to_k``, ``to_v``, ``to_out.0``); other keys are unchanged."""
    out = {}
    for key, value in state.items():
        head, sep, tail = key.partition(".attentions.0.")
        if sep:
            name, dot, rest = tail.partition(".")
            tail = f"{_LEGACY_ATTENTION.get(name, name)}{dot}{rest}"
        out[head + sep + tail] = value
    return out


def _listing(items: list[str]) -> str:
    shown = ", ".join(items[:_MAX_LISTED])
    return shown + (f", ... ({len(items)} in all)" if len(items) > _MAX_LISTED else "")


def state_dict_to_variables(state: dict[str, np.ndarray], cfg: SDVAEConfig, where: str = "checkpoint") -> dict:
    """Map a diffusers ``AutoencoderKL`` state dict (numpy arrays, current or legacy names) to Flax
    variables ``{"params": ...}`` of ``encoders.sd_vae.AutoencoderKL(cfg)``.

    Unexpected keys raise :class:`UnknownKeyError`; missing or mis-shaped ones :class:`InvalidInputError`
    (each message lists up to 10 names, with the file shape and the expected shape for a mis-shaped one).
    ``where`` (the file) heads every message.
    """
    state = current_names(state)
    want = expected_tensors(cfg)
    unexpected = sorted(set(state) - set(want))
    missing = sorted(set(want) - set(state))
    wrong = []
    params: dict = {}
    for key in sorted(set(want) & set(state)):
        path, layout, shape = want[key]
        a = np.asarray(state[key], np.float32)
        if layout == "linear" and a.shape == shape + (1, 1):  # a 1x1 conv of LDM's attention
            a = a[:, :, 0, 0]
        if a.shape != shape:
            wrong.append(f"{key}: file {tuple(a.shape)}, expected {shape}")
            continue
        if layout == "conv":
            a = a.transpose(2, 3, 1, 0)
        elif layout == "linear":
            a = a.T
        node = params
        for part in path[:-1]:
            node = node.setdefault(part, {})
        node[path[-1]] = np.ascontiguousarray(a)
    arch = (f"block_out_channels {list(cfg.block_out_channels)}, layers_per_block {cfg.layers_per_block}, "
            f"latent_channels {cfg.latent_channels}")
    if missing or wrong:
        listed = [f"missing keys: {_listing(missing)}"] if missing else []
        listed += [f"mis-shaped keys: {_listing(wrong)}"] if wrong else []
        listed += [f"unexpected keys: {_listing(unexpected)}"] if unexpected else []
        raise InvalidInputError(f"{where}: does not fit the AutoencoderKL of its config.json ({arch}): "
                                + "; ".join(listed) + "; check that config.json belongs to these weights")
    if unexpected:
        raise UnknownKeyError(f"{where}: keys an AutoencoderKL ({arch}) does not have: {_listing(unexpected)}; "
                              "this is not a plain Stable Diffusion VAE checkpoint, or config.json does not "
                              "belong to it")
    variables = {"params": params}
    check_variables(cfg, variables, where)
    return variables


def load_diffusers_vae(src: str | Path) -> tuple[SDVAEConfig, dict]:
    """``(cfg, variables)`` from a diffusers ``AutoencoderKL`` folder (or a pipeline folder's ``vae/``):
    a local path, a Hugging Face repo id or an ``hf://`` path (``rae_nwm_jax.hub``; for a pipeline repo
    name its ``vae`` folder, ``hf://org/pipeline/vae``, so only that is fetched)."""
    folder = vae_folder(locate(src, "diffusers VAE").path)
    cfg = SDVAEConfig.from_dict(_read_json(folder / "config.json"), str(folder / "config.json"))
    path = weight_file(folder)
    return cfg, state_dict_to_variables(read_tensors(path), cfg, str(path))


def convert_sd_vae(src: str | Path, out: str | Path, license: str | None = None) -> Path:
    """``rae-nwm convert sd-vae SRC OUT``: write ``OUT/{config.json, variables/, README.md}`` (kind
    ``sd_vae``), whose model card records the source, its files' SHA-256 and ``license`` (default: the
    source repo card's). Returns ``OUT``."""
    located = locate(src, "diffusers VAE")
    folder = vae_folder(located.path)
    cfg, variables = load_diffusers_vae(folder)
    weights = weight_file(folder)
    files = {label(located, folder / "config.json"): folder / "config.json", label(located, weights): weights}
    n = len(expected_tensors(cfg))
    checks = [f"all {n} checkpoint tensors mapped, none missing or unexpected, every shape as config.json gives "
              f"(block_out_channels {list(cfg.block_out_channels)}, layers_per_block {cfg.layers_per_block}, "
              f"latent_channels {cfg.latent_channels}, scaling_factor {cfg.scaling_factor})"]
    prov = provenance("rae-nwm convert sd-vae", located, files, license, checks,
                      UNMEASURED.format(what="diffusers AutoencoderKL",
                                        tol="1e-4 on the latent mean and logvar, 5e-4 on decoded pixels"),
                      tags=("stable-diffusion", "vae", "autoencoder"), cards=(folder / "README.md",))
    return save_sd_vae(out, cfg, variables, prov)


def _read_json(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except ValueError as e:
        raise InvalidInputError(f"{path} is not valid JSON ({e})") from None
