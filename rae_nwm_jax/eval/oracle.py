"""MiniWorld as a perfect world model: the view a candidate's actions really lead to.

For planning problems cut from MiniWorld trajectories (``data.miniworld.collect``'s, whose names give
each run's reset seed), :class:`OracleViews` drives a candidate's per-step actions from the problem's
logged pose (as the navigation episodes move: straight, halting before a wall, then the turn) in the
run's own layout and renders the view at the end. Encoded and compared with the goal frame's tokens
it scores a candidate exactly as CEM scores a world model's prediction, so
``planning_diagnostics.score_informativeness(scorer=oracle_scorer(...))`` measures how informative the
score itself is, and :class:`OracleRollout` lets CEM plan with it.

Every render runs on one worker thread that owns the environment: a ``jax.pure_callback`` runs on
XLA's threads, and MiniWorld's OpenGL context draws only on the thread that created it (elsewhere
every view comes back blank).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Callable, NamedTuple

import numpy as np


class OracleViews:
    """MiniWorld views after executing candidates' actions in planning problems.

    ``trajectories``: ``eval.trajectories.Trajectory`` objects of MiniWorld runs (names from
    ``data.miniworld.trajectory_name``); ``starts``: ``[M, 2]`` (trajectory, t) problem starts;
    ``render``: the collection's (width, height); ``image_size``: the encoder's input size."""

    def __init__(self, trajectories, starts, *, env_name: str, render, image_size: int):
        self.trajectories, self.starts, self.image_size = trajectories, np.asarray(starts), image_size
        self.env_name, self.render = env_name, tuple(render)
        self.worker = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self.env, self.current = None, None

    def views(self, problems, actions) -> np.ndarray:
        """``[K]`` problem indices, ``[K, H, 3]`` per-step actions (model units) -> float32 views
        ``[K, S, S, 3]`` in [0, 1] at each candidate's end pose."""
        return self.worker.submit(self._views, np.asarray(problems), np.asarray(actions)).result()

    def close(self) -> None:
        def shut():
            if self.env is not None:
                self.env.close()
                self.env = None

        self.worker.submit(shut).result()
        self.worker.shutdown()

    def _views(self, problems, actions):
        from rae_nwm_jax.data import miniworld as mw
        from rae_nwm_jax.data.actions import action_to_metric
        from rae_nwm_jax.eval.navigation import move, observe

        if self.env is None:
            self.env = mw.make_env(self.env_name, self.render[0], self.render[1], 0)
        out = np.empty((len(problems), self.image_size, self.image_size, 3), np.float32)
        for i in np.argsort(problems, kind="stable"):  # one layout reset per trajectory
            j, t = self.starts[int(problems[i])]
            tr = self.trajectories[j]
            if self.current != j:
                self.env.reset(seed=mw.reset_seed(tr.name))
                self.current = j
            pos, yaw = tr.positions[t], float(tr.yaws[t])
            for step in np.asarray(action_to_metric(np.asarray(actions[i], np.float64), tr.spacing)):
                pos, yaw, _ = move(self.env, pos, yaw, step)
            out[i] = observe(self.env, pos, yaw, self.image_size)
        return out


def oracle_scorer(views: OracleViews, goals, encode: Callable, batch: int = 256) -> Callable:
    """``(problems [K], actions [K, H, 3]) -> [K]``: DINO distance between each problem's goal tokens
    (``goals [M, L, D]``) and the encoded view at the candidate's end pose (the ``scorer`` of
    ``planning_diagnostics.score_informativeness``)."""
    from rae_nwm_jax.planning.scores import dino_distance

    def score(problems, actions):
        problems = np.asarray(problems)
        out = np.empty(len(problems), np.float32)
        for b in range(0, len(problems), batch):
            sl = slice(b, b + batch)
            tokens = np.asarray(encode(views.views(problems[sl], np.asarray(actions)[sl])))
            out[sl] = np.asarray(dino_distance(tokens, goals[problems[sl]]))
        return out

    return score


@dataclasses.dataclass(frozen=True, eq=False)
class OracleRollout:
    """A CEM ``rollout_fn`` whose every step is the encoded view at the candidate's end pose (CEM
    scores only the last). The problem is found from its last context frame's tokens (``contexts``:
    their bytes -> problem index); the views come from a host callback, the encoding runs in the
    traced program. Plan with ``rollout_stride=1``: the simulator drives each step as given."""

    views: OracleViews
    contexts: dict
    encode: Callable

    def _render(self, last_context, actions):
        problem = self.contexts[np.asarray(last_context, np.float32).tobytes()]
        return self.views.views(np.full(len(actions), problem), np.asarray(actions))

    def __call__(self, variables, context, actions, frames_per_step, key):
        import jax
        import jax.numpy as jnp

        del variables, key
        b, t = actions.shape[:2]
        s = self.views.image_size
        images = jax.pure_callback(self._render, jax.ShapeDtypeStruct((b, s, s, 3), jnp.float32), context[0, -1],
                                   actions, vmap_method="sequential")
        tokens = self.encode(images)
        return jnp.broadcast_to(tokens[:, None], (b, t, *tokens.shape[1:]))


class ProblemOracle(NamedTuple):
    """The oracle of a set of planning problems: its ``views``, the problem ``starts`` (``[M, 2]``),
    the diagnosis ``score`` (:func:`oracle_scorer`) and CEM's ``rollout`` (:class:`OracleRollout`)."""

    views: OracleViews
    starts: np.ndarray
    score: Callable
    rollout: OracleRollout


def oracle_for_problems(trajectories, *, horizon: int, context: int, every: int, encode: Callable, env_name: str,
                        render, image_size: int) -> ProblemOracle:
    """The oracle on the planning problems of ``eval.planning`` (``planning_starts`` /
    ``planning_batch``: the problems ``score_informativeness`` and ``compare_planners`` number the same
    way); ``views.close()`` when done."""
    from rae_nwm_jax.eval import planning as pl

    starts = pl.planning_starts([len(tr) for tr in trajectories], horizon, context, every)
    ctx, goals, _, _ = pl.planning_batch(trajectories, starts, horizon, context)
    views = OracleViews(trajectories, starts, env_name=env_name, render=render, image_size=image_size)
    return ProblemOracle(views, starts, oracle_scorer(views, goals, encode),
                         OracleRollout(views, {c[-1].tobytes(): i for i, c in enumerate(ctx)}, encode))
