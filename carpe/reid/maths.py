"""The equations of CARPE-ID (Rollo et al.), as pure functions so they can be checked by hand."""

from __future__ import annotations

import math

import numpy as np


def statistical_distance(x: np.ndarray, mu: np.ndarray, sigma: np.ndarray, sigma_floor: float) -> float:
    """Eq. (1): d = sqrt( (1/D) * sum_i ((x_i - mu_i) / sigma_i)^2 ).

    Gap closed: sigma starts as a zero vector, so each sigma_i is floored at `sigma_floor` (> 0).
    """
    scale = np.maximum(sigma, sigma_floor)
    z = (x.astype(np.float64) - mu) / scale
    return float(math.sqrt(float(np.dot(z, z)) / len(z)))


def statistical_distances(xs: np.ndarray, mu: np.ndarray, sigma: np.ndarray, sigma_floor: float) -> np.ndarray:
    """Eq. (1) for every row of `xs` (N x D) at once."""
    scale = np.maximum(sigma, sigma_floor)
    z = (xs.astype(np.float64) - mu) / scale
    return np.sqrt(np.einsum("ij,ij->i", z, z) / xs.shape[1])


def alpha_damp(n: int, delta: float, alpha_max: float = 1.0) -> float:
    """Eq. (4): alpha = 2 / (N_damp + 1) with N_damp = N * Delta.

    Gap closed: for N * Delta < 1 the formula gives alpha > 1 (the new value would be over-weighted and
    the old one weighted negatively); alpha is clamped to `alpha_max` (1 = take the new value).
    """
    return min(alpha_max, 2.0 / (n * delta + 1.0))


def dema(previous, new, alpha: float):
    """Eq. (3): chi[k] = alpha * psi + (1 - alpha) * chi[k-1]; works on floats and arrays."""
    return alpha * new + (1.0 - alpha) * previous


def delta_features(distance: float) -> float:
    """Eq. (5): Delta_f = min(1, d / 2)."""
    return min(1.0, distance / 2.0)


def delta_threshold(distance: float, threshold: float) -> float:
    """Eq. (6): Delta_lambda = max(1, 2 d / lambda_d). A non-positive lambda_d gives the neutral 1."""
    if threshold <= 0.0 or not math.isfinite(threshold):
        return 1.0
    return max(1.0, 2.0 * distance / threshold)


def threshold(mu_d: float, spread_d: float, k: float = 2.0) -> float:
    """Eq. (2): lambda_d = mu_d + 2 sigma_d (k = 2 in the paper)."""
    return mu_d + k * spread_d
