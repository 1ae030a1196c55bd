"""MiniWorld collector: simulated trajectories in exactly the NWM format (the embedded default dataset).

An exploring agent moves continuously in the plane (its pose is set directly, not through
MiniWorld's discrete actions): constant forward speed of ``step`` metres per frame (0.25 m at 4 Hz
= 1 m/s, matching ``nwm_format.DATASETS["miniworld"]``), a smoothly wandering turn rate, and
turning in place when a wall or object lies within ``lookahead`` metres ahead.

Conventions. MiniWorld is y-up with the agent's heading ``dir`` and forward vector
``(cos dir, 0, -sin dir)`` in (X, Y, Z), ``dir`` increasing when turning left. Viewed from above
(+Y), ``(X, -Z)`` is a right-handed plane in which a left turn is counter-clockwise, so the NWM
pose is ``position = (X, -Z)``, ``yaw = dir``: forward is ``(cos yaw, sin yaw)``, as in real data.
Rendering needs ``pyglet.options["headless"] = True`` before ``import miniworld`` (EGL).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np

from rae_nwm_jax.data import nwm_format
from rae_nwm_jax.errors import InvalidInputError

DATASET = "miniworld"
STEP = nwm_format.DATASETS[DATASET].metric_waypoint_spacing


def env_id(name: str) -> str:
    """``OneRoom`` -> ``MiniWorld-OneRoom-v0``; full ids pass through."""
    if not name.startswith("MiniWorld-"):
        name = f"MiniWorld-{name}"
    return name if name.rsplit("-", 1)[-1].startswith("v") else f"{name}-v0"


def make_env(name: str = "OneRoom", width: int = 320, height: int = 240, seed: int = 0):
    """A headless MiniWorld environment, reset with ``seed``; returns the unwrapped env."""
    import pyglet

    pyglet.options["headless"] = True
    import gymnasium
    import miniworld  # noqa: F401  (registers the MiniWorld-* ids)

    try:
        env = gymnasium.make(env_id(name), obs_width=width, obs_height=height, render_mode="rgb_array")
    except gymnasium.error.Error as e:
        known = sorted(k for k in gymnasium.registry if k.startswith("MiniWorld-"))
        raise InvalidInputError(f"unknown MiniWorld environment {name!r} ({e}); known: {known}") from None
    env.reset(seed=seed)
    return env.unwrapped


def get_pose(env) -> tuple[np.ndarray, float]:
    """The agent's NWM pose: ``(position [2] = (X, -Z) metres, yaw = dir radians)``."""
    x, _, z = env.agent.pos
    return np.array([x, -z]), float(env.agent.dir)


def _world(xy) -> np.ndarray:
    return np.array([xy[0], 0.0, -xy[1]])


def set_pose(env, position, yaw: float) -> None:
    """Place the agent at NWM pose ``position [2]``, ``yaw`` (inverse of ``get_pose``)."""
    env.agent.pos = _world(position)
    env.agent.dir = float(yaw)


def render_at_pose(env, position, yaw: float) -> np.ndarray:
    """First-person RGB uint8 ``[H, W, 3]`` seen from NWM pose ``(position, yaw)``; the agent stays there."""
    set_pose(env, position, yaw)
    return env.render_obs()


def blocked(env, position, yaw: float, dist: float) -> bool:
    """Whether the agent's disc would hit a wall or entity anywhere on the next ``dist`` metres."""
    heading = np.array([math.cos(yaw), math.sin(yaw)])
    probes = np.linspace(0.0, dist, max(2, int(dist / 0.1) + 1))[1:]
    return any(env.intersect(env.agent, _world(position + d * heading), env.agent.radius) for d in probes)


