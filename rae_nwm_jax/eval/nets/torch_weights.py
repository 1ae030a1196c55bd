"""Metric networks' PyTorch weight files -> Flax variables (names and layouts only).

Each Flax module here is named after its torch module, so a Flax variable path maps to one torch
key: ``params/<mod>/kernel`` <- ``<mod>.weight`` (conv ``[O, I, kh, kw]`` -> ``[kh, kw, I, O]``),
``params/<mod>/bias`` <- ``<mod>.bias``, ``params/<mod>/scale`` <- ``<mod>.weight`` (BatchNorm),
``batch_stats/<mod>/{mean,var}`` <- ``<mod>.running_{mean,var}``. The key set the model needs is
read from its own variable shapes; a file missing any of them, holding a key that is neither
needed nor known-unused, or holding a tensor of the wrong shape is refused with every offender
named. Files are read with ``rae_nwm_jax.torch_io.load_torch_file`` (tensors only, no code).

    inception_v3_google-0cc3c7bd.pth  torchvision Inception-v3; AuxLogits.*, fc.* and
                                      num_batches_tracked are known and unused (fc = identity)
    alexnet-owt-7be5be79.pth          torchvision AlexNet; classifier.* unused (LPIPS taps features)
    lpips weights/v0.1/alex.pth       lin{0..4}.model.1.weight [1, C, 1, 1] -> lin[k] [C]
"""

from __future__ import annotations

import functools
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
from flax import traverse_util

from rae_nwm_jax.torch_io import load_torch_file, to_numpy
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError

INCEPTION_FILE = "inception_v3_google-0cc3c7bd.pth"
ALEXNET_FILE = "alexnet-owt-7be5be79.pth"
LPIPS_LIN_FILE = "alex.pth"  # the lpips package's lpips/weights/v0.1/alex.pth
_INCEPTION_UNUSED = re.compile(r"^(AuxLogits\..+|fc\.(weight|bias)|.+\.num_batches_tracked)$")
_ALEXNET_UNUSED = re.compile(r"^classifier\.\d+\.(weight|bias)$")
_LEAF = {("params", "kernel"): "weight", ("params", "bias"): "bias", ("params", "scale"): "weight",
         ("batch_stats", "mean"): "running_mean", ("batch_stats", "var"): "running_var"}


class MissingWeightsError(InputFileNotFoundError):
    """A pretrained-weight file the user has to supply is not where it was looked for."""


def require_file(path, filename: str, what: str, source: str) -> Path:
    """``path`` (the file itself, or a folder holding ``filename``) if it exists; else an error
    naming the file, where it was looked for and where it comes from."""
    if path is None:
        raise MissingWeightsError(f"{what} needs {filename} ({source}): pass its path")
    p = Path(path)
    if p.is_dir():
        p = p / filename
    if not p.is_file():
        raise MissingWeightsError(f"{what}: weight file {p} is missing; it is {filename} ({source}): download it "
                                  "on a machine with internet and copy it there (nothing is downloaded here)")
    return p


def state_dict_file(path: Path, what: str, unwrap: str | None = None) -> dict[str, np.ndarray]:
    """A weight file's state dict as float32 numpy; ``unwrap`` names the entry holding it when the
    file is a dict around one (e.g. ``{"state_dict": ...}``)."""
    sd = load_torch_file(path, what)
    if unwrap is not None and isinstance(sd, dict) and isinstance(sd.get(unwrap), dict):
        sd = sd[unwrap]
    if not isinstance(sd, dict) or not all(hasattr(v, "shape") for v in sd.values()):
        raise InvalidInputError(f"{what}: {path} is not a state_dict (a dict of tensors), got {type(sd).__name__}")
    return {k: to_numpy(v) for k, v in sd.items()}


def _torch_layout(kernel: np.ndarray) -> np.ndarray:
    """A torch weight in the Flax layout: conv ``[O, I, kh, kw]`` -> ``[kh, kw, I, O]``."""
    return kernel.transpose(2, 3, 1, 0) if kernel.ndim == 4 else kernel.T


def listed(keys, limit: int = 12) -> str:
    keys = sorted(keys)
    return ", ".join(keys[:limit]) + (f" (+{len(keys) - limit} more)" if len(keys) > limit else "")


def expected_keys(template, module_key) -> dict[str, tuple[tuple, tuple[int, ...]]]:
    """``{torch key: (Flax variable path, Flax shape)}`` of a template (see ``convert_state_dict``)."""
    wanted = {}
    for path, leaf in traverse_util.flatten_dict(template).items():
        collection, *mod, name = path
        key = ".".join(filter(None, (module_key(tuple(mod)), _LEAF.get((collection, name), name))))
        wanted[key] = (path, tuple(leaf.shape))
    return wanted


def torch_shape(path: tuple, shape: tuple[int, ...]) -> tuple[int, ...]:
    """The torch-layout shape of a Flax variable (kernels transposed back)."""
    if path[-1] != "kernel":
        return tuple(shape)
    return (shape[3], shape[2], shape[0], shape[1]) if len(shape) == 4 else tuple(shape[::-1])


