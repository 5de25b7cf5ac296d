"""Faces blurred in what a session shows (the recorded images, a live view), never in what the pipeline decides from.

`record.blur_faces`: "bystanders" blurs every face but the target's, "all" every face, "none" nothing (no
`FaceBlur` is built). The frame loop's images are never touched: `FaceBlur.image_of(result)` returns a blurred
copy, on the recorder's writer thread (and a live view's), so neither the camera loop nor a decision sees it.

Which faces: those of the privacy detector, a YuNet of its own, whatever `faces.*` says, on the whole frame every
WHOLE_FRAME_EVERY-th frame and otherwise in the regions where a face can be (`search_regions`: person boxes, the
faces of the previous frame, the pipeline's own face boxes, which alone would make privacy depend on the fusion
settings: they exist only where face recognition ran, above `faces.score_threshold`, and only frontal).

Whose face is the target's ("bystanders"): see `target_face` and `target_known`. When in doubt, the face is blurred.

How strongly: see BLUR_MARGIN and BLUR_SIGMA (measured on the two-person Hamilton clip, README "Privacy"). The
blurred image is searched again and what is found is blurred too (MAX_SEARCHES, FOLLOW_SEARCHES): blurring a face
changes YuNet's scores around it, and faces it had not found, or had merged with another, come up.
"""

from __future__ import annotations

import dataclasses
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
from carpe.perception import faces as _faces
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
MAX_SEARCHES = 3  # searches of a whole-frame frame at most: the source image, then the blurred one while it shows faces

# Where YuNet looks (FaceBlur). The whole frame costs 26-31 ms on one core at 768x576; a region of the head end of a
# person box under 1 ms.
WHOLE_FRAME_EVERY = 30  # frames 0, K, 2K, ...: the whole frame (a face outside every person box is found there)
FOLLOW_SEARCHES = 1  # rounds on a frame searched in regions: on PETS ("all"), 3 leave 4 of 431 faces findable
# instead of 6, for 2.5 ms more a frame
FOLLOW_GAP = 3  # a frame follows the faces of the sequence's previous frame at most this many frames back
PERSON_HEAD = 0.5  # the top half of a person box: a standing person's head, a close-up's face
PERSON_PAD = 0.15  # of the box's width, on the sides and above
FACE_PAD = 1.0  # of a face's size on each side: where it may have moved to, and YuNet's context
WHOLE_SHARE = 0.5  # regions covering more than this share of the frame: the whole frame is searched instead
REGION_SCORE_THRESHOLD = 0.2  # in a region YuNet sees less context around a face: what it scores 0.33-0.36 on
# the whole frame it may score under 0.3 there
REGION_MIN_SIDE = 64  # a region smaller than this (a far person) is scaled up to it: YuNet costs the same
REGION_MAX_SCALE = 2.0
REGION_STEP = 32  # region inputs are whole multiples of this (YuNet pads to 32): one YuNet per size
MOSAIC_TILE = 128  # region inputs up to this high are searched side by side in one run (`mosaic_strips`)
MOSAIC_WIDTH = 512
_REGION_DETECTORS = 64  # YuNets kept, one per region input size (~6 ms to make one)

# The target's face (see target_face).
IN_BOX = 0.8  # share of a face's area inside the target's box for it to be a face in that box
CLEAR_NEAREST = 1.5  # another face in the box at less than this times the nearest one's distance: in doubt
SAME_FACE = 0.5  # share of the smaller box inside the larger for two detections to be one face (YuNet also
# fires on a mouth or an eye region of a large face)

_MEMO_PLANS = 256  # frames whose blurred boxes are remembered (a few bytes each): a consumer lagging behind
# another by up to a recorder queue (record.queue_frames, 64) does not run YuNet on the frame again
_MEMO_IMAGES = 4  # frames whose blurred image is remembered (an image each)
_EMPTY = np.zeros((0, 0, 3), np.uint8)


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
    searches: int  # YuNet runs on this frame (a whole frame or one region: one run each)
    whole_frame: bool  # the first search was of the whole frame (else: of the regions where faces can be)


@dataclass(frozen=True)
class _Plan:
    """What was blurred on one frame: enough to blur its image again, and to follow its faces on the next."""

    frame: weakref.ref  # the Frame, weakly: another run's frame with the same index and stamp is not this one
    done: BlurredFrame


