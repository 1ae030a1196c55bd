"""NWM's CDiT (facebookresearch/nwm ``models.py``: ``CDiT``, sizes ``CDiT-S/B/L/XL`` with patch 2) in Flax:
config, module, NWM's own initialization and the parameter count.

``out = NWMCDiT(cfg).apply(variables, x_t [N,L,C], t [N], y [N,3], x_cond [N,context,L,C], rel_t [N])`` with
``out [N, L, out_dim]`` float32: tokens of one SD-VAE latent frame channels-last, ``L = grid*grid`` row-major
(h, w), i.e. NWM's NCHW latent ``z`` is ``z.permute(0, 2, 3, 1).reshape(N, H*W, C)``; ``out`` is NWM's
unpatchified output brought to the same layout (channels ``[:C]`` the noise prediction, ``[C:]`` the
variance interpolation values with ``learn_sigma``). ``t`` is the diffusion step in NWM's units
(0..999), as its model receives it.

Where NWM's CDiT computes what this project's CDiT-DH layers compute, it uses them: the cross-attention
(``nn.MultiheadAttention(add_bias_kv=True)``: ``nn.attention.CrossAttention``), the 11-chunk adaLN order
(``model.cdit.BLOCK_CHUNKS``), the final layer (``model.ddt_head.FinalLayer`` with a global condition),
the patch convolution (``nn.dense.PatchConv``). New here: GLIDE's sinusoidal timestep embedder, NWM's
action embedder over it, the self-attention without RoPE (timm ``Attention``), the GELU-tanh MLP (timm
``Mlp``), affine-free LayerNorms, the learned ``pos_embed``, ``c = t_emb + rel_t_emb + y_emb``, unpatchify.

``variables = {"params": ...}`` (no constants: NWM's positional table is a learned parameter). Parameter
paths mirror NWM's state dict: torch ``blocks.3.cttn.in_proj_weight`` is ``params/blocks_3/cttn/in_proj/kernel``
(``kernel = weight.T``), ``x_embedder.proj.weight [D, C, p, p]`` is ``x_embedder/proj/kernel [p, p, C, D]``.
"""

from __future__ import annotations

import dataclasses
import math

import einops
import flax.linen as nn
import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax import kernels as kernel_choice
from rae_nwm_jax.errors import InvalidInputError, UnknownKeyError
from rae_nwm_jax.model.cdit import BLOCK_CHUNKS
from rae_nwm_jax.model.ddt_head import FinalLayer
from rae_nwm_jax.model.world_model import check_inputs, dummy_inputs
from rae_nwm_jax.nn.adaln import modulate
from rae_nwm_jax.nn.attention import CrossAttention, scaled_dot_product
from rae_nwm_jax.nn.dense import Dense, PatchConv
from rae_nwm_jax.nn.init import embedder_init, linear_init, zero_init
from rae_nwm_jax.nn.norms import layer_norm_no_affine
from rae_nwm_jax.nn.policy import FLOAT32, Policy, policy_for

DTYPES = ("float32", "bfloat16")  # the compute dtypes; nn.policy.Policy applies them
FREQUENCY_DIM = 256  # NWM's TimestepEmbedder frequency_embedding_size (never changed by its configs)
MAX_PERIOD = 10_000

# NWM's ``CDiT_models`` (models.py): patch 2, mlp_ratio 4, the rest as here.
NWM_SIZES = {
    "CDiT-S/2": dict(depth=12, hidden=384, heads=6),
    "CDiT-B/2": dict(depth=12, hidden=768, heads=12),
    "CDiT-L/2": dict(depth=24, hidden=1024, heads=16),
    "CDiT-XL/2": dict(depth=28, hidden=1152, heads=16),
}


