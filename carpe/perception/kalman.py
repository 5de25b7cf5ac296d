"""Constant-velocity Kalman filter on boxes in xyah form, as in SORT / DeepSORT / ByteTrack.

State: (x, y, a, h, vx, vy, va, vh) with (x, y) the box centre, a = width / height, h the height.
Noise is scaled by the box height (the reference's "std weights" 1/20 and 1/160) so that a large,
near person is allowed to move more pixels per frame than a small, far one. The aspect ratio gets a
fixed small noise instead: people keep their shape much better than their size.
"""

from __future__ import annotations

import numpy as np
import scipy.linalg

STD_WEIGHT_POSITION = 1.0 / 20.0
STD_WEIGHT_VELOCITY = 1.0 / 160.0
_NDIM = 4


class KalmanFilterXYAH:
    """The reference ByteTrack filter (dt = 1 frame). Arrays are float64; `predict` also takes batches."""

    def __init__(
        self, std_weight_position: float = STD_WEIGHT_POSITION, std_weight_velocity: float = STD_WEIGHT_VELOCITY
    ) -> None:
        self.std_weight_position = std_weight_position
        self.std_weight_velocity = std_weight_velocity
        self.motion_mat = np.eye(2 * _NDIM)
        self.motion_mat[:_NDIM, _NDIM:] = np.eye(_NDIM)  # position += velocity * 1 frame
        self.update_mat = np.eye(_NDIM, 2 * _NDIM)  # we observe the position part only

    def initiate(self, measurement: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Mean and covariance of a new track from one xyah measurement (velocity unknown, hence wide)."""
        measurement = np.asarray(measurement, dtype=np.float64)
        mean = np.concatenate([measurement, np.zeros(_NDIM)])
        h = measurement[3]
        pos, vel = 2.0 * self.std_weight_position * h, 10.0 * self.std_weight_velocity * h
        std = np.array([pos, pos, 1e-2, pos, vel, vel, 1e-5, vel])
        return mean, np.diag(np.square(std))

    def predict(self, mean: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """One step ahead. `mean` is (8,) or (N, 8), `covariance` (8, 8) or (N, 8, 8)."""
        h = mean[..., 3]
        ones = np.ones_like(h)
        pos, vel = self.std_weight_position * h, self.std_weight_velocity * h
        std = np.stack([pos, pos, 1e-2 * ones, pos, vel, vel, 1e-5 * ones, vel], axis=-1)
        # Process noise uses the height *before* the step, as the reference does.
        motion_cov = np.square(std)[..., :, None] * np.eye(2 * _NDIM)
        new_mean = mean @ self.motion_mat.T
        new_covariance = self.motion_mat @ covariance @ self.motion_mat.T + motion_cov
        return new_mean, new_covariance

    def project(self, mean: np.ndarray, covariance: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The state's distribution in measurement space, measurement noise included."""
        h = mean[3]
        pos = self.std_weight_position * h
        innovation_cov = np.diag(np.square([pos, pos, 1e-1, pos]))
        projected_mean = self.update_mat @ mean
        projected_cov = self.update_mat @ covariance @ self.update_mat.T + innovation_cov
        return projected_mean, projected_cov

    def update(
        self, mean: np.ndarray, covariance: np.ndarray, measurement: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray]:
        """Correct one (8,) state with one xyah measurement."""
        projected_mean, projected_cov = self.project(mean, covariance)
        # The innovation covariance is symmetric positive definite: solve with Cholesky, never invert.
        chol = scipy.linalg.cho_factor(projected_cov, lower=True, check_finite=False)
        gain = scipy.linalg.cho_solve(chol, (covariance @ self.update_mat.T).T, check_finite=False).T
        innovation = np.asarray(measurement, dtype=np.float64) - projected_mean
        new_mean = mean + gain @ innovation
        new_covariance = covariance - gain @ projected_cov @ gain.T
        return new_mean, new_covariance


def xyxy_to_xyah(box: np.ndarray) -> np.ndarray:
    """x1 y1 x2 y2 -> centre x, centre y, width / height, height."""
    x1, y1, x2, y2 = (float(v) for v in box)
    w, h = x2 - x1, y2 - y1
    return np.array([x1 + w / 2.0, y1 + h / 2.0, w / h, h])


def xyah_to_xyxy(xyah: np.ndarray) -> np.ndarray:
    """The inverse of `xyxy_to_xyah`; takes (4,) or (N, 4) (extra state columns are ignored)."""
    xyah = np.asarray(xyah, dtype=np.float64)
    x, y, a, h = xyah[..., 0], xyah[..., 1], xyah[..., 2], xyah[..., 3]
    w = a * h
    return np.stack([x - w / 2.0, y - h / 2.0, x + w / 2.0, y + h / 2.0], axis=-1)
