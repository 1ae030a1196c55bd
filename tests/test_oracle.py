"""eval.oracle: MiniWorld as a perfect world model. The logged actions lead back to the logged goal view,
other actions do not, and the CEM rollout (a host callback on XLA's threads) sees the same views as a
direct call (MiniWorld's OpenGL context draws blank views on any thread but its own)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.data import miniworld as mw
from rae_nwm_jax.eval import planning as pl
from rae_nwm_jax.eval.open_loop import step_actions_at
from rae_nwm_jax.eval.oracle import oracle_for_problems, oracle_scorer
from rae_nwm_jax.eval.trajectories import load_trajectories

from helpers import miniworld_env_or_skip

pytestmark = pytest.mark.sim

RENDER, SIZE, H = (64, 48), 32, 4


def encode(images):
    """Raw 8x8 pixel patches minus the frame's mean patch (traceable): ``[B, 16, 192]``."""
    x = jnp.asarray(images, jnp.float32)
    b = x.shape[0]
    patches = x.reshape(b, 4, 8, 4, 8, 3).transpose(0, 1, 3, 2, 4, 5).reshape(b, 16, 192)
    return patches - patches.mean(axis=1, keepdims=True)


@pytest.fixture(scope="module")
def problems(tmp_path_factory):
    miniworld_env_or_skip(*RENDER).close()
    root = tmp_path_factory.mktemp("oracle")
    mw.collect(root, "OneRoom", trajectories=2, seed=7, steps=24, width=RENDER[0], height=RENDER[1], progress=False)
    trajs = load_trajectories(root, mw.DATASET, "train", encode_fn=encode, image_size=SIZE)
    starts = pl.planning_starts([len(tr) for tr in trajs], H, 1, 8)
    ctx, goals, _, _ = pl.planning_batch(trajs, starts, H, 1)
    oracle = oracle_for_problems(trajs, horizon=H, context=1, every=8, encode=encode, env_name="OneRoom",
                                 render=RENDER, image_size=SIZE)
    np.testing.assert_array_equal(oracle.starts, starts)  # numbered as the planning evaluations number them
    logged = np.stack([step_actions_at(trajs[j], t, H) for j, t in starts])
    yield trajs, starts, ctx, goals, oracle, logged
    oracle.views.close()


def test_logged_actions_lead_back_to_the_goal_view(problems):
    trajs, starts, _, goals, oracle, logged = problems
    score = oracle.score
    np.testing.assert_array_equal(score(np.arange(2), logged[:2]), oracle_scorer(oracle.views, goals, encode)(
        np.arange(2), logged[:2]))
    idx = np.arange(len(starts))
    truth = score(idx, logged)
    assert truth.max() < 0.02, truth  # the render at the logged end pose vs the JPEG-stored frame
    turned = logged.copy()
    turned[:, -1, 2] += 1.0  # the same path, then 1 rad more turn at the end
    assert (score(idx, turned) > truth + 0.05).all()
    shuffled = score(idx[::-1], logged)  # each problem's own start pose matters
    np.testing.assert_array_equal(score(idx[::-1], logged), shuffled)
    assert not np.allclose(shuffled, truth[::-1])


def test_the_cem_rollout_sees_the_same_views_inside_a_compiled_program(problems):
    trajs, starts, ctx, goals, oracle, logged = problems
    rollout, views = oracle.rollout, oracle.views
    p = len(starts) - 1
    cands = np.repeat(logged[p][None], 3, 0)
    cands[1, :, 2] += 0.3
    cands[2, :, 0] *= 0.0
    out = jax.jit(rollout)(None, jnp.repeat(jnp.asarray(ctx[p])[None], 3, 0), jnp.asarray(cands), 1,
                           jax.random.key(0))
    assert out.shape == (3, H, 16, 192)
    direct = np.asarray(encode(views.problem_views(np.full(3, p), cands)))
    np.testing.assert_allclose(np.asarray(out[:, -1]), direct, atol=1e-6)
    assert np.abs(direct[0] - direct[1]).max() > 1e-3  # different actions, different views (not blank)


def test_views_are_the_same_from_any_calling_thread(problems):
    """XLA runs a large program's host callbacks on its own threads: a view asked for there must be the
    one the environment's own thread draws (a GL context used from another thread draws nothing)."""
    import concurrent.futures

    _, starts, _, _, oracle, logged = problems
    views = oracle.views
    idx = np.arange(len(starts))
    here = views.problem_views(idx, logged)
    with concurrent.futures.ThreadPoolExecutor(max_workers=1) as other:
        there = other.submit(views.problem_views, idx, logged).result()
    np.testing.assert_array_equal(there, here)
    assert here.std() > 0.05  # a real view, not a blank frame


def test_navigation_oracle_plans_from_each_agents_own_pose():
    """eval.oracle.NavigationOracle in a real closed loop: run_policy hands it every agent's pose, and
    its CEM rollout (a host callback inside the compiled planner) sees the view from that pose in that
    episode's layout, exactly as a fresh environment on this thread renders it."""
    from rae_nwm_jax.eval import navigation as nav
    from rae_nwm_jax.eval.oracle import NavigationOracle
    from rae_nwm_jax.planning.cem import CEMConfig
    from rae_nwm_jax.planning.trajectory_samplers import get_prior

    miniworld_env_or_skip(*RENDER).close()
    cfg = nav.NavConfig(episodes=2, max_steps=2, min_goal_dist=1.5, max_goal_dist=3.0, goal_heading="bearing",
                        width=RENDER[0], height=RENDER[1], image_size=SIZE, context=1, stop_distance=0.0)
    cem = CEMConfig(num_samples=8, num_elites=3, horizon=H, opt_steps=1, rollout_stride=2)
    oracle = NavigationOracle(cem, get_prior("default"), encode, env_name=cfg.env, render=RENDER,
                              image_size=SIZE, spacing=cfg.spacing)
    try:
        assert oracle.cem.rollout_stride == 1  # the simulator drives every step
        report = nav.navigate(encode, cfg, jax.random.key(0), policies={"oracle": oracle})
        res = report["results"]["oracle"]
        assert [r["steps"] for r in res] == [2, 2] and all(r["path_length"] > 0 for r in res)
        # The last step's agents: the rollout's view with no further action is their own view.
        assert len(oracle.where) == 2
        ctx = np.stack([np.frombuffer(b, np.float32).reshape(16, 192) for b in oracle.where])[:, None]
        still = jnp.zeros((2, H, 3))
        for i, (layout, pos, yaw, _) in enumerate(oracle.where.values()):
            env = mw.make_env(cfg.env, *RENDER, seed=layout)
            try:
                want = np.asarray(encode(nav.observe(env, pos, yaw, SIZE)[None]))[0]
            finally:
                env.close()
            np.testing.assert_allclose(want, ctx[i, 0], atol=1e-6)  # the pose is that agent's: its own view
            got = jax.jit(oracle.rollout)(None, jnp.repeat(jnp.asarray(ctx[i])[None], 2, 0), still, 1,
                                          jax.random.key(1))
            np.testing.assert_allclose(np.asarray(got[0, -1]), want, atol=1e-6)
            assert layout in (cfg.seed, cfg.seed + 1)
        assert len({k for k in oracle.where}) == 2 and np.abs(ctx[0] - ctx[1]).max() > 1e-3
    finally:
        oracle.views.close()
