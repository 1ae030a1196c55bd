"""Figures a person looks at rather than reads: a rollout strip, and the gate over flow time.

The rollout strip shows a held-out rollout as frames: the logged frames on top and, below, either
the decoded predictions (with an RAE decoder) or, without one, the frame of a **retrieval pool**
whose tokens are nearest to each prediction (DINO distance). The pool is other trajectories (the
training split), never the query trajectory, so a retrieved frame is not the answer itself. Each
panel is labelled with its time ahead and its DINO distance to the logged frame.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.data import actions as actions_lib
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import plots
from rae_nwm_jax.eval.open_loop import FPS
from rae_nwm_jax.planning.scores import dino_distance


def rollout_strip(world_model, traj, steps: int, key, sampler, *, pool=(), decode_fn=None, panels: int = 6):
    """``(Figure, info)``: a ``steps``-frame rollout from the start of ``traj`` (logged actions).

    ``pool``: trajectories to retrieve from (without ``decode_fn``); ``info`` has per shown step the
    distance of the prediction to the logged frame and, for retrieval, the retrieved frame and its
    distance to the prediction.
    """
    c = world_model.cfg.context
    if len(traj) < c + steps:
        raise InvalidInputError(f"{traj.name} has {len(traj)} frames; the strip needs {c + steps}")
    if decode_fn is None and not pool:
        raise InvalidInputError("rollout_strip: give a decoder or a retrieval pool of other trajectories")
    t = c - 1
    acts = actions_lib.step_deltas(traj.positions[t:t + steps + 1], traj.yaws[t:t + steps + 1], traj.spacing)
    ctx = jnp.asarray(traj.tokens[None, :c], jnp.float32)
    pred = np.asarray(world_model.rollout(ctx, jnp.asarray(acts[None], jnp.float32), key, sampler=sampler))[0]
    truth = np.asarray(traj.tokens[t + 1:t + steps + 1], np.float32)
    d_truth = np.asarray(dino_distance(pred, truth))
    shown = sorted({int(round(x)) for x in np.linspace(1, steps, min(panels, steps))})
    info = {"trajectory": traj.name, "steps": shown, "seconds": [k / FPS for k in shown],
            "dino_to_truth": [float(d_truth[k - 1]) for k in shown]}
    if decode_fn is not None:
        images = [np.clip(np.asarray(im), 0, 1) for im in np.asarray(decode_fn(pred[np.asarray(shown) - 1]))]
        labels = [f"decoded, d={d_truth[k - 1]:.3f}" for k in shown]
    else:
        found = []
        for k in shown:
            cands = []
            for tr in pool:
                d = np.asarray(dino_distance(pred[k - 1][None], np.asarray(tr.tokens, np.float32)))
                cands.append((float(d.min()), tr, int(d.argmin())))
            found.append(min(cands, key=lambda x: x[0]))
        dists, names, frames = [f[0] for f in found], [f[1].name for f in found], [f[2] for f in found]
        images = [nwm_format.load_frame(f[1].frames_dir / f"{f[2]}.jpg") for f in found]
        labels = [f"{n} #{j}\nd(pred)={dp:.3f} d(truth)={d_truth[k - 1]:.3f}"
                  for n, j, dp, k in zip(names, frames, dists, shown)]
        info |= {"retrieved": [[n, j] for n, j in zip(names, frames)], "dino_retrieved_to_prediction": dists}
    fig, axes = plots.figure(2, len(shown), figsize=(2.0 * len(shown), 4.8), squeeze=False, layout="constrained")
    for i, k in enumerate(shown):
        axes[0, i].imshow(nwm_format.load_frame(traj.frames_dir / f"{t + k}.jpg"))
        axes[0, i].set_title(f"logged, +{k / FPS:g} s", fontsize=7)
        axes[1, i].imshow(images[i])
        axes[1, i].set_title(labels[i], fontsize=6)
    for ax in axes.ravel():
        ax.set_xticks([]), ax.set_yticks([])
    how = "decoded predictions" if decode_fn is not None else "nearest frame of other trajectories (retrieval)"
    fig.suptitle(f"Rollout on {traj.name}: logged frames (top) vs {how} (bottom)", fontsize=8)
    return fig, info


def gate_figure(stats: dict, label: str = "learned gate"):
    """``P_dyn`` and ``R_dyn`` over flow time (``gate_analysis.gate_statistics``): median, IQR band."""
    fig, axes = plots.figure(1, 2, figsize=(9, 3.2), squeeze=False)
    for ax, name, title in zip(axes[0], ("P_dyn", "R_dyn"), ("dynamics proportion $P_{dyn}$",
                                                           "dynamics-to-time ratio $R_{dyn}$")):
        s = stats[name]
        (line,) = ax.plot(stats["t"], s["median"], "o-", ms=3, label=f"{label} (median)")
        ax.fill_between(stats["t"], s["q25"], s["q75"], alpha=0.25, color=line.get_color(), linewidth=0,
                        label="inter-quartile range")
        ax.set_xlabel("flow time t (1 = noise)"), ax.set_ylabel(name), ax.set_title(title, fontsize=9)
        ax.grid(alpha=0.3), ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


def gate_stats_of(world_model, trajectories, ts=None, horizon: int = 1) -> dict:
    """Gate statistics of ``world_model`` on the logged actions of ``trajectories`` (``horizon``
    frames ahead), at flow times ``ts`` (default 11 points from 1 to 0)."""
    from rae_nwm_jax.eval.gate_analysis import gate_statistics

    acts = np.concatenate([actions_lib.step_deltas(tr.positions, tr.yaws, tr.spacing) for tr in trajectories])
    y = jnp.asarray(acts, jnp.float32)
    rel_t = jnp.full((len(acts),), horizon / 128, jnp.float32)
    cond = jax.jit(lambda t: world_model.condition(jnp.full((len(acts),), t, jnp.float32), y, rel_t))
    return gate_statistics(cond, np.linspace(1.0, 0.0, 11) if ts is None else ts)
