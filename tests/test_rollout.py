"""SE(2) action composition, direct prediction and sequential rollouts (docs/protocol.md#rollouts,
docs/protocol.md#actions)."""

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax import geometry
from rae_nwm_jax.flow.rollout import predict, predict_direct, rel_time, rollout
from rae_nwm_jax.flow.samplers import SamplerConfig

N, C, L, D = 2, 4, 3, 2
DINO_REG = SamplerConfig("dino_reg")


def _trajectory(t=12, seed=0):
    rng = np.random.default_rng(seed)
    yaws = np.cumsum(rng.uniform(-1.5, 1.5, t))  # wraps past +-pi several times
    steps = rng.normal(size=(t, 2))
    positions = np.cumsum(steps, axis=0)
    return positions, yaws


def test_wrap_angle_range():
    a = np.linspace(-20, 20, 1001)
    w = geometry.wrap_angle(a)
    assert w.min() >= -np.pi and w.max() < np.pi
    np.testing.assert_allclose(np.sin(w), np.sin(a), atol=1e-12)
    assert geometry.wrap_angle(np.pi) == pytest.approx(-np.pi)


def test_relative_pose_hand_example():
    # Facing +y at (1, 1): a goal at (1, 2) facing -x is 1 ahead, turned left by pi/2.
    a = geometry.relative_pose(np.array([1.0, 1.0]), np.pi / 2, np.array([1.0, 2.0]), np.pi)
    np.testing.assert_allclose(a, [1.0, 0.0, np.pi / 2], atol=1e-12)
    # A goal to the robot's left (world -x when facing +y) has dy > 0.
    b = geometry.relative_pose(np.array([1.0, 1.0]), np.pi / 2, np.array([0.0, 1.0]), np.pi / 2)
    np.testing.assert_allclose(b, [0.0, 1.0, 0.0], atol=1e-12)


def test_step_actions_telescope_to_the_direct_action():
    positions, yaws = _trajectory()
    steps = geometry.step_actions(positions, yaws)
    assert steps.shape == (11, 3)
    for i in range(len(yaws) - 1):
        for j in range(i + 1, len(yaws)):
            direct = geometry.relative_pose(positions[i], yaws[i], positions[j], yaws[j])
            composed = geometry.compose_steps(steps[i:j])
            np.testing.assert_allclose(composed[:2], direct[:2], atol=1e-9)
            assert abs(geometry.wrap_angle(composed[2] - direct[2])) < 1e-9
            assert -np.pi <= composed[2] < np.pi


def test_composition_is_associative_and_matches_accumulate():
    rng = np.random.default_rng(1)
    a, b, c = (np.concatenate([rng.normal(size=2), rng.uniform(-3, 3, 1)]) for _ in range(3))
    left = geometry.compose(geometry.compose(a, b), c)
    right = geometry.compose(a, geometry.compose(b, c))
    np.testing.assert_allclose(left, right, atol=1e-12)
    acc = geometry.accumulate_steps(np.stack([a, b, c]))
    np.testing.assert_allclose(acc[1], geometry.compose(a, b), atol=1e-12)
    np.testing.assert_allclose(acc[2], left, atol=1e-12)


def test_composition_commutes_with_a_uniform_translation_scale():
    # Why composing normalized actions is exact: (dx, dy) / 64 before or after composing.
    steps = geometry.step_actions(*_trajectory(seed=2))
    scaled = steps * np.array([1 / 64, 1 / 64, 1.0])
    np.testing.assert_allclose(
        geometry.compose_steps(scaled), geometry.compose_steps(steps) * np.array([1 / 64, 1 / 64, 1.0]), atol=1e-12
    )


