"""Person detection with YOLOX-nano (Ge et al., 2021), Megvii's ONNX release, on onnxruntime CPU.

The ONNX file outputs YOLOX's raw prediction grid (1 x 3549 x 85): per anchor point raw x, y, w, h, then
objectness and 80 class probabilities. Inspected on PETS frames, objectness and class columns are
already sigmoided (all in [0, 1]; YOLOX's head applies the sigmoid before export) while x, y, w, h are
raw (negative values, exp/offset still to apply), so only the box part is decoded here.

Letterboxing, decoding and NMS are pure module-level functions so that they can be unit-tested on
hand-computed values without the model.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from carpe import models
from carpe.boxes import box_iou
from carpe.config import DetectorConfig
from carpe.errors import ModelError
from carpe.perception.onnx import cpu_session
from carpe.types import Detections, Frame

STRIDES: tuple[int, ...] = (8, 16, 32)
PAD_VALUE = 114  # YOLOX's letterbox grey
PERSON = 0  # COCO class index


def letterbox(image: np.ndarray, size: int) -> tuple[np.ndarray, float]:
    """YOLOX preprocessing: resize keeping aspect ratio so the image fits `size` x `size`, paste it
    top-left aligned on a grey (114) canvas, HWC BGR uint8 -> 1 x 3 x size x size float32 0..255.

    Returns the blob and the scale r (letterbox pixels = original pixels * r).
    """
    height, width = image.shape[:2]
    scale = min(size / height, size / width)
    # int() truncation as in YOLOX's `preproc`, so the pixels match what the model was evaluated with.
    new_w, new_h = max(1, int(width * scale)), max(1, int(height * scale))
    canvas = np.full((size, size, 3), PAD_VALUE, dtype=np.uint8)
    canvas[:new_h, :new_w] = cv2.resize(image, (new_w, new_h), interpolation=cv2.INTER_LINEAR)
    blob = np.ascontiguousarray(canvas.transpose(2, 0, 1)[None], dtype=np.float32)
    return blob, scale


def make_grid(size: int, strides: tuple[int, ...] = STRIDES) -> tuple[np.ndarray, np.ndarray]:
    """Anchor-point grid of YOLOX: for each stride the cells (x, y) in row-major order (y outer).

    Returns grid (A x 2, float32, cell coordinates) and the stride of each point (A, float32).
    """
    grids, steps = [], []
    for stride in strides:
        cells = size // stride
        ys, xs = np.meshgrid(np.arange(cells), np.arange(cells), indexing="ij")
        grids.append(np.stack((xs, ys), axis=-1).reshape(-1, 2))
        steps.append(np.full(cells * cells, stride))
    return np.concatenate(grids).astype(np.float32), np.concatenate(steps).astype(np.float32)


def decode(raw: np.ndarray, size: int, strides: tuple[int, ...] = STRIDES) -> tuple[np.ndarray, np.ndarray]:
    """Decode the raw grid (A x (5 + classes), obj/cls already sigmoided) into person boxes x1 y1 x2 y2
    in letterbox pixels and person scores = objectness * P(person)."""
    grid, stride = make_grid(size, strides)
    if raw.shape[0] != len(grid):
        raise ValueError(
            f"YOLOX output has {raw.shape[0]} points, a {size}px input with strides {strides} gives {len(grid)}"
        )
    raw = raw.astype(np.float32, copy=False)
    centre = (raw[:, :2] + grid) * stride[:, None]
    half = np.exp(raw[:, 2:4]) * stride[:, None] / 2
    boxes = np.concatenate((centre - half, centre + half), axis=1)
    scores = raw[:, 4] * raw[:, 5 + PERSON]
    return boxes, scores


def nms(boxes: np.ndarray, scores: np.ndarray, iou_threshold: float) -> np.ndarray:
    """Greedy NMS. Indices of the kept boxes, best score first; equal scores keep index order (stable
    sort), so the result never depends on the sort implementation. A box is suppressed when its IoU
    with a kept box exceeds `iou_threshold` (YOLOX's `ovr <= nms_thr` keeps)."""
    order = np.argsort(-scores, kind="stable")
    keep: list[int] = []
    while order.size:
        best = int(order[0])
        keep.append(best)
        rest = order[1:]
        order = rest[box_iou(boxes[best], boxes[rest]) <= iou_threshold]
    return np.asarray(keep, dtype=np.int64)


def postprocess(
    raw: np.ndarray, scale: float, width: int, height: int, config: DetectorConfig
) -> tuple[np.ndarray, np.ndarray]:
    """Raw grid -> person boxes in original pixels (clipped, filtered) and their scores, best first."""
    boxes, scores = decode(raw, config.input_size)
    passed = np.flatnonzero(scores >= config.score_threshold)
    boxes, scores = boxes[passed], scores[passed]
    kept = nms(boxes, scores, config.nms_iou)
    boxes, scores = boxes[kept] / scale, scores[kept]
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, width)
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, height)
    box_w, box_h = boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1]
    # Boxes lying wholly in the padding clip to zero area: they are no detections.
    good = (box_w > 0) & (box_h > 0) & (box_h >= config.min_box_height)
    return boxes[good].astype(np.float32), scores[good].astype(np.float32)


class YoloxDetector:
    """YOLOX-nano person detector. Deterministic: fixed threads, sequential execution, CPU provider only."""

    def __init__(self, config: DetectorConfig, model_path: Path | None = None):
        self.config = config
        self.model_path = Path(model_path) if model_path is not None else models.resolve(config.model)
        self.session = cpu_session(self.model_path, config.threads)
        model_input = self.session.get_inputs()[0]
        self.input_name = model_input.name
        expected = [1, 3, config.input_size, config.input_size]
        if list(model_input.shape) != expected:
            raise ModelError(f"{self.model_path}: input shape {model_input.shape}, config expects {expected}")
        # the decoder reads YOLOX's one raw grid: refused here, in one line, rather than on the first frame
        outputs = [list(o.shape) for o in self.session.get_outputs()]
        points = len(make_grid(config.input_size)[0])
        if len(outputs) != 1 or len(outputs[0]) != 3 or outputs[0][1] != points or not outputs[0][2] >= 6:
            raise ModelError(
                f"{self.model_path}: outputs {outputs}, but the detector decodes YOLOX's raw grid, one output of 1 x "
                f"{points} x (5 + classes) at a {config.input_size}px input: detector.model must be a YOLOX export"
            )

    def detect(self, frame: Frame) -> Detections:
        blob, scale = letterbox(frame.image, self.config.input_size)
        raw = self.session.run(None, {self.input_name: blob})[0][0]
        boxes, scores = postprocess(raw, scale, frame.width, frame.height, self.config)
        return Detections(frame.index, boxes, scores)
