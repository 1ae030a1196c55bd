"""A rollout strip: a figure a person looks at rather than reads.

The rollout strip shows a held-out rollout as frames: the logged frames on top and, below, either
the decoded predictions (with an RAE decoder) or, without one, the frame of a **retrieval pool**
whose tokens are nearest to each prediction (DINO distance). The notebook's pool is other
trajectories (the training split), never the query, so a retrieved frame is not the answer itself;
the demo's strip retrieves from the query trajectory and its title says so. Each
panel is labelled with its time ahead and its DINO distance to the logged frame.
"""

from __future__ import annotations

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
    own = any(p.name == traj.name for p in pool)
    how = ("decoded predictions" if decode_fn is not None else
           f"nearest frame of {'the logged trajectories' if own else 'other trajectories'} (retrieval)")
    fig.suptitle(f"Rollout on {traj.name}: logged frames (top) vs {how} (bottom)", fontsize=8)
    return fig, info
