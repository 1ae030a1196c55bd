"""The small public API for notebooks and other code.

    wm = load_world_model("converted_dir")            # or a training workdir, or a .pth.tar (RAE-NWM or NWM)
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
from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp

from rae_nwm_jax import kernels as kernel_choice
from rae_nwm_jax import precision as precision_choice
from rae_nwm_jax.encoders.dinov2 import RAE_IMAGE_SIZE
from rae_nwm_jax.errors import InputFileNotFoundError, InvalidInputError
from rae_nwm_jax.diffusion import DiffusionConfig
from rae_nwm_jax.flow.rollout import Sampler, predict, predict_direct, rollout
from rae_nwm_jax.flow.samplers import DIFFUSION_METHODS, METHODS, SamplerConfig
from rae_nwm_jax.hub import resolve
from rae_nwm_jax.model import family, store
from rae_nwm_jax.model.family import AnyConfig
from rae_nwm_jax.model.world_model import condition_outputs

NWM_SAMPLING_STEPS = 250  # NWM's evaluation and planning: create_diffusion("250")


def apply_fn_for(cfg: AnyConfig, kernels: str | None = None, precision: str | None = None):
    """One ``module.apply`` object per config (either family, ``model.family``), kernel choice and
    precision (None: the current one, ``rae_nwm_jax.kernels``, ``rae_nwm_jax.precision``): jitted
    callers take it as a static argument, so reusing the same object is what lets them reuse their
    compilation, and another choice is another object, so another compilation."""
    return _apply_fn(cfg, kernel_choice.resolve(kernels), precision_choice.resolve(precision))


@functools.lru_cache(maxsize=None)
def _apply_fn(cfg: AnyConfig, kernels: str, precision: str):
    return family.module_for(cfg, kernels, precision).apply


def sampler_from_record(recorded: dict | None) -> Sampler | None:
    """A checkpoint's recorded ``{"method", "num_steps"}`` as the sampler config of its kind."""
    if not recorded:
        return None
    if recorded["method"] in DIFFUSION_METHODS:
        return DiffusionConfig(num_steps=int(recorded["num_steps"]), method=recorded["method"])
    return SamplerConfig(recorded["method"], int(recorded["num_steps"]))


