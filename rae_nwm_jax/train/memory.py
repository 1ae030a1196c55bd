"""Memory per chip of one training step on a mesh, from abstract shapes only (nothing is allocated).

``plan_memory`` builds the train state with ``jax.eval_shape``, shards it by the config's rules
(``sharding.train_state_shardings``), and compiles the real step ahead of time for that mesh
(``sharding.jit_train_step``, state donated). Two kinds of figures come out:

* the state's bytes per chip, exact on any backend: for each leaf, the bytes of the shard one
  device holds (``NamedSharding.shard_shape``), summed per part (params, AdamW moments, EMA, ...);
* XLA's memory analysis of the compiled step (``Compiled.memory_analysis()``): argument, output,
  aliased (donated) and temporary bytes per device. The temporaries are the activations kept for the
  backward pass, the gradients and the compiler's scratch buffers at the given micro-batch. They
  come from the compiler of the backend that compiled the step (on a CPU host, XLA:CPU); XLA:GPU and
  XLA:TPU fuse, rematerialise and schedule differently, so their temporaries differ.

Meshes too large for the host's devices compile on fake CPU devices (``jax_num_cpu_devices``, set
before JAX starts its backends).
"""

from __future__ import annotations

import copy
import dataclasses
import math

import jax
import numpy as np
from jax.sharding import NamedSharding

from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.train import sharding as shd

GIB = float(1 << 30)


def parse_mesh(text: str) -> dict:
    """``"data=8"``, ``"fsdp=8"``, ``"data=2,fsdp=4"`` -> ``{"data": int, "fsdp": int}`` (an axis not
    named is 1)."""
    mesh = {"data": 1, "fsdp": 1}
    for part in filter(None, (p.strip() for p in text.split(","))):
        name, _, size = part.partition("=")
        if name.strip() not in mesh or not size.strip().isdigit() or int(size) < 1:
            raise InvalidInputError(f"--mesh {text!r}: write axis=size pairs over data and fsdp, e.g. data=8, "
                                    "fsdp=8 or data=2,fsdp=4")
        mesh[name.strip()] = int(size)
    return mesh


def ensure_devices(n: int) -> list:
    """``n`` devices: the host's own, or (before JAX starts its backends) ``n`` fake CPU devices."""
    try:
        jax.config.update("jax_num_cpu_devices", max(n, 1))
    except RuntimeError:  # backends already started: the devices are what they are
        pass
    devices = jax.devices()
    if len(devices) < n:
        raise InvalidInputError(f"the mesh needs {n} devices but JAX has {len(devices)} ({devices[0].platform}); run "
                                "with JAX_PLATFORMS=cpu to compile for that many fake CPU devices")
    return devices[:n]


@dataclasses.dataclass(frozen=True)
class MemoryPlan:
    """Bytes per chip. ``state``: part -> exact shard bytes of the train state's leaves; ``xla``: the
    compiled step's ``memory_analysis`` fields (empty: not compiled), at ``depth``, extrapolated from
    the two ``compiled_depths`` when those are not ``depth``; ``peak`` = arguments + outputs - aliased
    + temporaries."""

    config: str
    mesh: dict
    micro_batch: int
    grad_accum: int
    goals: int
    depth: int
    platform: str
    state: dict
    xla: dict
    compiled_depths: tuple = ()

    @property
    def state_total(self) -> int:
        return sum(self.state.values())

    @property
    def peak(self) -> int:
        x = self.xla
        return x["argument"] + x["output"] - x["alias"] + x["temp"]

    def table(self) -> str:
        mesh = ",".join(f"{k}={v}" for k, v in self.mesh.items())
        lines = [f"{self.config}: mesh {mesh}, micro-batch {self.micro_batch} observations x {self.goals} goals per "
                 f"chip, grad_accum {self.grad_accum}, backbone depth {self.depth}",
                 f"{'per chip':<34}{'bytes':>16}{'GiB':>10}"]
        rows = [(f"state: {k}", v) for k, v in self.state.items()] + [("state total (exact)", self.state_total)]
        if self.xla:
            rows += [(f"XLA {k}", self.xla[k]) for k in ("argument", "output", "alias", "temp")]
            rows += [("peak = arg + out - alias + temp", self.peak)]
        lines += [f"{name:<34}{v:>16,d}{v / GIB:>10.3f}" for name, v in rows]
        if self.xla:
            how = ("" if self.compiled_depths == (self.depth,) else
                   f"; extrapolated linearly from compiles at depths {self.compiled_depths[0]} and "
                   f"{self.compiled_depths[1]}")
            lines.append(f"XLA figures: compiled for the {self.platform} backend (jax {jax.__version__}){how}. "
                         "XLA:GPU and XLA:TPU fuse and schedule differently, so their temporaries differ; "
                         "the state bytes are exact on any backend.")
        return "\n".join(lines)

    def as_dict(self) -> dict:
        return {**dataclasses.asdict(self), "state_total": self.state_total, "peak": self.peak if self.xla else None}


def _shard_bytes(leaf, sharding: NamedSharding) -> int:
    shape = sharding.shard_shape(leaf.shape)
    return math.prod(shape) * np.dtype(leaf.dtype).itemsize


