"""The stub world model the CEM tests share (imported as ``fixtures_cem``; pytest puts tests/ on the path).

Its tokens encode the pose the actions reach (random Fourier features of (x, y, yaw)), so the goal
tokens of a target pose have a known optimum for the planner: the DINO distance is 0 exactly at the
target pose and grows smoothly away from it. No world model is compiled.
"""

import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.planning import trajectory_samplers as ts

L, D, J, C = 4, 16, 8, 2  # tokens per frame, channels (= 2J), Fourier features, context frames
POS_SCALE = 10.0  # waypoint-spacing units per unit of the stub's pose code


def stub_variables(seed=0):
    """The stub's ``{"params": {"freqs" [J, 3], "phase" [L, J]}}``, drawn from ``seed``."""
    rng = np.random.default_rng(seed)
    return {"params": {"freqs": jnp.asarray(rng.normal(size=(J, 3)), jnp.float32),
                       "phase": jnp.asarray(rng.uniform(0, 2 * np.pi, size=(L, J)), jnp.float32)}}


def encode_pose(variables, pos, yaw):
    """Tokens ``[..., L, D]`` of a pose: <enc(q), enc(q')> per position = mean_j cos(w_j.(q-q'))."""
    q = jnp.concatenate([pos / POS_SCALE, yaw[..., None]], axis=-1)
    arg = (q @ variables["params"]["freqs"].T)[..., None, :] + variables["params"]["phase"]
    return jnp.concatenate([jnp.cos(arg), jnp.sin(arg)], axis=-1) / np.sqrt(J)


TRACES = {"n": 0}  # how often stub_rollout was traced (a test resets and reads it)


def stub_rollout(variables, context, actions, frames_per_step, key):
    """Pose after each step (cumsum in the start frame, like the planner's trajectory) -> tokens."""
    TRACES["n"] += 1
    assert context.shape[0] == actions.shape[0] and isinstance(frames_per_step, int)
    pos = ts.predicted_trajectory(actions)
    yaw = jnp.cumsum(actions[..., 2], axis=-1)
    return encode_pose(variables, pos, yaw)


def goal_for(variables, ctrl, horizon):
    """Goal tokens ``[L, D]`` and the true trajectory ``[H, 2]`` of candidate ``ctrl [P, 3]``."""
    actions = ts.candidate_actions(jnp.asarray(ctrl, jnp.float32), horizon)
    traj = ts.predicted_trajectory(actions)
    return encode_pose(variables, traj[-1], actions[:, 2].sum()), traj


def stub_problems(variables, ctrls, horizon):
    """Planning problems whose goals are the poses the candidates ``ctrls`` reach: ``(context [n, C, L,
    D] zeros, goal tokens [n, L, D], true trajectories [n, horizon, 2])``."""
    goals, trajs = zip(*(goal_for(variables, c, horizon) for c in ctrls))
    n = len(ctrls)
    context = jnp.zeros((n, C, L, D))
    return context, jnp.stack(goals), jnp.stack(trajs)
