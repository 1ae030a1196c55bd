"""The CDiT-DH world model (docs/protocol.md#transition-model): config, Flax module, init and parameter count.

``v = CDiTDH(cfg).apply(variables, x_t [N,L,D], t [N], y [N,3], x_cond [N,C,L,D], rel_t [N])`` with
``v [N,L,D]`` (float32), tokens channels-last, ``L = grid*grid`` row-major (h, w).

``variables = {"params": ..., "constants": ...}``. Parameter paths mirror the reference state dict:
torch ``blocks.3.attn.qkv.weight`` is ``params/blocks_3/attn/qkv/kernel`` (kernel = weight.T); the
1x1 convs ``x_embedder.proj`` and ``x_embedder_head.proj`` are Dense layers. ``constants`` holds the
frozen tensors: ``pos_embed [context+1, L, D]`` (all slots identical, stored like torch) and every
Gaussian Fourier ``W``. The reference's unused ``head_cond_projector`` and ``final_cond_proj`` are
not part of this model.
"""

from __future__ import annotations

import dataclasses
import math

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax import kernels as kernel_choice
from rae_nwm_jax.errors import InvalidInputError, UnknownKeyError
from rae_nwm_jax.model import conditioning as cond_lib
from rae_nwm_jax.model.cdit import CDiTBlock, TokenEmbedder
from rae_nwm_jax.model.ddt_head import FinalLayer, HeadBlock
from rae_nwm_jax.nn.dense import Dense
from rae_nwm_jax.nn.embeddings import GaussianFourierEmbedder, sincos_2d_table
from rae_nwm_jax.nn.init import linear_init
from rae_nwm_jax.nn.policy import policy_for
from rae_nwm_jax.nn.rope import rope_2d_tables
from rae_nwm_jax.nn.swiglu import swiglu_hidden

DTYPES = ("float32", "bfloat16")  # the compute dtypes; nn.policy.Policy applies them


