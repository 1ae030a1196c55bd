"""Shared pieces of the speed, memory and cost benchmarks: machine line, timing, peaks, FLOP count, models.

Nothing here is a test. Every script prints one table and one ``BENCH_<NAME> {json}`` line that
starts with the machine description from :func:`machine`. The scripts import this module as
``common`` (``python bench/<script>.py`` puts bench/ first on the path); the studies in
``experiments/`` import it as ``bench.common`` (run as modules from the repository root). It needs
``rae_nwm_jax`` installed (``pip install -e .``); :func:`make_pair` and the torch loops need torch
and ``rae_nwm_reference`` (``pip install -e '.[test]'``).
"""

from __future__ import annotations

import dataclasses
import os
import platform
import statistics
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]  # the checkout (cwd of the benchmarks' child processes)

TORCH_THREADS = 2

# The sizes both the JAX model and the PyTorch reference take, read from the presets.
SIZE_KEYS = ("in_dim", "grid", "hidden", "depth", "heads", "mlp_ratio", "context", "head_hidden", "head_depth",
             "head_heads", "fourier_dim")


def preset_sizes(name: str) -> dict:
    """``SIZE_KEYS`` of ``configs/<name>.py``'s model section."""
    from rae_nwm_jax.configs import load_config

    model = load_config(name)["model"]
    return {k: model[k] for k in SIZE_KEYS}


# The paper's CDiT-B/2 + DDT head, and the tiny CPU model (for CEM on a CPU).
PAPER = preset_sizes("rae_nwm_b")
TINY = {**preset_sizes("tiny_cpu"), "depth": 2}  # two blocks, as docs/results.md's tiny-model figures were measured
SIZES = {"paper": PAPER, "tiny": TINY}


def setup_torch(threads: int = TORCH_THREADS):
    import torch

    torch.set_num_threads(threads)
    return torch


def machine(extra: dict | None = None) -> dict:
    """CPU/accelerator, cores, versions, XLA flags, threads and the load average right now."""
    import jax

    try:
        import torch
    except ImportError:
        torch = None
    cpu = platform.processor() or platform.machine()
    try:
        for line in open("/proc/cpuinfo"):
            if line.startswith("model name"):
                cpu = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    dev = jax.devices()[0]
    out = {
        "cpu": cpu,
        "cores": os.cpu_count(),
        "jax_device": f"{dev.platform}:{getattr(dev, 'device_kind', '')}",
        "jax": jax.__version__,
        "torch": torch.__version__ if torch else None,
        "xla_flags": os.environ.get("XLA_FLAGS", ""),
        "torch_threads": torch.get_num_threads() if torch else None,
        # XLA:CPU runs its Eigen thread pool on every visible core (no flag limits it here).
        "xla_threads": os.cpu_count(),
        "loadavg": [round(x, 2) for x in os.getloadavg()],
    }
    return {**out, **(extra or {})}


def print_machine(m: dict) -> None:
    print(f"machine: {m['cpu']}, {m['cores']} cores, jax {m['jax']} on {m['jax_device']}, torch {m['torch']} "
          f"({m['torch_threads']} threads), XLA_FLAGS={m['xla_flags']!r}, load average {m['loadavg']}")


# ------------------------------------------------------------------------------------------ timing


def block(x):
    """Wait for a jax pytree (no-op for torch / numpy)."""
    import jax

    return jax.block_until_ready(x)


SETTLE_S = 0.2