def test_geometry_keeps_the_array_kind_and_works_under_jit():
    steps = geometry.step_actions(*_trajectory(seed=3)).astype(np.float32)
    assert isinstance(geometry.compose_steps(steps), np.ndarray)
    out = jax.jit(geometry.compose_steps)(jnp.asarray(steps))
    assert isinstance(out, jax.Array)
    np.testing.assert_allclose(out, geometry.compose_steps(steps), atol=1e-5)
    with pytest.raises(ValueError, match=r"\[\.\.\., k, 3\]"):
        geometry.compose_steps(steps[:, :2])


# A stub network whose output reveals what it was given. With the dino_reg sampler the prediction is
# exactly its output, so the rollout's context bookkeeping can be checked to the bit.
WEIGHTS = np.array([1.0, 10.0, 100.0, 1000.0], np.float32)


def _revealing_net(variables, x_t, t, y, x_cond, rel_t):
    mix = jnp.einsum("c,nc...->n...", variables["w"], x_cond)
    return mix * 1e-3 + y[:, :1, None] + rel_t[:, None, None]


def _context(seed=0, n=N):
    return jax.random.normal(jax.random.key(seed), (n, C, L, D))


def _numpy_rollout(context, actions, frames_per_step):
    ctx, frames = list(np.asarray(context).transpose(1, 0, 2, 3)), []
    for i in range(actions.shape[1]):
        mix = sum(w * f for w, f in zip(WEIGHTS, ctx))
        frame = mix * 1e-3 + np.asarray(actions)[:, i, :1, None] + frames_per_step / 128
        frames.append(frame)
        ctx = ctx[1:] + [frame]  # append the prediction, drop the oldest frame
    return np.stack(frames, axis=1)


def test_rollout_slides_the_context():
    context = _context()
    actions = jax.random.normal(jax.random.key(1), (N, 6, 3))
    variables = {"w": jnp.asarray(WEIGHTS)}
    out = rollout(_revealing_net, variables, jax.random.key(0), context, actions, 2, DINO_REG)
    assert out.shape == (N, 6, L, D)
    np.testing.assert_allclose(out, _numpy_rollout(context, actions, 2), rtol=1e-5)


def test_direct_prediction_composes_actions_and_sets_rel_t():
    def echo(variables, x_t, t, y, x_cond, rel_t):
        # Writes the action and rel_t it was given into its output [N, L=3, D=2].
        return jnp.concatenate([y, rel_t[:, None], jnp.zeros((y.shape[0], 2))], axis=1).reshape(x_t.shape)

    steps = jnp.asarray(np.stack([geometry.step_actions(*_trajectory(9, s)) for s in range(N)]), jnp.float32)
    out = predict_direct(echo, {}, jax.random.key(0), _context(), steps, 2, DINO_REG).reshape(N, -1)
    np.testing.assert_allclose(out[:, :3], geometry.compose_steps(np.asarray(steps)), atol=1e-5)
    np.testing.assert_allclose(out[:, 3], np.full(N, 8 * 2 / 128))
    assert float(rel_time(64)) == 0.5


def test_flow_rollout_uses_fold_in_keys_per_step():
    # The Euler rollout equals a Python loop of `predict` with key fold_in(key, i) and the slid context.
    context = _context()
    actions = jax.random.normal(jax.random.key(1), (N, 3, 3))
    variables = {"w": jnp.asarray(WEIGHTS)}

    def net(variables, x_t, t, y, x_cond, rel_t):
        return (x_t - _revealing_net(variables, x_t, t, y, x_cond, rel_t)) / t[:, None, None]

    sampler = SamplerConfig("euler", 5)
    key = jax.random.key(4)
    out = rollout(net, variables, key, context, actions, 1, sampler)
    ctx = context
    for i in range(3):
        frame = predict(net, variables, jax.random.fold_in(key, i), ctx, actions[:, i], rel_time(1), sampler)
        np.testing.assert_allclose(out[:, i], frame, rtol=1e-5, atol=1e-6)
        ctx = jnp.concatenate([ctx[:, 1:], frame[:, None]], axis=1)
    # Different steps draw different noise: the same stub from the same context differs across keys.
    assert not np.allclose(out[:, 0], predict(net, variables, key, context, actions[:, 0], rel_time(1), sampler))


