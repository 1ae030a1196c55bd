"""MiDaS DPT_Large in Flax and the authors' depth-consistency metric (docs/protocol.md#depth-l1).

The network is MiDaS's ``DPTDepthModel(backbone="vitl16_384", non_negative=True)``, what
``torch.hub.load("intel-isl/MiDaS", "DPT_Large")`` builds: a timm ViT-L/16 (position table resized
bilinearly for other grids, as MiDaS's ``forward_flex``) read out after blocks 5, 11, 17, 23; each
readout is projected with the CLS token (``readout="project"``), mapped to the patch grid and
resampled x4, x2, x1, x1/2 (``act_postprocess1-4``); ``layer*_rn`` convs, four fusion blocks
(residual conv units, bilinear ``align_corners=True`` upsampling) and the head (conv, x2, conv,
ReLU, 1x1 conv, ReLU) give non-negative inverse depth ``[B, H, W]`` at the input's resolution.

``depth_consistency`` is the authors' ``evaluate.py`` ``DepthConsistencyMetric``: images
(channels-last ``[B, H, W, 3]`` in [0, 1]) resized to 384 (bicubic, antialias, torch's exactly),
scaled to [-1, 1], depth predicted, each map min-max normalized on its own, L1 averaged over pixels.
Weights are user supplied: ``load_midas`` reads MiDaS's ``dpt_large_384.pt`` (torch.hub's file).
"""

from __future__ import annotations

import dataclasses
import functools
from pathlib import Path

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.encoders.resize import resize_bicubic
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval.nets.torch_weights import MissingWeightsError

CHECKPOINT_FILE = "dpt_large_384.pt"
MIDAS_MEAN = MIDAS_STD = 0.5  # the authors' DepthConsistencyMetric buffers (DPT_Large's own transform)
DEPTH_NORM_EPS = 1e-6


@dataclasses.dataclass(frozen=True)
class MidasConfig:
    """One DPT with a plain-ViT backbone; the defaults are DPT_Large (``vitl16_384``)."""

    width: int = 1024
    depth: int = 24
    heads: int = 16
    mlp_dim: int = 4096
    patch_size: int = 16
    pos_grid: int = 24  # the position table is 1 + pos_grid**2 rows: trained at 384 px
    hooks: tuple[int, ...] = (5, 11, 17, 23)
    reassemble: tuple[int, ...] = (256, 512, 1024, 1024)  # act_postprocess1-4 channels
    features: int = 256  # scratch.layer*_rn and the fusion blocks
    head_features: int = 32
    num_classes: int = 1000  # timm's ImageNet head: in the checkpoint, unused
    input_size: int = 384  # the metric's resize target (the authors' evaluate.py)

    def __post_init__(self):
        hooks_ok = len(self.hooks) == 4 and list(self.hooks) == sorted(set(self.hooks)) and self.hooks[-1] < self.depth
        if self.width % self.heads or not hooks_ok or len(self.reassemble) != 4:
            raise InvalidInputError(f"MidasConfig: need width divisible by heads ({self.width}, {self.heads}), 4 "
                                    f"increasing hooks below depth {self.depth} ({self.hooks}) and 4 reassemble "
                                    f"widths ({self.reassemble})")


DPT_LARGE = MidasConfig()


# --- resampling, as torch's bilinear interpolate -----------------------------------------------

@functools.lru_cache(maxsize=64)
def bilinear_matrix(in_size: int, out_size: int, align_corners: bool) -> np.ndarray:
    """``[out, in]`` weights of torch ``F.interpolate(mode="bilinear")`` along one axis."""
    i = np.arange(out_size, dtype=np.float64)
    if align_corners:
        src = i * ((in_size - 1) / (out_size - 1) if out_size > 1 else 0.0)
    else:  # half-pixel centres, clamped at 0
        src = np.maximum((i + 0.5) * (in_size / out_size) - 0.5, 0.0)
    lo = np.minimum(np.floor(src).astype(int), in_size - 1)
    m = np.zeros((out_size, in_size), np.float64)
    np.add.at(m, (np.arange(out_size), lo), 1 - (src - lo))
    np.add.at(m, (np.arange(out_size), np.minimum(lo + 1, in_size - 1)), src - lo)
    return m.astype(np.float32)


