"""ByteTracker: the Kalman filter by hand, association behaviours on synthetic boxes, and PETS09 ground truth."""

from __future__ import annotations

import time
from pathlib import Path

import numpy as np
import pytest

from carpe.boxes import iou_matrix
from carpe.config import TrackerConfig
from carpe.perception.kalman import KalmanFilterXYAH, xyah_to_xyxy, xyxy_to_xyah
from carpe.perception.tracker import ByteTracker, Tracker, linear_assignment
from carpe.types import Detections, Tracks
from tests.conftest import PETS_GT


def dets(frame: int, boxes: list[list[float]], scores: list[float] | float = 0.9) -> Detections:
    if not isinstance(scores, list):
        scores = [scores] * len(boxes)
    return Detections(frame, np.array(boxes, dtype=np.float32).reshape(-1, 4), np.array(scores, dtype=np.float32))


def box(x: float, y: float, w: float = 50.0, h: float = 100.0) -> list[float]:
    return [x, y, x + w, y + h]


def run(tracker: ByteTracker, frames: list[Detections]) -> list[Tracks]:
    return [tracker.update(d) for d in frames]


# --- Kalman filter -------------------------------------------------------------------------------------------


def test_kalman_initiate_predict_update_by_hand():
    kf = KalmanFilterXYAH()
    x, y, a, h = 10.0, 20.0, 0.5, 40.0
    mean, cov = kf.initiate(np.array([x, y, a, h]))
    # initiate: position std 2 * h / 20 = 4, velocity std 10 * h / 160 = 2.5; aspect 1e-2 and 1e-5.
    np.testing.assert_allclose(mean, [x, y, a, h, 0, 0, 0, 0])
    np.testing.assert_allclose(np.diag(cov), [16, 16, 1e-4, 16, 6.25, 6.25, 1e-10, 6.25], rtol=1e-12)
    assert np.count_nonzero(cov - np.diag(np.diag(cov))) == 0

    mean, cov = kf.predict(mean, cov)
    # F P F^T + Q, per coordinate a 2x2 block [[p + v, v], [v, v]] plus Q = diag((h/20)^2, (h/160)^2) = (4, 1/16).
    p_pos, p_cross, p_vel = 16 + 6.25 + 4, 6.25, 6.25 + 0.0625
    np.testing.assert_allclose(mean, [x, y, a, h, 0, 0, 0, 0])
    for i in (0, 1, 3):
        np.testing.assert_allclose(cov[[i, i, i + 4, i + 4], [i, i + 4, i, i + 4]], [p_pos, p_cross, p_cross, p_vel])
    np.testing.assert_allclose(cov[[2, 2, 6], [2, 6, 6]], [1e-4 + 1e-10 + 1e-4, 1e-10, 1e-10 + 1e-10], rtol=1e-9)

    z = np.array([12.0, 19.0, 0.5, 44.0])
    mean, cov = kf.update(mean, cov, z)
    # Innovation variance S = P_pos + R, R = (h/20)^2 = 4; gain (P_pos / S, P_cross / S) per coordinate.
    s = p_pos + 4.0
    k_pos, k_vel = p_pos / s, p_cross / s
    innovation = z - [x, y, a, h]
    np.testing.assert_allclose(mean[:4], [x, y, a, h] + k_pos * innovation, rtol=1e-12)
    np.testing.assert_allclose(mean[4:], k_vel * innovation, atol=1e-12)
    for i in (0, 1, 3):
        expected = [p_pos - p_pos * k_pos, p_cross - p_cross * k_pos, p_vel - p_cross * k_vel]
        np.testing.assert_allclose(cov[[i, i, i + 4], [i, i + 4, i + 4]], expected, rtol=1e-12)
    np.testing.assert_allclose(cov[0, 1], 0.0, atol=1e-12)  # coordinates stay uncorrelated

    # Next step: position moves by the velocity; the noise now scales with the corrected height.
    previous_mean, previous_cov = mean.copy(), cov.copy()
    mean, cov = kf.predict(mean, cov)
    np.testing.assert_allclose(mean[:4], previous_mean[:4] + previous_mean[4:], rtol=1e-12)
    h1 = previous_mean[3]
    np.testing.assert_allclose(
        cov[0, 0], previous_cov[0, 0] + 2 * previous_cov[0, 4] + previous_cov[4, 4] + (h1 / 20) ** 2, rtol=1e-12
    )
    np.testing.assert_allclose(cov[4, 4], previous_cov[4, 4] + (h1 / 160) ** 2, rtol=1e-12)