class FaceBlur:
    """Blurs the faces of each frame for whoever shows it; one object serves several consumers (the recorder's writer
    thread, a live view's thread): thread-safe, and a frame asked for twice is searched once. Frames are remembered by
    index and stamp and checked to be the same Frame object (held weakly), so another run's frame is never taken for
    one seen before.

    Where YuNet looks (see WHOLE_FRAME_EVERY): the whole frame on every WHOLE_FRAME_EVERY-th frame (index 0, K,
    2K, ...), and on a frame whose predecessor (at most FOLLOW_GAP frames back) was not searched in sequence; on the
    others only the regions where a face can be (`search_regions`): the head end of every person box, and around
    the faces of the previous frame and the pipeline's own face boxes. `apply` is the sequence (the recorder: every
    frame, in order), so what it blurs is a function of the frames and their results, never of timing. `image_of`
    (a live view, which skips frames and may run ahead of the recorder) takes the sequence's plan when there is one
    and otherwise searches the whole frame itself, without becoming part of the sequence."""

    def __init__(self, mode: str, detector: YuNetFaceDetector) -> None:
        if mode not in BLUR_MODES:
            raise UsageError(f"FaceBlur mode: expected one of {list(BLUR_MODES)}, got {mode!r}")
        self.mode = mode
        self.detector = detector
        self.model_files = dict(detector.model_files)
        self._model_path = next(iter(detector.model_files.values()))
        self._lock = threading.Lock()  # the YuNet objects, the memos and the sequence
        # per (frame index, stamp, whole frame searched first): the plan, and a few blurred images
        self._plans: OrderedDict[tuple[int, int, bool], _Plan] = OrderedDict()
        self._images: OrderedDict[tuple[int, int, bool], tuple[weakref.ref, BlurredFrame]] = OrderedDict()
        self._last: tuple[int, int, BlurredFrame] | None = None  # the sequence's latest frame: index, stamp, plan
        # one YuNet per region size: YuNet reallocates its network whenever its input size changes (~0.7 ms)
        self._region_detectors: OrderedDict[tuple[int, int], _RegionYuNet] = OrderedDict()

    def image_of(self, result: FrameResult) -> np.ndarray:
        """The frame's image as it may be shown: faces blurred. Never modifies `result.frame.image`. For a consumer
        that may skip frames or run ahead (a live view): the sequence's plan of the frame if `apply` made one, else
        a whole-frame search of its own."""
        frame = result.frame
        with self._lock:
            for whole in (False, True):
                done = self._remembered(frame, whole)
                if done is not None:
                    return done.image
            return self._made(result, whole=True).image

    def apply(self, result: FrameResult) -> BlurredFrame:
        """The blurred frame and what was blurred (the recorder counts the faces), for the consumer that sees every
        frame in order (the recorder): this frame's plan follows the faces of the sequence's previous frame."""
        frame = result.frame
        with self._lock:
            done = self._remembered(frame, False)  # the sequence's plan of this frame (a consumer behind asks again)
            if done is None:
                previous = self._previous(frame)
                whole = previous is None or frame.index % WHOLE_FRAME_EVERY == 0
                done = self._remembered(frame, whole) or self._made(result, whole, previous)
            if self._last is None or (frame.index > self._last[0] and frame.stamp_ns > self._last[1]):
                self._last = (frame.index, frame.stamp_ns, done)  # only forward: a consumer behind reads the memo
            return done

    def _previous(self, frame) -> BlurredFrame | None:
        """The sequence's plan of a frame at most FOLLOW_GAP before this one (of the same run), if any."""
        if self._last is None:
            return None
        index, stamp, done = self._last
        return done if 0 < frame.index - index <= FOLLOW_GAP and stamp < frame.stamp_ns else None

    def _remembered(self, frame, whole: bool) -> BlurredFrame | None:
        key = (frame.index, frame.stamp_ns, whole)
        seen = self._images.get(key)
        if seen is not None and seen[0]() is frame:
            return seen[1]
        plan = self._plans.get(key)
        if plan is None or plan.frame() is not frame:
            return None
        # searched before (by a consumer further ahead): the same boxes blurred again, in the same order
        done = dataclasses.replace(plan.done, image=_blurred_copy(frame.image, plan.done.blurred))
        _remember(self._images, key, (weakref.ref(frame), done), _MEMO_IMAGES)
        return done

    def _made(self, result: FrameResult, whole: bool, previous: BlurredFrame | None = None) -> BlurredFrame:
        frame = result.frame
        regions = None if whole else search_regions(result, previous)
        height, width = frame.image.shape[:2]
        if regions is not None and sum((r[2] - r[0]) * (r[3] - r[1]) for r in regions) > WHOLE_SHARE * width * height:
            regions = None  # close-ups: the regions are most of the frame, which costs less in one run
        done = self._search_and_blur(frame.image, result, regions)
        key = (frame.index, frame.stamp_ns, whole)
        # the plan keeps the boxes only (its image is dropped): a consumer lagging far behind blurs them again
        _remember(self._plans, key, _Plan(weakref.ref(frame), dataclasses.replace(done, image=_EMPTY)), _MEMO_PLANS)
        _remember(self._images, key, (weakref.ref(frame), done), _MEMO_IMAGES)
        return done

    def _search_and_blur(
        self, source: np.ndarray, result: FrameResult, regions: list[tuple[int, int, int, int]] | None
    ) -> BlurredFrame:
        """`regions` None: the whole frame, searched again while it shows faces (MAX_SEARCHES); else the regions,
        and around what was blurred there (FOLLOW_SEARCHES)."""
        height, width = source.shape[:2]
        if regions is None:
            boxes = self.detector.detect(source)[0]
            searches = 1
        else:
            found, searches = self._search_regions(source, regions)
            if result.faces_ran and len(result.faces.boxes):
                # the pipeline's own (0.7, frontal, of the whole frame): faces for sure, and their boxes are those
                # a whole-frame search gives (the target's rule and the blur then work on the same boxes)
                theirs = result.faces.boxes
                mine = [not any(same_face(box, face) for face in theirs) for box in found[:, :4]]
                found = np.concatenate([found[np.asarray(mine, bool).reshape(-1)], np.c_[theirs, result.faces.scores]])
                found = found.astype(np.float32)
            # the target's face by what the whole frame's search would find (at PRIVACY_SCORE_THRESHOLD): a weaker
            # detection on it neither puts it in doubt nor is blurred (that would blur the target's face; one just
            # below it is: a face of 0.36 under the target's close-up at the clip's frame 131)
            sure = found[:, 4] >= PRIVACY_SCORE_THRESHOLD
            kept = found[sure, :4][target_face(found[sure, :4], result.decision)] if self.mode == "bystanders" else None
            boxes = found[:, :4]
            if kept is not None and len(kept):
                boxes = boxes[sure | ~_touches(boxes, kept)]
        if regions is None:
            kept = boxes[target_face(boxes, result.decision)] if self.mode == "bystanders" else boxes[:0]
        elif kept is None:
            kept = boxes[:0]
        image = None
        blurred: list[np.ndarray] = []
        faces = 0
        rounds = 1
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
            if rounds == (MAX_SEARCHES if regions is None else FOLLOW_SEARCHES):
                break
            if regions is None:
                # blurring changes YuNet's scores, also far from what was blurred (a 80 x 220 px "face" comes up
                # beside a 40 px one blurred at the Hamilton clip's frame 53): the whole frame again
                boxes = self.detector.detect(image)[0]
                searches += 1
            else:
                again = merged_regions([face_region(box, width, height) for box in new])
                found, more = self._search_regions(image, again)
                boxes = found[:, :4][(found[:, 4] >= PRIVACY_SCORE_THRESHOLD) | ~_touches(found[:, :4], kept)]
                searches += more
            rounds += 1
        if image is None:
            image = source  # nothing to blur: the frame's own (read-only) image
        else:
            image.setflags(write=False)
        return BlurredFrame(image, _boxes(blurred), _boxes(kept), faces, searches, regions is None)

    def _search_regions(self, image: np.ndarray, regions) -> tuple[np.ndarray, int]:
        """YuNet's faces in the regions (N x 5: x1 y1 x2 y2 in image coordinates, score) and the number of runs: the small regions' inputs side
        by side, those of one height in one run (`mosaic`: a run costs ~0.3 ms more than its pixels), each large
        one in its own. One OpenCV thread setting for all of them (setting it costs up to 0.5 ms a time)."""
        inputs = [region_input(image, region) for region in regions]
        found, runs = [], 0
        with _faces._THREADS_LOCK:  # every YuNet of the process sets its OpenCV threads under this lock
            previous = cv2.getNumThreads()
            cv2.setNumThreads(self.detector.threads)
            try:
                large = [one for one in inputs if one[0].shape[0] > MOSAIC_TILE]
                for crop, scales, origin in large:
                    found.append(_to_image(self._region_yunet(crop).faces(crop), scales, origin, image.shape))
                small = [one for one in inputs if one[0].shape[0] <= MOSAIC_TILE]
                for strip in mosaic_strips(small):
                    canvas = np.concatenate([crop for crop, _, _ in strip], axis=1)
                    boxes = self._region_yunet(canvas).faces(canvas)
                    found += _from_strip(boxes, strip, image.shape)
                    runs += 1
                runs += len(large)
            finally:
                cv2.setNumThreads(previous)
        return (np.concatenate(found) if found else np.zeros((0, 5), np.float32)), runs

    def _region_yunet(self, crop: np.ndarray) -> _RegionYuNet:
        size = (crop.shape[1], crop.shape[0])
        detector = self._region_detectors.get(size)
        if detector is None:
            detector = _RegionYuNet(self._model_path, size)
            _remember(self._region_detectors, size, detector, _REGION_DETECTORS)
        else:
            self._region_detectors.move_to_end(size)
        return detector