def resize_bilinear(x: jnp.ndarray, size: tuple[int, int], align_corners: bool) -> jnp.ndarray:
    """``x [B, H, W, C]`` -> ``[B, h, w, C]`` as torch bilinear (no antialias)."""
    mh = jnp.asarray(bilinear_matrix(x.shape[1], size[0], align_corners))
    mw = jnp.asarray(bilinear_matrix(x.shape[2], size[1], align_corners))
    hi = jax.lax.Precision.HIGHEST
    x = jnp.einsum("oh,bhwc->bowc", mh, x, precision=hi)
    return jnp.einsum("pw,bowc->bopc", mw, x, precision=hi)


# --- the timm ViT-L/16 backbone ------------------------------------------------------------------

_gelu = functools.partial(jax.nn.gelu, approximate=False)


class TimmAttention(nn.Module):
    """timm's / DINO's ViT self-attention (fused ``qkv`` with bias, scale head_dim ** -0.5, ``proj``);
    MiDaS's and DreamSim's ViTs share it."""

    heads: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:  # [B, L, D]; timm's qkv rows are (3, heads, head_dim)
        qkv = nn.Dense(3 * x.shape[-1], name="qkv")(x)
        q, k, v = einops.rearrange(qkv, "b l (n h e) -> n b h l e", n=3, h=self.heads)
        att = jax.nn.softmax(jnp.einsum("bhle,bhme->bhlm", q, k) * q.shape[-1] ** -0.5, axis=-1)
        out = einops.rearrange(jnp.einsum("bhlm,bhme->bhle", att, v), "b h l e -> b l (h e)")
        return nn.Dense(x.shape[-1], name="proj")(out)


class _Block(nn.Module):
    cfg: MidasConfig

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:  # [B, L, D], pre-norm, LayerNorm eps 1e-6 (timm)
        x = x + TimmAttention(self.cfg.heads, name="attn")(nn.LayerNorm(1e-6, name="norm1")(x))
        h = nn.LayerNorm(1e-6, name="norm2")(x)
        h = nn.Dense(self.cfg.width, name="fc2")(_gelu(nn.Dense(self.cfg.mlp_dim, name="fc1")(h)))
        return x + h


class _ViT(nn.Module):
    """Patch embedding, CLS, resized position table, blocks; returns the hooked blocks' outputs."""

    cfg: MidasConfig

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> list[jnp.ndarray]:  # x [B, H, W, 3] -> 4 x [B, 1+L, D]
        cfg, p = self.cfg, self.cfg.patch_size
        tokens = nn.Conv(cfg.width, (p, p), strides=(p, p), padding="VALID", name="patch_embed")(x)
        b, gh, gw, _ = tokens.shape
        init = nn.initializers.normal(0.02)
        cls = self.param("cls_token", init, (1, 1, cfg.width))
        pos = self.param("pos_embed", init, (1, 1 + cfg.pos_grid ** 2, cfg.width))
        if (gh, gw) != (cfg.pos_grid, cfg.pos_grid):
            grid = einops.rearrange(pos[:, 1:], "1 (h w) d -> 1 h w d", h=cfg.pos_grid)
            grid = resize_bilinear(grid, (gh, gw), align_corners=False)
            pos = jnp.concatenate([pos[:, :1], einops.rearrange(grid, "1 h w d -> 1 (h w) d")], axis=1)
        x = jnp.concatenate([jnp.broadcast_to(cls, (b, 1, cfg.width)),
                             einops.rearrange(tokens, "b h w d -> b (h w) d")], axis=1) + pos
        outputs = []
        for i in range(cfg.depth):
            outputs.append(x := _Block(cfg, name=f"blocks_{i}")(x))
        return [outputs[i] for i in cfg.hooks]