def test_kalman_batched_predict_matches_single():
    kf = KalmanFilterXYAH()
    states = [kf.initiate(np.array([10.0 * i, 5.0, 0.4, 30.0 + i])) for i in range(3)]
    means, covs = kf.predict(np.stack([m for m, _ in states]), np.stack([c for _, c in states]))
    for i, (m, c) in enumerate(states):
        single_mean, single_cov = kf.predict(m, c)
        np.testing.assert_allclose(means[i], single_mean)
        np.testing.assert_allclose(covs[i], single_cov)


def test_box_conversions_round_trip():
    b = np.array([10.0, 20.0, 40.0, 80.0])
    np.testing.assert_allclose(xyxy_to_xyah(b), [25.0, 50.0, 0.5, 60.0])
    np.testing.assert_allclose(xyah_to_xyxy(xyxy_to_xyah(b)), b)


# --- matching helpers ----------------------------------------------------------------------------------------


def test_iou_matrix():
    a = np.array([[0, 0, 10, 10], [0, 0, 0, 10]], dtype=float)  # the second box has no area
    b = np.array([[5, 0, 15, 10], [0, 0, 10, 10]], dtype=float)
    np.testing.assert_allclose(iou_matrix(a, b), [[50 / 150, 1.0], [0.0, 0.0]])
    assert iou_matrix(a, np.zeros((0, 4))).shape == (2, 0)


def test_linear_assignment_gates_inside_the_solver():
    # Unconstrained, (0,1) + (1,0) is cheapest (1.1), and thresholding afterwards would keep only (1,0).
    # With the cost limit inside the problem, matching (0,0) and leaving the rest is better (0.1 + 0.8).
    cost = np.array([[0.1, 0.9], [0.2, 2.0]])
    assert linear_assignment(cost, 0.8) == ([(0, 0)], [1], [1])
    assert linear_assignment(np.zeros((0, 3)), 0.8) == ([], [], [0, 1, 2])


# --- tracker behaviours --------------------------------------------------------------------------------------


def test_is_a_tracker():
    assert isinstance(ByteTracker(TrackerConfig()), Tracker)


def test_steady_box_keeps_one_id_and_reports_the_detection_box():
    tracker = ByteTracker(TrackerConfig())
    frames = [dets(i, [box(100 + 7 * i, 50 + 2 * i)]) for i in range(60)]
    for d, tracks in zip(frames, run(tracker, frames), strict=True):
        assert tracks.frame_index == d.frame_index
        assert tracks.ids.tolist() == [1]
        np.testing.assert_array_equal(tracks.boxes, d.boxes)  # the observation, not the Kalman estimate
        np.testing.assert_array_equal(tracks.scores, d.scores)


def test_two_crossing_boxes_keep_their_ids():
    tracker = ByteTracker(TrackerConfig())
    frames = []
    for i in range(40):
        frames.append(dets(i, [box(100 + 6 * i, 100), box(340 - 6 * i, 120)]))  # they meet around i = 20
    outputs = run(tracker, frames)
    for i, tracks in enumerate(outputs):
        assert tracks.ids.tolist() == [1, 2]
        # id 1 started as the left box moving right: it must stay with that box through the crossing.
        np.testing.assert_array_equal(tracks.box_of(1), np.float32(box(100 + 6 * i, 100)))
        np.testing.assert_array_equal(tracks.box_of(2), np.float32(box(340 - 6 * i, 120)))


def _gap_sequence(gap: int, before: int = 10, after: int = 5) -> list[Detections]:
    """One box moving right, absent for `gap` frames; the track must follow its predicted position."""
    frames = []
    for i in range(before + gap + after):
        present = i < before or i >= before + gap
        frames.append(dets(i, [box(100 + 4 * i, 80)] if present else []))
    return frames


def test_short_miss_is_reassociated_with_the_old_id():
    tracker = ByteTracker(TrackerConfig())
    outputs = run(tracker, _gap_sequence(gap=5))
    ids = [t.ids.tolist() for t in outputs]
    assert ids == [[1]] * 10 + [[]] * 5 + [[1]] * 5


def test_buffer_bounds_reassociation_and_scales_with_frame_rate():
    config = TrackerConfig(track_buffer_frames=10)
    assert ByteTracker(config, frame_rate=15.0).max_time_lost == 5
    max_lost = ByteTracker(config).max_time_lost
    assert max_lost == 10
    # Missed for exactly the buffer: still the old id.
    ids = [t.ids.tolist() for t in run(ByteTracker(config), _gap_sequence(gap=max_lost))]
    assert ids[-5:] == [[1]] * 5
    # One frame more: the old track is gone; the new one is confirmed on its second match, with a fresh id.
    ids = [t.ids.tolist() for t in run(ByteTracker(config), _gap_sequence(gap=max_lost + 1))]
    assert ids[-5:] == [[]] + [[2]] * 4


