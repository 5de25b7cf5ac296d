"""Multi-object tracking: one `Tracker` interface, and ByteTrack (Zhang et al., ECCV 2022) behind it.

`ByteTracker` follows the reference implementation's BYTETracker.update step by step (ifzhang/ByteTrack,
yolox/tracker/byte_tracker.py); the places where it deliberately differs are marked "Deviation" below.
It is deterministic: no wall clock, no random numbers, no iteration over sets or dicts, and the ID
counter belongs to the instance (the reference keeps it on a class, shared by every tracker in the
process, so a second tracker or a rerun in the same process starts at another ID).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass
from typing import Protocol, runtime_checkable

import numpy as np
from scipy.optimize import linear_sum_assignment

from carpe.boxes import iou_matrix
from carpe.config import TrackerConfig
from carpe.errors import UsageError
from carpe.perception.kalman import KalmanFilterXYAH, xyah_to_xyxy, xyxy_to_xyah
from carpe.types import Detections, Tracks

# A tracked and a lost track overlapping by more than this IoU are the same person twice (reference: 0.15 cost).
DUPLICATE_IOU = 0.85


@runtime_checkable
class Tracker(Protocol):
    """What the pipeline needs of any multi-object tracker (ByteTrack here; others can follow)."""

    def update(self, detections: Detections) -> Tracks:
        """Associate one frame's detections; frames must come in order, one call per frame."""
        ...

    def reset(self) -> None:
        """Forget all tracks (e.g. at a new sequence)."""
        ...


class _State(enum.Enum):
    TRACKED = 1
    LOST = 2
    REMOVED = 3


@dataclass(eq=False)  # identity semantics: two tracks are never "equal" because their numbers are
class _Track:
    mean: np.ndarray  # (8,) Kalman state, xyah + velocities
    covariance: np.ndarray  # (8, 8)
    box: np.ndarray  # (4,) x1 y1 x2 y2 of the detection last matched
    score: float  # score of that detection
    start_frame: int
    frame: int  # last frame in which a detection was matched
    state: _State = _State.TRACKED
    track_id: int = 0  # 0 until confirmed (the reference's is_activated)

    def kalman_box(self) -> np.ndarray:
        return xyah_to_xyxy(self.mean[:4])


def linear_assignment(cost: np.ndarray, limit: float) -> tuple[list[tuple[int, int]], list[int], list[int]]:
    """Minimum-cost matching in which a pair is matched only when its cost is below `limit`.

    This is what the reference gets from lap.lapjv(extend_cost=True, cost_limit=limit): the matrix is
    extended so that leaving a row and a column unmatched costs limit / 2 each, hence a pair is worth
    matching exactly when its cost is under `limit`. Thresholding *after* an unconstrained assignment
    would differ: it can spend a row on a pair that is then rejected while a good pair existed.
    Returns (matches, unmatched rows, unmatched columns), each sorted ascending.
    """
    n, m = cost.shape
    if n == 0 or m == 0:
        return [], list(range(n)), list(range(m))
    # Pairs at or over the limit get a cost above it, so they are never chosen (ties are not left to the solver).
    gated = np.where(cost < limit, cost, limit + 1.0)
    extended = np.full((n + m, n + m), limit / 2.0)
    extended[n:, m:] = 0.0
    extended[:n, :m] = gated
    rows, cols = linear_sum_assignment(extended)
    matches = [(int(r), int(c)) for r, c in zip(rows, cols, strict=True) if r < n and c < m and cost[r, c] < limit]
    matched_rows = {r for r, _ in matches}
    matched_cols = {c for _, c in matches}
    return matches, [r for r in range(n) if r not in matched_rows], [c for c in range(m) if c not in matched_cols]


