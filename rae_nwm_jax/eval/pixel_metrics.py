"""Pixel-space metrics through their usual PyTorch packages, with user-supplied weights (section 10).

LPIPS (AlexNet, package ``lpips``), DreamSim (package ``dreamsim``, the ensemble model) and FID
(Inception-v3 pool features, 2048-d, package ``pytorch-fid``) all fetch pretrained weights from the
internet on first use. Here nothing is downloaded: each loader takes the folder where the user put
the weight files, checks that the expected file is there (naming it when it is not), then checks the
package, then builds the model so that the package finds the files in its cache and never
downloads. The Frechet distance itself is ``eval.frechet`` (tested on Gaussians).

Images are ``[B, H, W, 3]`` float in [0, 1] (channels-last, like the rest of the project); they are
converted to PyTorch's ``[B, 3, H, W]`` here. Paired metrics return ``[B]`` float numpy arrays,
``fid_features`` returns ``[B, 2048]``; both plug into ``open_loop.evaluate_prediction``.
"""

from __future__ import annotations

import importlib
import os
from pathlib import Path

import numpy as np

from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.eval.frechet import frechet_distance_from_features

# torchvision's AlexNet checkpoint, which lpips.LPIPS(net="alex") loads through torch.hub.
ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
# pytorch-fid's FID Inception weights (the TF-Inception port), loaded through torch.hub.
FID_INCEPTION_FILE = "pt_inception-2015-12-05-6726825d.pth"
# dreamsim unpacks dreamsim_checkpoint.zip into <cache_dir>/ensemble_lora (plus backbone .pth files).
DREAMSIM_DIR = "ensemble_lora"
# The image-space DINO metric's network: a Hugging Face DINOv2 ViT-B/14 folder without registers
# (facebook/dinov2-base: the same weights as torch.hub's dinov2_vitb14, which the authors load).
DINO_METRIC_DIR = "dinov2_vitb14"
METRICS = ("lpips", "dreamsim", "fid", "dino_image")


class MissingWeightsError(InputFileNotFoundError):
    """A pretrained-weight file the user has to supply is not where it was looked for."""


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


def lpips_metric(torch_home, device: str = "cpu"):
    """LPIPS with the AlexNet backbone: ``fn(pred, gt [B, H, W, 3] in [0, 1]) -> [B]`` (lower = closer).

    ``torch_home`` must hold ``hub/checkpoints/alexnet-owt-7be5be79.pth`` (torchvision's AlexNet);
    the LPIPS linear heads ship inside the ``lpips`` package.
    """
    _hub_checkpoint(torch_home, ALEXNET_FILE, "LPIPS (AlexNet)")
    lpips = _require("lpips", "lpips", "LPIPS")
    import torch

    os.environ["TORCH_HOME"] = str(torch_home)
    model = lpips.LPIPS(net="alex", verbose=False).to(device).eval()

    def fn(pred, gt):
        with torch.no_grad():
            d = model(_to_torch(pred, True, device), _to_torch(gt, True, device))
        return d.reshape(-1).cpu().numpy()

    return fn


def dreamsim_metric(cache_dir, device: str = "cpu"):
    """DreamSim (ensemble): ``fn(pred, gt [B, H, W, 3] in [0, 1]) -> [B]`` (lower = closer).

    ``cache_dir`` is dreamsim's own ``cache_dir`` after a download elsewhere: it must hold the
    unpacked ``ensemble_lora/`` folder and the backbone checkpoints next to it.
    """
    if cache_dir is None or not (Path(cache_dir) / DREAMSIM_DIR).is_dir():
        raise MissingWeightsError(f"DreamSim: {Path(cache_dir or '<cache_dir>') / DREAMSIM_DIR} is missing; run "
                                  "dreamsim(pretrained=True, cache_dir=...) once with internet and copy that "
                                  "cache_dir here (nothing is downloaded here)")
    ds = _require("dreamsim", "dreamsim", "DreamSim")
    import torch
    import torch.nn.functional as F

    model, _ = ds.dreamsim(pretrained=True, device=device, cache_dir=str(cache_dir))

    def fn(pred, gt):
        size = (224, 224)  # dreamsim's preprocessing: resize to 224, inputs in [0, 1]
        a = F.interpolate(_to_torch(pred, False, device), size=size, mode="bicubic", align_corners=False)
        b = F.interpolate(_to_torch(gt, False, device), size=size, mode="bicubic", align_corners=False)
        with torch.no_grad():
            return model(a.clamp(0, 1), b.clamp(0, 1)).reshape(-1).cpu().numpy()

    return fn


