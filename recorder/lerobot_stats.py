"""LeRobot 0.4.4's per-episode statistics (meta/stats.json, the episodes' `stats/...` columns), in numpy alone.

Copied from lerobot.datasets.compute_stats (Apache-2.0, the HuggingFace team), which cannot be imported without
torch (it imports lerobot.datasets.utils). The arithmetic is lerobot's, operation for operation, so that a dataset
written without lerobot holds the same numbers as one written through it (tests/test_lerobot.py compares them).
What lerobot does that looks wrong is kept too, since a copy must give lerobot's values:
- a uint8 camera's mean of squares is taken in uint8 (`batch ** 2` wraps at 256), so its `std` is not the pixels';
- a feature with a NaN gets NaN for every statistic but `count`;
- `count` is the number of frames for a numeric feature and for an image feature (the sampled frames), but the
  number of pixels per channel for a video feature (lerobot's streaming encoder counts those).

- numeric_stats: a numeric feature's column (compute_episode_stats, numeric branch).
- image_stats: an image feature's frames, sampled (sample_indices) and downsized (downsample) as lerobot samples
  the PNG files it wrote (compute_episode_stats, image branch).
- VideoStats: a video feature's frames, every one, one at a time, as lerobot's streaming encoder counts them
  (video_utils._CameraEncoderThread, then LeRobotDataset.save_episode's normalisation).
"""

from __future__ import annotations

import warnings

import numpy as np

QUANTILES = (0.01, 0.10, 0.50, 0.90, 0.99)  # compute_stats.DEFAULT_QUANTILES
QUANTILE_KEYS = tuple(f"q{int(q * 100):02d}" for q in QUANTILES)  # q01 q10 q50 q90 q99
_BINS = 5000  # RunningQuantileStats' num_quantile_bins


class RunningQuantileStats:
    """Per-column min, max, mean, std and histogram quantiles of batches of rows (compute_stats.RunningQuantileStats,
    unchanged but for its docstrings)."""

    def __init__(self) -> None:
        self._count = 0
        self._mean = None
        self._mean_of_squares = None
        self._min = None
        self._max = None
        self._histograms = None
        self._bin_edges = None

    def update(self, batch: np.ndarray) -> None:
        batch = batch.reshape(-1, batch.shape[-1])
        num_elements, vector_length = batch.shape
        if self._count == 0:
            self._mean = np.mean(batch, axis=0)
            self._mean_of_squares = np.mean(batch**2, axis=0)
            self._min = np.min(batch, axis=0)
            self._max = np.max(batch, axis=0)
            self._histograms = [np.zeros(_BINS) for _ in range(vector_length)]
            self._bin_edges = [
                np.linspace(self._min[i] - 1e-10, self._max[i] + 1e-10, _BINS + 1) for i in range(vector_length)
            ]
        else:
            if vector_length != self._mean.size:
                raise ValueError("The length of new vectors does not match the initialized vector length.")
            new_max = np.max(batch, axis=0)
            new_min = np.min(batch, axis=0)
            max_changed = np.any(new_max > self._max)
            min_changed = np.any(new_min < self._min)
            self._max = np.maximum(self._max, new_max)
            self._min = np.minimum(self._min, new_min)
            if max_changed or min_changed:
                self._adjust_histograms()
        self._count += num_elements
        batch_mean = np.mean(batch, axis=0)
        batch_mean_of_squares = np.mean(batch**2, axis=0)
        self._mean += (batch_mean - self._mean) * (num_elements / self._count)
        self._mean_of_squares += (batch_mean_of_squares - self._mean_of_squares) * (num_elements / self._count)
        with warnings.catch_warnings():  # np.histogram of a bool column: "Converting input from bool to uint8"
            warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
            for i in range(batch.shape[1]):
                hist, _ = np.histogram(batch[:, i], bins=self._bin_edges[i])
                self._histograms[i] += hist

    def get_statistics(self) -> dict[str, np.ndarray]:
        if self._count < 2:
            raise ValueError("Cannot compute statistics for less than 2 vectors.")
        variance = self._mean_of_squares - self._mean**2
        stats = {
            "min": self._min.copy(),
            "max": self._max.copy(),
            "mean": self._mean.copy(),
            "std": np.sqrt(np.maximum(0, variance)),
            "count": np.array([self._count]),
        }
        target_counts = [q * self._count for q in QUANTILES]
        for key, target_count in zip(QUANTILE_KEYS, target_counts, strict=True):
            stats[key] = np.array(
                [
                    _single_quantile(hist, edges, target_count)
                    for hist, edges in zip(self._histograms, self._bin_edges, strict=True)
                ]
            )
        return stats

    def _adjust_histograms(self) -> None:
        for i in range(len(self._histograms)):
            old_edges = self._bin_edges[i]
            old_hist = self._histograms[i]
            padding = (self._max[i] - self._min[i]) * 1e-10
            new_edges = np.linspace(self._min[i] - padding, self._max[i] + padding, _BINS + 1)
            old_centers = (old_edges[:-1] + old_edges[1:]) / 2
            new_hist = np.zeros(_BINS)
            for old_center, count in zip(old_centers, old_hist, strict=False):
                if count > 0:
                    bin_idx = np.searchsorted(new_edges, old_center) - 1
                    bin_idx = max(0, min(bin_idx, _BINS - 1))
                    new_hist[bin_idx] += count
            self._histograms[i] = new_hist
            self._bin_edges[i] = new_edges


