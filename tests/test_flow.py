"""Flow-matching path, time shift, time sampling and losses (Eq. 5, docs/protocol.md#flow-matching)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.flow import path

N, C, L, D = 4, 3, 6, 5


def _batch(seed=0, n=N):
    ks = jax.random.split(jax.random.key(seed), 4)
    return dict(
        x=jax.random.normal(ks[0], (n, L, D)),
        x_cond=jax.random.normal(ks[1], (n, C, L, D)),
        y=jax.random.normal(ks[2], (n, 3)),
        rel_t=jax.random.uniform(ks[3], (n,)),
    )


def test_path_endpoints_and_velocity_is_its_time_derivative():
    b = _batch()
    eps = jax.random.normal(jax.random.key(9), b["x"].shape)
    np.testing.assert_allclose(path.interpolate(b["x"], eps, jnp.zeros(N)), b["x"])
    np.testing.assert_allclose(path.interpolate(b["x"], eps, jnp.ones(N)), eps)
    t = jnp.array([0.1, 0.4, 0.7, 0.95])
    d_dt = jax.jvp(lambda tt: path.interpolate(b["x"], eps, tt), (t,), (jnp.ones(N),))[1]
    np.testing.assert_allclose(d_dt, path.target_velocity(b["x"], eps), atol=1e-6)


def test_shift_factor_and_shift_properties():
    assert path.shift_factor(256, 768) == pytest.approx(math.sqrt(48))
    assert path.shift_factor(256, 16) == pytest.approx(1.0)
    s = math.sqrt(48)
    u = jnp.linspace(0.0, 1.0, 101)
    t = path.shift_time(u, s)
    assert float(t[0]) == 0.0 and float(t[-1]) == pytest.approx(1.0)
    assert bool(jnp.all(jnp.diff(t) > 0)) and bool(jnp.all(t >= u))  # s > 1 pushes toward noise
    # The shifts form a group: shift by 1/s undoes shift by s; shift 1 is the identity.
    np.testing.assert_allclose(path.shift_time(t, 1 / s), u, atol=1e-6)
    np.testing.assert_allclose(path.shift_time(u, 1.0), u)


def test_uniform_time_sampling_matches_the_shifted_distribution():
    s, n = math.sqrt(48), 20000
    t = np.asarray(path.sample_time(jax.random.key(0), n, s, "uniform"))
    assert t.min() >= 0.0 and t.max() < float(path.shift_time(0.999, s))
    # P(t <= tau) = shift^-1(tau) / 0.999; compare the empirical CDF (KS-style, 4 sigma ~ 0.015).
    taus = np.linspace(0.05, 0.95, 19)
    cdf = np.asarray(path.shift_time(taus, 1 / s)) / 0.999
    emp = (t[None, :] <= taus[:, None]).mean(axis=1)
    assert np.abs(emp - cdf).max() < 0.015


def test_logit_normal_time_sampling_median():
    s, n = 2.0, 20000
    t = np.asarray(path.sample_time(jax.random.key(1), n, s, "logit_normal", loc=0.5, scale=1.0))
    # The median of sigmoid(N(0.5, 1)) is sigmoid(0.5); the shift is monotone so medians map.
    expected = float(path.shift_time(jax.nn.sigmoid(0.5), s))
    assert abs(np.median(t) - expected) < 0.01
    with pytest.raises(ValueError, match="logit_normal"):
        path.sample_time(jax.random.key(1), 3, s, "beta")


def test_logit_normal_time_sampling_is_truncated_like_the_authors():
    # Authors' transport.truncated_logitnormal_sample(low=0, high=0.999): with loc 6 about 18 % of
    # an untruncated draw would exceed 0.999; here none does and the CDF is the truncated one,
    # P(u <= x) = Phi((logit x - loc) / scale) / Phi((logit 0.999 - loc) / scale) (tolerance 0.015, n 20000).
    from scipy.special import logit, ndtr

    u = np.asarray(path.sample_time(jax.random.key(2), 20000, 1.0, "logit_normal", loc=6.0, scale=1.0))
    assert u.max() <= path.T_MAX and u.min() >= 0.0
    xs = np.array([0.99, 0.995, 0.998, 0.999])
    cdf = ndtr(logit(xs) - 6.0) / ndtr(logit(path.T_MAX) - 6.0)
    assert np.abs((u[None] <= xs[:, None]).mean(1) - cdf).max() < 0.015


def test_mse_is_mean_over_tokens_then_batch():
    b = _batch()
    pred = b["x"] * 0.5
    per_sample = ((np.asarray(pred) - np.asarray(b["x"])) ** 2).reshape(N, -1).mean(1)
    assert float(path.mse(pred, b["x"])) == pytest.approx(per_sample.mean(), rel=1e-6)


def test_flow_loss_is_zero_for_the_exact_velocity_of_a_point_mass():
    # Data = one fixed point x0: the true velocity is (x_t - x0) / t = eps - x0, so the loss is 0;
    # a zero predictor pays E||eps - x0||^2 = 1 + mean(x0^2).
    b = _batch(n=512)
    x0 = b["x"][:1]
    x = jnp.broadcast_to(x0, b["x"].shape)

    def exact(variables, x_t, t, y, x_cond, rel_t):
        return (x_t - x0) / t[:, None, None]

    def zero(variables, x_t, t, y, x_cond, rel_t):
        return jnp.zeros_like(x_t)

    args = (jax.random.key(3), x, b["x_cond"], b["y"], b["rel_t"])
    assert float(path.flow_matching_loss(exact, {}, *args)) < 1e-5
    expected = 1.0 + float(jnp.mean(x0**2))
    assert float(path.flow_matching_loss(zero, {}, *args)) == pytest.approx(expected, rel=0.02)


def test_flow_loss_passes_the_conditioning_through():
    b = _batch()
    seen = {}

    def spy(variables, x_t, t, y, x_cond, rel_t):
        seen.update(y=y, x_cond=x_cond, rel_t=rel_t, t=t)
        return jnp.zeros_like(x_t)

    path.flow_matching_loss(spy, {}, jax.random.key(0), **b, shift=3.0)
    for k in ("y", "x_cond", "rel_t"):
        np.testing.assert_array_equal(seen[k], b[k])
    assert seen["t"].shape == (N,)


def test_flow_loss_rejects_mismatched_shapes():
    b = _batch()
    with pytest.raises(ValueError, match="x_cond"):
        path.flow_matching_loss(None, {}, jax.random.key(0), b["x"], b["x_cond"][:, :, :3], b["y"], b["rel_t"])
    with pytest.raises(ValueError, match="actions y"):
        path.flow_matching_loss(None, {}, jax.random.key(0), b["x"], b["x_cond"], b["y"][:, :2], b["rel_t"])


def test_dino_reg_feeds_the_last_context_frame_at_t_one_and_regresses_the_target():
    b = _batch()

    def net(variables, x_t, t, y, x_cond, rel_t):
        # Equals 2 x_cond[:, -1] exactly iff x_t = x_cond[:, -1] and t = 1.
        return x_cond[:, -1] + x_t + (t - 1.0)[:, None, None]

    pred = path.dino_reg_predict(net, {}, b["x_cond"], b["y"], b["rel_t"])
    np.testing.assert_array_equal(pred, 2 * b["x_cond"][:, -1])
    loss = path.dino_reg_loss(net, {}, b["x"], b["x_cond"], b["y"], b["rel_t"])
    assert float(loss) == pytest.approx(float(jnp.mean((2 * b["x_cond"][:, -1] - b["x"]) ** 2)), rel=1e-6)


def _tiny_toy(n: int, overrides=()):
    """The tiny CDiT-DH (reference init) and ``n`` random contexts, actions and 1-frame horizons."""
    from rae_nwm_jax.configs import apply_overrides, load_config
    from rae_nwm_jax.model.world_model import CDiTDH, config_from_dict, init_world_model

    cfg = config_from_dict(apply_overrides(load_config("tiny_cpu"), list(overrides)), "tiny_cpu")
    ks = jax.random.split(jax.random.key(1), 2)
    x_cond = jax.random.normal(ks[0], (n, cfg.context, cfg.tokens, cfg.in_dim))
    y = jax.random.uniform(ks[1], (n, 3), minval=-1, maxval=1)
    return CDiTDH(cfg), init_world_model(cfg, jax.random.key(0)), x_cond, y, jnp.full((n,), 1 / 128)


@pytest.mark.slow  # compiles the tiny model's training step
def test_dino_reg_trains_the_real_network_below_the_constant_mean_predictor():
    """DINO-Reg on the tiny CDiT-DH (one block): the target depends on the context and the action,
    so a network whose only trained leaf is the final bias (what the zero fixed input gave: the
    per-channel token mean whatever the inputs) cannot go below the constant-mean predictor's MSE.
    60 Adam steps must go well below it (observed 0.004 vs 0.79) and train most parameter leaves."""
    import optax

    model, variables, x_cond, y, rel_t = _tiny_toy(16, ["model.depth=1"])
    x = 0.7 * x_cond[:, -1] + y[:, :1, None]  # the current frame, shifted by the action
    constant_mean = float(jnp.mean((x - x.mean(axis=0)) ** 2))
    opt = optax.adam(3e-3)

    def loss(params):
        return path.dino_reg_loss(model.apply, {**variables, "params": params}, x, x_cond, y, rel_t)

    @jax.jit
    def train(params):
        def step(carry, _):
            params, opt_state = carry
            value, grads = jax.value_and_grad(loss)(params)
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), value

        (trained, _), _ = jax.lax.scan(step, (params, opt.init(params)), None, length=60)
        return trained, loss(trained)

    trained, end = train(variables["params"])
    changed = [a for a, b in zip(jax.tree.leaves(trained), jax.tree.leaves(variables["params"]))
               if not np.array_equal(np.asarray(a), np.asarray(b))]
    print(f"DINO-Reg MSE {float(end):.3f} vs constant mean {constant_mean:.3f}; "
          f"{len(changed)} of {len(jax.tree.leaves(trained))} leaves trained")
    assert float(end) < 0.5 * constant_mean
    assert len(changed) > 0.5 * len(jax.tree.leaves(trained))


@pytest.mark.slow  # ~14 s, mostly compiling the tiny model's training step
def test_flow_loss_of_the_tiny_world_model_falls_on_a_toy_dataset():
    # Toy task: the future frame is the last context frame. Adam on Eq. 5 for 500 steps (one compiled
    # program) on the tiny CDiT-DH with one block; the loss is measured on 16 fixed noise/time draws
    # before and after.
    import optax

    model, variables, x_cond, y, rel_t = _tiny_toy(8, ["model.depth=1"])
    x = x_cond[:, -1]
    opt = optax.adam(3e-3)

    def loss(params, key):
        # shift 1: the tiny token grid would give s < 1, i.e. mostly near-clean, uninformative times.
        full = {**variables, "params": params}
        return path.flow_matching_loss(model.apply, full, key, x, x_cond, y, rel_t, shift=1.0)

    def eval_loss(params):
        return jnp.mean(jax.vmap(lambda k: loss(params, k))(jax.random.split(jax.random.key(7), 16)))

    @jax.jit
    def train(params):
        def step(carry, i):
            params, opt_state = carry
            value, grads = jax.value_and_grad(loss)(params, jax.random.fold_in(jax.random.key(2), i))
            updates, opt_state = opt.update(grads, opt_state, params)
            return (optax.apply_updates(params, updates), opt_state), value

        (trained, _), _ = jax.lax.scan(step, (params, opt.init(params)), jnp.arange(500))
        return eval_loss(params), eval_loss(trained)

    start, end = map(float, train(variables["params"]))
    print(f"flow-matching loss {start:.3f} -> {end:.3f}")
    # Zero-initialized output: v = 0 pays E||eps - x||^2 = 1 + E x^2 ~ 2 at the start.
    assert start == pytest.approx(2.0, rel=0.1)
    assert end < 0.4 * start  # observed 1.99 -> 0.57 (one block; two blocks gave 0.48)