def fid_features(torch_home, device: str = "cpu"):
    """Inception-v3 pool features for FID: ``fn(images [B, H, W, 3] in [0, 1]) -> [B, 2048]``.

    ``torch_home`` must hold ``hub/checkpoints/pt_inception-2015-12-05-6726825d.pth`` (pytorch-fid's
    weights). Inputs are resized to 299 and normalized inside the model, as pytorch-fid does.
    """
    _hub_checkpoint(torch_home, FID_INCEPTION_FILE, "FID (Inception-v3)")
    inception = _require("pytorch_fid.inception", "pytorch-fid", "FID")
    import torch

    os.environ["TORCH_HOME"] = str(torch_home)
    block = inception.InceptionV3.BLOCK_INDEX_BY_DIM[2048]
    model = inception.InceptionV3([block]).to(device).eval()

    def fn(images):
        with torch.no_grad():
            feats = model(_to_torch(images, False, device))[0]
        return feats.reshape(feats.shape[0], -1).cpu().numpy()

    return fn


def dino_image_metric(model_dir):
    """The authors' image-space DINO distance (their ``evaluate.py`` ``DINOMetric``), in JAX:
    ``fn(pred, gt [B, H, W, 3] in [0, 1]) -> [B]``.

    Both images are resized to 224 with antialiased bicubic (torch's, exactly), ImageNet-normalized,
    encoded by DINOv2 ViT-B/14 *without* registers, and compared on its patch tokens after the final
    LayerNorm with its affine (``x_norm_patchtokens``): per token ``1 - cos``, averaged over tokens.
    This is not the token-space ``dino`` of the model's own RAE-normalized latents.
    """
    import jax.numpy as jnp

    from rae_nwm_jax.api import load_encoder
    from rae_nwm_jax.encoders.resize import resize_bicubic
    from rae_nwm_jax.planning.scores import dino_distance

    folder = Path(model_dir) if model_dir is not None else None
    if folder is None or not (folder / "config.json").is_file():
        raise MissingWeightsError(f"image DINO metric: {folder or '<weights>/' + DINO_METRIC_DIR} is not a Hugging Face "
                                  "DINOv2 folder; save facebook/dinov2-base (ViT-B/14, no registers) there on a "
                                  "machine with internet (nothing is downloaded here)")
    encoder = load_encoder(folder, image_size=None)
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
    """FID between two sets of Inception features ``[N1, 2048]``, ``[N2, 2048]`` (``eval.frechet``)."""
    return frechet_distance_from_features(pred_features, gt_features)


def load_metrics(weights_dir, names=METRICS, device: str = "cpu"):
    """``(image_metrics, feature_fns)`` for ``open_loop.evaluate_prediction`` from one folder.

    Layout of ``weights_dir``: ``torch/hub/checkpoints/{alexnet..., pt_inception...}.pth`` (a
    TORCH_HOME), ``dreamsim/ensemble_lora/...`` (a dreamsim cache_dir) and ``dinov2_vitb14/`` (a
    Hugging Face facebook/dinov2-base folder, for ``dino_image``).
    """
    root = Path(weights_dir)
    unknown = set(names) - set(METRICS)
    if unknown:
        raise InvalidInputError(f"unknown pixel metrics {sorted(unknown)}; choose from {', '.join(METRICS)}")
    image_metrics, feature_fns = {}, {}
    if "lpips" in names:
        image_metrics["lpips"] = lpips_metric(root / "torch", device)
    if "dreamsim" in names:
        image_metrics["dreamsim"] = dreamsim_metric(root / "dreamsim", device)
    if "fid" in names:
        feature_fns["fid"] = fid_features(root / "torch", device)
    if "dino_image" in names:
        image_metrics["dino_image"] = dino_image_metric(root / DINO_METRIC_DIR)
    return image_metrics, feature_fns