@functools.partial(jax.jit, static_argnums=0)
def _velocity(apply_fn, variables, x_t, t, y, x_cond, rel_t):
    return apply_fn(variables, x_t, t, y, x_cond, rel_t)


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """A CDiT-DH world model: its config, its variables (``{"params", "constants"}``) and its apply."""

    cfg: AnyConfig
    variables: dict
    normalized_tokens: bool | None = None  # trained on RAE-normalized tokens (None: not recorded)
    source: str = ""  # what was loaded: the folder, or the training step and which weights
    sampler: Sampler | None = None  # the sampler the model was made for (a distilled student's), if recorded
    encoder: dict | None = None  # the identity of the encoder its training tokens came from (None: not recorded)

    @property
    def family(self) -> str:
        """``"cdit_dh"`` (RAE-NWM, flow matching) or ``"nwm"`` (NWM, Gaussian diffusion)."""
        return family.family_of(self.cfg)

    @property
    def apply_fn(self):
        """``apply_fn(variables, x_t, t, y, x_cond, rel_t)``, the same object for equal configs."""
        return apply_fn_for(self.cfg)

    def sampler_for(self, method: str | None = None, steps: int | None = None,
                    shift: float | None = None) -> Sampler:
        """The sampler to use: what is given, else what the model recorded (a distilled student's
        steps), else the family's reference: Euler on 49 steps for CDiT-DH, NWM's DDPM on the 250-step
        respacing for NWM (docs/protocol.md#nwm-baseline). ``shift``: the flow time-grid shift (default:
        the recorded one, else ``sqrt(L * D / 4096)`` from the token shape); NWM has none."""
        if self.family == "nwm":
            if method is not None and method not in DIFFUSION_METHODS:
                raise InvalidInputError(f"sampler {method!r} integrates a flow; the NWM world model ({self.source or 'given'}) "
                                        f"is a diffusion model: choose one of {DIFFUSION_METHODS}")
            if shift is not None:
                raise InvalidInputError("--sampler-shift shifts the flow time grid; the NWM world model has none")
            rec = self.sampler if isinstance(self.sampler, DiffusionConfig) else DiffusionConfig(num_steps=NWM_SAMPLING_STEPS)
            return dataclasses.replace(rec, method=method or rec.method, num_steps=steps or rec.num_steps)
        if method in DIFFUSION_METHODS:
            raise InvalidInputError(f"sampler {method!r} samples a diffusion model; this world model ({self.source or 'given'}) "
                                    f"is a flow model: choose one of {METHODS}")
        rec = self.sampler if isinstance(self.sampler, SamplerConfig) else SamplerConfig()
        return SamplerConfig(method or rec.method, steps or rec.num_steps, shift if shift is not None else rec.shift)

    def _default_sampler(self) -> Sampler:
        # CDiT-DH's methods have always defaulted to the reference Euler-49, whatever was recorded.
        return SamplerConfig() if self.family == "cdit_dh" else self.sampler_for()

    def with_variables(self, variables: dict) -> "WorldModel":
        return dataclasses.replace(self, variables=variables)

    def velocity(self, x_t, t, context, action, rel_t):
        """Network output for ``x_t [N, L, D]``, time ``t [N]``, context ``[N, C, L, D]``, action
        ``[N, 3]``, horizon ``rel_t [N]`` (``frames / 128``): CDiT-DH's velocity ``v [N, L, D]`` at flow
        time ``t`` in [0, 1]; NWM's noise and variance values ``[N, L, 2D]`` at diffusion step ``t``."""
        n = x_t.shape[0]
        t = jnp.broadcast_to(jnp.asarray(t, jnp.float32), (n,))
        rel_t = jnp.broadcast_to(jnp.asarray(rel_t, jnp.float32), (n,))
        return _velocity(self.apply_fn, self.variables, x_t, t, action, context, rel_t)

    def predict(self, context, action, rel_t, key, sampler: Sampler | None = None):
        """One generated frame ``rel_t * 128`` frames ahead: ``[N, L, D]``. ``sampler`` (here and below):
        default Euler on 49 steps for CDiT-DH, :meth:`sampler_for`'s DDPM-250 for NWM."""
        return predict(self.apply_fn, self.variables, key, context, action, rel_t, sampler or self._default_sampler())

    def predict_direct(self, context, step_actions, key, frames_per_step: int = 1,
                       sampler: Sampler | None = None):
        """Direct prediction after the per-step actions ``[N, k, 3]`` composed in SE(2): ``[N, L, D]``."""
        return predict_direct(self.apply_fn, self.variables, key, context, step_actions, frames_per_step,
                              sampler or self._default_sampler())

    def rollout(self, context, actions, key, frames_per_step: int = 1, sampler: Sampler | None = None):
        """Sequential rollout with the sliding context: actions ``[N, T, 3]`` -> frames ``[N, T, L, D]``."""
        return rollout(self.apply_fn, self.variables, key, context, actions, frames_per_step,
                       sampler or self._default_sampler())

    def condition(self, t, y, rel_t):
        """Eq. 3 pieces ``(t_emb, c_dyn, g, c)``, each ``[N, D]``, for gate analysis (CDiT-DH only)."""
        if self.family != "cdit_dh":
            raise InvalidInputError(f"the gate analysis reads CDiT-DH's dynamics gate; {self.source or 'this model'} is "
                                    f"a {self.family} world model")
        return condition_outputs(self.cfg, self.variables, t, y, rel_t)


def init(cfg: AnyConfig, key=None) -> WorldModel:
    """A freshly initialised world model of either family (each family's reference init, which
    gives a zero output)."""
    return WorldModel(cfg, family.init_variables(cfg, jax.random.key(0) if key is None else key))


