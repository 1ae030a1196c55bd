"""Frechet distance on Gaussians with closed-form answers."""

import numpy as np
import pytest
import scipy.linalg
from scipy.stats import special_ortho_group

from rae_nwm_jax.eval.frechet import frechet_distance, frechet_distance_from_features, gaussian_stats


def test_one_dimensional():
    # d^2 = (m1 - m2)^2 + (s1 - s2)^2 for N(m, s^2).
    d = frechet_distance(np.array([1.0]), np.array([[4.0]]), np.array([-2.0]), np.array([[9.0]]))
    np.testing.assert_allclose(d, 9.0 + 1.0, rtol=1e-12)


def test_diagonal_covariances():
    rng = np.random.default_rng(0)
    a, b = rng.uniform(0.1, 3.0, size=(2, 6))
    mu1, mu2 = rng.normal(size=(2, 6))
    want = np.sum((mu1 - mu2) ** 2) + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
    np.testing.assert_allclose(frechet_distance(mu1, np.diag(a), mu2, np.diag(b)), want, rtol=1e-10)


def test_commuting_covariances_in_a_rotated_basis():
    # S1 = Q diag(a) Q^T, S2 = Q diag(b) Q^T commute: d^2 = |dmu|^2 + sum (sqrt a - sqrt b)^2.
    q = special_ortho_group.rvs(8, random_state=1)
    rng = np.random.default_rng(1)
    a, b = rng.uniform(0.05, 2.0, size=(2, 8))
    s1, s2 = q @ np.diag(a) @ q.T, q @ np.diag(b) @ q.T
    want = 1.0 + np.sum((np.sqrt(a) - np.sqrt(b)) ** 2)
    np.testing.assert_allclose(frechet_distance(np.zeros(8), s1, np.eye(8)[0], s2), want, rtol=1e-9)


def test_general_case_vs_scipy_sqrtm_and_symmetry():
    # Non-commuting covariances: compare with tr(sqrtm(S1 S2)) from scipy; tolerance 1e-8 relative.
    rng = np.random.default_rng(2)
    x, y = rng.normal(size=(2, 5, 5))
    s1, s2 = x @ x.T + 0.1 * np.eye(5), y @ y.T + 0.1 * np.eye(5)
    mu1, mu2 = rng.normal(size=(2, 5))
    ref = np.sum((mu1 - mu2) ** 2) + np.trace(s1 + s2) - 2 * np.trace(scipy.linalg.sqrtm(s1 @ s2)).real
    d = frechet_distance(mu1, s1, mu2, s2)
    np.testing.assert_allclose(d, ref, rtol=1e-8)
    np.testing.assert_allclose(frechet_distance(mu2, s2, mu1, s1), d, rtol=1e-8)


def test_singular_covariance_is_stable():
    # Rank-deficient covariances (fewer samples than features, as with small FID sets).
    rng = np.random.default_rng(3)
    f = rng.normal(size=(4, 10))
    mu, s = gaussian_stats(f)
    assert np.linalg.matrix_rank(s) < 10
    np.testing.assert_allclose(frechet_distance(mu, s, mu, s), 0.0, atol=1e-6)
    # Same spread, shifted: only the mean term remains.
    np.testing.assert_allclose(frechet_distance_from_features(f, f + 2.0), 4.0 * 10, rtol=1e-7)


def test_from_features_equals_gaussian_stats():
    rng = np.random.default_rng(4)
    f1, f2 = rng.normal(size=(300, 3)), rng.normal(size=(200, 3)) * 2.0 + 1.0
    mu1, s1 = gaussian_stats(f1)
    np.testing.assert_allclose(s1, np.cov(f1.T), rtol=1e-12)
    np.testing.assert_allclose(frechet_distance_from_features(f1, f2),
                               frechet_distance(mu1, s1, *gaussian_stats(f2)), rtol=1e-12)


def test_shape_errors():
    with pytest.raises(ValueError, match="covariances"):
        frechet_distance(np.zeros(3), np.eye(2), np.zeros(3), np.eye(3))
    with pytest.raises(ValueError, match="N >= 2"):
        gaussian_stats(np.zeros((1, 4)))