class _RegionYuNet:
    """The privacy detector's model at REGION_SCORE_THRESHOLD for one input size, run by FaceBlur under the OpenCV
    thread setting it holds (YuNetFaceDetector.detect sets and restores it around every run)."""

    def __init__(self, model_path: Path, size: tuple[int, int]) -> None:
        self._detector = cv2.FaceDetectorYN.create(
            str(model_path), "", size, REGION_SCORE_THRESHOLD, PRIVACY_FACES.nms_iou, _faces.YUNET_TOP_K
        )

    def faces(self, crop: np.ndarray) -> np.ndarray:
        """Faces in the crop (N x 5: x1 y1 x2 y2 score), best score first."""
        _, raw = self._detector.detect(crop)
        if raw is None or len(raw) == 0:
            return np.zeros((0, 5), np.float32)
        raw = raw[np.isfinite(raw).all(axis=1)]  # on some region inputs YuNet returns a NaN row
        raw = raw[np.argsort(-raw[:, 14], kind="stable")].astype(np.float32)
        return np.stack([raw[:, 0], raw[:, 1], raw[:, 0] + raw[:, 2], raw[:, 1] + raw[:, 3], raw[:, 14]], axis=1)


def mosaic_strips(inputs: list) -> list[list]:
    """Region inputs of one height side by side, up to MOSAIC_WIDTH pixels a strip (in the order given within a
    height, heights in ascending order)."""
    strips = []
    for height in sorted({crop.shape[0] for crop, _, _ in inputs}):
        strip, width = [], 0
        for one in (one for one in inputs if one[0].shape[0] == height):
            if strip and width + one[0].shape[1] > MOSAIC_WIDTH:
                strips.append(strip)
                strip, width = [], 0
            strip.append(one)
            width += one[0].shape[1]
        strips.append(strip)
    return strips


