"""Pixel-space metrics with user-supplied weights, as the authors' ``evaluate.py`` computes them
(docs/protocol.md#metrics).

* ``lpips``: LPIPS v0.1 with AlexNet, in JAX (``eval.nets.lpips``), from torchvision's
  ``alexnet-owt-7be5be79.pth`` and the lpips package's ``weights/v0.1/alex.pth``.
* ``fid``: torcheval's ``FrechetInceptionDistance`` (the authors'): torchvision's Inception-v3
  (``inception_v3_google-0cc3c7bd.pth``) in JAX with torcheval's preprocessing
  (``eval.nets.inception``), and torcheval's formula for the value (``fid``).
* ``fid_pytorch_fid``: pytorch-fid's TF-ported Inception (``pt_inception-2015-12-05-6726825d.pth``)
  through the ``pytorch-fid`` package; its values differ from the authors'.
* ``dreamsim``: the dreamsim package's ensemble (DINO, CLIP and OpenCLIP ViT-B/16 with its LoRA) in
  JAX (``eval.nets.dreamsim``), from dreamsim's own ``cache_dir``, fed the authors' PIL
  preprocessing (``dreamsim_preprocess``).
* ``dino_image``: the authors' image-space DINO distance, in JAX.

Nothing is downloaded: each loader takes the folder where the user put the files and names the
file and the place it was looked for when one is missing. Images are ``[B, H, W, 3]`` float in
[0, 1] (channels-last); paired metrics return ``[B]`` float numpy arrays, feature functions
``[B, 2048]``; both plug into ``open_loop.evaluate_prediction``. A feature function carries its
FID formula as ``fn.distance(pred_features, gt_features)``.
"""

from __future__ import annotations

import functools
import importlib
import os
from collections.abc import Callable
from pathlib import Path

import numpy as np

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval.frechet import frechet_distance_from_features
from rae_nwm_jax.eval.nets.inception import torcheval_fid
from rae_nwm_jax.eval.nets.torch_weights import ALEXNET_FILE, INCEPTION_FILE, MissingWeightsError

__all__ = ["MissingWeightsError", "METRICS", "load_metrics"]  # MissingWeightsError: re-exported

# pytorch-fid's FID Inception weights (the TF-Inception port), loaded through torch.hub.
PYTORCH_FID_FILE = "pt_inception-2015-12-05-6726825d.pth"
# The lpips package's linear heads, kept under <weights_dir> at the package's own relative path.
LPIPS_LIN_PATH = Path("lpips") / "weights" / "v0.1" / "alex.pth"
DREAMSIM_SIZE = 224  # dreamsim_args["img_size"]
# The image-space DINO metric's network: a Hugging Face DINOv2 ViT-B/14 folder without registers
# (facebook/dinov2-base: the same weights as torch.hub's dinov2_vitb14, which the authors load).
DINO_METRIC_DIR = "dinov2_vitb14"
METRICS = ("lpips", "dreamsim", "fid", "fid_pytorch_fid", "dino_image", "depth_l1")


def _hub_checkpoint(torch_home, filename: str, what: str) -> Path:
    """``<torch_home>/hub/checkpoints/<filename>``, the path torch.hub reads before downloading."""
    if torch_home is None:
        raise MissingWeightsError(f"{what} needs {filename}: pass the TORCH_HOME folder that holds "
                                  f"hub/checkpoints/{filename}")
    path = Path(torch_home) / "hub" / "checkpoints" / filename
    if not path.is_file():
        raise MissingWeightsError(f"{what}: weight file {path} is missing; download {filename} on a machine "
                                  f"with internet and copy it there (nothing is downloaded here)")
    return path


def _require(module: str, pip_name: str, what: str):
    try:
        return importlib.import_module(module)
    except ImportError:
        raise ImportError(f"{what} needs the Python package {pip_name!r} (import {module}); "
                          f"install it with `pip install {pip_name}`") from None