@dataclasses.dataclass(frozen=True)
class NWMConfig:
    """Sizes of NWM's CDiT; the defaults are CDiT-XL/2 on 224 px frames (28 x 28 x 4 SD-VAE latents)."""

    in_dim: int = 4  # latent channels (SD-VAE: 4); NWM's in_channels
    grid: int = 28  # latent side (image side / 8); NWM's input_size
    patch: int = 2  # patch side of the convolutional patch embedding
    hidden: int = 1152  # transformer width
    depth: int = 28  # CDiT blocks
    heads: int = 16  # attention heads (self and cross)
    mlp_ratio: float = 4.0  # MLP hidden width int(hidden * mlp_ratio)
    context: int = 4  # context frames; NWM's context_size
    learn_sigma: bool = True  # also output the variance interpolation values (out_dim = 2 * in_dim)
    dtype: str = "float32"  # compute dtype, "float32" or "bfloat16"; parameters are always float32
    remat: bool = False  # recompute each block's activations in the backward pass (same numbers)

    def __post_init__(self):
        for name in ("in_dim", "grid", "patch", "hidden", "depth", "heads", "context"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"NWMConfig.{name}={value!r} must be an integer >= 1")
        value = self.mlp_ratio
        if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
            raise InvalidInputError(f"NWMConfig.mlp_ratio={value!r} must be a finite number > 0")
        for name in ("learn_sigma", "remat"):
            if not isinstance(getattr(self, name), bool):
                raise InvalidInputError(f"NWMConfig.{name}={getattr(self, name)!r} must be true or false")
        if self.dtype not in DTYPES:
            raise InvalidInputError(f"NWMConfig.dtype={self.dtype!r}; choose one of {DTYPES}")
        if self.grid % self.patch:
            raise InvalidInputError(f"NWMConfig.grid={self.grid} is not divisible by patch={self.patch}")
        if self.hidden % self.heads:
            raise InvalidInputError(f"NWMConfig.hidden={self.hidden} is not divisible by heads={self.heads}")
        if self.hidden < 3:
            raise InvalidInputError(f"NWMConfig.hidden={self.hidden} must be >= 3 (the action embedder splits it)")
        if int(self.hidden * self.mlp_ratio) < 1:
            raise InvalidInputError(f"NWMConfig.mlp_ratio={self.mlp_ratio} leaves no MLP width at hidden={self.hidden}")

    @property
    def tokens(self) -> int:
        """Tokens of one latent frame in the project's layout, ``grid * grid``."""
        return self.grid * self.grid

    @property
    def patches(self) -> int:
        """Transformer tokens per frame, ``(grid / patch)^2`` (NWM's ``num_patches``)."""
        return (self.grid // self.patch) ** 2

    @property
    def out_dim(self) -> int:
        """Output channels per latent token: ``2 * in_dim`` with ``learn_sigma``, else ``in_dim``."""
        return 2 * self.in_dim if self.learn_sigma else self.in_dim

    @property
    def mlp_hidden(self) -> int:
        """The MLP's hidden width, ``int(hidden * mlp_ratio)`` as NWM's ``CDiTBlock``."""
        return int(self.hidden * self.mlp_ratio)


# ------------------------------------------------------------------------------------------ layers


def timestep_embedding(t: jax.Array, dim: int, max_period: float = MAX_PERIOD) -> jax.Array:
    """GLIDE's sinusoidal embedding (NWM ``TimestepEmbedder.timestep_embedding``): ``[N] -> [N, dim]`` float32,
    ``[cos(t f), sin(t f)]`` (cos first) with ``f_i = exp(-ln(max_period) i / (dim//2))``, one zero channel
    appended for odd ``dim``. ``t`` may be fractional."""
    half = dim // 2
    # The exponent rounded as torch's float32 ops round it, then exp correctly rounded: NWM's float32
    # frequencies to within an ulp (they meet steps up to 999, so an ulp shows).
    exponent = np.float32(-math.log(max_period)) * np.arange(half, dtype=np.float32) / np.float32(half)
    freqs = np.exp(exponent.astype(np.float64)).astype(np.float32)
    args = t.astype(jnp.float32)[:, None] * jnp.asarray(freqs)[None, :]
    emb = jnp.concatenate([jnp.cos(args), jnp.sin(args)], axis=-1)
    return jnp.pad(emb, ((0, 0), (0, dim % 2)))


class TimestepEmbedder(nn.Module):
    """Scalar ``[N] -> [N, hidden]``: :func:`timestep_embedding` (width 256) -> Linear -> SiLU -> Linear
    (NWM ``TimestepEmbedder``; params ``mlp_0``, ``mlp_2`` = torch ``mlp.0``, ``mlp.2``, init N(0, 0.02))."""

    hidden: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, s: jax.Array) -> jax.Array:
        p = self.policy
        h = Dense(self.hidden, p, name="mlp_0", **embedder_init())(timestep_embedding(s, FREQUENCY_DIM))
        return Dense(self.hidden, p, name="mlp_2", **embedder_init())(p.act(nn.silu, h))