def _from_strip(boxes: np.ndarray, strip: list, shape) -> list[np.ndarray]:
    """A strip's detections, each in the image of the input its centre lies in, clipped to that input."""
    found, x = [], 0
    centres = (boxes[:, 0] + boxes[:, 2]) / 2
    for crop, scales, origin in strip:
        width = crop.shape[1]
        own = boxes[(centres >= x) & (centres < x + width)] - np.array([x, 0, x, 0, 0], np.float32)
        own[:, [0, 2]] = np.clip(own[:, [0, 2]], 0, width)
        own[:, [1, 3]] = np.clip(own[:, [1, 3]], 0, crop.shape[0])
        found.append(_to_image(own, scales, origin, shape))
        x += width
    return found


def _touches(boxes: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Which boxes overlap one of `faces` (the target's)."""
    return np.array([bool(np.any(inside_share(faces, box) > 0)) for box in boxes], bool).reshape(-1)


def _to_image(boxes: np.ndarray, scales, origin, shape) -> np.ndarray:
    """Detections (N x 5) of a region's input in the image's pixels, clipped to the image."""
    (scale_x, scale_y), (left, top) = scales, origin
    boxes = boxes / np.array([scale_x, scale_y] * 2 + [1], np.float32) + np.array([left, top, left, top, 0], np.float32)
    boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, shape[1])
    boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, shape[0])
    return boxes.astype(np.float32)


def search_regions(result: FrameResult, previous: BlurredFrame | None) -> list[tuple[int, int, int, int]]:
    """Where a face can be on a frame searched without the whole frame (merged where they overlap): the head end
    of every person box (detections and tracks), and around the previous frame's faces (blurred and kept; for
    faces outside every person box: a person the detector missed) and the pipeline's own face boxes."""
    height, width = result.frame.image.shape[:2]
    regions = [person_region(box, width, height) for box in (*result.detections.boxes, *result.tracks.boxes)]
    faces = [] if previous is None else [*previous.blurred, *previous.kept]
    if result.faces_ran:
        faces += list(result.faces.boxes)
    regions += [face_region(box, width, height) for box in faces]
    return merged_regions(regions)


