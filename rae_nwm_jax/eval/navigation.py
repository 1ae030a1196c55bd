"""Closed-loop image-goal navigation in MiniWorld: the stand-in for the paper's Habitat experiment.

Episode. A held-out MiniWorld layout (``env.reset(seed)`` with seeds disjoint from the collection's
``0..N-1``; default from 10000), the agent's start pose from that reset, and a goal pose sampled
uniformly in the room at ``min_goal_dist..max_goal_dist`` metres from the start, clear of walls and
objects (and, with ``goal_clearance``, with that many metres free ahead of its view; the start is
turned in place until ``start_clearance`` metres are free ahead of it), with a
uniform heading (``goal_heading="uniform"``) or facing along the start-to-goal line
(``"bearing"``, as a logged trajectory's future frame faces the direction of travel). The goal is
given only as the image rendered at the goal pose (encoded to tokens); the agent sees its own
first-person view.

Loop (every policy, same rules). Context = the last ``C`` observed frames' tokens (the first
observation repeated at the start). At each step the agent stops if the DINO distance between its
current view and the goal image is at most ``stop_distance``, otherwise its policy picks one action
``(dx, dy, dyaw)`` (metres, in the agent's frame) which is executed as a continuous move: straight
to the target position, halted at the last collision-free point before a wall or object, then the
turn. The episode ends at the stop or after ``max_steps`` actions.

Metrics. Success: the final position is within ``success_radius`` (1 m) of the goal (also
reported: ``sr_stopped``, success with the stop rule having fired). SPL = mean of
``S * l / max(p, l)`` with ``p`` the path length driven and ``l`` the **straight-line** start-goal
distance: the shortest path in an open room (exact in ``OneRoom`` unless its box lies on the line,
a lower bound otherwise, which makes SPL slightly optimistic for every policy alike).

Policies:
* ``cem`` -- CEM planning in token space with the world model from the current context toward
  the goal tokens (``planning.cem``); the first action of the plan is executed (re-planned every step).
* ``random`` -- random walk: each step executes the first action of one candidate drawn from the
  same CEM prior (the planner's action distribution without the world model).
* ``greedy`` -- goal-greedy hill climbing on the *observed* DINO distance, no world model and no
  look-ahead: step ``greedy_step`` m forward when the last action lowered the distance of the
  current view to the goal image (or at the first step), otherwise turn in place by
  ``greedy_turn`` rad (always left) and compare again after the turn.

The stop rule uses the measured distance, not the planner's predicted one: the CEM score refers to
the frame ``horizon`` steps ahead, so it says whether the goal is reachable, not whether it is reached.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path
from typing import Callable

import jax
import jax.numpy as jnp
import numpy as np
from PIL import Image

from rae_nwm_jax import geometry
from rae_nwm_jax.data import actions as actions_lib
from rae_nwm_jax.data import miniworld as mw
from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InvalidInputError
from rae_nwm_jax.eval import plots
from rae_nwm_jax.planning import trajectory_samplers as ts
from rae_nwm_jax.planning.cem import CEMConfig, plan_sharded
from rae_nwm_jax.planning.scores import dino_distance

POLICIES = ("cem", "random", "greedy")
GOAL_HEADINGS = ("uniform", "bearing")


@dataclasses.dataclass(frozen=True)
class NavConfig:
    """Episode generation, loop and baseline settings (module docstring)."""

    env: str = "OneRoom"
    episodes: int = 10
    seed: int = 10_000
    max_steps: int = 40
    min_goal_dist: float = 2.0
    max_goal_dist: float = 5.0
    success_radius: float = 1.0
    # "uniform": the goal view faces any direction; "bearing": it faces along the start-to-goal line,
    # as a logged trajectory's future frame faces the direction of travel (the planning problems' goals).
    goal_heading: str = "uniform"
    # The goal view (and the start view) must see at least this many metres of free floor straight
    # ahead (0: any view; a view into a nearby wall is a uniform grey patch that matches every other
    # wall, and the collection policy, which turns away from walls 1.5 m ahead, never records one).
    goal_clearance: float = 0.0
    start_clearance: float = 0.0
    stop_distance: float = 0.1
    width: int = 320
    height: int = 240
    image_size: int = nwm_format.IMAGE_SIZE
    context: int = 4
    spacing: float = mw.STEP  # metres per waypoint unit of the model's actions
    greedy_step: float = mw.STEP
    greedy_turn: float = 0.5


@dataclasses.dataclass(frozen=True)
class Episode:
    """One navigation problem: layout seed, start and goal poses (NWM convention, metres / rad)."""

    seed: int
    start_pos: tuple[float, float]
    start_yaw: float
    goal_pos: tuple[float, float]
    goal_yaw: float

    @property
    def geodesic(self) -> float:
        """Straight-line start-goal distance, the ``l`` of SPL (module docstring)."""
        return float(np.linalg.norm(np.subtract(self.goal_pos, self.start_pos)))


def _free(env, pos) -> bool:
    return not env.intersect(env.agent, np.array([pos[0], 0.0, -pos[1]]), env.agent.radius)


def sample_episode(env, seed: int, cfg: NavConfig) -> Episode:
    """Reset ``env`` with ``seed`` and draw a reachable goal pose (rejection sampling, seeded)."""
    if cfg.goal_heading not in GOAL_HEADINGS:
        raise InvalidInputError(f"goal_heading must be one of {GOAL_HEADINGS}, got {cfg.goal_heading!r}")
    env.reset(seed=seed)
    start, yaw = mw.get_pose(env)
    rng = np.random.default_rng(seed)
    r = env.agent.radius
    if cfg.start_clearance > 0:  # turn the start in place to a heading with that much floor ahead
        turn = np.random.default_rng([seed, 1])
        for _ in range(1000):
            if not mw.blocked(env, start, yaw, cfg.start_clearance):
                break
            yaw = float(turn.uniform(-math.pi, math.pi))
        else:
            raise InvalidInputError(f"no start heading with {cfg.start_clearance} m clear ahead in {cfg.env} "
                                    f"(seed {seed}); lower start_clearance")
    for _ in range(10_000):
        goal = np.array([rng.uniform(env.min_x + r, env.max_x - r), -rng.uniform(env.min_z + r, env.max_z - r)])
        if cfg.min_goal_dist <= np.linalg.norm(goal - start) <= cfg.max_goal_dist and _free(env, goal):
            heading = float(rng.uniform(-math.pi, math.pi))  # drawn either way: the same goals for both rules
            if cfg.goal_heading == "bearing":
                heading = float(math.atan2(goal[1] - start[1], goal[0] - start[0]))
            if cfg.goal_clearance > 0 and mw.blocked(env, goal, heading, cfg.goal_clearance):
                continue
            return Episode(seed, tuple(map(float, start)), yaw, tuple(map(float, goal)), heading)
    raise InvalidInputError(f"no free goal {cfg.min_goal_dist}..{cfg.max_goal_dist} m from the start in {cfg.env} "
                            f"(seed {seed}) with {cfg.goal_clearance} m clear ahead; widen the goal-distance range "
                            "or lower goal_clearance")


def move(env, pos, yaw: float, action) -> tuple[np.ndarray, float, float]:
    """Execute ``action = (dx, dy, dyaw)`` (metres, agent frame) from pose ``(pos, yaw)``, respecting walls.

    The agent slides straight toward ``pos + R(yaw) (dx, dy)`` and halts at the last free point
    (5 cm probes) before a collision; then it turns by ``dyaw``. Returns
    ``(new_pos [2], new_yaw, distance moved)``.
    """
    pos = np.asarray(pos, np.float64)
    delta = np.asarray(geometry.rotate(np.asarray(action[:2], np.float64), yaw))
    length = float(np.linalg.norm(delta))
    new = pos
    for f in np.linspace(0.0, 1.0, max(2, int(math.ceil(length / 0.05)) + 1))[1:]:
        cand = pos + f * delta
        if not _free(env, cand):
            break
        new = cand
    new_yaw = float(geometry.wrap_angle(yaw + float(action[2])))
    mw.set_pose(env, new, new_yaw)
    return new, new_yaw, float(np.linalg.norm(new - pos))


def observe(env, pos, yaw, image_size: int) -> np.ndarray:
    """First-person view at a pose, preprocessed as the training frames: float32 ``[S, S, 3]`` in [0, 1]."""
    frame = mw.render_at_pose(env, pos, yaw)
    return nwm_format.preprocess_pil(Image.fromarray(frame), image_size).astype(np.float32) / 255.0


# ------------------------------------------------------------------------------------ policies
# A policy maps (context [E, C, L, D], goal [E, L, D], d_now [E], d_prev [E], key) to actions
# [E, 3] in metres / radians in each agent's frame. One with ``needs_poses = True`` also gets
# ``poses=[(layout seed, position [2], yaw)]``, the agents' true poses (eval.oracle.NavigationOracle).


def cem_policy(rollout_fn, variables, cem: CEMConfig, prior: ts.ControlPointPrior, spacing: float):
    """Re-plan with CEM every step and execute the plan's first action (un-normalized to metres)."""
    mu, sigma = prior.arrays(cem.num_control_points)

    def act(context, goal, d_now, d_prev, key):
        res = plan_sharded(variables, jnp.asarray(context), jnp.asarray(goal), mu, sigma, key,
                           rollout_fn=rollout_fn, cfg=cem)
        return np.asarray(actions_lib.action_to_metric(res.actions[:, 0], spacing))

    return act


