"""Device mesh, parameter sharding rules and the sharded, donated, AOT-compiled train step.

Mesh axes: ``data`` (pure data parallel) and ``fsdp`` (data parallel whose params, optimizer state and
EMA are sharded). The batch is split over both axes. Axis types are ``Auto``: shardings are given
explicitly at the ``jit`` boundary (``NamedSharding``) and XLA propagates them through the model, so
the model code carries no sharding annotations. (``Explicit`` would make every op inside the model
sharding-typed, which buys nothing for a pure DP/FSDP layout.)

Sharding rules live in the config (``mesh.rules``): a list of ``(regex, action)`` matched in order
against the ``/``-joined param path (e.g. ``blocks_3/attn/qkv/kernel``); action ``"fsdp"`` shards the
largest dimension divisible by the fsdp size (replicating when none divides or the leaf is smaller
than ``mesh.fsdp_min_size``), ``"replicate"`` replicates, and a tuple is a literal PartitionSpec.
"""

from __future__ import annotations

import re
from typing import Any

import jax
import numpy as np
import optax
from jax.sharding import NamedSharding, PartitionSpec as P

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.train.state import TrainState

BATCH_AXES = ("data", "fsdp")


def make_mesh(mesh_cfg: dict, devices=None) -> jax.sharding.Mesh:
    """``mesh_cfg = {"data": int, "fsdp": int}``; one entry may be -1 (use the remaining devices)."""
    devices = list(jax.devices() if devices is None else devices)
    n = len(devices)
    data, fsdp = int(mesh_cfg["data"]), int(mesh_cfg["fsdp"])
    if data == -1 and fsdp == -1:
        raise InvalidInputError("mesh.data and mesh.fsdp cannot both be -1")
    if data == -1:
        data = n // fsdp
    elif fsdp == -1:
        fsdp = n // data
    if data * fsdp != n:
        raise InvalidInputError(f"mesh data={data} x fsdp={fsdp} = {data * fsdp} devices, but {n} are available; "
                         "set mesh.data / mesh.fsdp (e.g. --set mesh.data=-1) to match")
    auto = jax.sharding.AxisType.Auto
    return jax.make_mesh((data, fsdp), ("data", "fsdp"), axis_types=(auto, auto), devices=devices)


def path_name(path) -> str:
    """A pytree key path as ``a/b/c`` (the names the sharding rules match)."""
    return "/".join(str(getattr(k, "key", getattr(k, "name", getattr(k, "idx", k)))) for k in path)


def _fsdp_spec(shape, fsdp: int, min_size: int) -> P:
    if fsdp == 1 or int(np.prod(shape, dtype=np.int64)) < min_size:
        return P()
    dims = sorted(range(len(shape)), key=lambda d: (-shape[d], d))
    for d in dims:
        if shape[d] % fsdp == 0:
            spec = [None] * len(shape)
            spec[d] = "fsdp"
            return P(*spec)
    return P()


def param_partition_specs(params, mesh: jax.sharding.Mesh, mesh_cfg: dict):
    """PartitionSpec for every leaf of ``params`` (arrays or ShapeDtypeStructs) by the config rules."""
    rules = [(re.compile(pat), action) for pat, action in mesh_cfg["rules"]]
    min_size = int(mesh_cfg["fsdp_min_size"])
    fsdp = mesh.shape["fsdp"]

    def spec(path, leaf):
        name = path_name(path)
        for pat, action in rules:
            if pat.fullmatch(name):
                if action == "fsdp":
                    return _fsdp_spec(leaf.shape, fsdp, min_size)
                if action == "replicate":
                    return P()
                if len(action) != len(leaf.shape):
                    raise InvalidInputError(f"mesh.rules: spec {action} for {name!r} has {len(action)} entries "
                                     f"but the param has shape {leaf.shape}")
                return P(*action)
        return P()

    return jax.tree_util.tree_map_with_path(spec, params)


def train_state_shardings(abstract_state: TrainState, mesh, mesh_cfg: dict,
                          optimizer: optax.GradientTransformation) -> TrainState:
    """NamedShardings for a whole TrainState: params, EMA and the param-shaped optimizer moments share
    the param rule; scalars (step, Adam count) and constants are replicated."""
    replicated = NamedSharding(mesh, P())
    params = jax.tree.map(lambda s: NamedSharding(mesh, s),
                          param_partition_specs(abstract_state.params, mesh, mesh_cfg))
    opt = optax.tree_map_params(optimizer, lambda _, s: s, abstract_state.opt_state, params,
                                transform_non_params=lambda _: replicated)
    return TrainState(step=replicated, params=params,
                      constants=jax.tree.map(lambda _: replicated, abstract_state.constants),
                      opt_state=opt, ema_params=params)


def batch_sharding(mesh, ndim: int) -> NamedSharding:
    """Leading (batch) dim split over ``data`` and ``fsdp``; the rest replicated."""
    return NamedSharding(mesh, P(BATCH_AXES, *([None] * (ndim - 1))))


def make_global_batch(local_batch: dict, mesh) -> dict:
    """Per-host numpy batch (this process's contiguous rows) -> global ``jax.Array``s sharded over the mesh."""
    nproc = jax.process_count()
    n_shards = mesh.shape["data"] * mesh.shape["fsdp"]

    def to_global(path, x):
        x = np.asarray(x)
        global_shape = (x.shape[0] * nproc, *x.shape[1:])
        if global_shape[0] % n_shards:
            raise InvalidInputError(f"batch field {path_name(path)!r}: global batch {global_shape[0]} "
                             f"(= {x.shape[0]} per host x {nproc} hosts) is not divisible by the "
                             f"{n_shards} data x fsdp shards; change train.global_batch or the mesh")
        return jax.make_array_from_process_local_data(batch_sharding(mesh, x.ndim), x, global_shape)

    return jax.tree_util.tree_map_with_path(to_global, local_batch)


def abstract_global_batch(local_batch: dict, mesh) -> dict:
    """ShapeDtypeStructs of the global batch (for AOT compilation before the first real batch)."""
    nproc = jax.process_count()
    return jax.tree.map(
        lambda x: jax.ShapeDtypeStruct((x.shape[0] * nproc, *x.shape[1:]), x.dtype,
                                       sharding=batch_sharding(mesh, x.ndim)), local_batch)


def with_shardings(abstract_tree, shardings):
    """Attach shardings to a tree of ShapeDtypeStructs (the restore/compile target)."""
    return jax.tree.map(lambda a, s: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=s), abstract_tree, shardings)


def jit_train_step(train_step, state_shardings: TrainState, mesh, abstract_state, abstract_batch) -> Any:
    """``jax.jit`` with explicit in/out shardings and a donated state, compiled ahead of time.

    Returns the compiled executable; it raises on any later shape/dtype/sharding change instead of
    silently recompiling.
    """
    replicated = NamedSharding(mesh, P())
    batch_sh = jax.tree.map(lambda a: a.sharding, abstract_batch)
    jitted = jax.jit(train_step, in_shardings=(state_shardings, batch_sh, replicated),
                     out_shardings=(state_shardings, replicated), donate_argnums=0)
    key = jax.ShapeDtypeStruct((2,), np.uint32, sharding=replicated)
    return jitted.lower(with_shardings(abstract_state, state_shardings), abstract_batch, key).compile()


def shard_state(state: TrainState, state_shardings: TrainState) -> TrainState:
    """Place an (unsharded) state onto the mesh."""
    return jax.device_put(state, state_shardings)