# --- reassemble, fusion, head (MiDaS's blocks.py / backbones/utils.py) ---------------------------

def _conv3(features: int, name: str, use_bias: bool = True, stride: int = 1) -> nn.Conv:
    return nn.Conv(features, (3, 3), strides=(stride, stride), padding=((1, 1), (1, 1)), use_bias=use_bias, name=name)


class _Reassemble(nn.Module):
    """``act_postprocess{s}``: project readout, tokens to a map, 1x1 conv, resample by stage."""

    out: int
    stage: int  # 0..3: x4, x2, x1, x1/2

    @nn.compact
    def __call__(self, tokens: jnp.ndarray, grid: tuple[int, int]) -> jnp.ndarray:  # [B, 1+L, D] -> [B, h, w, out]
        patches, readout = tokens[:, 1:], jnp.broadcast_to(tokens[:, :1], tokens[:, 1:].shape)
        x = _gelu(nn.Dense(tokens.shape[-1], name="readout")(jnp.concatenate([patches, readout], axis=-1)))
        x = einops.rearrange(x, "b (h w) d -> b h w d", h=grid[0], w=grid[1])
        x = nn.Conv(self.out, (1, 1), name="project")(x)
        if self.stage < 2:  # ConvTranspose2d(kernel_size = stride = f): each pixel becomes an f x f patch
            f = 4 >> self.stage
            kernel = self.param("resample_kernel", nn.initializers.lecun_normal(), (f, f, self.out, self.out))
            y = einops.rearrange(jnp.einsum("bhwc,ijco->bhiwjo", x, kernel), "b h i w j o -> b (h i) (w j) o")
            return y + self.param("resample_bias", nn.initializers.zeros, (self.out,))
        if self.stage == 3:
            return _conv3(self.out, "resample", stride=2)(x)
        return x


class _ResidualConvUnit(nn.Module):
    features: int

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        h = _conv3(self.features, "conv1")(jax.nn.relu(x))
        return _conv3(self.features, "conv2")(jax.nn.relu(h)) + x


class _Fusion(nn.Module):
    """``FeatureFusionBlock_custom``: add the skip through a residual unit, refine, upsample, 1x1 conv."""

    features: int

    @nn.compact
    def __call__(self, x: jnp.ndarray, skip: jnp.ndarray | None, size: tuple[int, int] | None) -> jnp.ndarray:
        res1 = _ResidualConvUnit(self.features, name="res1")  # refinenet4 holds it unused, as MiDaS
        if skip is not None:
            x = x + res1(skip)
        elif self.is_initializing():
            res1(x)
        x = _ResidualConvUnit(self.features, name="res2")(x)
        x = resize_bilinear(x, size or (2 * x.shape[1], 2 * x.shape[2]), align_corners=True)
        return nn.Conv(self.features, (1, 1), name="out_conv")(x)