def _images(images) -> np.ndarray:
    """Channels-last float32 images ``[B, H, W, 3]``, or an error naming the shape received."""
    x = np.asarray(images, np.float32)
    if x.ndim != 4 or x.shape[-1] != 3:
        raise InvalidInputError(f"images must be [B, H, W, 3] in [0, 1], got shape {x.shape}")
    return x


def _to_torch(images, scale_to_signed: bool, device):
    import torch

    x = _images(images)
    x = torch.from_numpy(np.ascontiguousarray(x.transpose(0, 3, 1, 2))).to(device)
    return x * 2 - 1 if scale_to_signed else x


def lpips_params(weights_dir) -> dict:
    """LPIPS (AlexNet) parameters from a ``--pixel-weights`` folder (``torch/hub/checkpoints/
    alexnet-owt-7be5be79.pth`` and ``lpips/weights/v0.1/alex.pth``), e.g. for the CEM LPIPS score."""
    from rae_nwm_jax.eval.nets.torch_weights import load_lpips

    root = Path(weights_dir)
    return load_lpips(_hub_checkpoint(root / "torch", ALEXNET_FILE, "LPIPS (AlexNet)"), root / LPIPS_LIN_PATH)


def lpips_metric(torch_home, lin_file):
    """LPIPS v0.1 (AlexNet) in JAX: ``fn(pred, gt [B, H, W, 3] in [0, 1]) -> [B]`` (lower = closer).

    ``torch_home`` must hold ``hub/checkpoints/alexnet-owt-7be5be79.pth`` (torchvision's AlexNet);
    ``lin_file`` is the lpips package's ``weights/v0.1/alex.pth`` (or a folder holding it).
    """
    import jax

    from rae_nwm_jax.eval.nets.lpips import lpips_distance
    from rae_nwm_jax.eval.nets.torch_weights import load_lpips

    params = load_lpips(_hub_checkpoint(torch_home, ALEXNET_FILE, "LPIPS (AlexNet)"), lin_file)
    distance = jax.jit(lpips_distance)

    def fn(pred, gt):
        return np.asarray(distance(params, _images(pred), _images(gt)))

    return fn


def dreamsim_preprocess(images, size: int = DREAMSIM_SIZE) -> np.ndarray:
    """The authors' DreamSim input: ``images [B, H, W, 3]`` in [0, 1] -> ``[B, 3, size, size]``.

    Per image, as ``evaluate.py`` feeds ``preprocess(to_pil(x))``: torchvision's ``ToPILImage``
    (``x.mul(255).byte()``: float32 product, truncated, not rounded), dreamsim's ``preprocess``
    (``convert("RGB")``, ``Resize((224, 224), BICUBIC)`` on the PIL image, i.e. PIL's own bicubic
    resize, then ``ToTensor``: uint8 / 255 in float32). Values are clipped to [0, 1] first (a
    no-op on the PNG-read images the authors pass; torch's byte cast of out-of-range floats is
    undefined).
    """
    from PIL import Image

    x = _images(images)
    u8 = (np.clip(x, 0, 1) * np.float32(255)).astype(np.uint8)
    out = np.empty((x.shape[0], 3, size, size), np.float32)
    for i, im in enumerate(u8):
        pil = Image.fromarray(im).convert("RGB").resize((size, size), Image.Resampling.BICUBIC)
        out[i] = np.asarray(pil).transpose(2, 0, 1).astype(np.float32) / np.float32(255)
    return out