@dataclasses.dataclass(frozen=True)
class WorldModelConfig:
    """Sizes and switches of CDiT-DH; the defaults are the paper's CDiT-B/2 + DDT head.

    ``dtype`` is the compute dtype ("float32" or "bfloat16"); parameters are always float32.
    ``remat`` recomputes each block's activations in the backward pass (less memory, same numbers).
    Which kernels run the layers is not part of the model (``rae_nwm_jax.kernels``), nor is torch's
    bf16 autocast, which replaces ``dtype``'s rules when chosen (``rae_nwm_jax.precision``).
    """

    in_dim: int = 768
    grid: int = 16
    hidden: int = 768
    depth: int = 12
    heads: int = 12
    mlp_ratio: float = 4.0
    context: int = 4
    head_hidden: int = 2048
    head_depth: int = 2
    head_heads: int = 16
    head_mlp_ratio: float = 4.0
    use_ddt_head: bool = True
    conditioning: str = "learned_gate"
    fourier_dim: int = 256
    rope_theta: float = 1e4
    dtype: str = "float32"
    remat: bool = False

    def __post_init__(self):
        for name in ("in_dim", "grid", "hidden", "depth", "heads", "context", "head_hidden", "head_depth",
                     "head_heads", "fourier_dim"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise InvalidInputError(f"WorldModelConfig.{name}={value!r} must be an integer >= 1")
        for name in ("mlp_ratio", "head_mlp_ratio", "rope_theta"):
            value = getattr(self, name)
            if not isinstance(value, (int, float)) or isinstance(value, bool) or not math.isfinite(value) or value <= 0:
                raise InvalidInputError(f"WorldModelConfig.{name}={value!r} must be a finite number > 0")
        if self.conditioning not in cond_lib.CONDITIONING_KINDS:
            raise InvalidInputError(f"WorldModelConfig.conditioning={self.conditioning!r}; choose one of {cond_lib.CONDITIONING_KINDS}")
        if self.dtype not in DTYPES:
            raise InvalidInputError(f"WorldModelConfig.dtype={self.dtype!r}; choose one of {DTYPES}")
        for width, heads, what in [(self.hidden, self.heads, ""), (self.head_hidden, self.head_heads, "head_")]:
            if width % heads or (width // heads) % 4:
                raise InvalidInputError(
                    f"WorldModelConfig.{what}hidden={width} with {what}heads={heads}: the head width must be an "
                    "integer divisible by 4 (2D RoPE rotates pairs along two axes)"
                )
        if self.hidden % 4:
            raise InvalidInputError(f"WorldModelConfig.hidden={self.hidden} must be divisible by 4 (2D sin-cos table)")

    @property
    def tokens(self) -> int:
        return self.grid * self.grid


class CDiTDH(nn.Module):
    """Conditional DiT backbone with cross-attention to the context, plus the DDT head.

    ``kernels``: ``rae_nwm_jax.kernels`` choice; ``precision``: ``rae_nwm_jax.precision`` choice
    (``"bf16_autocast"``: torch's bf16 autocast rules, else ``cfg.dtype``'s); each fixed when the module
    is built (None: the current one).
    """

    cfg: WorldModelConfig
    kernels: str | None = None
    precision: str | None = None

    def setup(self):
        cfg = self.cfg
        kn = kernel_choice.resolve(self.kernels)
        self.policy = p = policy_for(self.precision, cfg.dtype)
        table = sincos_2d_table(cfg.hidden, cfg.grid)
        self.pos_embed = self.variable(
            "constants", "pos_embed", lambda: jnp.broadcast_to(jnp.asarray(table), (cfg.context + 1, cfg.tokens, cfg.hidden))
        )
        self.x_embedder = TokenEmbedder(cfg.hidden, p)
        self.t_embedder = GaussianFourierEmbedder(cfg.hidden, cfg.fourier_dim, p)
        self.time_embedder = GaussianFourierEmbedder(cfg.hidden, cfg.fourier_dim, p)
        self.y_embedder = cond_lib.ActionEmbedder(cfg.hidden, cfg.fourier_dim, p)
        if cfg.conditioning in ("learned_gate", "scheduled_gate"):
            self.dyn_fuse_1 = Dense(cfg.hidden, p, **linear_init())
            self.dyn_fuse_3 = Dense(cfg.hidden, p, **linear_init())
        if cfg.conditioning == "learned_gate":
            self.dyn_gate_1 = Dense(cfg.hidden, p, **linear_init())
        if cfg.conditioning == "mlp":
            self.cond_mlp_1 = Dense(cfg.hidden, p, **linear_init())
            self.cond_mlp_3 = Dense(cfg.hidden, p, **linear_init())
        block_cls, head_cls = (nn.remat(CDiTBlock), nn.remat(HeadBlock)) if cfg.remat else (CDiTBlock, HeadBlock)
        self.blocks = [block_cls(cfg.heads, swiglu_hidden(cfg.hidden, cfg.mlp_ratio), p, kn) for _ in range(cfg.depth)]
        if cfg.use_ddt_head:
            self.x_embedder_head = TokenEmbedder(cfg.head_hidden, p)
            # Fed by the backbone's stream, a strided tensor in the authors' torch (nn.policy).
            self.head_projector = Dense(cfg.head_hidden, p, torch_layer="strided_linear", **linear_init())
            self.head_blocks = [
                head_cls(cfg.head_heads, swiglu_hidden(cfg.head_hidden, cfg.head_mlp_ratio), p, kn)
                for _ in range(cfg.head_depth)
            ]
        self.final_layer = FinalLayer(cfg.in_dim, p)

    def condition(self, t: jax.Array, y: jax.Array, rel_t: jax.Array) -> cond_lib.GlobalCondition:
        """``t [N]``, ``y [N, 3]``, ``rel_t [N]`` -> ``GlobalCondition`` (t_emb, c_dyn, g, c), each ``[N, D]``."""
        layers = {
            name: getattr(self, name)
            for name in ("dyn_fuse_1", "dyn_fuse_3", "dyn_gate_1", "cond_mlp_1", "cond_mlp_3")
            if hasattr(self, name)
        }
        return cond_lib.global_condition(
            self.cfg.conditioning, t, self.t_embedder(t), self.y_embedder(y), self.time_embedder(rel_t), layers,
            self.policy,
        )

    def __call__(self, x_t: jax.Array, t: jax.Array, y: jax.Array, x_cond: jax.Array, rel_t: jax.Array) -> jax.Array:
        """Velocity ``[N, L, in_dim]`` (float32) for noisy target tokens ``x_t [N, L, in_dim]`` at flow
        time ``t [N]``, action ``y [N, 3]``, context tokens ``x_cond [N, C, L, in_dim]``, horizon ``rel_t [N]``."""
        cfg = self.cfg
        check_inputs(cfg, x_t, t, y, x_cond, rel_t)
        n = x_t.shape[0]
        pos = self.pos_embed.value
        # The backbone's residual stream is float32 under every policy: the embedded tokens meet the
        # float32 position table (torch's promotion does the same under autocast).
        x = self.x_embedder(x_t).astype(jnp.float32) + pos[cfg.context]
        ctx = self.x_embedder(x_cond).astype(jnp.float32) + pos[: cfg.context]
        ctx = ctx.reshape(n, cfg.context * cfg.tokens, cfg.hidden)
        cond = self.condition(t, y, rel_t)

        rope = rope_2d_tables(cfg.grid, cfg.hidden // cfg.heads, cfg.rope_theta)
        for block in self.blocks:
            x = block(x, cond.c, ctx, rope)

        if not cfg.use_ddt_head:
            return self.final_layer(x, cond.c[:, None, :]).astype(jnp.float32)
        z = self.head_projector(self.policy.act(nn.silu, x + cond.t_emb[:, None, :].astype(jnp.float32)))
        h = self.policy.residual(self.x_embedder_head(x_t))
        head_rope = rope_2d_tables(cfg.grid, cfg.head_hidden // cfg.head_heads, cfg.rope_theta)
        for block in self.head_blocks:
            h = block(h, z, head_rope)
        return self.final_layer(h, z).astype(jnp.float32)


def condition_outputs(cfg: WorldModelConfig, variables: dict, t, y, rel_t) -> cond_lib.GlobalCondition:
    """Gate analysis (supplement D): ``(t_emb, c_dyn, g, c)``, each ``[N, D]``, for ``t, rel_t [N]``, ``y [N, 3]``
    (at the current ``rae_nwm_jax.precision``)."""
    return CDiTDH(cfg, "xla").apply(variables, t, y, rel_t, method="condition")


def check_inputs(cfg, x_t, t, y, x_cond, rel_t, model: str = "CDiTDH") -> None:
    """Raise an ``InvalidInputError`` naming the input of ``model`` whose shape does not fit ``cfg`` (either
    family's config: both read ``tokens``, ``in_dim`` and ``context``)."""
    n = x_t.shape[0] if x_t.ndim else None
    expected = {
        "x_t": (x_t, (n, cfg.tokens, cfg.in_dim)),
        "t": (t, (n,)),
        "y": (y, (n, 3)),
        "x_cond": (x_cond, (n, cfg.context, cfg.tokens, cfg.in_dim)),
        "rel_t": (rel_t, (n,)),
    }
    for name, (arr, shape) in expected.items():
        if tuple(arr.shape) != shape:
            raise InvalidInputError(
                f"{model} input {name} has shape {tuple(arr.shape)}, expected {shape} "
                f"(N={n}, L=grid*grid={cfg.tokens}, D=in_dim={cfg.in_dim}, C=context={cfg.context}; tokens channels-last)"
            )


def dummy_inputs(cfg, n: int = 1) -> tuple[jax.Array, ...]:
    """Zero inputs ``(x_t, t, y, x_cond, rel_t)`` of batch ``n`` for init and compilation (either family's
    config)."""
    return (
        jnp.zeros((n, cfg.tokens, cfg.in_dim), jnp.float32),
        jnp.zeros((n,), jnp.float32),
        jnp.zeros((n, 3), jnp.float32),
        jnp.zeros((n, cfg.context, cfg.tokens, cfg.in_dim), jnp.float32),
        jnp.zeros((n,), jnp.float32),
    )


def init_world_model(cfg: WorldModelConfig, key: jax.Array) -> dict:
    """Reference initialization -> ``{"params": ..., "constants": ...}`` (the untrained model gives v = 0)."""
    variables = jax.jit(CDiTDH(cfg, "xla", "float32").init)(key, *dummy_inputs(cfg))
    return {"params": variables["params"], "constants": variables["constants"]}


def abstract_variables(cfg: WorldModelConfig) -> dict:
    """``init_world_model``'s pytree as ``jax.ShapeDtypeStruct`` leaves (no memory allocated)."""
    return jax.eval_shape(lambda key: init_world_model(cfg, key), jax.random.key(0))


# Top-level module names -> the part of the model they belong to, for the parameter breakdown.
_PARTS = {
    "x_embedder": "token embedding",
    "pos_embed": "token embedding",
    "t_embedder": "conditioning",
    "time_embedder": "conditioning",
    "y_embedder": "conditioning",
    "dyn_fuse_1": "conditioning",
    "dyn_fuse_3": "conditioning",
    "dyn_gate_1": "conditioning",
    "cond_mlp_1": "conditioning",
    "cond_mlp_3": "conditioning",
    "x_embedder_head": "DDT head",
    "head_projector": "DDT head",
    "final_layer": "final layer",
}

_PART_ORDER = ("token embedding", "conditioning", "backbone blocks", "DDT head", "final layer")


def count_parameters(cfg: WorldModelConfig) -> dict[str, int]:
    """Element counts by part (``params`` and ``constants`` together) from ``jax.eval_shape``."""
    counts = dict.fromkeys(_PART_ORDER, 0)
    for collection in abstract_variables(cfg).values():
        for path, leaf in jax.tree_util.tree_flatten_with_path(collection)[0]:
            top = path[0].key
            part = "backbone blocks" if top.startswith("blocks_") else "DDT head" if top.startswith("head_blocks_") else _PARTS[top]
            counts[part] += math.prod(leaf.shape)
    return {part: count for part, count in counts.items() if count}


def unused_reference_parameters(cfg: WorldModelConfig) -> int:
    """Elements of the reference's two unused projections ``head_cond_projector``, ``final_cond_proj``
    (each ``Linear(hidden, head_hidden)``; present only with the DDT head)."""
    return 2 * (cfg.head_hidden * cfg.hidden + cfg.head_hidden) if cfg.use_ddt_head else 0


LEGACY_FIELDS = ("attention", "matmul")


def config_from_dict(config: dict, source: str = "config") -> WorldModelConfig:
    """``WorldModelConfig(**config["model"])`` with an error that names the source and the bad keys."""
    if "model" not in config:
        raise UnknownKeyError(f"{source} has no 'model' entry (found {sorted(config)})")
    # Configs saved before the kernel choice left the model carry these; they never changed the numbers.
    model = {k: v for k, v in config["model"].items() if k not in LEGACY_FIELDS}
    unknown = set(model) - {f.name for f in dataclasses.fields(WorldModelConfig)}
    if unknown:
        raise UnknownKeyError(f"{source}: unknown model fields {sorted(unknown)}")
    unset = [k for k in ("in_dim", "grid") if k in model and model[k] is None]
    if unset:  # small_cpu's: training fills them from the token cache
        raise InvalidInputError(f"{source}: model.{' and model.'.join(unset)} come from the token cache when training "
                                "starts; to build the model without one, give them, e.g. --set model.in_dim=768 --set "
                                "model.grid=16 (DINOv2-B at 224 px)")  # fmt: skip
    return WorldModelConfig(**model)