def test_new_tracks_need_a_second_match_and_spurious_boxes_burn_no_id():
    tracker = ByteTracker(TrackerConfig())
    a = box(100, 100)
    frames = [
        dets(0, [a]),
        dets(1, [a]),
        dets(2, [a, box(400, 100)]),  # appears once only: never confirmed
        dets(3, [a]),
        dets(4, [a, box(250, 300)]),  # a new person: unconfirmed on its first frame
        dets(5, [a, box(252, 300)]),
    ]
    ids = [t.ids.tolist() for t in run(tracker, frames)]
    assert ids == [[1], [1], [1], [1], [1], [1, 2]]


def test_first_frame_tracks_are_confirmed_at_once_in_detection_order():
    tracks = ByteTracker(TrackerConfig()).update(dets(7, [box(300, 0), box(0, 0), box(600, 0)]))
    assert tracks.ids.tolist() == [1, 2, 3]
    np.testing.assert_array_equal(tracks.box_of(2), np.float32(box(0, 0)))


def test_low_score_detections_continue_tracks_but_never_start_or_revive_them():
    config = TrackerConfig()
    low = 0.3
    assert config.low_threshold < low < config.high_threshold
    tracker = ByteTracker(config)
    frames = [dets(i, [box(100 + 3 * i, 100)], 0.9) for i in range(5)]
    frames += [dets(i, [box(100 + 3 * i, 100)], low) for i in range(5, 10)]
    outputs = run(tracker, frames)
    assert [t.ids.tolist() for t in outputs] == [[1]] * 10
    np.testing.assert_allclose(outputs[-1].scores, [low])

    # A score exactly at the high threshold counts as low (the reference would drop it altogether).
    tracker = ByteTracker(config)
    seq = [dets(0, [box(100, 100)]), dets(1, [box(101, 100)], config.high_threshold)]
    assert [t.ids.tolist() for t in run(tracker, seq)] == [[1], [1]]

    # Only low scores (or high scores under the new-track threshold): nothing is ever tracked.
    for score in (low, 0.55):
        tracker = ByteTracker(config)
        assert all(len(t) == 0 for t in run(tracker, [dets(i, [box(100, 100)], score) for i in range(10)]))

    # A lost track is re-found by high scores only (the second association looks at tracked tracks).
    tracker = ByteTracker(config)
    seq = [dets(i, [box(100, 100)], 0.9) for i in range(5)] + [dets(5, []), dets(6, [])]
    seq += [dets(7, [box(100, 100)], low), dets(8, [box(100, 100)], 0.9)]
    assert [t.ids.tolist() for t in run(tracker, seq)] == [[1]] * 5 + [[], [], [], [1]]


def test_empty_and_degenerate_detections():
    tracker = ByteTracker(TrackerConfig())
    empty = Detections(0, np.zeros((0, 4)), np.zeros(0))
    tracks = tracker.update(empty)
    assert len(tracks) == 0 and tracks.boxes.shape == (0, 4) and tracks.ids.dtype == np.int64
    # After an empty first frame new tracks need their second match, as in the reference.
    ids = [t.ids.tolist() for t in run(tracker, [dets(1, [box(10, 10)]), dets(2, [box(10, 10)]), dets(3, [])])]
    assert ids == [[], [1], []]
    # Boxes without area are ignored rather than poisoning the filter with a division by zero.
    tracks = ByteTracker(TrackerConfig()).update(dets(0, [[5, 5, 5, 50], [0, 0, 10, 0], box(10, 10)]))
    assert tracks.ids.tolist() == [1]


def _clutter_sequence(n_frames: int = 120) -> list[Detections]:
    """People walking with jitter, misses and low-score clutter; generated once from a fixed seed."""
    rng = np.random.default_rng(0)
    starts = rng.uniform(0, 500, size=(6, 2))
    velocities = rng.uniform(-4, 4, size=(6, 2))
    frames = []
    for i in range(n_frames):
        boxes, scores = [], []
        for p in range(6):
            if rng.random() < 0.1:
                continue  # missed
            x, y = starts[p] + velocities[p] * i + rng.normal(0, 1.5, 2)
            boxes.append(box(x, y, 40, 90))
            scores.append(float(rng.uniform(0.2, 0.95)))
        for _ in range(rng.integers(0, 3)):
            x, y = rng.uniform(0, 600, 2)
            boxes.append(box(x, y, 30, 60))
            scores.append(float(rng.uniform(0.1, 0.7)))
        frames.append(dets(i, boxes, scores))
    return frames