def convert_state_dict(sd: dict[str, np.ndarray], template, *, module_key, unused: re.Pattern | None,
                       what: str, src) -> dict:
    """Flax variables shaped like ``template`` (a pytree of shapes) from torch ``sd``.

    ``module_key(path)`` gives the torch module name of a Flax module path; keys matching
    ``unused`` (None: none) may be present and are dropped; a module's own parameter (e.g. a
    ``cls_token``) keeps its name. Errors list every missing, unexpected and mis-shaped key.
    """
    wanted = expected_keys(template, module_key)
    missing = set(wanted) - set(sd)
    unexpected = {k for k in set(sd) - set(wanted) if unused is None or not unused.match(k)}
    bad_shape = []
    for key, (path, shape) in wanted.items():
        if key in sd:
            if tuple(sd[key].shape) != torch_shape(path, shape):
                bad_shape.append(f"{key} {tuple(sd[key].shape)} (expected {shape} after transposing)"
                                 if path[-1] == "kernel" else f"{key} {tuple(sd[key].shape)} (expected {shape})")
    problems = []
    if missing:
        problems.append(f"missing keys: {listed(missing)}")
    if unexpected:
        problems.append(f"unknown keys: {listed(unexpected)}")
    if bad_shape:
        problems.append(f"wrong shapes: {listed(bad_shape)}")
    if problems:
        raise InvalidInputError(f"{what}: {src} does not match the network: " + "; ".join(problems))
    out = {}
    for key, (path, _) in wanted.items():
        v = sd[key]
        out[path] = jnp.asarray(_torch_layout(v) if path[-1] == "kernel" else v, jnp.float32)
    return traverse_util.unflatten_dict(out)


@functools.lru_cache(maxsize=1)
def inception_template():
    from rae_nwm_jax.eval.nets.inception import InceptionV3

    x = jax.ShapeDtypeStruct((1, 299, 299, 3), jnp.float32)
    return jax.eval_shape(InceptionV3().init, jax.random.key(0), x)


def load_inception(path) -> dict:
    """torchvision's ``inception_v3_google-0cc3c7bd.pth`` (a file, or the folder holding it) ->
    ``{"params", "batch_stats"}`` for ``inception.inception_features``."""
    what = "FID Inception-v3 (torchvision)"
    p = require_file(path, INCEPTION_FILE, what, "torchvision's Inception_V3_Weights.IMAGENET1K_V1, the weights "
                     "torcheval's FrechetInceptionDistance loads")
    return convert_state_dict(state_dict_file(p, what), inception_template(), module_key=".".join,
                              unused=_INCEPTION_UNUSED, what=what, src=p)


@functools.lru_cache(maxsize=1)
def alexnet_template():
    from rae_nwm_jax.eval.nets.lpips import AlexNetFeatures

    x = jax.ShapeDtypeStruct((1, 64, 64, 3), jnp.float32)
    return jax.eval_shape(AlexNetFeatures().init, jax.random.key(0), x)


def load_lpips(alexnet_path, lin_path) -> dict:
    """LPIPS v0.1 (AlexNet) parameters ``{"alexnet": ..., "lin": [w0..w4]}`` for
    ``lpips.lpips_distance`` from torchvision's ``alexnet-owt-7be5be79.pth`` and the lpips package's
    ``weights/v0.1/alex.pth`` (each a file or the folder holding it)."""
    what = "LPIPS (AlexNet)"
    a = require_file(alexnet_path, ALEXNET_FILE, what, "torchvision's AlexNet_Weights.IMAGENET1K_V1, which "
                     "lpips.LPIPS(net='alex') loads through torch.hub")
    lin = require_file(lin_path, LPIPS_LIN_FILE, what, "the linear heads shipped in the lpips package as "
                       "lpips/weights/v0.1/alex.pth")
    alexnet = convert_state_dict(state_dict_file(a, what), alexnet_template(),
                                 module_key=lambda mod: ".".join(mod).replace("features_", "features."),
                                 unused=_ALEXNET_UNUSED, what=what, src=a)
    from rae_nwm_jax.eval.nets.lpips import CHANNELS

    sd = state_dict_file(lin, what)
    wanted = {f"lin{k}.model.1.weight": (1, c, 1, 1) for k, c in enumerate(CHANNELS)}
    missing = set(wanted) - set(sd)
    unexpected = set(sd) - set(wanted)
    bad = [f"{k} {tuple(sd[k].shape)} (expected {s})" for k, s in wanted.items() if k in sd and sd[k].shape != s]
    if missing or unexpected or bad:
        raise InvalidInputError(f"{what}: {lin} is not LPIPS v0.1 AlexNet heads: missing keys: {listed(missing)}; "
                                f"unknown keys: {listed(unexpected)}; wrong shapes: {listed(bad)}")
    return {"alexnet": alexnet["params"],
            "lin": [jnp.asarray(sd[k].reshape(-1), jnp.float32) for k in wanted]}
