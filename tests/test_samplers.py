"""Samplers against analytic ODE solutions (docs/protocol.md#sampling)."""

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from rae_nwm_jax.flow.samplers import SamplerConfig, euler_sample, heun_sample, sample, time_grid

SHIFT = math.sqrt(48.0)


def _x1(shape=(2, 4, 3), seed=0):
    return jax.random.normal(jax.random.key(seed), shape)


def test_reference_grid_has_50_points_from_1_to_shifted_0_001():
    grid = np.asarray(time_grid(49, SHIFT))
    assert grid.shape == (50,)
    assert grid[0] == 1.0
    # shift(0.001) = s*0.001 / (1 + (s-1)*0.001) ~ 0.0069: no final jump to 0.
    assert grid[-1] == pytest.approx(SHIFT * 1e-3 / (1 + (SHIFT - 1) * 1e-3), rel=1e-4)
    assert 0.0068 < grid[-1] < 0.0070
    assert np.all(np.diff(grid) < 0)
    # Float64 recomputation of t_i = shift(1 - 0.999 i / 49).
    u = 1 - 0.999 * np.arange(50) / 49
    np.testing.assert_allclose(grid, SHIFT * u / (1 + (SHIFT - 1) * u), rtol=1e-5)


def test_config_counts_evaluations_and_rejects_bad_values():
    assert SamplerConfig().num_evaluations == 49
    assert SamplerConfig("heun", 10).num_evaluations == 20
    assert SamplerConfig("dino_reg").num_evaluations == 1
    with pytest.raises(ValueError, match="method"):
        SamplerConfig("rk4")
    with pytest.raises(ValueError, match="num_steps"):
        SamplerConfig("euler", 0)


def test_euler_makes_49_velocity_evaluations_at_the_grid_times():
    seen = []

    def velocity(x, t):
        jax.debug.callback(lambda tt: seen.append(float(tt[0])), t)
        return jnp.zeros_like(x)

    jax.block_until_ready(sample(velocity, _x1(), SamplerConfig(shift=SHIFT)))
    jax.effects_barrier()
    grid = np.asarray(time_grid(49, SHIFT))
    assert len(seen) == 49
    np.testing.assert_allclose(seen, grid[:-1], rtol=1e-6)  # never evaluated at the last point


def test_euler_is_exact_for_a_constant_field():
    # dx/dt = c  =>  x(t_end) = x1 + (t_end - 1) c; Euler is exact for this field.
    x1, c = _x1(), _x1(seed=1)
    grid = time_grid(49, SHIFT)
    out = euler_sample(lambda x, t: jnp.broadcast_to(c, x.shape), x1, grid)
    np.testing.assert_allclose(out, x1 + (grid[-1] - 1.0) * c, atol=1e-5)


def test_euler_follows_the_straight_path_of_a_point_mass():
    # For data = x0, the flow velocity is v(x, t) = (x - x0) / t, whose solution is the straight path
    # x(t) = x0 + t (x1 - x0); Euler steps along it exactly.
    x1, x0 = _x1(), _x1(seed=1)
    grid = time_grid(49, SHIFT)
    out = sample(lambda x, t: (x - x0) / t[:, None, None], x1, SamplerConfig(shift=SHIFT))
    np.testing.assert_allclose(out, x0 + grid[-1] * (x1 - x0), atol=1e-5)


def test_heun_is_exact_for_a_field_linear_in_t():
    # dx/dt = a + b t: the trapezoid rule is exact, Euler is not.
    x1, a, b = _x1(), 0.3, -1.7
    grid = time_grid(49, SHIFT)
    exact = x1 + a * (grid[-1] - 1.0) + 0.5 * b * (grid[-1] ** 2 - 1.0)

    def velocity(x, t):
        return jnp.broadcast_to((a + b * t)[:, None, None], x.shape)

    np.testing.assert_allclose(heun_sample(velocity, x1, grid), exact, atol=1e-5)
    assert np.abs(np.asarray(euler_sample(velocity, x1, grid) - exact)).max() > 1e-3


def _nonlinear_error(method, steps):
    """Max error on dx/dt = cos(t) x, solved by x(t) = x1 exp(sin t - sin 1) (float64 reference)."""
    x1, grid = _x1(), time_grid(steps, SHIFT)
    exact = np.asarray(x1, np.float64) * np.exp(np.sin(float(grid[-1])) - np.sin(1.0))
    out = method(lambda x, t: jnp.cos(t)[:, None, None] * x, x1, grid)
    return float(np.abs(np.asarray(out, np.float64) - exact).max())