class ByteTracker:
    """ByteTrack: associate every detection box, high scores first, then low ones to the tracks left over."""

    def __init__(self, config: TrackerConfig, frame_rate: float = 30.0) -> None:
        if not frame_rate > 0:
            raise UsageError(f"ByteTracker: frame_rate must be positive, got {frame_rate}")
        self.config = config
        self.frame_rate = float(frame_rate)
        # The buffer is given in frames at 30 fps; the reference scales it to keep the same duration in seconds.
        self.max_time_lost = int(self.frame_rate / 30.0 * config.track_buffer_frames)
        self._kalman = KalmanFilterXYAH()
        self._next_id = 1  # kept across reset(): an ID is never reused within one tracker instance
        self.reset()

    def reset(self) -> None:
        self._frame = 0  # number of update() calls since reset; the reference's frame_id
        self._tracked: list[_Track] = []  # confirmed tracks and the new, unconfirmed ones
        self._lost: list[_Track] = []

    def update(self, detections: Detections) -> Tracks:
        self._frame += 1
        frame = self._frame
        cfg = self.config
        boxes = np.asarray(detections.boxes, dtype=np.float64)
        scores = np.asarray(detections.scores, dtype=np.float64)
        # Deviation: boxes without area (or not finite) are dropped; the reference would divide by a zero height.
        valid = np.all(np.isfinite(boxes), axis=1) & (boxes[:, 2] > boxes[:, 0]) & (boxes[:, 3] > boxes[:, 1])
        high = np.flatnonzero(valid & (scores > cfg.high_threshold))
        # Deviation: the reference takes low < score < high, silently dropping a score equal to the threshold.
        low = np.flatnonzero(valid & (scores > cfg.low_threshold) & (scores <= cfg.high_threshold))

        unconfirmed = [t for t in self._tracked if t.track_id == 0]
        pool = [t for t in self._tracked if t.track_id > 0] + self._lost
        self._predict(pool)
        activated: list[_Track] = []
        refound: list[_Track] = []

        # First association: high-score detections against confirmed and lost tracks.
        cost = self._cost(pool, boxes[high], scores[high], cfg.fuse_score)
        matches, unmatched_pool, unmatched_high = linear_assignment(cost, cfg.match_iou)
        for row, col in matches:
            track = pool[row]
            (activated if track.state is _State.TRACKED else refound).append(track)
            self._observe(track, boxes[high[col]], scores[high[col]], frame)

        # Second association: low-score detections (occluded, blurred people) against tracks that were
        # tracked until the last frame. Never against lost tracks, and low boxes never start a track:
        # that is what keeps the background clutter among low scores from becoming tracks.
        remaining = [pool[row] for row in unmatched_pool if pool[row].state is _State.TRACKED]
        cost = self._cost(remaining, boxes[low], scores[low], fuse=False)
        matches, unmatched_remaining, _ = linear_assignment(cost, cfg.second_match_iou)
        for row, col in matches:
            activated.append(remaining[row])
            self._observe(remaining[row], boxes[low[col]], scores[low[col]], frame)
        for row in unmatched_remaining:
            remaining[row].state = _State.LOST

        # New tracks from the last frame get one chance to be confirmed by a high-score detection. As in the
        # reference they are not predicted first: one frame old, their velocity is still zero anyway.
        left = high[unmatched_high]
        cost = self._cost(unconfirmed, boxes[left], scores[left], cfg.fuse_score)
        matches, unmatched_unconfirmed, unmatched_left = linear_assignment(cost, cfg.unconfirmed_match_iou)
        for row, col in matches:
            activated.append(unconfirmed[row])
            self._observe(unconfirmed[row], boxes[left[col]], scores[left[col]], frame)
        for row in unmatched_unconfirmed:
            unconfirmed[row].state = _State.REMOVED

        for col in unmatched_left:
            det = left[col]
            if scores[det] < cfg.new_track_threshold:
                continue
            mean, covariance = self._kalman.initiate(xyxy_to_xyah(boxes[det]))
            track = _Track(mean, covariance, boxes[det].copy(), float(scores[det]), frame, frame)
            if frame == 1:  # the first frame has nothing to confirm against: its tracks count at once
                self._confirm(track)
            activated.append(track)

        # Deviation: a lost track past the buffer leaves the pool now. In the reference it lingers one more
        # frame (removed_stracks is extended only after it is subtracted), and once revived it can never be
        # lost again (its id stays in removed_stracks); removed tracks are also not kept forever here.
        for track in self._lost:
            if frame - track.frame > self.max_time_lost:
                track.state = _State.REMOVED

        survivors = [t for t in self._tracked if t.state is _State.TRACKED]
        known = {id(t) for t in survivors}  # membership only, never iterated
        tracked = survivors + [t for t in activated if id(t) not in known] + refound
        lost = [t for t in self._lost if t.state is _State.LOST] + [remaining[r] for r in unmatched_remaining]
        self._tracked, self._lost = self._remove_duplicates(tracked, lost)

        # Every confirmed track in `tracked` was matched in this frame (the others became lost or removed).
        # Its box is the detection, not the Kalman estimate: crops for re-identification must show the
        # person as observed, and the filter lags or overshoots when a person turns or stops.
        out = [t for t in self._tracked if t.track_id > 0 and t.frame == frame]
        out.sort(key=lambda t: t.track_id)
        return Tracks(
            frame_index=detections.frame_index,
            ids=np.array([t.track_id for t in out], dtype=np.int64),
            boxes=np.array([t.box for t in out], dtype=np.float32).reshape(-1, 4),
            scores=np.array([t.score for t in out], dtype=np.float32),
        )

    def _predict(self, tracks: list[_Track]) -> None:
        if not tracks:
            return
        means = np.stack([t.mean for t in tracks])
        # A lost track keeps drifting at its last velocity, but its height stops changing (reference).
        lost = np.array([t.state is not _State.TRACKED for t in tracks])
        means[lost, 7] = 0.0
        means, covariances = self._kalman.predict(means, np.stack([t.covariance for t in tracks]))
        for track, mean, covariance in zip(tracks, means, covariances, strict=True):
            track.mean, track.covariance = mean, covariance

    def _cost(self, tracks: list[_Track], boxes: np.ndarray, scores: np.ndarray, fuse: bool) -> np.ndarray:
        """1 - IoU between the tracks' Kalman boxes and the detections; with `fuse`, 1 - IoU * score."""
        track_boxes = np.array([t.kalman_box() for t in tracks]).reshape(-1, 4)
        similarity = iou_matrix(track_boxes, boxes)
        if fuse:
            similarity = similarity * scores[None, :]
        return 1.0 - similarity

    def _observe(self, track: _Track, box: np.ndarray, score: float, frame: int) -> None:
        track.mean, track.covariance = self._kalman.update(track.mean, track.covariance, xyxy_to_xyah(box))
        track.box = box.copy()
        track.score = float(score)
        track.frame = frame
        track.state = _State.TRACKED
        if track.track_id == 0:
            self._confirm(track)

    def _confirm(self, track: _Track) -> None:
        # Deviation: the reference draws the ID when a track is created, so every unconfirmed one-frame track
        # burns one; here IDs are drawn on confirmation and the published IDs have no gaps.
        track.track_id = self._next_id
        self._next_id += 1

    @staticmethod
    def _remove_duplicates(tracked: list[_Track], lost: list[_Track]) -> tuple[list[_Track], list[_Track]]:
        """Of a tracked and a lost track on the same spot keep the one tracked longer (the tracked one on a tie)."""
        if not tracked or not lost:
            return tracked, lost
        iou = iou_matrix(np.array([t.kalman_box() for t in tracked]), np.array([t.kalman_box() for t in lost]))
        drop_tracked, drop_lost = np.zeros(len(tracked), bool), np.zeros(len(lost), bool)
        for p, q in zip(*np.nonzero(iou > DUPLICATE_IOU), strict=True):
            age_p = tracked[p].frame - tracked[p].start_frame
            age_q = lost[q].frame - lost[q].start_frame
            if age_p > age_q:
                drop_lost[q] = True
            else:
                drop_tracked[p] = True
        for track in [t for t, d in zip(tracked, drop_tracked, strict=True) if d]:
            track.state = _State.REMOVED
        for track in [t for t, d in zip(lost, drop_lost, strict=True) if d]:
            track.state = _State.REMOVED
        kept_tracked = [t for t, d in zip(tracked, drop_tracked, strict=True) if not d]
        kept_lost = [t for t, d in zip(lost, drop_lost, strict=True) if not d]
        return kept_tracked, kept_lost
