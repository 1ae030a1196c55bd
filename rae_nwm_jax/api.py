"""The small public API for notebooks and other code.

    wm = load_world_model("converted_dir")            # or a training workdir, or a .pth.tar
    v = wm.velocity(x_t, t, context, action, rel_t)   # [N, L, D]
    x = wm.predict(context, action, rel_t, key)       # [N, L, D]
    enc = load_encoder("dinov2_folder")               # converted or Hugging Face; enc.encode(images)
    xs = wm.rollout(context, actions, key)            # [N, T, L, D]

Tokens are channels-last: frames ``[N, L, D]`` (``L = grid*grid`` row-major), context
``[N, C, L, D]`` (oldest first), actions ``[N, 3]`` / ``[N, T, 3]`` in the model's normalized
units (``rae_nwm_jax.data.actions``). Every method calls a jitted function with the weights passed
as an argument, so a ``WorldModel`` compiles once per input shape and can be re-pointed at new
weights (``with_variables``) without recompiling.
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import jax
import jax.numpy as jnp

from rae_nwm_jax import kernels as kernel_choice
from rae_nwm_jax import precision as precision_choice
from rae_nwm_jax.encoders.dinov2 import RAE_IMAGE_SIZE
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.flow.rollout import predict, predict_direct, rollout
from rae_nwm_jax.flow.samplers import SamplerConfig
from rae_nwm_jax.hub import resolve
from rae_nwm_jax.model import store
from rae_nwm_jax.model.world_model import CDiTDH, WorldModelConfig, condition_outputs, init_world_model


def apply_fn_for(cfg: WorldModelConfig, kernels: str | None = None, precision: str | None = None):
    """One ``CDiTDH(cfg, kernels, precision).apply`` object per config, kernel choice and precision
    (None: the current one, ``rae_nwm_jax.kernels``, ``rae_nwm_jax.precision``): jitted callers take
    it as a static argument, so reusing the same object is what lets them reuse their compilation,
    and another choice is another object, so another compilation."""
    return _apply_fn(cfg, kernel_choice.resolve(kernels), precision_choice.resolve(precision))


@functools.lru_cache(maxsize=None)
def _apply_fn(cfg: WorldModelConfig, kernels: str, precision: str):
    return CDiTDH(cfg, kernels, precision).apply


@functools.partial(jax.jit, static_argnums=0)
def _velocity(apply_fn, variables, x_t, t, y, x_cond, rel_t):
    return apply_fn(variables, x_t, t, y, x_cond, rel_t)


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """A CDiT-DH world model: its config, its variables (``{"params", "constants"}``) and its apply."""

    cfg: WorldModelConfig
    variables: dict
    normalized_tokens: bool | None = None  # trained on RAE-normalized tokens (None: not recorded)
    source: str = ""  # what was loaded: the folder, or the training step and which weights
    sampler: SamplerConfig | None = None  # the sampler the model was made for (a distilled student's), if recorded
    encoder: dict | None = None  # the identity of the encoder its training tokens came from (None: not recorded)

    @property
    def apply_fn(self):
        """``apply_fn(variables, x_t, t, y, x_cond, rel_t)``, the same object for equal configs."""
        return apply_fn_for(self.cfg)

    def sampler_for(self, method: str | None = None, steps: int | None = None,
                    shift: float | None = None) -> SamplerConfig:
        """The sampler to use: what is given, else what the model recorded (a distilled student's
        steps), else the reference (Euler, 49 steps). ``shift``: the time-grid shift (default: the
        recorded one, else ``sqrt(L * D / 4096)`` from the token shape)."""
        rec = self.sampler or SamplerConfig()
        return SamplerConfig(method or rec.method, steps or rec.num_steps, shift if shift is not None else rec.shift)

    def with_variables(self, variables: dict) -> "WorldModel":
        return dataclasses.replace(self, variables=variables)

    def velocity(self, x_t, t, context, action, rel_t):
        """Network output ``v [N, L, D]`` for ``x_t [N, L, D]``, flow time ``t [N]``, context
        ``[N, C, L, D]``, action ``[N, 3]``, horizon ``rel_t [N]`` (``frames / 128``)."""
        n = x_t.shape[0]
        t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (n,))
        rel_t = jnp.broadcast_to(jnp.asarray(rel_t, jnp.float32), (n,))
        return _velocity(self.apply_fn, self.variables, x_t, t, action, context, rel_t)

    def predict(self, context, action, rel_t, key, sampler: SamplerConfig = SamplerConfig()):
        """One generated frame ``rel_t * 128`` frames ahead: ``[N, L, D]``."""
        return predict(self.apply_fn, self.variables, key, context, action, rel_t, sampler)

    def predict_direct(self, context, step_actions, key, frames_per_step: int = 1,
                       sampler: SamplerConfig = SamplerConfig()):
        """Direct prediction after the per-step actions ``[N, k, 3]`` composed in SE(2): ``[N, L, D]``."""
        return predict_direct(self.apply_fn, self.variables, key, context, step_actions, frames_per_step, sampler)

    def rollout(self, context, actions, key, frames_per_step: int = 1, sampler: SamplerConfig = SamplerConfig()):
        """Sequential rollout with the sliding context: actions ``[N, T, 3]`` -> frames ``[N, T, L, D]``."""
        return rollout(self.apply_fn, self.variables, key, context, actions, frames_per_step, sampler)

    def condition(self, t, y, rel_t):
        """Eq. 3 pieces ``(t_emb, c_dyn, g, c)``, each ``[N, D]``, for gate analysis."""
        return condition_outputs(self.cfg, self.variables, t, y, rel_t)


def init(cfg: WorldModelConfig, key=None) -> WorldModel:
    """A freshly initialised (reference init, so zero velocity) world model."""
    return WorldModel(cfg, init_world_model(cfg, jax.random.key(0) if key is None else key))


def load_world_model(path: str | Path, weights: str = "ema", trust_checkpoint: bool = False) -> WorldModel:
    """Load a world model from a world-model folder (``config.json`` + ``variables/``, as written
    by ``rae-nwm convert raenwm``), a training workdir (its newest checkpoint), or an authors'
    PyTorch checkpoint file (``.pth.tar`` / ``.pt``, converted in memory). ``path`` is a local path,
    a Hugging Face repo id ``org/name`` or ``hf://org/name[@revision][/path]`` (``rae_nwm_jax.hub``).

    ``weights``: ``"ema"`` (default, what inference uses) or ``"model"`` / ``"params"`` for the raw
    trained parameters; ignored for world-model folders, which hold one set.
    ``trust_checkpoint``: open a PyTorch file with the full unpickler, which can run code the file
    carries (``rae_nwm_jax.torch_io``); by default only tensors and plain containers are read.
    """
    p = resolve(path, "world model")
    if not p.exists():
        raise InputFileNotFoundError(f"no world model at {p}")
    if weights not in ("ema", "model", "params"):
        raise InvalidInputError(f"weights must be 'ema', 'model' or 'params', got {weights!r}")
    if p.is_file():
        from rae_nwm_jax.convert.torch_raenwm import convert_raenwm

        kind = "ema" if weights == "ema" else "model"
        conv = convert_raenwm(p, weights=kind, trust=trust_checkpoint)
        return WorldModel(conv.cfg, conv.variables, normalized_tokens=True,  # the authors' always are
                          source=f"PyTorch checkpoint {p} ({kind} weights)")
    if store.is_world_model_dir(p):
        return WorldModel(*store.read_world_model_folder(p), normalized_tokens=store.token_normalization(p),
                          source=f"world-model folder {p}", encoder=store.token_encoder(p))
    from rae_nwm_jax.train.checkpoint import (load_trained_world_model, trained_encoder, trained_sampler,
                                              trained_token_normalization)

    kind = "ema" if weights == "ema" else "params"
    cfg, variables, step = load_trained_world_model(p, weights=kind)
    recorded = trained_sampler(p)
    return WorldModel(cfg, variables, normalized_tokens=trained_token_normalization(p), encoder=trained_encoder(p),
                      sampler=SamplerConfig(recorded["method"], int(recorded["num_steps"])) if recorded else None,
                      source=f"training checkpoint {step} (step {step.name}, {'EMA' if kind == 'ema' else 'raw'} weights)")


class NormalizationMismatch(InvalidInputError):
    """Tokens normalized differently from the ones the world model was trained on."""


def check_token_normalization(wm: WorldModel, tokens_normalized: bool | None, source: str,
                              flag: str = "--ignore-normalization") -> None:
    """Refuse tokens whose RAE normalization differs from the model's training tokens (both known)."""
    if wm.normalized_tokens is None or tokens_normalized is None or wm.normalized_tokens == tokens_normalized:
        return
    kind = {True: "RAE-normalized", False: "raw (un-normalized)"}
    raise NormalizationMismatch(
        f"{source} gives {kind[tokens_normalized]} tokens but the world model was trained on "
        f"{kind[wm.normalized_tokens]} ones: use the encoder statistics the model was trained with "
        f"(--stats), or pass {flag} to evaluate anyway")