def dreamsim_metric(cache_dir, configs=None):
    """DreamSim (the ensemble the authors score with) in JAX: ``fn(pred, gt [B, H, W, 3] in [0, 1])
    -> [B]`` (``eval.nets.dreamsim``; no dreamsim, peft or torchvision package needed).

    ``cache_dir`` is dreamsim's own ``cache_dir`` after ``dreamsim(pretrained=True)`` ran once with
    internet: ``ensemble_lora/``, ``checkpoints/dino_vitbase16_pretrain.pth`` and the two CLIP
    ``*_pretrain.pth.tar``. Inputs go through ``dreamsim_preprocess``. ``configs`` (default
    ``dreamsim.ENSEMBLE``) is for tests with small networks of the same structure.
    """
    import jax

    from rae_nwm_jax.eval.nets import dreamsim as ds

    configs = ds.ENSEMBLE if configs is None else tuple(configs)
    params = ds.load_dreamsim(cache_dir, configs)
    distance = jax.jit(functools.partial(ds.distance, configs=configs))
    size = configs[0].image

    def fn(pred, gt):
        a, b = (dreamsim_preprocess(x, size).transpose(0, 2, 3, 1) for x in (pred, gt))
        with jax.default_matmul_precision("highest"):  # the authors' networks are fp32 torch
            return np.asarray(distance(params, a, b))

    return fn


def fid_features(torch_home):
    """torcheval's FID features in JAX: ``fn(images [B, H, W, 3] in [0, 1]) -> [B, 2048]``.

    ``torch_home`` must hold ``hub/checkpoints/inception_v3_google-0cc3c7bd.pth`` (torchvision's
    Inception-v3, what torcheval loads). Images are clamped to [0, 1] as the authors do before
    ``update``. ``fn.distance`` is torcheval's FID formula (``fid``).
    """
    from rae_nwm_jax.eval.nets.inception import inception_features
    from rae_nwm_jax.eval.nets.torch_weights import load_inception

    variables = load_inception(_hub_checkpoint(torch_home, INCEPTION_FILE, "FID Inception-v3 (torchvision)"))

    def fn(images):
        return np.asarray(inception_features(variables, np.clip(_images(images), 0, 1)))

    fn.distance = fid
    return fn


def pytorch_fid_features(torch_home, device: str = "cpu"):
    """pytorch-fid's Inception pool features: ``fn(images [B, H, W, 3] in [0, 1]) -> [B, 2048]``.

    ``torch_home`` must hold ``hub/checkpoints/pt_inception-2015-12-05-6726825d.pth``; needs the
    ``pytorch-fid`` package. Not the authors' FID (see ``eval.nets.inception``). ``fn.distance`` is
    pytorch-fid's usual closed form (``eval.frechet``).
    """
    _hub_checkpoint(torch_home, PYTORCH_FID_FILE, "FID (pytorch-fid Inception)")
    inception = _require("pytorch_fid.inception", "pytorch-fid", "FID (pytorch-fid)")
    import torch

    os.environ["TORCH_HOME"] = str(torch_home)
    block = inception.InceptionV3.BLOCK_INDEX_BY_DIM[2048]
    model = inception.InceptionV3([block]).to(device).eval()

    def fn(images):
        with torch.no_grad():
            feats = model(_to_torch(images, False, device))[0]
        return feats.reshape(feats.shape[0], -1).cpu().numpy()

    fn.distance = frechet_distance_from_features
    return fn


