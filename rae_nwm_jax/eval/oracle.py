"""MiniWorld as a perfect world model: the view a candidate's actions really lead to.

:class:`PoseViews` drives candidates' per-step actions from given poses (as the navigation episodes
move: straight, halting before a wall, then the turn) in a layout rebuilt from its reset seed and
renders the view at the end. Encoded and compared with the goal frame's tokens it scores a
candidate exactly as CEM scores a world model's prediction. Two users:

- planning problems cut from MiniWorld trajectories (``data.miniworld.collect``'s, whose names give
  each run's reset seed): :class:`OracleViews` starts each problem at its logged pose, so
  ``planning_diagnostics.score_informativeness(scorer=oracle_scorer(...))`` measures how informative
  the score itself is, and :func:`oracle_for_problems`'s :class:`OracleRollout` lets CEM plan with it;
- closed-loop navigation (``eval.navigation``): :class:`NavigationOracle` is a policy that re-plans
  with CEM every step from the agent's current pose, with the same rollout.

Every render runs on one worker thread that owns the environment: a ``jax.pure_callback`` runs on
XLA's threads, and MiniWorld's OpenGL context draws only on the thread that created it (elsewhere
every view comes back blank).
"""

from __future__ import annotations

import concurrent.futures
import dataclasses
from typing import Callable, NamedTuple

import numpy as np


class PoseViews:
    """MiniWorld views after executing candidates' actions from given start poses.

    ``render``: the environment's (width, height); ``image_size``: the encoder's input size."""

    def __init__(self, *, env_name: str, render, image_size: int):
        self.env_name, self.render, self.image_size = env_name, tuple(render), image_size
        self.worker = concurrent.futures.ThreadPoolExecutor(max_workers=1)
        self.env, self.layout = None, None

    def views(self, layouts, positions, yaws, actions, spacing) -> np.ndarray:
        """``[K]`` layout (reset) seeds, ``[K, 2]`` start positions, ``[K]`` yaws, ``[K, H, 3]`` per-step
        actions in model units, ``spacing`` (m per unit, scalar or ``[K]``) -> float32 views
        ``[K, S, S, 3]`` in [0, 1] at each candidate's end pose."""
        k = len(layouts)
        args = (np.asarray(layouts), np.asarray(positions, np.float64).reshape(k, 2), np.asarray(yaws, np.float64),
                np.asarray(actions), np.broadcast_to(np.asarray(spacing, np.float64), (k,)))
        return self.worker.submit(self._views, *args).result()

    def close(self) -> None:
        def shut():
            if self.env is not None:
                self.env.close()
                self.env = None

        self.worker.submit(shut).result()
        self.worker.shutdown()

    def _views(self, layouts, positions, yaws, actions, spacing):
        from rae_nwm_jax.data import miniworld as mw
        from rae_nwm_jax.data.actions import action_to_metric
        from rae_nwm_jax.eval.navigation import move, observe

        if self.env is None:
            self.env = mw.make_env(self.env_name, self.render[0], self.render[1], 0)
        out = np.empty((len(layouts), self.image_size, self.image_size, 3), np.float32)
        for i in np.argsort(layouts, kind="stable"):  # one reset per layout
            if self.layout != int(layouts[i]):
                self.env.reset(seed=int(layouts[i]))
                self.layout = int(layouts[i])
            pos, yaw = positions[i], float(yaws[i])
            for step in np.asarray(action_to_metric(np.asarray(actions[i], np.float64), spacing[i])):
                pos, yaw, _ = move(self.env, pos, yaw, step)
            out[i] = observe(self.env, pos, yaw, self.image_size)
        return out