class EncoderMismatch(InvalidInputError):
    """Tokens from another encoder than the one the world model was trained on."""


def check_encoder(wm: WorldModel, identity: dict | None, source: str, flag: str = "--ignore-encoder") -> None:
    """Refuse tokens of an encoder other than the one the model's training tokens came from, when
    both are known (``data.token_cache.encoder_identity``: the config, weights and statistics
    digests; the folder path is not compared, so a copied encoder passes)."""
    if wm.encoder is None or identity is None:
        return
    from rae_nwm_jax.data.token_cache import encoder_difference

    why = encoder_difference(wm.encoder, identity)
    if why is not None:
        why = why.replace("cache built from", "the model was trained on tokens of").replace("cache: ", "model: ")
        raise EncoderMismatch(f"{source} comes from another encoder than the world model's training tokens "
                              f"({wm.source}): {why}. Use that encoder (or a cache built with it), or pass {flag} "
                              "to go on anyway")


def load_encoder(path: str | Path, stats: str | Path | None = None, image_size: int | None = RAE_IMAGE_SIZE,
                 matmul_precision: str = "highest"):
    """The frozen DINOv2 encoder of a folder written by ``rae-nwm convert dinov2`` or of a Hugging
    Face DINOv2 / DINOv2-with-registers folder (converted in memory): ``encoders.encoder.Encoder``.
    ``path`` (and ``stats``) may be a Hugging Face repo id or ``hf://`` path (``rae_nwm_jax.hub``).

    ``stats``: RAE latent statistics (``stat.pt`` / ``.npz``); default the folder's ``stats.npz``.
    """
    from rae_nwm_jax.encoders.encoder import Encoder

    p = resolve(path, "encoder")
    stats = resolve(stats, "encoder statistics") if stats is not None else None
    if not p.is_dir():
        raise InputFileNotFoundError(f"encoder folder {p} does not exist")
    from rae_nwm_jax.folders import folder_kind

    if folder_kind(p) == "encoder":
        return Encoder.load(p, stats, image_size, matmul_precision)
    from rae_nwm_jax.convert.hf_dinov2 import load_hf_params

    cfg, params = load_hf_params(p)
    return Encoder.from_params(cfg, params, p, stats, image_size, matmul_precision)


def encoder_for(world_model: WorldModel, path: str | Path, stats: str | Path | None = None,
                matmul_precision: str = "highest"):
    """:func:`load_encoder` at the input size that gives ``world_model``'s tokens: ``grid x patch``
    pixels (224 for the paper's 16x16 grid of ViT-B/14 patches, 56 for the demo's 4x4); its width
    must be the model's ``in_dim``."""
    probe = load_encoder(path, stats, image_size=None, matmul_precision=matmul_precision)
    if probe.hidden_size != world_model.cfg.in_dim:
        raise InvalidInputError(f"encoder {path} gives {probe.hidden_size}-channel tokens; the world model "
                                f"({world_model.source or 'given'}) needs {world_model.cfg.in_dim}")
    probe.image_size = world_model.cfg.grid * probe.patch_size
    return probe

