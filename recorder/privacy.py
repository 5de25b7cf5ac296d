"""Faces blurred in what a session shows (the recorded images, a live view), never in what the pipeline decides from.

`record.blur_faces`: "bystanders" blurs every face but the target's, "all" every face, "none" nothing (no
`FaceBlur` is built). The frame loop's images are never touched: `FaceBlur.image_of(result)` returns a blurred
copy, on the recorder's writer thread (and a live view's), so neither the camera loop nor a decision sees it.

Which faces: those of the privacy detector, a YuNet of its own, run on every frame whatever `faces.*` says. The
pipeline's own face boxes (`FrameResult.faces`) are not reused: they exist only on the frames face recognition ran
on (`faces.every_n_frames`, none at all with faces off), above `faces.score_threshold` and `faces.min_face_size`,
and only the frontal ones (profiles are not embedded), so privacy would depend on the fusion settings.

Whose face is the target's ("bystanders"): see `target_face` and `target_known`. When in doubt, the face is blurred.

How strongly: see BLUR_MARGIN and BLUR_SIGMA (measured on the two-person Hamilton clip, README "Privacy"). The
blurred image is searched again and what is found is blurred too (MAX_SEARCHES): blurring a face changes YuNet's
scores around it, and faces it had not found, or had merged with another, come up.
"""

from __future__ import annotations

import threading
import weakref
from collections import OrderedDict
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from carpe.config import FaceConfig, RecordConfig
from carpe.errors import UsageError
from carpe.perception.faces import YuNetFaceDetector
from carpe.pipeline import FrameResult
from carpe.types import Decision

BLUR_MODES = ("bystanders", "all")  # record.blur_faces values that blur ("none" builds no FaceBlur)

# The privacy detector: the registry's YuNet at a lower score threshold than face fusion's 0.7 and no minimum size
# (a missed face is a leak, a spurious blur costs nothing). On the Hamilton clip, detections between 0.3 and 0.7
# include dim audience faces; below 0.3 they are mostly hands, parts of faces already found and dark background.
PRIVACY_DETECTOR_MODEL = FaceConfig().detector_model
PRIVACY_SCORE_THRESHOLD = 0.3
PRIVACY_MIN_FACE_SIZE = 0
PRIVACY_FACES = FaceConfig(
    detector_model=PRIVACY_DETECTOR_MODEL, score_threshold=PRIVACY_SCORE_THRESHOLD, min_face_size=PRIVACY_MIN_FACE_SIZE
)
# One OpenCV thread: the detector runs beside the frame loop (on the writer's thread), which keeps the other core.
PRIVACY_THREADS = 1

# The blurred region is the face box grown by BLUR_MARGIN of its width and height on each side (YuNet's box runs from
# the brows to the chin; dlib's landmark square is 1.1 x its width and lower), low-passed with a Gaussian whose sigma
# is BLUR_SIGMA of the region's longer side: the region becomes a smooth blob of its colours. On the clip (every
# second frame, all faces blurred, JPEG q90; benchmarks/privacy_strength.py), nothing YuNet finds on a blurred face
# scores 0.3 from sigma 0.15 at this margin, and 0.25 leaves it at most 0.12 there (at a margin of 0.25, sigma 0.25
# leaves 0.15 and sigma 0.1 0.75).
BLUR_MARGIN = 0.4
BLUR_SIGMA = 0.25
# The Gaussian runs on the region shrunk to this many pixels on its longer side, then scaled back: the same
# low-pass at any face size, for a fraction of a millisecond (a 500-pixel kernel on a close-up takes ~170 ms).
BLUR_GRID = 16
MAX_SEARCHES = 3  # YuNet runs on one frame at most: the source image, then the blurred one while it shows faces

# The target's face (see target_face).
IN_BOX = 0.8  # share of a face's area inside the target's box for it to be a face in that box
CLEAR_NEAREST = 1.5  # another face in the box at less than this times the nearest one's distance: in doubt
SAME_FACE = 0.5  # share of the smaller box inside the larger for two detections to be one face (YuNet also
# fires on a mouth or an eye region of a large face)

_MEMO_PLANS = 256  # frames whose blurred boxes are remembered (a few bytes each): a consumer lagging behind
# another by up to a recorder queue (record.queue_frames, 64) does not run YuNet on the frame again
_MEMO_IMAGES = 4  # frames whose blurred image is remembered (an image each)