def test_heun_reaches_the_analytic_answer_with_fewer_evaluations_than_euler():
    # Error vs evaluations (Euler: S evals, Heun: 2S) on the shifted grid.
    euler = {s: _nonlinear_error(euler_sample, s) for s in (50, 100, 200, 4000)}
    heun = {s: _nonlinear_error(heun_sample, s) for s in (50, 100, 1000)}
    print("euler evals->err", euler, "heun evals->err", {2 * s: e for s, e in heun.items()})
    # Convergence orders: halving h halves Euler's error and quarters Heun's.
    assert 1.8 < euler[50] / euler[100] < 2.2 and 1.8 < euler[100] / euler[200] < 2.2
    assert 3.5 < heun[50] / heun[100] < 4.5
    # Heun with 2000 evaluations is within 1e-5; Euler with twice as many is still 10x further.
    assert heun[1000] < 1e-5
    assert euler[4000] > 1e-4
    # At equal cost (200 evaluations) Heun is already far closer.
    assert heun[100] < euler[200] / 10


def test_sampler_jits_with_variables_as_arguments():
    # The velocity closure is built inside jit from the variables argument: new values, no retrace.
    cfg = SamplerConfig("heun", 100, SHIFT)

    @jax.jit
    def run(variables, x1):
        return sample(lambda x, t: variables["a"] * x, x1, cfg)

    x1 = _x1()
    grid = time_grid(100, SHIFT)
    for a in (0.5, -1.0):
        # dx/dt = a x: x(t_end) = x1 exp(a (t_end - 1)); Heun error ~ h^2.
        exact = x1 * jnp.exp(a * (grid[-1] - 1.0))
        np.testing.assert_allclose(run({"a": jnp.float32(a)}, x1), exact, rtol=1e-3)
    assert run._cache_size() == 1


def test_dino_reg_config_has_no_ode():
    with pytest.raises(ValueError, match="dino_reg"):
        sample(lambda x, t: x, _x1(), SamplerConfig("dino_reg"))


def _interior_error(method, steps, t0=0.9, t1=0.1):
    """Max error on dx/dt = cos(t) x over a uniform grid from t0 to t1 (float64 reference)."""
    x1, grid = _x1(), jnp.linspace(t0, t1, steps + 1)
    exact = np.asarray(x1, np.float64) * np.exp(np.sin(t1) - np.sin(t0))
    out = method(lambda x, t: jnp.cos(t)[:, None, None] * x, x1, grid)
    return float(np.abs(np.asarray(out, np.float64) - exact).max())


@pytest.mark.parametrize("name", ["ab2", "dpm2m"])
def test_multistep_solvers_are_second_order_at_one_evaluation_per_step(name):
    """AB2 and DPM-Solver++(2M) on dx/dt = cos(t) x (float64 reference), one evaluation per step:
    on a uniform grid inside (0, 1) the error at least quarters when the step halves (order >= 2,
    like Heun at half its cost; DPM does better on this field) and is below a third of Euler's at
    equal evaluations. On the reference grid AB2 keeps
    its order; DPM's steps in lambda = log((1 - t) / t) do not shrink near t = 1 and at the shifted
    end point t ~ 0.007 (its last step is first order), so there it is only checked to converge."""
    from rae_nwm_jax.flow.samplers import SAMPLERS

    method = SAMPLERS[name]
    err = {s: _interior_error(method, s) for s in (10, 20, 40)}
    print(name, "interior steps->err", err)
    assert err[10] / err[20] > 3.3 and err[20] / err[40] > 3.3  # at least second order
    assert err[10] < _interior_error(euler_sample, 10) / 3
    ref = {s: _nonlinear_error(method, s) for s in (25, 50, 100)}
    print(name, "reference-grid steps->err", ref)
    if name == "ab2":
        assert 3.3 < ref[25] / ref[50] < 4.7 and 3.3 < ref[50] / ref[100] < 4.7
    assert ref[25] > ref[50] > ref[100] and ref[25] < _nonlinear_error(euler_sample, 25)
    assert SamplerConfig(name, 8).num_evaluations == 8


def test_dpm2m_is_exact_for_a_constant_data_prediction_and_starts_as_euler():
    """With the velocity of a point mass (D(x, t) = x0 for every x, t), the exponential integrator
    lands on x0's path exactly at any step count; its first step equals Euler's."""
    from rae_nwm_jax.flow.samplers import dpm2m_sample

    x1, x0 = _x1(), _x1(seed=2)

    def velocity(x, t):  # v = (x - x0) / t, i.e. D = x - t v = x0
        return (x - x0) / t[:, None, None]

    for steps in (1, 3, 8):
        grid = time_grid(steps, SHIFT)
        t_end = float(grid[-1])
        np.testing.assert_allclose(dpm2m_sample(velocity, x1, grid), (1 - t_end) * x0 + t_end * x1, atol=1e-5)
    one = time_grid(1, SHIFT)
    np.testing.assert_allclose(dpm2m_sample(velocity, x1, one), euler_sample(velocity, x1, one), atol=1e-6)