def person_region(box, width: int, height: int) -> tuple[int, int, int, int]:
    """The head end of a person box: its top PERSON_HEAD of the height, grown by PERSON_PAD of its width on the
    sides and above (a head above the box's top, an arm's width beside it)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    pad = PERSON_PAD * (x2 - x1)
    return _pixels(x1 - pad, y1 - pad, x2 + pad, y1 + PERSON_HEAD * (y2 - y1), width, height)


def face_region(box, width: int, height: int) -> tuple[int, int, int, int]:
    """Around a face: its box grown by FACE_PAD of its size on each side (where it may have moved, and the context
    YuNet needs)."""
    x1, y1, x2, y2 = (float(v) for v in box)
    pad = FACE_PAD * max(x2 - x1, y2 - y1)
    return _pixels(x1 - pad, y1 - pad, x2 + pad, y2 + pad, width, height)


def _pixels(x1: float, y1: float, x2: float, y2: float, width: int, height: int) -> tuple[int, int, int, int]:
    return (
        max(0, int(np.floor(x1))),
        max(0, int(np.floor(y1))),
        min(width, int(np.ceil(x2))),
        min(height, int(np.ceil(y2))),
    )


def merged_regions(regions) -> list[tuple[int, int, int, int]]:
    """The regions, those that overlap joined into their bounding box until none overlap (empty ones dropped);
    sorted, so that the order of the input does not matter."""
    merged = [r for r in regions if r[2] > r[0] and r[3] > r[1]]
    joined = True
    while joined:
        joined = False
        for i in range(len(merged)):
            for j in range(i + 1, len(merged)):
                a, b = merged[i], merged[j]
                if a[0] < b[2] and b[0] < a[2] and a[1] < b[3] and b[1] < a[3]:
                    merged[i] = (min(a[0], b[0]), min(a[1], b[1]), max(a[2], b[2]), max(a[3], b[3]))
                    del merged[j]
                    joined = True
                    break
            if joined:
                break
    return sorted(merged)


def input_side(pixels: float) -> int:
    """A region input's side for a region of `pixels` (scaled): the next multiple of REGION_STEP, of 2 x that
    from 8 steps, of 4 x from 16: a few sizes, so a few YuNets, for at most an eighth more pixels a side."""
    steps = max(1, int(np.ceil(pixels / REGION_STEP)))
    unit = 1 if steps <= 8 else 2 if steps <= 16 else 4
    return int(np.ceil(steps / unit)) * unit * REGION_STEP


def region_input(
    image: np.ndarray, region: tuple[int, int, int, int]
) -> tuple[np.ndarray, tuple[float, float], tuple[int, int]]:
    """What YuNet is given for a region: the region scaled up to REGION_MIN_SIDE pixels on its longer side when
    smaller (far faces found as on a larger image; at most REGION_MAX_SCALE), grown to whole multiples of
    REGION_STEP pixels (`input_side`: YuNet pads its input to 32 anyway, and few sizes keep few YuNets) with the pixels
    around it, or black beyond the image. Returns the input, its scale (x, y) and its top-left in the image."""
    height, width = image.shape[:2]
    x1, y1, x2, y2 = region
    scale = min(REGION_MAX_SCALE, max(1.0, REGION_MIN_SIDE / max(x2 - x1, y2 - y1)))
    spans = []
    for low, high, limit in ((x1, x2, width), (y1, y2, height)):
        if scale == 1.0:
            # at the whole frame's scale the input starts on YuNet's coarsest grid (REGION_STEP): inside, YuNet
            # sees what it sees on the whole frame, and scores a face as there (off the grid, faces it scores
            # 0.33-0.36 on the frame were missed); past the image's end black, as YuNet pads the whole frame
            start = low // REGION_STEP * REGION_STEP
            pixels = input_side(high - start)
            spans.append((start, min(limit, start + pixels), pixels))
            continue
        pixels = input_side((high - low) * scale)
        side = pixels / scale  # in image pixels
        start = int(round(min(max(0.0, (low + high - side) / 2), max(0.0, limit - side))))
        spans.append((start, min(limit, start + int(np.ceil(side))), pixels))
    (left, right, out_w), (top, bottom, out_h) = spans
    crop = image[top:bottom, left:right]
    if scale != 1.0:
        wanted = (min(out_w, round((right - left) * scale)), min(out_h, round((bottom - top) * scale)))
        crop = cv2.resize(crop, wanted, interpolation=cv2.INTER_LINEAR)
    scales = (crop.shape[1] / (right - left), crop.shape[0] / (bottom - top))
    if crop.shape[1] != out_w or crop.shape[0] != out_h:  # the image ends before the input does
        crop = cv2.copyMakeBorder(crop, 0, out_h - crop.shape[0], 0, out_w - crop.shape[1], cv2.BORDER_CONSTANT)
    return np.ascontiguousarray(crop), scales, (left, top)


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