def dino_image_metric(model_dir, load_encoder: Callable):
    """The authors' image-space DINO distance (their ``evaluate.py`` ``DINOMetric``), in JAX:
    ``fn(pred, gt [B, H, W, 3] in [0, 1]) -> [B]``. ``load_encoder(folder, image_size=None)`` reads
    the Hugging Face DINOv2 folder ``model_dir`` into an ``Encoder``: ``rae_nwm_jax.load_encoder``,
    passed in by the caller (the conversion it needs sits above the evaluation).

    Both images are resized to 224 with antialiased bicubic (torch's, exactly), ImageNet-normalized,
    encoded by DINOv2 ViT-B/14 *without* registers, its position table resampled from 37x37 to 16x16
    as ``torch.hub``'s ``dinov2_vitb14`` does (``encoders.dinov2.torch_hub_config``: scale factor
    ``16.1 / 37``, not transformers' size 16), and compared on its patch tokens after the final
    LayerNorm with its affine (``x_norm_patchtokens``): per token ``1 - cos``, averaged over tokens.
    This is not the token-space ``dino`` of the model's own RAE-normalized latents.
    """
    import jax.numpy as jnp

    from rae_nwm_jax.encoders.dinov2 import torch_hub_config
    from rae_nwm_jax.encoders.resize import resize_bicubic
    from rae_nwm_jax.planning.scores import dino_distance

    folder = Path(model_dir) if model_dir is not None else None
    if folder is None or not (folder / "config.json").is_file():
        raise MissingWeightsError(f"image DINO metric: {folder or '<weights>/' + DINO_METRIC_DIR} is not a Hugging Face "
                                  "DINOv2 folder; save facebook/dinov2-base (ViT-B/14, no registers) there on a "
                                  "machine with internet (nothing is downloaded here)")
    encoder = load_encoder(folder, image_size=None)
    encoder.cfg = torch_hub_config(encoder.cfg)  # the authors load torch.hub's dinov2_vitb14
    if encoder.cfg.num_register_tokens:
        raise InvalidInputError(f"{folder} is a DINOv2 with {encoder.cfg.num_register_tokens} registers; the authors' "
                                "image DINO metric uses ViT-B/14 without registers (facebook/dinov2-base)")

    def features(images):
        x = jnp.asarray(_images(images))
        return encoder.encode(resize_bicubic(x, (224, 224), antialias=True), mode="hf")[:, 1:]

    def fn(pred, gt):
        return np.asarray(dino_distance(features(pred), features(gt)))

    return fn


def fid(pred_features, gt_features) -> float:
    """The authors' FID between predicted and real Inception features ``[N1, 2048]``, ``[N2, 2048]``:
    torcheval's formula (``inception.torcheval_fid``, real = ground truth), statistics in float64."""
    return torcheval_fid(gt_features, pred_features)


def load_metrics(weights_dir, names=METRICS, device: str = "cpu", load_encoder: Callable | None = None):
    """``(image_metrics, feature_fns)`` for ``open_loop.evaluate_prediction`` from one folder.

    Layout of ``weights_dir``: ``torch/hub/checkpoints/{alexnet-owt-7be5be79,
    inception_v3_google-0cc3c7bd, pt_inception-2015-12-05-6726825d}.pth`` (a TORCH_HOME),
    ``lpips/weights/v0.1/alex.pth`` (from the lpips package), ``dreamsim/`` (a dreamsim
    cache_dir), ``dinov2_vitb14/`` (a Hugging Face facebook/dinov2-base folder) and
    ``torch/hub/checkpoints/dpt_large_384.pt`` (MiDaS DPT_Large, for ``depth_l1``). ``device``
    is the torch device of the one PyTorch metric, fid_pytorch_fid. ``load_encoder``: what
    ``dino_image`` reads its DINOv2 with (:func:`dino_image_metric`); needed only for that metric.
    """
    root = Path(weights_dir)
    unknown = set(names) - set(METRICS)
    if unknown:
        raise InvalidInputError(f"unknown pixel metrics {sorted(unknown)}; choose from {', '.join(METRICS)}")
    image_metrics, feature_fns = {}, {}
    if "lpips" in names:
        image_metrics["lpips"] = lpips_metric(root / "torch", root / LPIPS_LIN_PATH)
    if "dreamsim" in names:
        image_metrics["dreamsim"] = dreamsim_metric(root / "dreamsim")
    if "fid" in names:
        feature_fns["fid"] = fid_features(root / "torch")
    if "fid_pytorch_fid" in names:
        feature_fns["fid_pytorch_fid"] = pytorch_fid_features(root / "torch", device)
    if "dino_image" in names:
        if load_encoder is None:
            raise TypeError("load_metrics: the dino_image metric needs load_encoder (rae_nwm_jax.load_encoder)")
        image_metrics["dino_image"] = dino_image_metric(root / DINO_METRIC_DIR, load_encoder)
    if "depth_l1" in names:
        from rae_nwm_jax.eval.nets.midas import midas_depth_metric

        image_metrics["depth_l1"] = midas_depth_metric(root / "torch")
    return image_metrics, feature_fns