class DPT(nn.Module):
    """MiDaS DPTDepthModel: ``x [B, H, W, 3]`` in [-1, 1], H and W multiples of the patch -> ``[B, H, W]``."""

    cfg: MidasConfig

    @nn.compact
    def __call__(self, x: jnp.ndarray) -> jnp.ndarray:
        cfg = self.cfg
        grid = (x.shape[1] // cfg.patch_size, x.shape[2] // cfg.patch_size)
        layers = []
        for s, tokens in enumerate(_ViT(cfg, name="vit")(x)):
            y = _Reassemble(cfg.reassemble[s], s, name=f"reassemble_{s + 1}")(tokens, grid)
            layers.append(_conv3(cfg.features, f"layer{s + 1}_rn", use_bias=False)(y))
        f = cfg.features
        path = _Fusion(f, name="refinenet4")(layers[3], None, layers[2].shape[1:3])
        path = _Fusion(f, name="refinenet3")(path, layers[2], layers[1].shape[1:3])
        path = _Fusion(f, name="refinenet2")(path, layers[1], layers[0].shape[1:3])
        path = _Fusion(f, name="refinenet1")(path, layers[0], None)
        h = _conv3(f // 2, "head_conv1")(path)
        h = resize_bilinear(h, (2 * h.shape[1], 2 * h.shape[2]), align_corners=True)
        h = jax.nn.relu(_conv3(cfg.head_features, "head_conv2")(h))
        return jax.nn.relu(nn.Conv(1, (1, 1), name="head_conv3")(h))[..., 0]


def init_midas(cfg: MidasConfig, key: jax.Array) -> dict:
    """Random parameters of ``cfg``'s DPT (``{"params": ...}``), e.g. for tests."""
    return DPT(cfg).init(key, jnp.zeros((1, cfg.pos_grid * cfg.patch_size, cfg.pos_grid * cfg.patch_size, 3)))


def param_shapes(cfg: MidasConfig) -> dict:
    """``{"params": ...}`` as ``jax.ShapeDtypeStruct`` leaves: no compute, any size."""
    return jax.eval_shape(lambda: init_midas(cfg, jax.random.PRNGKey(0)))


# --- the metric ----------------------------------------------------------------------------------

def predict_depth(params: dict, images: jnp.ndarray, cfg: MidasConfig = DPT_LARGE) -> jnp.ndarray:
    """The authors' MiDaS call: ``images [B, H, W, 3]`` in [0, 1] -> inverse depth ``[B, S, S]``,
    ``S = cfg.input_size`` (bicubic antialiased resize to S, then ``(x - 0.5) / 0.5``)."""
    x = resize_bicubic(jnp.asarray(images, jnp.float32), (cfg.input_size, cfg.input_size), antialias=True)
    return DPT(cfg).apply(params, (x - MIDAS_MEAN) / MIDAS_STD)


def normalize_depth(depth: jnp.ndarray) -> jnp.ndarray:
    """Per-image min-max normalization of ``depth [B, H, W]``: ``(d - min) / (max - min + 1e-6)``."""
    lo, hi = depth.min(axis=(1, 2), keepdims=True), depth.max(axis=(1, 2), keepdims=True)
    return (depth - lo) / (hi - lo + DEPTH_NORM_EPS)


@functools.partial(jax.jit, static_argnames="cfg")
def _depth_l1(params, pred, truth, cfg):
    depth = predict_depth(params, jnp.concatenate([pred, truth]), cfg)  # one network call for both
    norm, b = normalize_depth(depth), pred.shape[0]
    return jnp.abs(norm[:b] - norm[b:]).mean(axis=(1, 2)), depth[:b], depth[b:]


def depth_consistency(params: dict, pred, truth, cfg: MidasConfig = DPT_LARGE, return_depth: bool = False):
    """Per image pair ``[B]``, the L1 between the normalized MiDaS depths of ``pred`` and ``truth``
    (``[B, H, W, 3]`` in [0, 1], one shape); ``return_depth`` adds both raw depth maps ``[B, S, S]``.
    The authors' ``evaluate.py`` reports its batch mean, after resizing ``pred`` to ``truth``'s size
    (bicubic, antialias) if they differ: do that before calling."""
    pred, truth = jnp.asarray(pred, jnp.float32), jnp.asarray(truth, jnp.float32)
    if pred.ndim != 4 or pred.shape[-1] != 3 or pred.shape != truth.shape:
        raise InvalidInputError(f"depth_consistency: pred and truth must be [B, H, W, 3] in [0, 1] of one shape, got "
                                f"{pred.shape} and {truth.shape}; resize pred to the truth's size first (bicubic, "
                                "antialias), as the authors' evaluate.py does")
    out = _depth_l1(params, pred, truth, cfg)
    return out if return_depth else out[0]


def midas_depth_metric(weights_path, cfg: MidasConfig = DPT_LARGE):
    """Depth consistency as an image metric (``load_midas(weights_path)``): ``fn(pred, gt) -> [B]`` numpy."""
    params = load_midas(weights_path, cfg)

    def fn(pred, gt):
        with jax.default_matmul_precision("highest"):  # the authors' fp32 torch
            return np.asarray(depth_consistency(params, pred, gt, cfg))

    return fn


def find_checkpoint(path) -> Path:
    """``path`` if a file, else ``path/dpt_large_384.pt`` or ``path/hub/checkpoints/...`` (a TORCH_HOME)."""
    p = Path(path if path is not None else ".")
    file_like = p.is_file() or p.suffix in (".pt", ".pth")
    looked = [p] if file_like else [p / CHECKPOINT_FILE, p / "hub" / "checkpoints" / CHECKPOINT_FILE]
    for candidate in looked:
        if candidate.is_file():
            return candidate
    raise MissingWeightsError(
        f"MiDaS DPT_Large weights not found: looked for {' and '.join(map(str, looked))}. Download "
        f"https://github.com/isl-org/MiDaS/releases/download/v3/{CHECKPOINT_FILE} on a machine with internet "
        "and put it there (nothing is downloaded here)")


def load_midas(path, cfg: MidasConfig = DPT_LARGE) -> dict:
    """MiDaS's ``dpt_large_384.pt`` (user supplied; see ``find_checkpoint``; read tensors-only) ->
    ``{"params": ...}``. A ``{"model", "optimizer"}`` file is unwrapped, as MiDaS's ``BaseModel.load``."""
    from rae_nwm_jax.torch_io import load_torch_file

    file = find_checkpoint(path)
    state = load_torch_file(file, "MiDaS DPT_Large checkpoint")
    if isinstance(state, dict) and "optimizer" in state and "model" in state:  # MiDaS BaseModel.load's format
        state = state["model"]
    return convert_state_dict(state, cfg, where=str(file))


# --- conversion (names and layouts only) ---------------------------------------------------------

_LAYOUTS = {  # torch weight -> (axis permutation, flax leaf name); biases are copied
    "linear": ((1, 0), "kernel"),  # [out, in] -> [in, out]
    "conv": ((2, 3, 1, 0), "kernel"),  # [out, in, kh, kw] -> [kh, kw, in, out]
    "norm": (None, "scale"),
}


def _rules(cfg: MidasConfig) -> list[tuple]:
    """Every converted key: ``(torch key, torch shape, flax path, axis permutation or None)``."""
    rules = []
    d, m, f, r = cfg.width, cfg.mlp_dim, cfg.features, cfg.reassemble

    def module(key: str, path: tuple[str, ...], layout: str, shape: tuple[int, ...], bias: bool = True):
        perm, leaf = _LAYOUTS[layout]
        rules.append((f"{key}.weight", shape, path + (leaf,), perm))
        if bias:
            rules.append((f"{key}.bias", shape[:1], path + ("bias",), None))

    vit = "pretrained.model"
    rules += [(f"{vit}.cls_token", (1, 1, d), ("vit", "cls_token"), None),
              (f"{vit}.pos_embed", (1, 1 + cfg.pos_grid ** 2, d), ("vit", "pos_embed"), None)]
    module(f"{vit}.patch_embed.proj", ("vit", "patch_embed"), "conv", (d, 3, cfg.patch_size, cfg.patch_size))
    for i in range(cfg.depth):
        for name, sub, layout, shape in (
                ("norm1", ("norm1",), "norm", (d,)), ("attn.qkv", ("attn", "qkv"), "linear", (3 * d, d)),
                ("attn.proj", ("attn", "proj"), "linear", (d, d)), ("norm2", ("norm2",), "norm", (d,)),
                ("mlp.fc1", ("fc1",), "linear", (m, d)), ("mlp.fc2", ("fc2",), "linear", (d, m))):
            module(f"{vit}.blocks.{i}.{name}", ("vit", f"blocks_{i}") + sub, layout, shape)
    for s in range(1, 5):
        key, path, out = f"pretrained.act_postprocess{s}", (f"reassemble_{s}",), r[s - 1]
        module(f"{key}.0.project.0", path + ("readout",), "linear", (d, 2 * d))
        module(f"{key}.3", path + ("project",), "conv", (out, d, 1, 1))
        if s < 3:  # ConvTranspose2d(kernel = stride = 4, 2): weights [in, out, kh, kw] -> [kh, kw, in, out]
            rules += [(f"{key}.4.weight", (out, out, 8 >> s, 8 >> s), path + ("resample_kernel",), (2, 3, 0, 1)),
                      (f"{key}.4.bias", (out,), path + ("resample_bias",), None)]
        elif s == 4:
            module(f"{key}.4", path + ("resample",), "conv", (out, out, 3, 3))
        module(f"scratch.layer{s}_rn", (f"layer{s}_rn",), "conv", (f, out, 3, 3), bias=False)
        key, path = f"scratch.refinenet{s}", (f"refinenet{s}",)
        for unit, name in (("resConfUnit1", "res1"), ("resConfUnit2", "res2")):
            for conv in ("conv1", "conv2"):
                module(f"{key}.{unit}.{conv}", path + (name, conv), "conv", (f, f, 3, 3))
        module(f"{key}.out_conv", path + ("out_conv",), "conv", (f, f, 1, 1))
    h = cfg.head_features
    for index, name, shape in ((0, "head_conv1", (f // 2, f, 3, 3)), (2, "head_conv2", (h, f // 2, 3, 3)),
                               (4, "head_conv3", (1, h, 1, 1))):
        module(f"scratch.output_conv.{index}", (name,), "conv", shape)
    return rules


def torch_key_shapes(cfg: MidasConfig) -> dict[str, tuple[int, ...]]:
    """The MiDaS state dict ``cfg`` reads, ``{key: torch shape}``, plus the four keys it ignores."""
    d, n = cfg.width, cfg.num_classes  # timm's final norm and ImageNet head: in the file, never read by DPT
    unused = {"norm.weight": (d,), "norm.bias": (d,), "head.weight": (n, d), "head.bias": (n,)}
    return {key: shape for key, shape, _, _ in _rules(cfg)} | {f"pretrained.model.{k}": v for k, v in unused.items()}


def _nest(items) -> dict:
    tree: dict = {}
    for path, value in items:
        node = tree
        for name in path[:-1]:
            node = node.setdefault(name, {})
        node[path[-1]] = value
    return {"params": tree}


def converted_shapes(cfg: MidasConfig) -> dict:
    """``{"params": ...}`` of the shapes ``convert_state_dict`` produces (tuples as leaves)."""
    return _nest((path, shape if perm is None else tuple(shape[j] for j in perm))
                 for _, shape, path, perm in _rules(cfg))


def convert_state_dict(state, cfg: MidasConfig = DPT_LARGE, where: str = "state dict") -> dict:
    """A MiDaS DPT state dict (torch tensors or arrays) -> ``{"params": ...}``; every missing,
    unexpected or mis-shaped key is named in one error."""
    from rae_nwm_jax.torch_io import to_numpy

    if not isinstance(state, dict):
        raise InvalidInputError(f"{where}: expected a MiDaS state dict (key -> tensor), got {type(state).__name__}")
    expected = torch_key_shapes(cfg)
    got = {k: tuple(getattr(v, "shape", ())) for k, v in state.items()}
    problems = {"missing keys": sorted(set(expected) - set(got)), "unexpected keys": sorted(set(got) - set(expected)),
                "mis-shaped": [f"{k} {got[k]} (expected {expected[k]})" for k in sorted(set(got) & set(expected))
                               if got[k] != expected[k]]}
    problems = [f"{what}: {', '.join(keys[:12])}" + (f" and {len(keys) - 12} more" if len(keys) > 12 else "")
                for what, keys in problems.items() if keys]
    if problems:
        raise InvalidInputError(f"{where} is not a MiDaS DPT_Large (vitl16_384) state dict for this config: "
                                + "; ".join(problems))
    return _nest((path, jnp.asarray(to_numpy(state[key]) if perm is None else to_numpy(state[key]).transpose(perm)))
                 for key, _, path, perm in _rules(cfg))