def state_bytes_per_chip(abstract_state, state_shardings) -> dict:
    """Part of the train state -> bytes of the shards one chip holds (even shardings: every chip the same)."""
    def total(tree, shardings):
        return sum(_shard_bytes(a, s) for a, s in zip(jax.tree.leaves(tree), jax.tree.leaves(shardings)))

    return {
        "params": total(abstract_state.params, state_shardings.params),
        "AdamW moments": total(abstract_state.opt_state, state_shardings.opt_state),
        "EMA": total(abstract_state.ema_params, state_shardings.ema_params),
        "constants + step": total((abstract_state.constants, abstract_state.step),
                                  (state_shardings.constants, state_shardings.step)),
    }


def abstract_batch(config: dict, observations: int, mesh) -> dict:
    """ShapeDtypeStructs of a global pipeline batch of ``observations`` (float32 tokens), batch-sharded."""
    m, g = config["model"], int(config["data"]["goals_per_obs"])
    c, length, d = int(m["context"]), int(m["grid"]) ** 2, int(m["in_dim"])
    shapes = {"context": (observations, c, length, d), "goals": (observations, g, length, d),
              "actions": (observations, g, 3), "rel_t": (observations, g)}
    return {k: jax.ShapeDtypeStruct(s, np.float32, sharding=shd.batch_sharding(mesh, len(s))) for k, s in shapes.items()}


def _compiled_memory(config: dict, mesh, model, teacher) -> dict:
    """XLA's per-device memory analysis of ``config``'s compiled train step on ``mesh``."""
    from rae_nwm_jax.train.loop import build_world_model
    from rae_nwm_jax.train.optim import make_optimizer
    from rae_nwm_jax.train.state import create_train_state
    from rae_nwm_jax.train.step import make_train_step, make_world_model_loss

    tcfg = config["train"]
    init_fn, apply_fn, condition_fn = model or build_world_model(config, teacher)
    optimizer = make_optimizer(tcfg)
    step = make_train_step(make_world_model_loss(apply_fn, tcfg, condition_fn), optimizer, tcfg)
    abstract = jax.eval_shape(lambda k: create_train_state(init_fn(k), optimizer), jax.random.PRNGKey(0))
    state_sh = shd.train_state_shardings(abstract, mesh, config["mesh"], optimizer)
    batch = abstract_batch(config, tcfg["global_batch"], mesh)
    mem = shd.jit_train_step(step, state_sh, mesh, abstract, batch).memory_analysis()
    return {"argument": mem.argument_size_in_bytes, "output": mem.output_size_in_bytes,
            "alias": mem.alias_size_in_bytes, "temp": mem.temp_size_in_bytes}


def plan_memory(config: dict, mesh_cfg: dict, micro_batch: int, *, grad_accum: int = 1, name: str = "config",
                compile_depth: int | None = None, state_only: bool = False, model: tuple | None = None,
                teacher: tuple | None = None, devices=None) -> MemoryPlan:
    """Per-chip memory of one train step of ``config`` on a ``mesh_cfg = {"data", "fsdp"}`` mesh with
    ``micro_batch`` observations per chip per micro-batch (global batch = micro_batch x chips x
    grad_accum). Nothing full-size is materialised: the state is abstract.

    ``compile_depth = d`` (below the model's depth ``D``) compiles the step at backbone depths ``d`` and
    ``d + 1`` and extrapolates XLA's figures linearly to ``D`` (every backbone block adds the same
    state and activations); the state bytes are always exact at depth ``D``. ``state_only`` skips
    compiling (``xla`` is empty). ``model``: ``(init_fn, apply_fn, condition_fn)`` replacing CDiT-DH.
    ``teacher``: a reflow config's teacher ``(cfg, variables)`` (``loop.build_world_model``).
    """
    from rae_nwm_jax.train.loop import build_world_model
    from rae_nwm_jax.train.optim import make_optimizer
    from rae_nwm_jax.train.state import create_train_state

    n = mesh_cfg["data"] * mesh_cfg["fsdp"]
    devices = devices if devices is not None else ensure_devices(n)
    config = copy.deepcopy(config)
    config["mesh"].update(mesh_cfg)
    config["train"].update(grad_accum=grad_accum, global_batch=micro_batch * n * grad_accum)
    mesh = shd.make_mesh(config["mesh"], devices)
    depth = int(config["model"]["depth"])
    init_fn = (model or build_world_model(config, teacher))[0]
    optimizer = make_optimizer(config["train"])
    abstract = jax.eval_shape(lambda k: create_train_state(init_fn(k), optimizer), jax.random.PRNGKey(0))
    state = state_bytes_per_chip(abstract, shd.train_state_shardings(abstract, mesh, config["mesh"], optimizer))
    xla, depths = {}, ()
    if not state_only and (compile_depth is None or compile_depth >= depth):
        xla, depths = _compiled_memory(config, mesh, model, teacher), (depth,)
    elif not state_only:
        if compile_depth < 1:
            raise InvalidInputError(f"--compile-depth {compile_depth}: must be >= 1")
        lo, hi = (_compiled_memory({**config, "model": {**config["model"], "depth": d}}, mesh, model, teacher)
                  for d in (compile_depth, compile_depth + 1))
        xla = {k: lo[k] + (depth - compile_depth) * (hi[k] - lo[k]) for k in lo}
        depths = (compile_depth, compile_depth + 1)
    return MemoryPlan(name, dict(mesh_cfg), micro_batch, grad_accum, int(config["data"]["goals_per_obs"]), depth,
                      devices[0].platform, state, xla, depths)