class OracleViews(PoseViews):
    """:class:`PoseViews` for planning problems: ``trajectories`` (``eval.trajectories.Trajectory``
    objects of MiniWorld runs, names from ``data.miniworld.trajectory_name``) and ``starts`` (``[M, 2]``
    (trajectory, t) problem starts); problem ``p`` starts at its trajectory's logged pose at ``t``."""

    def __init__(self, trajectories, starts, *, env_name: str, render, image_size: int):
        super().__init__(env_name=env_name, render=render, image_size=image_size)
        from rae_nwm_jax.data import miniworld as mw

        self.trajectories, self.starts = trajectories, np.asarray(starts)
        self.layouts = np.array([mw.reset_seed(tr.name) for tr in trajectories])

    def start(self, problems) -> tuple:
        """``[K]`` problem indices -> (layouts, positions, yaws, spacing) at their start poses."""
        j, t = self.starts[np.asarray(problems)].T
        trs = [self.trajectories[i] for i in j]
        return (self.layouts[j], np.stack([tr.positions[s] for tr, s in zip(trs, t)]),
                np.array([tr.yaws[s] for tr, s in zip(trs, t)]), np.array([tr.spacing for tr in trs]))

    def problem_views(self, problems, actions) -> np.ndarray:
        """``[K]`` problem indices, ``[K, H, 3]`` per-step actions (model units) -> views ``[K, S, S, 3]``."""
        problems = np.asarray(problems)
        if not len(problems):
            return np.empty((0, self.image_size, self.image_size, 3), np.float32)
        layouts, positions, yaws, spacing = self.start(problems)
        return self.views(layouts, positions, yaws, actions, spacing)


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
            tokens = np.asarray(encode(views.problem_views(problems[sl], np.asarray(actions)[sl])))
            out[sl] = np.asarray(dino_distance(tokens, goals[problems[sl]]))
        return out

    return score


@dataclasses.dataclass(frozen=True, eq=False)
class OracleRollout:
    """A CEM ``rollout_fn`` whose every step is the encoded view at the candidate's end pose (CEM
    scores only the last). ``start(last context frame's tokens [L, D]) -> (layout, position [2], yaw,
    spacing)`` says where a problem starts; the views come from a host callback, the encoding runs in
    the traced program. Plan with ``rollout_stride=1``: the simulator drives each step as given."""

    views: PoseViews
    start: Callable
    encode: Callable

    def _render(self, last_context, actions):
        layout, pos, yaw, spacing = self.start(np.asarray(last_context, np.float32))
        k = len(actions)
        return self.views.views(np.full(k, layout), np.repeat(np.asarray(pos)[None], k, 0), np.full(k, yaw),
                                np.asarray(actions), spacing)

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
    index = {c[-1].tobytes(): i for i, c in enumerate(ctx)}

    def start(last_context):
        layouts, pos, yaws, spacing = views.start([index[last_context.tobytes()]])
        return layouts[0], pos[0], yaws[0], spacing[0]

    return ProblemOracle(views, starts, oracle_scorer(views, goals, encode), OracleRollout(views, start, encode))


class NavigationOracle:
    """A navigation policy (``eval.navigation.run_policy``): CEM with MiniWorld as the world model.

    Every step it plans each agent's next moves with ``planning.cem`` from the prior, as the CEM
    policy does with a learned model, but every candidate is driven in the episode's own layout from
    the agent's current pose and scored by the encoded view at its end (:class:`OracleRollout`,
    ``rollout_stride=1``), then executes the plan's first action. ``views.close()`` when done."""

    needs_poses = True  # run_policy passes poses=[(layout seed, position, yaw)] per agent

    def __init__(self, cem, prior, encode: Callable, *, env_name: str, render, image_size: int, spacing: float):
        self.cem = dataclasses.replace(cem, rollout_stride=1)
        self.mu, self.sigma = prior.arrays(cem.num_control_points)
        self.spacing = spacing
        self.views = PoseViews(env_name=env_name, render=render, image_size=image_size)
        self.where: dict[bytes, tuple] = {}
        self.rollout = OracleRollout(self.views, lambda last: self.where[last.tobytes()], encode)

    def __call__(self, context, goal, d_now, d_prev, key, *, poses):
        import jax.numpy as jnp

        from rae_nwm_jax.data import actions as actions_lib
        from rae_nwm_jax.planning.cem import plan_sharded

        context = np.asarray(context, np.float32)
        self.where = {}
        for c, (layout, pos, yaw) in zip(context, poses):
            here = (int(layout), np.asarray(pos, np.float64), float(yaw), self.spacing)
            seen = self.where.setdefault(c[-1].tobytes(), here)
            if seen[0] != here[0] or not np.allclose(seen[1], here[1]) or seen[2] != here[2]:
                raise RuntimeError("two agents at different poses observe identical tokens: the oracle cannot "
                                   "tell their problems apart")
        res = plan_sharded(None, jnp.asarray(context), jnp.asarray(goal), self.mu, self.sigma, key,
                           rollout_fn=self.rollout, cfg=self.cem)
        return np.asarray(actions_lib.action_to_metric(res.actions[:, 0], self.spacing))
