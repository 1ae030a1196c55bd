"""Dynamics conditioning (paper Eq. 3, docs/protocol.md#dynamics-conditioning): the global vector ``c``
that drives adaLN.

The learned gate of the reference code::

    c_dyn = dyn_fuse_3(silu(dyn_fuse_1(silu([y_emb, span_emb]))))
    g     = sigmoid(dyn_gate_1(silu(t_emb)))
    c     = t_emb + g * c_dyn

and the paper's Table 4 ablations (this project's definitions; not in the reference code):
``"add"`` (``c = t_emb + y_emb + span_emb``), ``"mlp"`` (``c = MLP([t_emb, y_emb, span_emb])``) and
``"scheduled_gate"`` (``c = t_emb + s(t) c_dyn`` with ``s(t) = t``). All embeddings are ``[N, D]``.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from typing import NamedTuple

import flax.linen as nn
import jax
import jax.numpy as jnp

from rae_nwm_jax.nn.embeddings import GaussianFourierEmbedder
from rae_nwm_jax.nn.policy import FLOAT32, Policy

CONDITIONING_KINDS = ("learned_gate", "add", "mlp", "scheduled_gate")
Layer = Callable[[jax.Array], jax.Array]


class GlobalCondition(NamedTuple):
    """Everything gate analysis needs, each ``[N, D]``: ``c = t_emb + g * c_dyn``.

    For ``"add"`` and ``"mlp"`` there is no gate: ``g`` is one and ``c_dyn = c - t_emb``.
    """

    t_emb: jax.Array
    c_dyn: jax.Array
    g: jax.Array
    c: jax.Array


class ActionEmbedder(nn.Module):
    """Action ``y = (x, y, yaw)`` ``[N, 3] -> [N, D]``: three Gaussian Fourier embedders of widths
    ``D//3, D//3, D - 2(D//3)`` (``x_emb``, ``y_emb``, ``angle_emb``), concatenated."""

    hidden: int
    fourier_dim: int = 256
    policy: Policy = FLOAT32

    @nn.compact
    def __call__(self, y: jax.Array) -> jax.Array:
        third = self.hidden // 3
        widths = {"x_emb": third, "y_emb": third, "angle_emb": self.hidden - 2 * third}
        parts = [
            GaussianFourierEmbedder(w, self.fourier_dim, self.policy, name=name)(y[:, i])
            for i, (name, w) in enumerate(widths.items())
        ]
        return jnp.concatenate(parts, axis=-1)


def fuse_dynamics(y_emb: jax.Array, span_emb: jax.Array, fuse_1: Layer, fuse_3: Layer,
                  policy: Policy = FLOAT32) -> jax.Array:
    """``c_dyn = fuse_3(silu(fuse_1(silu([y_emb, span_emb]))))`` (torch ``dyn_fuse``: SiLU, Linear, SiLU, Linear)."""
    silu = functools.partial(policy.act, nn.silu)
    return fuse_3(silu(fuse_1(silu(jnp.concatenate([y_emb, span_emb], axis=-1)))))


def learned_gate(t_emb: jax.Array, gate_1: Layer, policy: Policy = FLOAT32) -> jax.Array:
    """``g = sigmoid(gate_1(silu(t_emb)))`` in (0, 1) (torch ``dyn_gate``: SiLU, Linear, Sigmoid)."""
    return policy.act(jax.nn.sigmoid, gate_1(policy.act(nn.silu, t_emb)))


def scheduled_gate(t: jax.Array, like: jax.Array) -> jax.Array:
    """Fixed schedule ``s(t) = t`` broadcast to ``like`` ``[N, D]``: strong at noise (t=1), off at data."""
    return jnp.broadcast_to(t.astype(like.dtype)[:, None], like.shape)


def gated_condition(t_emb: jax.Array, c_dyn: jax.Array, g: jax.Array) -> jax.Array:
    """Eq. 3: ``c = t_emb + g * c_dyn``."""
    return t_emb + g * c_dyn


def mlp_condition(t_emb: jax.Array, y_emb: jax.Array, span_emb: jax.Array, mlp_1: Layer, mlp_3: Layer,
                  policy: Policy = FLOAT32) -> jax.Array:
    """MLP-fusion ablation: ``c = mlp_3(silu(mlp_1(silu([t_emb, y_emb, span_emb]))))``."""
    silu = functools.partial(policy.act, nn.silu)
    return mlp_3(silu(mlp_1(silu(jnp.concatenate([t_emb, y_emb, span_emb], axis=-1)))))


def global_condition(
    kind: str, t: jax.Array, t_emb: jax.Array, y_emb: jax.Array, span_emb: jax.Array, layers: dict[str, Layer],
    policy: Policy = FLOAT32,
) -> GlobalCondition:
    """The global condition for ``kind`` (one of ``CONDITIONING_KINDS``) from the ``[N, D]`` embeddings.

    ``layers`` holds the kind's linear layers by torch name: ``dyn_fuse_1``, ``dyn_fuse_3``,
    ``dyn_gate_1`` (learned gate), ``dyn_fuse_*`` (scheduled gate), ``cond_mlp_1``, ``cond_mlp_3`` (mlp);
    ``policy`` runs the activations between them (docs/protocol.md#precision).
    """
    if kind == "learned_gate":
        c_dyn = fuse_dynamics(y_emb, span_emb, layers["dyn_fuse_1"], layers["dyn_fuse_3"], policy)
        g = learned_gate(t_emb, layers["dyn_gate_1"], policy)
    elif kind == "scheduled_gate":
        c_dyn = fuse_dynamics(y_emb, span_emb, layers["dyn_fuse_1"], layers["dyn_fuse_3"], policy)
        g = scheduled_gate(t, c_dyn)
    elif kind == "add":
        c_dyn, g = y_emb + span_emb, jnp.ones_like(t_emb)
    elif kind == "mlp":
        c = mlp_condition(t_emb, y_emb, span_emb, layers["cond_mlp_1"], layers["cond_mlp_3"], policy)
        return GlobalCondition(t_emb, c - t_emb, jnp.ones_like(t_emb), c)
    else:
        raise ValueError(f"unknown conditioning {kind!r}; choose one of {CONDITIONING_KINDS}")
    return GlobalCondition(t_emb, c_dyn, g, gated_condition(t_emb, c_dyn, g))


def dynamics_share(cond: GlobalCondition, eps: float = 1e-8) -> tuple[jax.Array, jax.Array]:
    """Supplement D, per sample ``[N]``: ``P_dyn = |g c_dyn| / (|t_emb| + |g c_dyn|)``,
    ``R_dyn = |g c_dyn| / (|t_emb| + eps)`` with L2 norms over channels."""
    dyn = jnp.linalg.norm((cond.g * cond.c_dyn).astype(jnp.float32), axis=-1)
    base = jnp.linalg.norm(cond.t_emb.astype(jnp.float32), axis=-1)
    return dyn / (base + dyn), dyn / (base + eps)