def inside_share(boxes: np.ndarray, box) -> np.ndarray:
    """The share of each box's area (N x 4, x1 y1 x2 y2) that lies inside `box`; 0 for an empty box."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    x1, y1, x2, y2 = (float(v) for v in box)
    width = np.clip(np.minimum(boxes[:, 2], x2) - np.maximum(boxes[:, 0], x1), 0, None)
    height = np.clip(np.minimum(boxes[:, 3], y2) - np.maximum(boxes[:, 1], y1), 0, None)
    area = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
    with np.errstate(divide="ignore", invalid="ignore"):
        return np.where(area > 0, width * height / area, 0.0)


def same_face(a, b) -> bool:
    """Whether two detections are one face: the smaller lies at least SAME_FACE inside the larger."""
    area = [(float(box[2]) - float(box[0])) * (float(box[3]) - float(box[1])) for box in (a, b)]
    small, large = (a, b) if area[0] <= area[1] else (b, a)
    return bool(inside_share(np.asarray(small)[None], large)[0] >= SAME_FACE)


def target_known(decision: Decision) -> bool:
    """Whether the decision names the target surely enough to leave a face in its box unblurred: a box, and either
    the target's face recognised in it (source "face") or the kept target within lambda_d of its model (or no
    model or threshold yet). A kept ID far from the model is in doubt: at a cut of the Hamilton clip the tracker
    hands the target's ID to the other person for one frame (distance 4.2, lambda_d 0.96)."""
    if decision.box is None:
        return False
    if decision.source == "face" or decision.distance is None or decision.threshold is None:
        return True
    return decision.distance <= decision.threshold


def target_face(boxes: np.ndarray, decision: Decision) -> np.ndarray:
    """Indices of the detections (N x 4) that are the target's face, for "bystanders": none when in doubt.

    A face is in the target's box when at least IN_BOX of its area is (a face partly inside is somebody's beside
    it, or the target's cut off: blurred either way). Of the faces in the box, the one nearest the box's top centre
    (where a standing person's head is; face fusion assigns faces to boxes by the same point) is the target's,
    with every detection that is the same face (`same_face`), unless another face in the box is nearly as near
    (less than CLEAR_NEAREST times as far): two heads in one box, and which is the target's is not known.
    """
    boxes = np.asarray(boxes, np.float64).reshape(-1, 4)
    if not target_known(decision) or len(boxes) == 0:
        return np.zeros(0, np.intp)
    x1, y1, x2, _ = decision.box
    inside = np.flatnonzero(inside_share(boxes, decision.box) >= IN_BOX)
    if len(inside) == 0:
        return inside
    centres = (boxes[inside, :2] + boxes[inside, 2:]) / 2
    distance = np.hypot(centres[:, 0] - (x1 + x2) / 2, centres[:, 1] - y1)
    nearest = inside[int(np.argmin(distance))]  # argmin takes the first (best score) on a tie
    face = [i for i in inside if same_face(boxes[i], boxes[nearest])]
    others = [d for i, d in zip(inside, distance, strict=True) if i not in face]
    if any(d < CLEAR_NEAREST * distance.min() for d in others):
        return np.zeros(0, np.intp)
    return np.asarray(face, np.intp)


def blurred_region(box, width: int, height: int, margin: float = BLUR_MARGIN) -> tuple[int, int, int, int]:
    """The pixels blurred for a face box: grown by `margin` on each side, whole pixels, inside the image."""
    x1, y1, x2, y2 = (float(v) for v in box)
    grow_x, grow_y = margin * (x2 - x1), margin * (y2 - y1)
    return (
        max(0, int(np.floor(x1 - grow_x))),
        max(0, int(np.floor(y1 - grow_y))),
        min(width, int(np.ceil(x2 + grow_x))),
        min(height, int(np.ceil(y2 + grow_y))),
    )


def blur_region(image: np.ndarray, region: tuple[int, int, int, int], sigma: float = BLUR_SIGMA) -> None:
    """Low-pass one region of a writable BGR image in place: a Gaussian of `sigma` x the region's longer side
    (see BLUR_SIGMA, BLUR_GRID)."""
    x1, y1, x2, y2 = region
    patch = image[y1:y2, x1:x2]
    height, width = patch.shape[:2]
    if height == 0 or width == 0:
        return
    scale = BLUR_GRID / max(width, height)
    size = (max(1, round(width * scale)), max(1, round(height * scale)))
    small = cv2.resize(patch, size, interpolation=cv2.INTER_AREA)
    small = cv2.GaussianBlur(small, (0, 0), sigma * BLUR_GRID, borderType=cv2.BORDER_REPLICATE)
    image[y1:y2, x1:x2] = cv2.resize(small, (width, height), interpolation=cv2.INTER_LINEAR)


@dataclass(frozen=True)
class BlurredFrame:
    """One frame as it may be shown, and what was done to it."""

    image: np.ndarray  # H x W x 3 BGR, read-only: the frame's own image when nothing was blurred
    blurred: np.ndarray  # K x 4 float32: the face boxes blurred, x1 y1 x2 y2, in order (a face found again: twice)
    kept: np.ndarray  # J x 4 float32: the target's face, left as it is ("bystanders", target known)
    faces_blurred: int  # distinct faces among `blurred`
    searches: int  # YuNet runs on this frame


