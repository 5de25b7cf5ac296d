"""YOLOX-nano detector: pure pre/post-processing on hand-computed values, then the real model on PETS."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.optimize import linear_sum_assignment

from carpe import models
from carpe.boxes import box_iou
from carpe.config import DetectorConfig
from carpe.perception.detector import YoloxDetector, decode, letterbox, make_grid, nms, postprocess
from carpe.types import Frame
from tests.conftest import PETS_DIR, PETS_GT, PETS_VIDEO

# Measured: recall 0.957 (111 of 116 gt boxes) on every 40th PETS frame, 0.910 over all 795 frames
# (default config: score 0.3, NMS 0.45). The floor leaves room for onnxruntime/OpenCV version drift.
RECALL_FLOOR = 0.90


# --- pure functions, hand-computed values ---------------------------------------------------------


def test_letterbox_scale_and_top_left_padding() -> None:
    image = np.empty((20, 40, 3), np.uint8)
    image[..., 0], image[..., 1], image[..., 2] = 1, 2, 3  # B, G, R
    blob, scale = letterbox(image, 16)
    assert scale == pytest.approx(0.4)  # min(16 / 20, 16 / 40)
    assert blob.shape == (1, 3, 16, 16) and blob.dtype == np.float32
    # 40 x 20 -> 16 x 8, pasted top-left; channel order stays BGR, values stay 0..255 (no mean/std).
    for channel, value in enumerate((1, 2, 3)):
        assert np.all(blob[0, channel, :8, :] == value)
    assert np.all(blob[0, :, 8:, :] == 114)


def test_letterbox_tall_image_pads_on_the_right() -> None:
    blob, scale = letterbox(np.zeros((100, 50, 3), np.uint8), 20)
    assert scale == pytest.approx(0.2)
    assert np.all(blob[0, :, :, :10] == 0) and np.all(blob[0, :, :, 10:] == 114)


def test_grid_is_row_major_per_stride() -> None:
    grid, stride = make_grid(64)  # 8x8 + 4x4 + 2x2 cells
    assert len(grid) == len(stride) == 84
    assert grid[0].tolist() == [0, 0] and grid[1].tolist() == [1, 0] and grid[8].tolist() == [0, 1]
    assert stride[63] == 8 and stride[64] == 16 and stride[80] == 32
    assert grid[83].tolist() == [1, 1]
    assert len(make_grid(416)[0]) == 3549  # the real model's output length


def _raw(points: dict[int, tuple[float, ...]], size: int = 64) -> np.ndarray:
    """Synthetic model output: zeros except the given rows (x, y, w, h, obj, cls0)."""
    raw = np.zeros((len(make_grid(size)[0]), 85), np.float32)
    for index, values in points.items():
        raw[index, : len(values)] = values
    return raw


def test_decode_hand_computed() -> None:
    # Row 9 = stride 8, cell (1, 1): centre ((0.5 + 1) * 8, (0.25 + 1) * 8) = (12, 10), w = e^ln2 * 8 = 16, h = 8.
    # Row 83 = stride 32, cell (1, 1): centre (32, 32), w = h = 32.
    raw = _raw({9: (0.5, 0.25, np.log(2), 0.0, 0.5, 0.8), 83: (0, 0, 0, 0, 1.0, 0.25)})
    raw[9, 6] = 0.99  # another class: must not count for the person score
    boxes, scores = decode(raw, 64)
    np.testing.assert_allclose(boxes[9], [4, 6, 20, 14], atol=1e-5)
    np.testing.assert_allclose(boxes[83], [16, 16, 48, 48], atol=1e-5)
    assert scores[9] == pytest.approx(0.4) and scores[83] == pytest.approx(0.25)
    assert np.count_nonzero(scores) == 2


def test_decode_rejects_wrong_grid() -> None:
    with pytest.raises(ValueError, match="points"):
        decode(np.zeros((100, 85), np.float32), 64)


def test_nms_suppresses_and_breaks_ties_by_index() -> None:
    boxes = np.array([[0, 0, 10, 10], [1, 0, 11, 10], [50, 50, 60, 60]], np.float32)
    assert box_iou(boxes[0], boxes[1:]) == pytest.approx([90 / 110, 0])
    assert nms(boxes, np.array([0.9, 0.8, 0.7], np.float32), 0.45).tolist() == [0, 2]
    assert nms(boxes, np.array([0.9, 0.8, 0.7], np.float32), 0.9).tolist() == [0, 1, 2]
    # Equal scores: the lower index wins, whatever order the boxes come in.
    same = np.array([[0, 0, 10, 10], [0, 0, 10, 10], [20, 0, 30, 10]], np.float32)
    assert nms(same, np.full(3, 0.5, np.float32), 0.45).tolist() == [0, 2]
    assert nms(same[[2, 1, 0]], np.full(3, 0.5, np.float32), 0.45).tolist() == [0, 1]
    assert nms(np.zeros((0, 4), np.float32), np.zeros(0, np.float32), 0.45).tolist() == []


def test_postprocess_scales_clips_and_filters() -> None:
    # Original 128 x 64 -> letterbox 64 x 32 (scale 0.5), rows 32..63 of the 64 x 64 input are padding.
    raw = _raw(
        {
            9: (0.5, 0.25, np.log(2), 0.0, 1.0, 0.9),  # (4, 6, 20, 14) -> (8, 12, 40, 28)
            83: (0, 0, 0, 0, 1.0, 0.8),  # (16, 16, 48, 48) -> (32, 32, 96, 96), clipped to y2 = 64
            49: (0, 0, 0, 0, 1.0, 0.7),  # stride 8 cell (1, 6): (8, 48, 16, 56) lies in the padding
            20: (0, 0, 0, 0, 1.0, 0.2),  # below the score threshold
        }
    )
    config = DetectorConfig(input_size=64, score_threshold=0.3)
    boxes, scores = postprocess(raw, 0.5, 128, 64, config)
    np.testing.assert_allclose(boxes, [[8, 12, 40, 28], [32, 32, 96, 64]], atol=1e-4)
    np.testing.assert_allclose(scores, [0.9, 0.8], atol=1e-6)
    assert boxes.dtype == np.float32 and scores.dtype == np.float32
    tall_only = DetectorConfig(input_size=64, score_threshold=0.3, min_box_height=20)
    boxes, _ = postprocess(raw, 0.5, 128, 64, tall_only)
    np.testing.assert_allclose(boxes, [[32, 32, 96, 64]], atol=1e-4)


# --- the real model on real frames ------------------------------------------------------------------


@pytest.fixture(scope="module")
def detector() -> YoloxDetector:
    try:
        models.resolve("yolox_nano_416x416")
    except models.ModelError as error:
        pytest.skip(f"YOLOX-nano model not available: {error}")
    return YoloxDetector(DetectorConfig(threads=2))


@pytest.fixture(scope="module")
def pets() -> tuple[dict[int, np.ndarray], np.ndarray]:
    """Every 40th PETS S2L1 frame (0-based index -> BGR image) and the gt rows (MOT, 1-based frames)."""
    video, gt_file = PETS_VIDEO, PETS_GT
    if not (video.is_file() and gt_file.is_file()):
        pytest.skip(f"PETS 2009 S2L1 not found under {PETS_DIR} (set CARPE_DATA to the shared data folder)")
    capture = cv2.VideoCapture(str(video))
    frames: dict[int, np.ndarray] = {}
    index = 0
    while True:
        ok, image = capture.read()
        if not ok:
            break
        if index % 40 == 0:
            frames[index] = image
        index += 1
    capture.release()
    assert index == 795, f"expected 795 frames in {video}, read {index}"
    return frames, np.loadtxt(gt_file, delimiter=",")


def test_recall_on_pets(detector: YoloxDetector, pets: tuple[dict[int, np.ndarray], np.ndarray]) -> None:
    frames, gt = pets
    matched = total = 0
    for index, image in frames.items():
        truth = gt[gt[:, 0] == index + 1][:, 2:6].copy()
        truth[:, 2:] += truth[:, :2]  # x, y, w, h -> x1 y1 x2 y2
        found = detector.detect(Frame(index, 0, image))
        assert found.frame_index == index
        assert np.all(found.boxes[:, :2] >= 0) and np.all(found.boxes[:, 2] <= image.shape[1])
        assert np.all(found.boxes[:, 3] <= image.shape[0]) and np.all(np.diff(found.scores) <= 0)
        total += len(truth)
        if len(truth) and len(found):
            iou = np.stack([box_iou(box, found.boxes) for box in truth])
            rows, cols = linear_sum_assignment(-iou)  # one detection per gt box
            matched += int(np.sum(iou[rows, cols] >= 0.5))
    assert total == 116
    assert matched / total >= RECALL_FLOOR, f"recall {matched}/{total} = {matched / total:.3f}"


def test_deterministic(detector: YoloxDetector, pets: tuple[dict[int, np.ndarray], np.ndarray]) -> None:
    frame = Frame(80, 0, pets[0][80])
    first, second = detector.detect(frame), detector.detect(frame)
    other = YoloxDetector(DetectorConfig(threads=2)).detect(frame)
    assert len(first) > 0
    for result in (second, other):
        assert np.array_equal(first.boxes, result.boxes) and np.array_equal(first.scores, result.scores)


def test_black_frame_has_no_detections(detector: YoloxDetector) -> None:
    found = detector.detect(Frame(0, 0, np.zeros((576, 768, 3), np.uint8)))
    assert len(found) == 0 and found.boxes.shape == (0, 4)


def test_a_detector_model_of_another_architecture_is_refused_in_one_line() -> None:
    """The store's NanoDet-m (six outputs, one per stride and head) is no YOLOX grid: refused when the detector is
    built, naming what it outputs, not with a shape error on the first frame."""
    try:
        models.resolve("nanodet_m_320")
    except models.ModelError as error:
        pytest.skip(f"NanoDet-m model not available: {error}")
    with pytest.raises(models.ModelError, match=r"outputs \[\[1, 1600, 80\].*YOLOX's raw grid.*1 x 2100 x"):
        YoloxDetector(DetectorConfig(model="nanodet_m_320", input_size=320))
