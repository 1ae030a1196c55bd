"""Frechet distance between Gaussians, the core of FID (issue 7 item 3).

``d^2 = |mu1 - mu2|^2 + tr(S1) + tr(S2) - 2 tr((S1 S2)^{1/2})``. The trace term is computed as
``tr((S1^{1/2} S2 S1^{1/2})^{1/2})`` (same eigenvalues as ``S1 S2``, but symmetric PSD), so both
square roots are real eigendecompositions in float64 with round-off negatives clipped to 0;
no complex ``sqrtm`` and no ad-hoc diagonal offsets. Host-side numpy: it runs once per evaluation.
"""

from __future__ import annotations

import numpy as np

from rae_nwm_jax.errors import InvalidInputError


def _psd_sqrt(s: np.ndarray) -> np.ndarray:
    """Symmetric square root of a symmetric PSD matrix ``[F, F]``."""
    w, v = np.linalg.eigh((s + s.T) / 2)
    return (v * np.sqrt(np.clip(w, 0.0, None))) @ v.T


def frechet_distance(mu1, sigma1, mu2, sigma2) -> float:
    """Squared Frechet (2-Wasserstein) distance between ``N(mu1, sigma1)`` and ``N(mu2, sigma2)``.

    Args:
      mu1, mu2: means ``[F]``; sigma1, sigma2: covariances ``[F, F]`` (symmetric PSD).
    Returns:
      the distance as FID reports it (the squared metric), >= 0.
    """
    mu1, mu2 = np.asarray(mu1, np.float64), np.asarray(mu2, np.float64)
    s1, s2 = np.asarray(sigma1, np.float64), np.asarray(sigma2, np.float64)
    f = mu1.shape[0]
    if mu1.shape != (f,) or mu2.shape != (f,) or s1.shape != (f, f) or s2.shape != (f, f):
        raise InvalidInputError(f"frechet_distance: expected means [F] and covariances [F, F], got "
                         f"{mu1.shape}, {s1.shape}, {mu2.shape}, {s2.shape}")
    r1 = _psd_sqrt(s1)
    m = r1 @ s2 @ r1
    tr_covmean = np.sum(np.sqrt(np.clip(np.linalg.eigvalsh((m + m.T) / 2), 0.0, None)))
    d = np.sum((mu1 - mu2) ** 2) + np.trace(s1) + np.trace(s2) - 2.0 * tr_covmean
    return float(max(d, 0.0))


def gaussian_stats(features) -> tuple[np.ndarray, np.ndarray]:
    """Mean ``[F]`` and unbiased covariance ``[F, F]`` of ``features [N, F]`` (N >= 2)."""
    x = np.asarray(features, np.float64)
    if x.ndim != 2 or x.shape[0] < 2:
        raise InvalidInputError(f"gaussian_stats: expected features [N >= 2, F], got {x.shape}")
    return x.mean(axis=0), np.cov(x, rowvar=False).reshape(x.shape[1], x.shape[1])


def frechet_distance_from_features(feats1, feats2) -> float:
    """Frechet distance between the Gaussians fitted to two feature sets ``[N1, F]``, ``[N2, F]``."""
    return frechet_distance(*gaussian_stats(feats1), *gaussian_stats(feats2))