def random_policy(prior: ts.ControlPointPrior, horizon: int, spacing: float, num_control_points: int = 3):
    """The first action of one candidate drawn from the CEM prior (no world model)."""
    mu, sigma = prior.arrays(num_control_points)

    def act(context, goal, d_now, d_prev, key):
        ctrl = mu + sigma * np.asarray(jax.random.normal(key, (len(goal), *mu.shape)))
        first = jax.vmap(ts.candidate_actions, in_axes=(0, None))(jnp.asarray(ctrl, jnp.float32), horizon)[:, 0]
        return np.asarray(actions_lib.action_to_metric(first, spacing))

    return act


def greedy_policy(step: float, turn: float):
    """Hill climbing on the observed distance: forward while it drops, else turn left in place."""

    def act(context, goal, d_now, d_prev, key):
        improved = d_now < d_prev  # d_prev = inf at the first step
        return np.stack([np.where(improved, step, 0.0), np.zeros_like(d_now),
                         np.where(improved, 0.0, turn)], axis=1)

    return act


# ---------------------------------------------------------------------------------- the loop


def run_policy(policy: Callable, envs, episodes, goal_tokens, encode_fn, cfg: NavConfig, key,
               views: list | None = None) -> list[dict]:
    """All episodes in lockstep (one policy call per step for the whole batch); per-episode results.
    ``views``: an empty list to receive each episode's observed frames (``[steps + 1, S, S, 3]`` uint8)."""
    e = len(episodes)
    pos = [np.asarray(ep.start_pos) for ep in episodes]
    yaw = [ep.start_yaw for ep in episodes]
    first = np.stack([observe(env, p, y, cfg.image_size) for env, p, y in zip(envs, pos, yaw)])
    seen = [[f] for f in first]
    obs = np.asarray(encode_fn(first))
    context = np.repeat(obs[:, None], cfg.context, axis=1)
    done, stopped = np.zeros(e, bool), np.zeros(e, bool)
    path, steps = np.zeros(e), np.zeros(e, int)
    d_prev = np.full(e, np.inf)
    tracks = [[list(p)] for p in pos]
    for step in range(cfg.max_steps + 1):
        d_now = np.asarray(dino_distance(context[:, -1], goal_tokens))
        stop = ~done & (d_now <= cfg.stop_distance)
        stopped |= stop
        done |= stop
        if done.all() or step == cfg.max_steps:
            break
        extra = {"poses": [(ep.seed, p, y) for ep, p, y in zip(episodes, pos, yaw)]} \
            if getattr(policy, "needs_poses", False) else {}
        acts = policy(context, goal_tokens, d_now, d_prev, jax.random.fold_in(key, step), **extra)
        frames = []
        for i in range(e):
            if not done[i]:
                pos[i], yaw[i], moved = move(envs[i], pos[i], yaw[i], acts[i])
                path[i] += moved
                steps[i] += 1
                tracks[i].append(list(pos[i]))
            frames.append(observe(envs[i], pos[i], yaw[i], cfg.image_size))
            if not done[i]:
                seen[i].append(frames[-1])
        new = np.asarray(encode_fn(np.stack(frames)))
        context = np.where(done[:, None, None, None], context,
                           np.concatenate([context[:, 1:], new[:, None]], axis=1))
        d_prev = np.where(done, d_prev, d_now)
    out = []
    for i, ep in enumerate(episodes):
        dist = float(np.linalg.norm(pos[i] - np.asarray(ep.goal_pos)))
        success = dist <= cfg.success_radius
        out.append({"seed": ep.seed, "success": bool(success), "stopped": bool(stopped[i]),
                    "final_distance": dist, "path_length": float(path[i]), "geodesic": ep.geodesic,
                    "spl": spl(success, ep.geodesic, float(path[i])), "steps": int(steps[i]),
                    "final_dino": float(np.asarray(dino_distance(context[i, -1], goal_tokens[i]))),
                    "track": tracks[i]})
    if views is not None:
        views.extend(np.round(np.stack(v) * 255).astype(np.uint8) for v in seen)
    return out