def _single_quantile(hist: np.ndarray, edges: np.ndarray, target_count: float) -> float:
    cumsum = np.cumsum(hist)
    idx = np.searchsorted(cumsum, target_count)
    if idx == 0:
        return edges[0]
    if idx >= len(cumsum):
        return edges[-1]
    count_before = cumsum[idx - 1]
    count_in_bin = cumsum[idx] - count_before
    if count_in_bin == 0:
        return edges[idx]
    fraction = (target_count - count_before) / count_in_bin
    return edges[idx] + fraction * (edges[idx + 1] - edges[idx])


def _rows_stats(rows: np.ndarray, count: int) -> dict[str, np.ndarray]:
    """get_feature_stats on rows already laid out one sample per row, `count` the samples they stand for."""
    if rows.shape[0] < 2:  # _compute_basic_stats: no histogram, the quantiles set to the mean
        stats = {
            "min": np.min(rows, axis=0),
            "max": np.max(rows, axis=0),
            "mean": np.mean(rows, axis=0),
            "std": np.std(rows, axis=0),
            "count": np.array([count]),
        }
        stats.update({key: stats["mean"].copy() for key in QUANTILE_KEYS})
        return stats
    running = RunningQuantileStats()
    running.update(rows)
    stats = running.get_statistics()
    stats["count"] = np.array([count])
    return stats


def numeric_stats(column: np.ndarray) -> dict[str, np.ndarray]:
    """A numeric feature's statistics from its column: (frames,) for a shape-(1,) feature (each statistic of shape
    (1,)), (frames, n) for a vector (each of shape (n,))."""
    rows = column.reshape(-1, 1) if column.ndim == 1 else column
    return _rows_stats(rows, column.shape[0])  # lerobot's keepdims reshape leaves both shapes as they are


def sample_indices(frames: int) -> list[int]:
    """The frames whose images lerobot reads for an image feature's statistics: about frames ** 0.75 of them (at
    least 100, or all when fewer; at most 10,000), evenly spaced (compute_stats.sample_indices)."""
    samples = max(min(100, frames), min(int(frames**0.75), 10_000))
    return np.round(np.linspace(0, frames - 1, samples)).astype(int).tolist()


def downsample(image_chw: np.ndarray) -> np.ndarray:
    """A C x H x W image strided to about 150 pixels on its longer side, when that is 300 or more
    (compute_stats.auto_downsample_height_width)."""
    _, height, width = image_chw.shape
    if max(width, height) < 300:
        return image_chw
    step = int(width / 150) if width > height else int(height / 150)
    return image_chw[:, ::step, ::step]


def _camera_normalised(stats: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """Per-channel statistics of 0-255 pixels as lerobot stores them: shape (C, 1, 1), divided by 255."""
    return {key: value if key == "count" else value.reshape(-1, 1, 1) / 255.0 for key, value in stats.items()}


def image_stats(sampled_chw: np.ndarray) -> dict[str, np.ndarray]:
    """An image feature's statistics from its sampled, downsized frames: (samples, C, h, w) uint8."""
    samples, channels = sampled_chw.shape[:2]
    rows = sampled_chw.transpose(0, 2, 3, 1).reshape(-1, channels)
    return _camera_normalised(_rows_stats(rows, samples))


class VideoStats:
    """A video feature's statistics, fed every frame (H x W x C uint8) in order; None for fewer than 2 frames."""

    def __init__(self) -> None:
        self._running = RunningQuantileStats()
        self.frames = 0

    def update(self, frame_hwc: np.ndarray) -> None:
        small = downsample(frame_hwc.transpose(2, 0, 1))
        self._running.update(small.transpose(1, 2, 0).reshape(-1, small.shape[0]))
        self.frames += 1

    def result(self) -> dict[str, np.ndarray] | None:
        return _camera_normalised(self._running.get_statistics()) if self.frames >= 2 else None