def explore(env, steps: int, rng: np.random.Generator, *, step: float = STEP, lookahead: float = 1.5,
            max_turn: float = 0.35):
    """Drive ``steps`` frames from the current pose.

    Returns ``frames [T, H, W, 3]`` uint8, ``positions [T, 2]`` metres, ``yaws [T]`` radians.

    Per frame: the turn rate follows an AR(1) wander (|rate| <= ``max_turn`` rad/frame); if the
    path ``lookahead`` metres ahead is blocked the agent turns in place (towards the freer side)
    instead of moving; otherwise it advances ``step`` metres along its new heading.
    """
    pos, yaw = get_pose(env)
    rate, turn_side = 0.0, 1.0
    frames, positions, yaws = [], [], []
    for _ in range(steps):
        frames.append(render_at_pose(env, pos, yaw))
        positions.append(pos.copy())
        yaws.append(yaw)
        rate = float(np.clip(0.85 * rate + rng.normal(0.0, 0.08), -max_turn, max_turn))
        new_yaw = yaw + rate
        if blocked(env, pos, new_yaw, lookahead):
            # Keep turning the way we turn unless only the other side is free.
            if blocked(env, pos, yaw + turn_side * 0.6, lookahead) and \
                    not blocked(env, pos, yaw - turn_side * 0.6, lookahead):
                turn_side = -turn_side
            yaw, rate = yaw + turn_side * max_turn, 0.0
        else:
            yaw = new_yaw
            if rng.random() < 0.02:
                turn_side = -turn_side
            pos = pos + step * np.array([math.cos(yaw), math.sin(yaw)])
        yaw = float(np.angle(np.exp(1j * yaw)))
    return np.stack(frames), np.stack(positions), np.asarray(yaws)


def trajectory_name(env_name: str, seed: int, index: int) -> str:
    """The name ``collect`` gives run ``index`` of ``seed``; ``reset_seed`` reads the reset seed back."""
    return f"{env_name}_{seed}_{index:04d}"


def reset_seed(name: str) -> int:
    """The seed ``collect`` reset the environment with for the run named ``name`` (``seed + index``)."""
    *_, seed, index = name.split("_")
    return int(seed) + int(index)


def collect(out, env_name: str = "OneRoom", trajectories: int = 10, seed: int = 0, steps: int = 200,
            width: int = 320, height: int = 240, progress: bool = True) -> list[str]:
    """Write ``trajectories`` exploration runs to ``<out>/miniworld/`` with splits in ``<out>/data_splits``.

    Each run resets the environment with ``seed + i`` (a fresh layout and start pose) and drives
    ``steps`` frames at 4 Hz-equivalent spacing. The last ``max(1, round(N/10))`` runs are the test
    split (none when N = 1). ``<out>/miniworld/collect_info.json`` records the settings and the
    measured mean spacing. Returns the trajectory names.
    """
    from tqdm import tqdm

    if trajectories < 1 or steps < 2:
        raise InvalidInputError(f"need trajectories >= 1 and steps >= 2, got {trajectories} and {steps}")
    out = Path(out)
    env = make_env(env_name, width, height, seed)
    names, spacings = [], []
    for i in tqdm(range(trajectories), desc=f"collect {env_name}", disable=not progress):
        env.reset(seed=seed + i)
        frames, positions, yaws = explore(env, steps, np.random.default_rng((seed, i)))
        name = trajectory_name(env_name, seed, i)
        nwm_format.write_trajectory(out / DATASET / name, frames, positions, yaws)
        spacings.append(np.linalg.norm(np.diff(positions, axis=0), axis=1).mean())
        names.append(name)
    env.close()
    n_test = max(1, round(trajectories / 10)) if trajectories > 1 else 0
    nwm_format.write_splits(out / nwm_format.SPLITS_DIR, DATASET,
                            {"train": names[: len(names) - n_test], "test": names[len(names) - n_test:]})
    info = {"env": env_id(env_name), "seed": seed, "trajectories": trajectories, "steps": steps,
            "image_size": [height, width], "nominal_spacing_m": STEP,
            "mean_spacing_m": float(np.mean(spacings))}
    (out / DATASET / "collect_info.json").write_text(json.dumps(info, indent=1))
    return names
