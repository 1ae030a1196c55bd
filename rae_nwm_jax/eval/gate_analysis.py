"""Gate analysis over flow time (supplement D): how strongly dynamics enter the global condition.

For each flow time ``t`` of a grid, ``P_dyn = |g c_dyn| / (|t_emb| + |g c_dyn|)`` and
``R_dyn = |g c_dyn| / (|t_emb| + eps)`` per sample (``model.conditioning.dynamics_share``),
summarized as median and inter-quartile range over samples and plotted against ``t``.
"""

from __future__ import annotations

import json
import os
from collections.abc import Callable, Sequence

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.model.conditioning import GlobalCondition, dynamics_share

QUANTILES = (25.0, 50.0, 75.0)
TITLES = {"P_dyn": "dynamics proportion $P_{dyn}$", "R_dyn": "dynamics-to-time ratio $R_{dyn}$"}


def world_model_conditioning(model, variables, y, rel_t) -> Callable[[float], GlobalCondition]:
    """``t -> GlobalCondition`` of a world model for fixed actions ``y [N, 3]`` and ``rel_t [N]``.

    ``model`` is a ``CDiTDH``; its ``condition`` method gives ``(t_emb, c_dyn, g, c)``, each ``[N, D]``.
    """
    y, rel_t = jnp.asarray(y, jnp.float32), jnp.asarray(rel_t, jnp.float32)
    cond = jax.jit(lambda v, t: model.apply(v, jnp.full(y.shape[:1], t, jnp.float32), y, rel_t,
                                            method="condition"))
    return lambda t: cond(variables, t)


def gate_statistics(conditioning: Callable, ts: Sequence[float], eps: float = 1e-8) -> dict:
    """Median and IQR of ``P_dyn(t)`` and ``R_dyn(t)`` over samples, for each ``t`` in ``ts``.

    Args:
      conditioning: ``t -> (t_emb, c_dyn, g, ...)``, each ``[N, D]`` for the same N samples.
      ts: flow times (1 = noise, 0 = data).
    Returns:
      ``{"t": [G], "P_dyn": {"q25", "median", "q75"}: [G] each, "R_dyn": {...}}`` as lists.
    """
    per_t = {"P_dyn": [], "R_dyn": []}
    for t in ts:
        t_emb, c_dyn, g = tuple(conditioning(float(t)))[:3]
        p, r = dynamics_share(GlobalCondition(t_emb, c_dyn, g, None), eps)
        per_t["P_dyn"].append(np.asarray(p))
        per_t["R_dyn"].append(np.asarray(r))
    out = {"t": [float(t) for t in ts]}
    for name, vals in per_t.items():
        q = np.percentile(np.stack(vals), QUANTILES, axis=1)
        out[name] = {"q25": q[0].tolist(), "median": q[1].tolist(), "q75": q[2].tolist()}
    return out


def write_gate_report(stats: dict, out_dir, *, label: str = "learned gate") -> dict[str, str]:
    """``gate_stats.json`` plus ``gate_P_dyn.png`` and ``gate_R_dyn.png`` (median line, IQR band)."""
    from rae_nwm_jax.eval.plots import plot_curves

    os.makedirs(out_dir, exist_ok=True)
    paths = {"json": os.path.join(out_dir, "gate_stats.json")}
    with open(paths["json"], "w") as f:
        json.dump(stats, f, indent=1)
    for name, title in TITLES.items():
        s = stats[name]
        paths[name] = os.path.join(out_dir, f"gate_{name}.png")
        plot_curves(paths[name], stats["t"], {label: {"y": s["median"], "lo": s["q25"], "hi": s["q75"]}},
                    xlabel="flow time t (1 = noise)", ylabel=name, title=title)
    return paths


def gate_stats_of(world_model, trajectories, ts=None, horizon: int = 1) -> dict:
    """:func:`gate_statistics` of an ``api.WorldModel`` on the logged actions of ``trajectories``
    (``horizon`` frames ahead), at flow times ``ts`` (default 11 points from 1 to 0)."""
    from rae_nwm_jax.data.actions import step_deltas
    from rae_nwm_jax.model.world_model import CDiTDH

    acts = np.concatenate([step_deltas(tr.positions, tr.yaws, tr.spacing) for tr in trajectories])
    cond = world_model_conditioning(CDiTDH(world_model.cfg, "xla"), world_model.variables, acts,
                                    np.full((len(acts),), horizon / 128, np.float32))
    return gate_statistics(cond, np.linspace(1.0, 0.0, 11) if ts is None else ts)


def gate_figure(stats: dict, label: str = "learned gate"):
    """``P_dyn`` and ``R_dyn`` over flow time in one figure: median line, inter-quartile band."""
    from rae_nwm_jax.eval import plots

    fig, axes = plots.figure(1, 2, figsize=(9, 3.2), squeeze=False)
    for ax, name in zip(axes[0], ("P_dyn", "R_dyn")):
        s = stats[name]
        (line,) = ax.plot(stats["t"], s["median"], "o-", ms=3, label=f"{label} (median)")
        ax.fill_between(stats["t"], s["q25"], s["q75"], alpha=0.25, color=line.get_color(), linewidth=0,
                        label="inter-quartile range")
        ax.set_xlabel("flow time t (1 = noise)"), ax.set_ylabel(name), ax.set_title(TITLES[name], fontsize=9)
        ax.grid(alpha=0.3), ax.legend(fontsize=7)
    fig.tight_layout()
    return fig

