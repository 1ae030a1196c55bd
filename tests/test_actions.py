"""Actions (docs/protocol.md#actions) against poses worked out by hand."""

import jax.numpy as jnp
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from rae_nwm_jax.data import actions

SPACING = 0.5


def test_goal_ahead_of_a_robot_facing_north():
    # Robot at (1, 2) facing +y (yaw pi/2); goal 3 m further north, 1 m east, facing east (yaw 0).
    # In the robot's frame (forward = +x, left = +y): 3 m forward, 1 m to the right -> (3, -1) m,
    # = (6, -2) waypoints at 0.5 m, normalized by 64 -> (6/64, -2/64); heading change -pi/2.
    pos = np.array([[1.0, 2.0], [2.0, 5.0]])
    yaw = np.array([np.pi / 2, 0.0])
    a = actions.goal_actions(pos, yaw, 0, [1], SPACING)
    np.testing.assert_allclose(a[0], [6 / 64, -2 / 64, -np.pi / 2], atol=1e-6)


def test_past_goal_and_yaw_wraparound():
    # Robot at the origin facing yaw 3.0 (almost west); a goal at yaw -3.0 differs by +0.283 rad
    # (through pi), not -6.0. The goal 2 m east is 2 m *behind* a west-facing robot: x ~ -2 m.
    pos = np.array([[2.0, 0.0], [0.0, 0.0]])
    yaw = np.array([-3.0, 3.0])
    a = actions.goal_actions(pos, yaw, 1, [0], 1.0)
    want_xy = np.array([2 * np.cos(3.0), -2 * np.sin(3.0)])  # rotate (2, 0) by -3.0
    np.testing.assert_allclose(a[0, :2] * 64, want_xy, atol=1e-5)
    np.testing.assert_allclose(a[0, 2], 2 * np.pi - 6.0, atol=1e-6)


def test_yaw_wrap_range_is_half_open():
    # A heading change of exactly +pi is reported as -pi: the range is [-pi, pi).
    pos = np.zeros((2, 2))
    a = actions.goal_actions(pos, np.array([0.0, np.pi]), 0, [1], 1.0)
    assert a[0, 2] == pytest.approx(-np.pi)


def test_normalization_is_the_reference_min_max():
    x = np.array([[-64.0, 64.0], [0.0, 32.0]])
    np.testing.assert_allclose(actions.normalize_xy(x), [[-1, 1], [0, 0.5]])
    np.testing.assert_allclose(actions.unnormalize_xy(actions.normalize_xy(x)), x)


def test_rel_time():
    np.testing.assert_allclose(actions.rel_time([4, 64, -8]), [4 / 128, 0.5, -8 / 128])


def test_square_path_deltas_by_hand():
    # Drive 1 m east, turn left, 1 m north, turn left: each step is 1 m forward then +pi/2 in its own
    # frame; direct action from start to end: (1, 1) m, heading +pi (wrapped to -pi).
    pos = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0]])
    yaw = np.array([0.0, np.pi / 2, np.pi])
    d = actions.step_deltas(pos, yaw, 1.0)
    np.testing.assert_allclose(d * [64, 64, 1], [[1, 0, np.pi / 2], [1, 0, np.pi / 2]], atol=1e-9)
    direct = actions.compose_deltas(d)
    np.testing.assert_allclose(direct * [64, 64, 1], [1, 1, -np.pi], atol=1e-9)


def _random_path(seed, k):
    rng = np.random.default_rng(seed)
    yaw = np.cumsum(rng.uniform(-2.5, 2.5, k + 1)) + 10.0  # many wrap-arounds
    pos = np.cumsum(rng.normal(0, 0.4, (k + 1, 2)), axis=0)
    return pos, yaw


@settings(max_examples=30, deadline=None)
@given(st.integers(0, 10_000), st.integers(1, 20))
def test_deltas_telescope_to_the_direct_action(seed, k):
    pos, yaw = _random_path(seed, k)
    direct = actions.goal_actions(pos, yaw, 0, [k], 0.3)[0]
    composed = actions.compose_deltas(actions.step_deltas(pos, yaw, 0.3))
    np.testing.assert_allclose(composed[:2], direct[:2], atol=1e-5)
    # Compare headings on the circle (both wrapped, but +-pi may land either side).
    assert abs(np.angle(np.exp(1j * (composed[2] - direct[2])))) < 1e-5
    # Every prefix also matches: accumulate_deltas gives each intermediate waypoint's relative pose.
    acc = actions.accumulate_deltas(actions.step_deltas(pos, yaw, 0.3))
    want = actions.goal_actions(pos, yaw, 0, np.arange(1, k + 1), 0.3)
    np.testing.assert_allclose(acc[:, :2], want[:, :2], atol=1e-5)


def test_inverse_recovers_metric_pose_and_runs_in_jax():
    pos, yaw = _random_path(3, 6)
    a = actions.goal_actions(pos, yaw, 2, [6], 0.25)[0]
    metric = actions.action_to_metric(a, 0.25)
    # Back to world: p_goal = p_t + R(yaw_t) @ dxy.
    c, s = np.cos(yaw[2]), np.sin(yaw[2])
    np.testing.assert_allclose(pos[2] + np.array([[c, -s], [s, c]]) @ metric[:2], pos[6], atol=1e-5)
    d = actions.step_deltas(pos, yaw, 0.25)
    np.testing.assert_allclose(np.asarray(actions.compose_deltas(jnp.asarray(d))),
                               actions.compose_deltas(d), atol=1e-5)