class ActionEmbedder(nn.Module):
    """Action ``(x, y, yaw)`` ``[N, 3] -> [N, hidden]`` (NWM ``ActionEmbedder``): three
    :class:`TimestepEmbedder` of widths ``hidden//3, hidden//3, hidden - 2(hidden//3)`` (``x_emb``,
    ``y_emb``, ``angle_emb``), concatenated."""

    hidden: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, y: jax.Array) -> jax.Array:
        third = self.hidden // 3
        widths = {"x_emb": third, "y_emb": third, "angle_emb": self.hidden - 2 * third}
        parts = [TimestepEmbedder(w, self.policy, name=name)(y[:, i]) for i, (name, w) in enumerate(widths.items())]
        return jnp.concatenate(parts, axis=-1)


class PatchEmbed(nn.Module):
    """timm ``PatchEmbed`` (no norm): latent ``[N, H, W, C]`` -> ``[N, (H/p)(W/p), hidden]`` tokens, row-major.

    ``proj`` is the ``p x p`` stride-``p`` convolution (kernel HWIO = torch OIHW transposed), initialized
    as NWM does: xavier-uniform of the kernel seen as a ``[hidden, C p p]`` matrix, zero bias.
    """

    hidden: int
    patch: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        init = nn.initializers.xavier_uniform(in_axis=(0, 1, 2), out_axis=-1)
        y = PatchConv(self.hidden, self.patch, self.policy, kernel_init=init, name="proj")(x)
        return einops.rearrange(y, "n h w d -> n (h w) d")