def spl(success: bool, shortest: float, path: float) -> float:
    """Success weighted by path length for one episode: ``S * l / max(p, l)`` (Anderson et al. 2018)."""
    return float(success) * shortest / max(path, shortest) if shortest > 0 else float(success)


def summarize(results: list[dict]) -> dict[str, float]:
    """SR, SPL, SR with the stop rule fired, mean final distance (m) and steps, over episodes."""
    return {"sr": float(np.mean([r["success"] for r in results])),
            "spl": float(np.mean([r["spl"] for r in results])),
            "sr_stopped": float(np.mean([r["success"] and r["stopped"] for r in results])),
            "final_distance": float(np.mean([r["final_distance"] for r in results])),
            "steps": float(np.mean([r["steps"] for r in results]))}


def navigate(encode_fn, cfg: NavConfig, key, *, policies: dict[str, Callable]) -> dict:
    """Build ``cfg.episodes`` held-out episodes and run every policy on them (same episodes, same rules).

    ``encode_fn(images [B, S, S, 3] in [0, 1]) -> tokens [B, L, D]``; ``policies`` name -> policy
    (``cem_policy``, ``random_policy``, ``greedy_policy``). Returns ``{"summary": {name: metrics},
    "episodes": [...], "results": {name: [per-episode dicts]}, "config": ...}``, plus ``"views"``
    (``{name: [per-episode uint8 frames]}``) and ``"goal_images"`` for :func:`write_report`'s strip
    (not written to the JSON).
    """
    envs = [mw.make_env(cfg.env, cfg.width, cfg.height, seed=cfg.seed + i) for i in range(cfg.episodes)]
    views = {name: [] for name in policies}
    try:
        episodes = [sample_episode(env, cfg.seed + i, cfg) for i, env in enumerate(envs)]
        goals = np.stack([observe(env, ep.goal_pos, ep.goal_yaw, cfg.image_size) for env, ep in zip(envs, episodes)])
        goal_tokens = np.asarray(encode_fn(goals))
        results = {name: run_policy(p, envs, episodes, goal_tokens, encode_fn, cfg, jax.random.fold_in(key, j),
                                    views=views[name])
                   for j, (name, p) in enumerate(policies.items())}
    finally:
        for env in envs:
            env.close()
    return {"summary": {name: summarize(r) for name, r in results.items()},
            "episodes": [dataclasses.asdict(ep) for ep in episodes], "results": results,
            "config": dataclasses.asdict(cfg), "views": views,
            "goal_images": np.round(goals * 255).astype(np.uint8)}