class FaceBlur:
    """Blurs the faces of each frame for whoever shows it; one object serves several consumers (the recorder's writer
    thread, a live view's thread): thread-safe, and a frame asked for twice is searched once. Frames are remembered by
    index and stamp and checked to be the same Frame object (held weakly), so another run's frame is never taken for
    one seen before."""

    def __init__(self, mode: str, detector: YuNetFaceDetector) -> None:
        if mode not in BLUR_MODES:
            raise UsageError(f"FaceBlur mode: expected one of {list(BLUR_MODES)}, got {mode!r}")
        self.mode = mode
        self.detector = detector
        self.model_files = dict(detector.model_files)
        self._lock = threading.Lock()  # one YuNet object, and the memos
        # per frame: (the Frame, weakly; the boxes blurred, the target's face kept, distinct faces blurred, searches)
        self._plans: OrderedDict[tuple[int, int], tuple] = OrderedDict()
        self._images: OrderedDict[tuple[int, int], tuple[weakref.ref, BlurredFrame]] = OrderedDict()

    def image_of(self, result: FrameResult) -> np.ndarray:
        """The frame's image as it may be shown: faces blurred. Never modifies `result.frame.image`."""
        return self.apply(result).image

    def apply(self, result: FrameResult) -> BlurredFrame:
        """The blurred frame and what was blurred (the recorder counts the faces)."""
        frame = result.frame
        key = (frame.index, frame.stamp_ns)
        with self._lock:
            seen = self._images.get(key)
            if seen is not None and seen[0]() is frame:
                return seen[1]
            plan = self._plans.get(key)
            if plan is not None and plan[0]() is frame:
                # searched before (by a consumer further ahead): the same boxes blurred again, in the same order
                _, blurred, kept, faces, searches = plan
                done = BlurredFrame(_blurred_copy(frame.image, blurred), blurred, kept, faces, searches)
            else:
                done = self._search_and_blur(frame.image, result.decision)
                plan = (weakref.ref(frame), done.blurred, done.kept, done.faces_blurred, done.searches)
                _remember(self._plans, key, plan, _MEMO_PLANS)
            _remember(self._images, key, (weakref.ref(frame), done), _MEMO_IMAGES)
            return done

    def _search_and_blur(self, source: np.ndarray, decision: Decision) -> BlurredFrame:
        height, width = source.shape[:2]
        boxes, _, _ = self.detector.detect(source)
        kept = boxes[target_face(boxes, decision)] if self.mode == "bystanders" else boxes[:0]
        image = None
        blurred: list[np.ndarray] = []
        faces = 0
        searches = 1
        while True:
            new = [box for box in boxes if not any(same_face(box, face) for face in kept)]
            if not new:
                break
            if image is None:
                image = source.copy()
            for box in new:
                blur_region(image, blurred_region(box, width, height))
                # a face found again where one was blurred is the same face, blurred once more, not one more face
                faces += not any(same_face(box, done) for done in blurred)
                blurred.append(box)
            if searches == MAX_SEARCHES:
                break
            boxes, _, _ = self.detector.detect(image)
            searches += 1
        if image is None:
            image = source  # nothing to blur: the frame's own (read-only) image
        else:
            image.setflags(write=False)
        return BlurredFrame(image, _boxes(blurred), _boxes(kept), faces, searches)


def _boxes(boxes) -> np.ndarray:
    array = np.asarray(list(boxes), np.float32).reshape(-1, 4)
    array.setflags(write=False)
    return array


def _blurred_copy(source: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    if len(boxes) == 0:
        return source
    height, width = source.shape[:2]
    image = source.copy()
    for box in boxes:
        blur_region(image, blurred_region(box, width, height))
    image.setflags(write=False)
    return image


def _remember(memo: OrderedDict, key, value, size: int) -> None:
    memo[key] = value
    memo.move_to_end(key)
    while len(memo) > size:
        memo.popitem(last=False)


def privacy_detector(model_path: str | Path | None = None) -> YuNetFaceDetector:
    """The privacy detector (see PRIVACY_SCORE_THRESHOLD): the registry's YuNet unless `model_path` names a file."""
    return YuNetFaceDetector(PRIVACY_FACES, model_path, threads=PRIVACY_THREADS)


def face_blur(config: RecordConfig, detector_path: str | Path | None = None) -> FaceBlur | None:
    """The FaceBlur of `record.blur_faces` (None for "none"); the model is loaded (and checked) now."""
    if config.blur_faces == "none":
        return None
    return FaceBlur(config.blur_faces, privacy_detector(detector_path))


def one_face_blur() -> Callable[[RecordConfig], FaceBlur | None]:
    """A `face_blur` that builds on its first call and returns that same object after: hand it to every consumer of
    one run (`recorder_factory(face_blurs=...)`, a live view), so that each frame is searched once."""
    built: list[FaceBlur | None] = []
    lock = threading.Lock()

    def build(config: RecordConfig) -> FaceBlur | None:
        with lock:
            if not built:
                built.append(face_blur(config))
            return built[0]

    return build