class Attention(nn.Module):
    """timm ``Attention(qkv_bias=True)`` without q/k norms: ``x [N, L, D] -> [N, L, D]``, fused ``qkv``
    (packed q;k;v then heads, ``reshape(N, L, 3, H, hd)``) and ``proj``; no positional rotation."""

    heads: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        n, length, dim = x.shape
        qkv = Dense(3 * dim, self.policy, name="qkv", **linear_init())(x)
        q, k, v = jnp.moveaxis(qkv.reshape(n, length, 3, self.heads, dim // self.heads), 2, 0)
        out = scaled_dot_product(q, k, v, self.kernels, self.policy).reshape(n, length, dim)
        return Dense(dim, self.policy, name="proj", **linear_init())(out)


class Mlp(nn.Module):
    """timm ``Mlp`` with NWM's tanh-approximated GELU: ``fc2(gelu_tanh(fc1(x)))``, ``[..., D] -> [..., D]``."""

    hidden: int
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        p = self.policy
        h = Dense(self.hidden, p, name="fc1", **linear_init())(x)
        return Dense(x.shape[-1], p, name="fc2", **linear_init())(p.act(lambda a: jax.nn.gelu(a, approximate=True), h))


class NWMBlock(nn.Module):
    """NWM ``CDiTBlock``: adaLN-Zero self-attention, cross-attention to the context tokens (with the learned
    key/value token), GELU MLP; every norm an affine-free LayerNorm (eps 1e-6).

    ``x [N, T, D]`` target tokens, ``c [N, D]`` global condition, ``ctx [N, context*T, D]`` embedded
    context tokens (the same for every block) -> ``[N, T, D]``. Its 11 adaLN chunks are CDiT-DH's, in
    the same order (``BLOCK_CHUNKS``).
    """

    heads: int
    mlp_hidden: int
    policy: Policy = FLOAT32
    kernels: str = "xla"

    @nn.compact
    def __call__(self, x: jax.Array, c: jax.Array, ctx: jax.Array) -> jax.Array:
        dim, p = x.shape[-1], self.policy
        norm = lambda a: layer_norm_no_affine(a, 1e-6, p)  # noqa: E731
        mod = Dense(len(BLOCK_CHUNKS) * dim, p, name="adaLN_modulation_1", **zero_init())(p.act(nn.silu, c))
        m = dict(zip(BLOCK_CHUNKS, jnp.split(mod[:, None, :], len(BLOCK_CHUNKS), axis=-1)))

        h = modulate(norm(x), m["shift_msa"], m["scale_msa"])
        x = x + m["gate_msa"] * Attention(self.heads, p, self.kernels, name="attn")(h)

        ctx = modulate(norm(ctx), m["shift_ca_xcond"], m["scale_ca_xcond"])
        h = modulate(norm(x), m["shift_ca_x"], m["scale_ca_x"])
        x = x + m["gate_ca_x"] * CrossAttention(self.heads, p, self.kernels, name="cttn")(h, ctx)

        h = modulate(norm(x), m["shift_mlp"], m["scale_mlp"])
        return x + m["gate_mlp"] * Mlp(self.mlp_hidden, p, name="mlp")(h)


# ------------------------------------------------------------------------------------------- model


def unpatchify(x: jax.Array, grid: int, patch: int) -> jax.Array:
    """NWM ``CDiT.unpatchify`` in the token layout: ``[N, (grid/p)^2, p*p*c]`` (each token's channels
    ordered (p, q, c)) -> ``[N, grid*grid, c]``, row-major (h, w)."""
    g = grid // patch
    return einops.rearrange(x, "n (h w) (p q c) -> n (h p w q) c", h=g, w=g, p=patch, q=patch)


class NWMCDiT(nn.Module):
    """NWM's CDiT (models.py ``CDiT.forward``) on the project's token layout.

    ``kernels``: ``rae_nwm_jax.kernels`` choice; ``precision``: ``rae_nwm_jax.precision`` choice, each fixed
    when the module is built (None: the current one). Under bf16 autocast the layers round as torch's
    autocast does for a linear reading a contiguous input (timm's layers) or, in the cross-attention, a
    strided one (MHA's batch-first transpose); only float32 is pinned against the reference.
    """

    cfg: NWMConfig
    kernels: str | None = None
    precision: str | None = None

    def setup(self):
        cfg = self.cfg
        kn = kernel_choice.resolve(self.kernels)
        self.policy = p = policy_for(self.precision, cfg.dtype)
        self.x_embedder = PatchEmbed(cfg.hidden, cfg.patch, p)
        self.t_embedder = TimestepEmbedder(cfg.hidden, p)
        self.y_embedder = ActionEmbedder(cfg.hidden, p)
        self.pos_embed = self.param(
            "pos_embed", nn.initializers.normal(0.02), (cfg.context + 1, cfg.patches, cfg.hidden), jnp.float32
        )
        block_cls = nn.remat(NWMBlock) if cfg.remat else NWMBlock
        self.blocks = [block_cls(cfg.heads, cfg.mlp_hidden, p, kn) for _ in range(cfg.depth)]
        self.final_layer = FinalLayer(cfg.patch * cfg.patch * cfg.out_dim, p)
        self.time_embedder = TimestepEmbedder(cfg.hidden, p)

    def __call__(self, x_t: jax.Array, t: jax.Array, y: jax.Array, x_cond: jax.Array, rel_t: jax.Array) -> jax.Array:
        """``[N, L, out_dim]`` float32 for noisy latent tokens ``x_t [N, L, C]`` at diffusion step ``t [N]``
        (0..999), action ``y [N, 3]``, context latents ``x_cond [N, context, L, C]``, horizon ``rel_t [N]``."""
        cfg = self.cfg
        check_inputs(cfg, x_t, t, y, x_cond, rel_t, model="NWMCDiT")
        n = x_t.shape[0]
        image = lambda a: einops.rearrange(a, "n (h w) c -> n h w c", h=cfg.grid)  # noqa: E731
        # The residual stream is float32 under every policy: the embedded tokens meet the float32
        # position table (torch's promotion does the same under autocast).
        x = self.x_embedder(image(x_t)).astype(jnp.float32) + self.pos_embed[cfg.context]
        ctx = self.x_embedder(image(x_cond.reshape(n * cfg.context, cfg.tokens, cfg.in_dim))).astype(jnp.float32)
        ctx = ctx.reshape(n, cfg.context, cfg.patches, cfg.hidden) + self.pos_embed[: cfg.context]
        ctx = ctx.reshape(n, cfg.context * cfg.patches, cfg.hidden)
        c = self.t_embedder(t) + self.time_embedder(rel_t) + self.y_embedder(y)

        for block in self.blocks:
            x = block(x, c, ctx)
        out = self.final_layer(x, c[:, None, :]).astype(jnp.float32)
        return unpatchify(out, cfg.grid, cfg.patch)


def init_nwm(cfg: NWMConfig, key: jax.Array) -> dict:
    """NWM's ``CDiT.initialize_weights`` -> ``{"params": ...}``: xavier-uniform linears (the patch conv as a
    matrix) with zero biases, MHA's own init for ``in_proj`` and ``bias_k/v``, ``pos_embed`` and the
    embedder MLPs N(0, 0.02), zero adaLN and final layers (so the untrained model outputs zeros)."""
    variables = jax.jit(NWMCDiT(cfg, "xla", "float32").init)(key, *dummy_inputs(cfg))
    return {"params": variables["params"]}


def abstract_nwm_variables(cfg: NWMConfig) -> dict:
    """``init_nwm``'s pytree as ``jax.ShapeDtypeStruct`` leaves (no memory allocated)."""
    return jax.eval_shape(lambda key: init_nwm(cfg, key), jax.random.key(0))


# Top-level module names -> the part of the model they belong to, for the parameter breakdown.
_PARTS = {
    "x_embedder": "patch embedding",
    "pos_embed": "patch embedding",
    "t_embedder": "conditioning",
    "time_embedder": "conditioning",
    "y_embedder": "conditioning",
    "final_layer": "final layer",
}
_PART_ORDER = ("patch embedding", "conditioning", "blocks", "final layer")


def count_nwm_parameters(cfg: NWMConfig) -> dict[str, int]:
    """Element counts by part (``patch embedding`` with ``pos_embed``, ``conditioning``, ``blocks``,
    ``final layer``) from ``jax.eval_shape``; the sum is NWM's ``sum(p.numel() for p in parameters())``."""
    counts = dict.fromkeys(_PART_ORDER, 0)
    for path, leaf in jax.tree_util.tree_flatten_with_path(abstract_nwm_variables(cfg)["params"])[0]:
        top = path[0].key
        counts["blocks" if top.startswith("blocks_") else _PARTS[top]] += math.prod(leaf.shape)
    return counts


def nwm_config_from_dict(d: dict, source: str = "config") -> NWMConfig:
    """``NWMConfig(**d)`` for a dict of its fields (a config's ``model`` section without ``family``), with
    an ``UnknownKeyError`` naming ``source`` and every unknown key."""
    if not isinstance(d, dict):
        raise InvalidInputError(f"{source}: the NWM model config must be a mapping of fields, got {type(d).__name__}")
    fields = {f.name for f in dataclasses.fields(NWMConfig)}
    unknown = sorted(set(d) - fields)
    if unknown:
        raise UnknownKeyError(f"{source}: unknown NWM model fields {unknown} (known: {sorted(fields)})")
    return NWMConfig(**d)