IMAGE_KEYS = ("views", "goal_images")


def write_report(report: dict, out_dir, strip_episodes: int = 3, strip_panels: int = 8) -> dict[str, Path]:
    """``navigation.json`` (everything but the frames), ``navigation.md`` (SR / SPL per policy) and, when
    the report has its frames, ``navigation_strip.png`` (:func:`plot_strip`); returns the paths."""
    c = report["config"]
    saved = {k: v for k, v in report.items() if k not in IMAGE_KEYS}
    paths = plots.write_report(
        out_dir, "navigation", saved, report["summary"], first_col="policy",
        title=f"Image-goal navigation, MiniWorld {c['env']}: {c['episodes']} episodes (seeds from {c['seed']})",
        intro=f"Success within {c['success_radius']} m of the goal; SPL with straight-line shortest paths.")
    if report.get("views"):
        fig = plot_strip(report, episodes=strip_episodes, panels=strip_panels)
        paths["strip"] = plots.save(fig, Path(out_dir) / "navigation_strip.png", dpi=90)
    return paths


def plot_strip(report: dict, policy: str | None = None, episodes: int = 3, panels: int = 8):
    """One row per episode (the first ``episodes``): the start view, the goal image, then up to
    ``panels`` views along ``policy``'s episode (default: the first policy, the CEM planner when
    present) evenly spaced from the first step to the last, the last titled with the outcome."""
    policy = policy or next(iter(report["views"]))
    views, results = report["views"][policy], report["results"][policy]
    n = min(episodes, len(views))
    fig, axes = plots.figure(n, panels + 2, figsize=(1.25 * (panels + 2), 1.5 * n + 0.4), squeeze=False,
                             layout="constrained")
    for row in range(n):
        frames, r = views[row], results[row]
        picks = np.unique(np.linspace(1, len(frames) - 1, panels).round().astype(int)) if len(frames) > 1 else []
        outcome = "reached" if r["success"] else "missed"
        cells = [(f"episode {r['seed']}: start", frames[0]), ("goal image", report["goal_images"][row])]
        cells += [(f"step {i}", frames[i]) for i in picks]
        if len(cells) > 2:
            cells[-1] = (f"{picks[-1]}: {r['final_distance']:.2f} m, {outcome}", cells[-1][1])
        for col, ax in enumerate(axes[row]):
            ax.axis("off")
            if col < len(cells):
                title, img = cells[col]
                ax.imshow(img, interpolation="nearest")
                ax.set_title(title, fontsize=7)
    fig.suptitle(f"Navigation: {policy}", fontsize=9)
    return fig