def interleaved(fns: dict, repeats: int, warmup: int = 1, settle: float = SETTLE_S) -> dict[str, dict]:
    """Time each callable in ``fns`` ``repeats`` times, alternating between them every round so a
    change in machine load hits all of them alike. Returns ``{name: {median, min, times}}`` (s).

    Each timed call starts ``settle`` seconds after the previous one ends: the worker threads of
    torch's OpenMP, OpenBLAS and XLA busy-wait for a while after a call, and on a 2-core machine
    one library's spinning threads would otherwise slow the next library's call.
    """
    for _ in range(warmup):
        for fn in fns.values():
            fn()
    times = {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            time.sleep(settle)
            t0 = time.perf_counter()
            fn()
            times[name].append(time.perf_counter() - t0)
    return {name: {"median": statistics.median(ts), "min": min(ts), "times": ts} for name, ts in times.items()}


class PeakRSS:
    """Peak resident-set growth (bytes) while the ``with`` body runs, sampled every 2 ms.

    torch's CPU allocator is not seen by ``tracemalloc`` (it tracks Python allocations only), so the
    process RSS is what measures torch's working memory.
    """

    def __enter__(self):
        self.base = self.peak = _rss()
        self._stop = threading.Event()
        self._t = threading.Thread(target=self._poll, daemon=True)
        self._t.start()
        return self

    def _poll(self):
        while not self._stop.wait(0.002):
            self.peak = max(self.peak, _rss())

    def __exit__(self, *exc):
        self._stop.set()
        self._t.join()
        self.peak = max(self.peak, _rss())
        self.bytes = self.peak - self.base


def _rss() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


def compile_jax(jitted, *args, compiler_options: dict | None = None, **kwargs):
    """``jitted.lower(*args).compile(compiler_options)`` -> ``(compiled, seconds, memory dict, xla flops or None)``."""
    t0 = time.perf_counter()
    compiled = jitted.lower(*args, **kwargs).compile(compiler_options)
    seconds = time.perf_counter() - t0
    mem = {}
    try:
        ma = compiled.memory_analysis()
        mem = {k: int(getattr(ma, f"{k}_size_in_bytes")) for k in ("argument", "output", "temp", "generated_code")}
    except Exception:  # memory_analysis is backend-dependent
        pass
    flops = None
    try:
        ca = compiled.cost_analysis()
        ca = ca[0] if isinstance(ca, (list, tuple)) else ca
        flops = float(ca.get("flops")) if ca and ca.get("flops") else None
    except Exception:
        pass
    return compiled, seconds, mem, flops


def timing_row(r: dict, jax_key: str, compile_s: float, mem: dict, torch_mem, flops: float, **fields) -> dict:
    """One result row from an :func:`interleaved` result ``r``: the medians of ``r[jax_key]`` and
    (when timed) ``r["torch"]``, compile time, JAX temp + output memory, torch's peak RSS, JAX GFLOP/s
    for ``flops`` per call and the torch/jax ``speedup``; ``fields`` go first (the row's labels)."""
    row = {**fields, "jax_s": r[jax_key]["median"], "torch_s": r["torch"]["median"] if "torch" in r else None,
           "compile_s": compile_s, "jax_mem": mem.get("temp", 0) + mem.get("output", 0), "torch_mem": torch_mem,
           "jax_gflops": flops / r[jax_key]["median"] / 1e9}
    if row["torch_s"]:
        row["speedup"] = row["torch_s"] / row["jax_s"]
    return row


# ------------------------------------------------------------------------------------ matmul peak


def matmul_peak(n: int | None = None, repeats: int = 5, with_torch: bool = True) -> dict:
    """This machine's measured dense f32 and bf16 matmul rate, GFLOP/s, in jax (and torch on the CPU).

    ``n x n @ n x n`` = ``2 n^3`` FLOPs (n = 2048 on a CPU, 8192 on an accelerator); the best of
    ``repeats`` (a peak, not a typical rate).
    """
    import jax
    import jax.numpy as jnp

    n = n or (2048 if jax.devices()[0].platform == "cpu" else 8192)
    out = {}
    flops = 2 * n**3
    f = jax.jit(lambda x, y: x @ y)
    for dtype in ("float32", "bfloat16"):
        a = jnp.asarray(np.random.default_rng(0).standard_normal((n, n)), dtype)
        block(f(a, a))
        fns = {"jax": lambda a=a: block(f(a, a))}
        if with_torch:
            torch = setup_torch()
            ta = torch.randn(n, n, dtype=getattr(torch, dtype))
            torch.mm(ta, ta)
            fns["torch"] = lambda ta=ta: torch.mm(ta, ta)
        r = interleaved(fns, repeats, warmup=0)
        out[dtype] = {k: flops / v["min"] / 1e9 for k, v in r.items()}
    return out


# ------------------------------------------------------------------------------------- FLOP count


def forward_flops(sizes: dict) -> dict[str, float]:
    """Multiply-add FLOPs (2 per MAC) of one CDiT-DH velocity evaluation for ONE sample, by part.

    Counted from the architecture (docs/protocol.md#transition-model, #ddt-head), matmuls only (norms,
    RoPE, softmax and the Fourier features are < 0.5 %). With L tokens, D hidden, C context frames, F = SwiGLU hidden:
      embed      2 (C+1) L D_in D                     (x_embedder on the target and the C context frames)
      per block  2 D 11D (adaLN, global) + 2 L D 3D (qkv) + 4 L^2 D (scores, PV) + 2 L D^2 (proj)
                 + 2 L D^2 (cross q) + 2 CL D 2D (cross k, v on the context) + 4 L (CL+1) D (cross attn)
                 + 2 L D^2 (out_proj) + 2 L D 2F + 2 L F D (SwiGLU)
      head       2 L D_in Dh (x_embedder_head) + 2 L D Dh (head_projector)
      head block 2 L Dh 6Dh (per-token adaLN) + 2 L Dh 3Dh + 4 L^2 Dh + 2 L Dh^2 + 2 L Dh 2Fh + 2 L Fh Dh
      final      2 L Dh 2Dh (per-token adaLN) + 2 L Dh D_in
    Paper size: ~92 G backbone + ~85 G head + 1.5 G embed = ~179 GFLOPs (a first-principles estimate:
    ~177; docs/protocol.md#compute-cost).
    """
    g = {**PAPER, "use_ddt_head": True, **sizes}
    din, L, D, C = g["in_dim"], g["grid"] ** 2, g["hidden"], g["context"]
    F = int(2 * int(D * g["mlp_ratio"]) / 3)
    embed = 2 * (C + 1) * L * din * D
    blk = (2 * D * 11 * D + 2 * L * D * 3 * D + 4 * L * L * D + 2 * L * D * D
           + 2 * L * D * D + 2 * C * L * D * 2 * D + 4 * L * (C * L + 1) * D + 2 * L * D * D
           + 2 * L * D * 2 * F + 2 * L * F * D)
    parts = {"embed": embed, "backbone": g["depth"] * blk}
    if g["use_ddt_head"]:
        Dh = g["head_hidden"]
        Fh = int(2 * int(Dh * g["mlp_ratio"]) / 3)
        hblk = (2 * L * Dh * 6 * Dh + 2 * L * Dh * 3 * Dh + 4 * L * L * Dh + 2 * L * Dh * Dh
                + 2 * L * Dh * 2 * Fh + 2 * L * Fh * Dh)
        parts["head"] = 2 * L * din * Dh + 2 * L * D * Dh + g["head_depth"] * hblk
        parts["final"] = 2 * L * Dh * 2 * Dh + 2 * L * Dh * din
    else:
        parts["final"] = 2 * D * 2 * D + 2 * L * D * din
    parts["total"] = sum(parts.values())
    return parts


# ------------------------------------------------------------------------------------------ models


@dataclasses.dataclass
class Pair:
    """The same random weights as a PyTorch reference module and as JAX ``(cfg, variables)``."""

    torch_model: object
    cfg: object
    variables: dict


def make_jax_only(sizes: dict, seed: int = 0, dtype: str = "float32") -> Pair:
    """Random JAX weights without torch (accelerator runs with ``--no-torch``): the reference init
    with every matrix redrawn as N(0, 1/fan_in), so the zero-initialised layers are live too."""
    import jax

    from rae_nwm_jax.model.world_model import WorldModelConfig, init_world_model

    cfg = WorldModelConfig(**sizes, dtype=dtype)
    variables = init_world_model(cfg, jax.random.key(seed))
    leaves, tree = jax.tree.flatten(variables["params"])
    keys = jax.random.split(jax.random.key(seed + 1), len(leaves))
    leaves = [jax.random.normal(k, x.shape) * (x.shape[0] ** -0.5 if x.ndim == 2 else 0.2) + (x if x.ndim < 2 else 0)
              for k, x in zip(keys, leaves)]
    return Pair(None, cfg, {**variables, "params": jax.tree.unflatten(tree, leaves)})


def make_pair(sizes: dict, seed: int = 0, dtype: str = "float32") -> Pair:
    """Random-weight PyTorch reference (``rae_nwm_reference.cdit_dh``, every tensor non-zero,
    ``randomize_``) converted to JAX with the project's converter (``export`` layout ->
    ``convert_state_dict``). Needs torch (the ``test`` extra)."""
    import dataclasses as dc

    import jax

    from rae_nwm_jax.convert.torch_raenwm import convert_state_dict, infer_config
    from rae_nwm_reference.cdit_dh import TorchCDiTDH, randomize_

    setup_torch()
    torch_model = randomize_(TorchCDiTDH(**sizes), seed).eval()
    sd = {k: v.numpy() for k, v in torch_model.state_dict().items()}
    cfg, _ = infer_config(sd)
    variables, _ = convert_state_dict(sd, cfg)
    del sd
    cfg = dc.replace(cfg, dtype=dtype)
    return Pair(torch_model, cfg, jax.tree.map(jax.numpy.asarray, variables))


def random_inputs(sizes: dict, n: int, seed: int = 1, with_torch: bool = True):
    """``(x_t, t, y, x_cond, rel_t)`` as torch channels-first tensors (None without torch) and as
    JAX token arrays ``[N, L, D]``, ``[N, C, L, D]``."""
    import jax.numpy as jnp

    g = {**PAPER, **sizes}
    din, L, c = g["in_dim"], g["grid"] ** 2, g["context"]
    rng = np.random.default_rng(seed)
    f32 = lambda *shape: rng.standard_normal(shape, dtype=np.float32)  # noqa: E731
    tokens = (f32(n, L, din), rng.random(n, dtype=np.float32), 0.1 * f32(n, 3), f32(n, c, L, din),
              rng.random(n, dtype=np.float32))
    jin = tuple(jnp.asarray(x) for x in tokens)
    if not with_torch:
        return None, jin
    torch = setup_torch()
    grid = g["grid"]
    # tokens [..., L, D] -> torch channels-first [..., D, h, w]
    chw = lambda x: torch.from_numpy(np.ascontiguousarray(np.swapaxes(x, -1, -2)).reshape(*x.shape[:-2], din, grid, grid))  # noqa: E731
    tin = (chw(tokens[0]), torch.from_numpy(tokens[1]), torch.from_numpy(tokens[2]), chw(tokens[3]),
           torch.from_numpy(tokens[4]))
    return tin, jin


def fmt_bytes(b) -> str:
    return "-" if b is None else f"{b / 2**20:.0f}M"


# ------------------------------------------------------------- the straightforward PyTorch loops


def torch_time_grid(num_steps: int, num_tokens: int, dim: int):
    """The reference Euler grid ``shift(1 - 0.999 i / S)``, i = 0..S, as a float32 torch tensor."""
    torch = setup_torch()
    s = (num_tokens * dim / 4096) ** 0.5
    u = 1.0 - 0.999 * torch.arange(num_steps + 1, dtype=torch.float64) / num_steps
    return (s * u / (1 + (s - 1) * u)).float()


def torch_predict(model, ctx, action, rel_t, noise, num_steps: int = 49):
    """Euler prediction as the reference sampler loop: ``ctx [N, C, D, h, w]``, ``action [N, 3]``,
    ``rel_t [N]``, ``noise [N, D, h, w]`` -> ``[N, D, h, w]``; ``num_steps`` model calls."""
    torch = setup_torch()
    n, _, d, h, w = ctx.shape
    grid = torch_time_grid(num_steps, h * w, d)
    x = noise
    for i in range(num_steps):
        t = torch.full((n,), float(grid[i]))
        x = x + (grid[i + 1] - grid[i]) * model(x, t, action, ctx, rel_t)
    return x


def torch_rollout(model, ctx, actions, num_steps: int = 49, frames_per_step: int = 1, seed: int = 0):
    """Sequential rollout loop: ``ctx [N, C, D, h, w]``, ``actions [N, T, 3]`` -> ``[N, T, D, h, w]``;
    each prediction is appended to the context and the oldest frame dropped."""
    torch = setup_torch()
    gen = torch.Generator().manual_seed(seed)
    rel_t = torch.full((ctx.shape[0],), frames_per_step / 128.0)
    frames = []
    for i in range(actions.shape[1]):
        noise = torch.randn(ctx[:, 0].shape, generator=gen)
        frame = torch_predict(model, ctx, actions[:, i], rel_t, noise, num_steps)
        ctx = torch.cat([ctx[:, 1:], frame[:, None]], dim=1)
        frames.append(frame)
    return torch.stack(frames, dim=1)
