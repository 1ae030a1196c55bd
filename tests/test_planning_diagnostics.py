"""eval.planning_diagnostics.score_informativeness on a stand-in world model whose final frame is the
heading: its score then orders candidates exactly by final yaw error, and the logged actions score best."""

import jax
import jax.numpy as jnp
import numpy as np

from rae_nwm_jax.eval.planning_diagnostics import score_informativeness
from rae_nwm_jax.eval.trajectories import Trajectory
from rae_nwm_jax.planning import CEMConfig, ControlPointPrior


def heading_rollout(variables, context, actions, frames_per_step, key):
    """Tokens ``[B, T, 1, 2]`` = (cos, sin) of the context frame's heading plus the summed yaw actions."""
    del variables, frames_per_step, key
    start = jnp.arctan2(context[:, -1, 0, 1], context[:, -1, 0, 0])
    theta = start[:, None] + jnp.cumsum(actions[..., 2], axis=1)
    return jnp.stack([jnp.cos(theta), jnp.sin(theta)], -1)[:, :, None, :]


def _weaving_trajectory() -> Trajectory:
    """40 frames weaving left and right; each frame's token is its heading (cos, sin)."""
    t = np.arange(40, dtype=np.float32)
    yaws = 0.6 * np.sin(t / 5.0)
    positions = np.cumsum(np.stack([np.cos(yaws), np.sin(yaws)], -1), 0).astype(np.float32)
    tokens = np.stack([np.cos(yaws), np.sin(yaws)], -1)[:, None, :].astype(np.float32)
    return Trajectory("a", tokens, positions, yaws, spacing=1.0)


def test_a_heading_only_world_model_ranks_candidates_by_final_yaw():
    trajs = [_weaving_trajectory()]
    cfg = CEMConfig(num_samples=8, num_elites=2, horizon=8, rollout_stride=4)
    out = score_informativeness(None, trajs, rollout_fn=heading_rollout, cfg=cfg,
                                prior=ControlPointPrior((0.015, 0.0, 0.0), (0.005, 0.015, 0.2)), key=jax.random.key(0),
                                context=1, every=8, samples=16, top=2, batch=64)
    assert out["problems"] == 4  # starts 0, 8, 16, 24 (the goal 8 frames ahead must exist)
    m = out["mean"]
    # The score is 1 - cos(yaw error): a monotone function of it, so the rank correlation is 1.
    np.testing.assert_allclose(out["per_problem"]["rho_yaw"], 1.0, atol=1e-6)
    assert m["top_yaw"] < m["random_yaw"]
    # The logged actions reach the goal's heading exactly: no candidate scores better.
    assert m["better_than_logged"] == 0.0
    assert -1.0 <= m["rho_ate"] <= 1.0


def test_a_scorer_replaces_the_world_model_row_for_row():
    """A ``scorer`` sees every candidate (and then the logged actions) with its problem's index: one that
    returns the problem index plus the candidate's summed yaw gives back exactly those scores, and the
    world model is never called."""
    trajs = [_weaving_trajectory()]
    cfg = CEMConfig(num_samples=8, num_elites=2, horizon=8, rollout_stride=4)
    seen = []

    def scorer(problems, actions):
        seen.append((np.asarray(problems), np.asarray(actions)))
        return 10.0 * np.asarray(problems) + np.asarray(actions)[..., 2].sum(-1)

    def no_rollout(*args):
        raise AssertionError("the world model must not run when a scorer is given")

    out = score_informativeness(None, trajs, rollout_fn=no_rollout, cfg=cfg, scorer=scorer,
                                prior=ControlPointPrior((0.015, 0.0, 0.0), (0.005, 0.015, 0.2)), key=jax.random.key(0),
                                context=1, every=8, samples=16, top=2)
    (problems, actions), = seen
    assert actions.shape == (4 * 17, 8, 3)  # per-step actions, not strided
    np.testing.assert_array_equal(problems, np.repeat(np.arange(4), 17))
    logged_yaw = actions.reshape(4, 17, 8, 3)[:, -1, :, 2].sum(-1)
    np.testing.assert_allclose(out["per_problem"]["logged_score"], 10.0 * np.arange(4) + logged_yaw, rtol=1e-5)
    assert out["starts"] == [[0, 0], [0, 8], [0, 16], [0, 24]]