def load_world_model(path: str | Path, weights: str = "ema", trust_checkpoint: bool = False) -> WorldModel:
    """Load a world model from a world-model folder (``config.json`` + ``variables/``, as written
    by ``rae-nwm convert raenwm`` or ``convert nwm``), a training workdir (its newest checkpoint), or a
    PyTorch checkpoint file (``.pth.tar`` / ``.pt``: the RAE-NWM authors' or NWM's, told apart by their
    keys, converted in memory). ``path`` is a local path,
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
        from rae_nwm_jax.convert.torch_nwm import convert_nwm, is_nwm_checkpoint
        from rae_nwm_jax.convert.torch_raenwm import convert_raenwm

        kind = "ema" if weights == "ema" else "model"
        if is_nwm_checkpoint(p):  # NWM's CDiT (the baseline): its own converter, its diffusion sampler
            cfg, variables = convert_nwm(p, weights=kind, trust=trust_checkpoint)
            return WorldModel(cfg, variables, source=f"NWM PyTorch checkpoint {p} ({kind} weights)")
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
                      sampler=sampler_from_record(recorded),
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
    if is_sd_vae_dir(p):
        if stats is not None:
            raise InvalidInputError(f"{p} is an SD-VAE (NWM's latents): RAE latent statistics (--stats) do not apply")
        return vae_encoder(p, image_size, matmul_precision)
    from rae_nwm_jax.convert.hf_dinov2 import load_hf_params

    cfg, params = load_hf_params(p)
    return Encoder.from_params(cfg, params, p, stats, image_size, matmul_precision)


def is_sd_vae_dir(path) -> bool:
    """Whether ``path`` holds an SD-VAE: a ``rae-nwm convert sd-vae`` folder, or a diffusers
    ``AutoencoderKL`` folder (its ``config.json`` names the class)."""
    import json

    from rae_nwm_jax.folders import folder_kind

    if folder_kind(path) == "sd_vae":
        return True
    cfg = Path(path) / "config.json"
    try:
        return cfg.is_file() and json.loads(cfg.read_text()).get("_class_name") == "AutoencoderKL"
    except (OSError, ValueError):
        return False


def load_sd_vae(path: str | Path, matmul_precision: str = "highest"):
    """NWM's SD-VAE (``encoders.sd_vae.SDVAE``) from a folder written by ``rae-nwm convert sd-vae`` or a
    diffusers ``AutoencoderKL`` folder (converted in memory); a local path, repo id or ``hf://`` path."""
    from rae_nwm_jax.encoders.sd_vae import SDVAE
    from rae_nwm_jax.folders import folder_kind

    p = resolve(path, "SD-VAE")
    if folder_kind(p) == "sd_vae":
        return SDVAE.load(p, matmul_precision)
    from rae_nwm_jax.convert.diffusers_vae import load_diffusers_vae

    return SDVAE(*load_diffusers_vae(p), matmul_precision=matmul_precision)


def vae_encoder(path: str | Path, image_size: int | None = 224, matmul_precision: str = "highest"):
    """:func:`load_sd_vae` behind the encoder interface (``encoders.vae_tokens.VAETokenEncoder``): what
    ``cache-tokens --encoder``, ``eval --encoder`` and ``serve`` use for an NWM world model."""
    from rae_nwm_jax.encoders.vae_tokens import VAETokenEncoder

    return VAETokenEncoder(load_sd_vae(path, matmul_precision), image_size)


class Decoder(NamedTuple):
    """A pixel decoder: ``decode(tokens [N, L, D]) -> images [N, H, W, 3]`` in [0, 1], and its
    ``variables``, whose latent statistics (an SD-VAE has none) say which tokens it reads
    (``encoders.rae_decoder.check_decoder_normalization``)."""

    decode: Callable
    variables: dict


def load_decoder(path: str | Path) -> Decoder:
    """The decoder of a ``rae-nwm convert rae-decoder`` folder, or, for NWM's latents, of an SD-VAE
    folder (``convert sd-vae`` or diffusers'); a local path, repo id or ``hf://`` path."""
    p = resolve(path, "decoder")
    if is_sd_vae_dir(p):
        vae = load_sd_vae(p)
        return Decoder(vae.decode, vae.variables)
    from rae_nwm_jax.encoders.rae_decoder import decode, load_rae_decoder

    cfg, variables = load_rae_decoder(p)
    return Decoder(functools.partial(decode, cfg, variables), variables)


def encoder_for(world_model: WorldModel, path: str | Path, stats: str | Path | None = None,
                matmul_precision: str = "highest"):
    """:func:`load_encoder` at the input size that gives ``world_model``'s tokens: ``grid x patch``
    pixels (224 for the paper's 16x16 grid of ViT-B/14 patches, 56 for the demo's 4x4; for NWM the
    SD-VAE's 28x28 latents of 8-pixel cells); its width must be the model's ``in_dim``."""
    probe = load_encoder(path, stats, image_size=None, matmul_precision=matmul_precision)
    if probe.hidden_size != world_model.cfg.in_dim:
        raise InvalidInputError(f"encoder {path} gives {probe.hidden_size}-channel tokens; the world model "
                                f"({world_model.source or 'given'}) needs {world_model.cfg.in_dim}")
    probe.image_size = world_model.cfg.grid * probe.patch_size
    return probe