def test_rollout_vmaps_over_candidates():
    m = 3
    context = _context()
    candidates = jax.random.normal(jax.random.key(2), (m, N, 4, 3))
    variables = {"w": jnp.asarray(WEIGHTS)}
    run = jax.vmap(lambda a: rollout(_revealing_net, variables, jax.random.key(0), context, a, 1, DINO_REG))
    out = run(candidates)
    assert out.shape == (m, N, 4, L, D)
    for j in range(m):
        np.testing.assert_allclose(out[j], _numpy_rollout(context, candidates[j], 1), rtol=1e-5)


def test_bad_shapes_name_the_argument():
    with pytest.raises(ValueError, match="actions"):
        rollout(_revealing_net, {"w": jnp.asarray(WEIGHTS)}, jax.random.key(0), _context(), jnp.zeros((N + 1, 2, 3)))
    with pytest.raises(ValueError, match="context"):
        predict(_revealing_net, {}, jax.random.key(0), jnp.zeros((N, L, D)), jnp.zeros((N, 3)), 0.1)


def test_rollout_with_the_tiny_world_model():
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict, init_world_model

    cfg = config_from_dict(load_config("tiny_cpu"), "tiny_cpu")
    model = CDiTDH(cfg)
    variables = init_world_model(cfg, jax.random.key(0))
    # Give the zero-initialized output layers weights so the prediction depends on the inputs.
    # (NumPy draws: per-leaf jax.random calls would compile one small program per leaf shape.)
    rng = np.random.default_rng(1)
    variables["params"] = jax.tree_util.tree_map(
        lambda p: p + 0.05 * rng.standard_normal(p.shape, np.float32), variables["params"]
    )
    context = jax.random.normal(jax.random.key(2), (N, cfg.context, cfg.tokens, cfg.in_dim))
    actions = jax.random.normal(jax.random.key(3), (N, 3, 3)) * 0.1
    sampler = SamplerConfig("euler", 4)
    out = rollout(model.apply, variables, jax.random.key(4), context, actions, 1, sampler)
    assert out.shape == (N, 3, cfg.tokens, cfg.in_dim) and bool(jnp.all(jnp.isfinite(out)))
    again = rollout(model.apply, variables, jax.random.key(4), context, actions, 1, sampler)
    np.testing.assert_array_equal(out, again)  # same key, same rollout
    # Each step's action matters: a different last action changes only the last frame.
    other = rollout(model.apply, variables, jax.random.key(4), context, actions.at[:, 2].add(0.5), 1, sampler)
    np.testing.assert_array_equal(other[:, :2], out[:, :2])
    assert not np.allclose(other[:, 2], out[:, 2])


@pytest.mark.slow
def test_full_size_49_step_prediction_compiles_ahead_of_time():
    # CDiT-B/2 + DDT head (configs/rae_nwm_b.py): lower and compile one 49-step Euler prediction
    # from abstract variables (nothing allocated), batch 1.
    from rae_nwm_jax.configs import load_config
    from rae_nwm_jax.model.world_model import CDiTDH, abstract_variables, config_from_dict

    cfg = config_from_dict(load_config("rae_nwm_b"), "rae_nwm_b")
    assert (cfg.tokens, cfg.in_dim, cfg.context) == (256, 768, 4)
    f32 = jnp.float32
    compiled = predict.lower(
        CDiTDH(cfg).apply,
        abstract_variables(cfg),
        jax.random.key(0),
        jax.ShapeDtypeStruct((1, cfg.context, cfg.tokens, cfg.in_dim), f32),
        jax.ShapeDtypeStruct((1, 3), f32),
        jax.ShapeDtypeStruct((1,), f32),
        SamplerConfig(),
    ).compile()
    assert compiled.out_info.shape == (1, cfg.tokens, cfg.in_dim)