def test_deterministic_and_ids_never_reused():
    frames = _clutter_sequence()
    first, second = run(ByteTracker(TrackerConfig()), frames), run(ByteTracker(TrackerConfig()), frames)
    for a, b in zip(first, second, strict=True):
        np.testing.assert_array_equal(a.ids, b.ids)
        np.testing.assert_array_equal(a.boxes, b.boxes)
        np.testing.assert_array_equal(a.scores, b.scores)
    ids = np.concatenate([t.ids for t in first])
    assert ids.min() == 1 and len(np.unique(ids)) == ids.max()  # ids drawn on confirmation: no gaps

    # reset() forgets the tracks but not the counter: the same run again, with every id shifted.
    tracker = ByteTracker(TrackerConfig())
    run(tracker, frames)
    tracker.reset()
    again = run(tracker, frames)
    for a, b in zip(first, again, strict=True):
        np.testing.assert_array_equal(a.ids + ids.max(), b.ids)
        np.testing.assert_array_equal(a.boxes, b.boxes)


# --- PETS09-S2L1 ground truth --------------------------------------------------------------------------------


def _load_mot_gt(path: Path, drop_ignored: bool) -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """frame -> (ids, x1 y1 x2 y2 boxes); MOT convention: a row with column 7 == 0 is not evaluated."""
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    if drop_ignored:
        rows = rows[rows[:, 6] != 0]
    out = {}
    for frame in np.unique(rows[:, 0]).astype(int):
        r = rows[rows[:, 0] == frame]
        xyxy = np.concatenate([r[:, 2:4], r[:, 2:4] + r[:, 4:6]], axis=1)
        out[int(frame)] = (r[:, 1].astype(int), xyxy)
    return out


def _greedy_match(a: np.ndarray, b: np.ndarray, min_iou: float = 0.5) -> list[tuple[int, int]]:
    iou = iou_matrix(a, b)
    pairs = []
    while iou.size and iou.max() >= min_iou:
        i, j = np.unravel_index(np.argmax(iou), iou.shape)
        pairs.append((int(i), int(j)))
        iou[i, :] = -1.0
        iou[:, j] = -1.0
    return pairs


# Measured: with the evaluated rows only, gt persons 11 and 12 vanish for 71 and 98 frames (their rows are
# flagged 0 there) - far beyond the one-second buffer - and come back under new ids: 2 switches, both
# re-entries, none an association error. Fed every row, the same sequence has no switch at all.
@pytest.mark.skipif(not PETS_GT.exists(), reason=f"PETS09-S2L1 ground truth not found at {PETS_GT} (set CARPE_DATA)")
@pytest.mark.parametrize(("drop_ignored", "switch_bound"), [(True, 2), (False, 0)])
def test_pets09_ground_truth_boxes_give_almost_one_to_one_ids(drop_ignored: bool, switch_bound: int):
    gt = _load_mot_gt(PETS_GT, drop_ignored)
    fps = 7.0  # seqinfo.ini: frameRate=7, so the 30-frame buffer becomes 7 frames (one second, as designed)
    tracker = ByteTracker(TrackerConfig(), frame_rate=fps)
    last_track_of: dict[int, int] = {}
    switches = matched = total = starts = 0
    previous_ids: set[int] = set()
    elapsed = 0.0
    for frame in range(1, max(gt) + 1):
        gt_ids, gt_boxes = gt.get(frame, (np.zeros(0, int), np.zeros((0, 4))))
        detections = Detections(frame, gt_boxes, np.full(len(gt_boxes), 0.9))
        start = time.perf_counter()
        tracks = tracker.update(detections)
        elapsed += time.perf_counter() - start
        # Published boxes are observations: each one is one of this frame's detection boxes.
        for b in tracks.boxes:
            assert np.any(np.all(detections.boxes == b, axis=1))
        total += len(gt_ids)
        if frame > 1:
            starts += sum(1 for g in gt_ids.tolist() if g not in previous_ids)
        previous_ids = set(gt_ids.tolist())
        for g, t in _greedy_match(gt_boxes, tracks.boxes):
            matched += 1
            gt_id, track_id = int(gt_ids[g]), int(tracks.ids[t])
            if last_track_of.get(gt_id, track_id) != track_id:
                switches += 1
            last_track_of[gt_id] = track_id
    ms_per_frame = 1000.0 * elapsed / max(gt)
    print(f"PETS09-S2L1 gt (drop_ignored={drop_ignored}): {switches} id switches, {matched}/{total} gt boxes tracked,")
    print(f"  {starts} (re)appearances after frame 1, {ms_per_frame:.3f} ms/frame")
    # The only boxes not tracked are the first frame of each (re)appearance: a new track waits for its second match.
    assert total - matched <= starts
    assert switches <= switch_bound
