"""Face detection (YuNet), 128-d face embeddings (dlib, as the face_recognition library) and a gallery.

Frame -> YuNetFaceDetector -> boxes -> DlibFaceEncoder -> vectors -> FaceGallery.match -> Faces.

The embeddings are those of the face_recognition library (dlib's ResNet, `face_recognition_models`),
so its tolerance of 0.6 applies; only the face detector differs (YuNet instead of dlib's HOG, which
is ~10x slower and misses small and turned faces). See `DlibFaceEncoder.dlib_rectangle` for how a
YuNet box is turned into the box the dlib landmark model expects.
"""

from __future__ import annotations

import json
import math
import threading
from collections.abc import Callable, Iterable, Sequence
from pathlib import Path

import cv2
import dlib
import numpy as np

from carpe import models
from carpe.config import FaceConfig
from carpe.errors import InputError, UsageError
from carpe.files import atomic_output
from carpe.types import Faces, Frame

FACE_VECTOR_DIM = 128
GALLERY_FORMAT = "carpe.face_gallery"
GALLERY_VERSION = 1

# OpenCV threads used while YuNet runs. cv2.setNumThreads is process-wide, so the detector sets this
# count around each detect() call and restores the previous one afterwards, under one process-wide lock
# (_THREADS_LOCK): the recorder's privacy detector (recorder/privacy.py, another thread) runs YuNet beside
# the pipeline's, and two interleaved set/restore pairs would leave the wrong count behind. Other OpenCV
# calls running at that moment (JPEG encoding, resizing) may see this count; their outputs do not depend
# on it. 2 = the CPU budget of the other stages (DetectorConfig.threads).
# With OpenCV 4.14 one and two threads give bit-identical YuNet outputs on the Hamilton clip; the
# count is pinned anyway so that timings are comparable and another build cannot change results.
YUNET_THREADS = 2
YUNET_TOP_K = 5000  # candidates kept before NMS (OpenCV's default)
_THREADS_LOCK = threading.Lock()

# Faces turned further than this (see face_turn) are not embedded. dlib's embedding and 5-point model
# were trained on faces found by its frontal HOG detector, but YuNet also finds profiles. On the Hamilton
# clip the profile close-up of Alex Lacamoire (|turn| median 1.2) lies 0.57-0.66 from BOTH portraits and
# was named Lin-Manuel Miranda in 3 frames and Alex in 6; a blurred audience face turned 0.57 matched
# Alex at 0.575. Portraits and test photos are at |turn| <= 0.2, Lin-Manuel on stage at <= 0.54 (97 %
# under 0.5), Alex's small three-quarter face at the piano at 0.19-0.47. 0.5 is about 50 degrees of yaw.
MAX_FACE_TURN = 0.5

# dlib model files shipped by the face_recognition_models package (registered in carpe.models).
_PREDICTOR_MODEL = "dlib_shape_predictor_5"
_ENCODER_MODEL = "dlib_face_recognition_resnet_v1"


class FaceError(InputError):
    """A face image, model file or enrolment cannot be used."""


class GalleryError(FaceError):
    """A gallery file is missing or malformed, a vector has the wrong length, or the gallery is empty."""


def face_turn(landmarks: np.ndarray) -> np.ndarray:
    """How far each face is turned sideways, from YuNet's landmarks (M x 10): 0 = frontal.

    The nose tip's offset from the midpoint of the eyes, measured along the eye line (so that a tilted
    head does not count), in inter-ocular distances; roughly 0.4 * tan(yaw) for an average head.
    """
    points = np.asarray(landmarks, np.float64).reshape(-1, 5, 2)
    eye_line = points[:, 1] - points[:, 0]
    eye_distance = np.linalg.norm(eye_line, axis=1)
    offset = np.einsum("md,md->m", points[:, 2] - (points[:, 0] + points[:, 1]) / 2, eye_line)
    with np.errstate(divide="ignore", invalid="ignore"):
        turn = offset / eye_distance**2
    return np.where(eye_distance > 0, turn, np.inf)


class YuNetFaceDetector:
    """YuNet via cv2.FaceDetectorYN: face boxes, scores and 5 landmarks per face."""

    def __init__(self, config: FaceConfig, model_path: str | Path | None = None, threads: int = YUNET_THREADS) -> None:
        path = Path(model_path) if model_path is not None else models.resolve(config.detector_model)
        if not path.is_file():
            raise FaceError(f"YuNet model file not found: {path}")
        self.config = config
        self.threads = threads
        self.model_files = {config.detector_model: path}
        self._size = (320, 320)  # replaced by the first image's size
        self._detector = cv2.FaceDetectorYN.create(
            str(path), "", self._size, config.score_threshold, config.nms_iou, YUNET_TOP_K
        )

    def detect(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Faces of a BGR uint8 image, best score first.

        Returns boxes (M x 4 float32, x1 y1 x2 y2, clipped to the image), scores (M float32) and
        landmarks (M x 10 float32: right eye, left eye, nose tip, right and left mouth corner, x y each,
        not clipped). Faces whose clipped box is narrower or shorter than config.min_face_size are dropped.
        """
        if image_bgr.ndim != 3 or image_bgr.shape[2] != 3:
            raise FaceError(f"expected an H x W x 3 BGR image, got shape {image_bgr.shape}")
        height, width = image_bgr.shape[:2]
        if (width, height) != self._size:
            self._size = (width, height)
            self._detector.setInputSize(self._size)
        with _THREADS_LOCK:
            previous = cv2.getNumThreads()
            cv2.setNumThreads(self.threads)
            try:
                _, raw = self._detector.detect(np.ascontiguousarray(image_bgr, dtype=np.uint8))
            finally:
                cv2.setNumThreads(previous)
        if raw is None or len(raw) == 0:
            return np.zeros((0, 4), np.float32), np.zeros(0, np.float32), np.zeros((0, 10), np.float32)
        raw = raw.astype(np.float32)
        raw = raw[np.argsort(-raw[:, 14], kind="stable")]
        boxes = np.stack([raw[:, 0], raw[:, 1], raw[:, 0] + raw[:, 2], raw[:, 1] + raw[:, 3]], axis=1)
        boxes[:, [0, 2]] = np.clip(boxes[:, [0, 2]], 0, width)
        boxes[:, [1, 3]] = np.clip(boxes[:, [1, 3]], 0, height)
        sides = np.minimum(boxes[:, 2] - boxes[:, 0], boxes[:, 3] - boxes[:, 1])
        keep = sides >= self.config.min_face_size
        return boxes[keep], raw[keep, 14].copy(), raw[keep, 4:14].copy()


class DlibFaceEncoder:
    """128-d face embeddings computed as face_recognition.face_encodings does (5-point landmarks, 1 jitter)."""

    # A YuNet box runs from the hairline to the chin and is taller than wide; dlib's HOG boxes, with
    # which the 5-point landmark model was trained, are squares about 1.1 x the YuNet width, centred
    # 0.06 x the YuNet height lower (medians over the 21 faces of the enrolment and test portraits).
    # With that square the descriptors are within 0.04 (median, 0.09 max) of face_recognition's own
    # on the same images, against 0.06 (0.14 max) with the raw YuNet box; the same person across the
    # portraits stays at <= 0.52 and different people at >= 0.69.
    SQUARE_SCALE = 1.1
    SQUARE_SHIFT = 0.06

    def __init__(
        self, predictor_path: str | Path | None = None, encoder_path: str | Path | None = None, num_jitters: int = 1
    ) -> None:
        predictor = Path(predictor_path) if predictor_path is not None else models.resolve(_PREDICTOR_MODEL)
        encoder = Path(encoder_path) if encoder_path is not None else models.resolve(_ENCODER_MODEL)
        for path in (predictor, encoder):
            if not path.is_file():
                raise FaceError(f"dlib model file not found: {path}")
        self.model_files = {_PREDICTOR_MODEL: predictor, _ENCODER_MODEL: encoder}
        self._predictor = dlib.shape_predictor(str(predictor))
        self._encoder = dlib.face_recognition_model_v1(str(encoder))
        # num_jitters > 1 averages randomly distorted chips (dlib seeds its own generator, so it stays
        # deterministic) and costs num_jitters x the time; 1 = face_recognition's default.
        self.num_jitters = num_jitters

    @classmethod
    def dlib_rectangle(cls, box: Sequence[float] | np.ndarray) -> dlib.rectangle:
        """The HOG-like square for a YuNet x1 y1 x2 y2 box (see the class comment).

        It is not clipped to the image: the landmark model reads the box only as a reference frame,
        and clipping would shift it off the face for faces at the image border.
        """
        x1, y1, x2, y2 = (float(v) for v in box)
        side = cls.SQUARE_SCALE * (x2 - x1)
        cx = (x1 + x2) / 2
        cy = (y1 + y2) / 2 + cls.SQUARE_SHIFT * (y2 - y1)
        left, top = round(cx - side / 2), round(cy - side / 2)
        size = max(1, round(side))
        return dlib.rectangle(left, top, left + size - 1, top + size - 1)

    def encode(self, image_bgr: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        """N x 128 float32 embeddings of the faces at `boxes` (N x 4, x1 y1 x2 y2) in a BGR image."""
        boxes = np.asarray(boxes, dtype=np.float32).reshape(-1, 4)
        if len(boxes) == 0:
            return np.zeros((0, FACE_VECTOR_DIM), np.float32)
        # face_recognition feeds dlib RGB images (PIL); the network was trained on RGB.
        rgb = np.ascontiguousarray(image_bgr[:, :, ::-1], dtype=np.uint8)
        vectors = np.empty((len(boxes), FACE_VECTOR_DIM), np.float32)
        for i, box in enumerate(boxes):
            shape = self._predictor(rgb, self.dlib_rectangle(box))
            vectors[i] = np.asarray(self._encoder.compute_face_descriptor(rgb, shape, self.num_jitters))
        return vectors


def _as_vectors(vectors: np.ndarray | Iterable[Sequence[float]], where: str) -> np.ndarray:
    array = np.asarray(vectors if isinstance(vectors, np.ndarray) else list(vectors), dtype=np.float32)
    if array.ndim == 1 and array.size == FACE_VECTOR_DIM:
        array = array.reshape(1, FACE_VECTOR_DIM)
    if array.size == 0:
        array = array.reshape(0, FACE_VECTOR_DIM)
    if array.ndim != 2 or array.shape[1] != FACE_VECTOR_DIM:
        raise GalleryError(f"{where}: expected vectors of length {FACE_VECTOR_DIM}, got shape {array.shape}")
    if not np.all(np.isfinite(array)):
        raise GalleryError(f"{where}: vectors contain NaN or infinity")
    return array


class FaceGallery:
    """Enrolled people: several 128-d face embeddings per name, matched by L2 distance."""

    def __init__(self, tolerance: float = 0.6) -> None:
        self.tolerance = tolerance  # same person if distance <= tolerance (face_recognition.compare_faces)
        self._people: dict[str, np.ndarray] = {}

    def __len__(self) -> int:
        return len(self._people)

    @property
    def names(self) -> tuple[str, ...]:
        """Enrolled names, sorted: the order in which ties are broken."""
        return tuple(sorted(self._people))

    def vectors_of(self, name: str) -> np.ndarray:
        return self._people[name].copy()

    def count(self, name: str) -> int:
        """How many embeddings `name` has (one per enrolled image)."""
        return len(self._people[name])

    def add(self, name: str, vectors: np.ndarray | Iterable[Sequence[float]]) -> None:
        """Append embeddings (N x 128, or one 128-vector) to `name`, creating it if new."""
        if not isinstance(name, str) or not name:
            raise GalleryError(f"a person's name must be a non-empty string, got {name!r}")
        array = _as_vectors(vectors, f"gallery.add({name!r})")
        if len(array) == 0:
            raise GalleryError(f"gallery.add({name!r}): no vectors given")
        old = self._people.get(name, np.zeros((0, FACE_VECTOR_DIM), np.float32))
        self._people[name] = np.concatenate([old, array])

    def distances(self, vectors: np.ndarray | Iterable[Sequence[float]]) -> tuple[tuple[str, ...], np.ndarray]:
        """(names, N x P float32): the distance of each query to the nearest embedding of each name."""
        if not self._people:
            raise GalleryError("the face gallery is empty: enrol at least one person before matching")
        queries = _as_vectors(vectors, "gallery.match").astype(np.float64)
        names = self.names
        table = np.empty((len(queries), len(names)), np.float32)
        for j, name in enumerate(names):
            diff = queries[:, None, :] - self._people[name].astype(np.float64)[None, :, :]
            table[:, j] = np.sqrt(np.einsum("nkd,nkd->nk", diff, diff)).min(axis=1)
        return names, table

    def match(
        self, vectors: np.ndarray | Iterable[Sequence[float]], tolerance: float | None = None
    ) -> tuple[list[str | None], np.ndarray]:
        """Nearest enrolled name per query (None when farther than the tolerance) and that distance.

        Ties go to the alphabetically first name (argmin over the sorted names takes the first).
        """
        limit = self.tolerance if tolerance is None else tolerance
        names, table = self.distances(vectors)
        if table.shape[0] == 0:
            return [], np.zeros(0, np.float32)
        best = np.argmin(table, axis=1)
        nearest = table[np.arange(len(best)), best]
        matched = [names[j] if d <= limit else None for j, d in zip(best, nearest, strict=True)]
        return matched, nearest.astype(np.float32)

    def to_json_dict(self) -> dict:
        # float32 -> float is exact and JSON writes the shortest repr that reads back to the same double,
        # so save/load round-trips bit for bit.
        return {
            "format": GALLERY_FORMAT,
            "version": GALLERY_VERSION,
            "people": {name: [[float(v) for v in row] for row in self._people[name]] for name in self.names},
        }

    def save(self, path: str | Path) -> None:
        """Write the gallery, replacing `path` only once the new one is complete (a failed save keeps the old)."""
        with atomic_output(path, overwrite=True) as temporary:
            temporary.write_text(json.dumps(self.to_json_dict(), indent=1) + "\n", encoding="utf-8")

    @classmethod
    def from_json_dict(cls, data: object, tolerance: float = 0.6, where: str = "gallery") -> FaceGallery:
        if not isinstance(data, dict) or data.get("format") != GALLERY_FORMAT:
            raise GalleryError(f"{where}: not a face gallery (expected format {GALLERY_FORMAT!r})")
        if data.get("version") != GALLERY_VERSION:
            raise GalleryError(
                f"{where}: unsupported gallery version {data.get('version')!r} (this carpe reads {GALLERY_VERSION})"
            )
        people = data.get("people")
        if not isinstance(people, dict):
            raise GalleryError(f"{where}: 'people' must be an object mapping names to lists of vectors")
        gallery = cls(tolerance)
        for name, vectors in people.items():
            if not isinstance(vectors, list) or not all(isinstance(v, list) for v in vectors):
                raise GalleryError(f"{where}: person {name!r} must map to a list of vectors")
            gallery.add(name, _as_vectors(vectors, f"{where}: person {name!r}"))
        return gallery

    @classmethod
    def load(cls, path: str | Path, tolerance: float = 0.6) -> FaceGallery:
        path = Path(path)
        try:
            text = path.read_text(encoding="utf-8")
        except FileNotFoundError:
            raise GalleryError(f"face gallery file not found: {path}") from None
        except (OSError, UnicodeDecodeError) as error:
            raise GalleryError(f"cannot read face gallery file {path}: {error}") from None
        try:
            data = json.loads(text)
        except json.JSONDecodeError as error:
            raise GalleryError(f"face gallery file {path} is not valid JSON: {error}") from None
        return cls.from_json_dict(data, tolerance, where=f"face gallery file {path}")


def check_gallery(gallery: str | Path | None, name: str | None) -> FaceGallery:
    """The gallery a run with faces uses, loaded and checked before any model loads: it is given, it reads, and
    `name` (a face:NAME target's, or None) is enrolled in it."""
    if not gallery:
        raise UsageError("face recognition needs a gallery: pass --gallery FILE (made by `carpe faces enroll`)")
    book = FaceGallery.load(Path(gallery))
    if name is not None and name not in book.names:
        raise UsageError(
            f"--target face:{name}: {name!r} is not enrolled in {gallery} (enrolled: {', '.join(book.names) or 'nobody'})"
        )
    return book


def read_image(path: str | Path) -> np.ndarray:
    """A BGR uint8 image from disk (alpha dropped), or a FaceError naming the file."""
    if not Path(path).is_file():  # checked first: imread only logs a warning and returns None
        raise FaceError(f"cannot read image {path}: no such file")
    image = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if image is None:
        raise FaceError(f"cannot read image {path} (missing, or not an image format OpenCV knows)")
    return image


class FaceRecognizer:
    """Detect, embed and name the faces of a frame: FaceConfig + YuNet + dlib + a gallery."""

    def __init__(
        self,
        config: FaceConfig,
        gallery: FaceGallery | None = None,
        detector: YuNetFaceDetector | None = None,
        encoder: DlibFaceEncoder | None = None,
        max_turn: float = MAX_FACE_TURN,
    ) -> None:
        self.config = config
        self.max_turn = max_turn
        self.gallery = gallery if gallery is not None else FaceGallery(config.tolerance)
        self.detector = detector if detector is not None else YuNetFaceDetector(config)
        self.encoder = encoder if encoder is not None else DlibFaceEncoder()

    def frontal_faces(self, image_bgr: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Boxes and scores of the detected faces turned at most max_turn (the ones dlib can embed)."""
        boxes, scores, landmarks = self.detector.detect(image_bgr)
        keep = np.abs(face_turn(landmarks)) <= self.max_turn
        return boxes[keep], scores[keep]

    def recognize(self, frame: Frame) -> Faces:
        """Frontal faces of `frame` with their names; with an empty gallery names are None, distances inf."""
        boxes, scores = self.frontal_faces(frame.image)
        vectors = self.encoder.encode(frame.image, boxes)
        if len(self.gallery) == 0:
            names: list[str | None] = [None] * len(boxes)
            distances = np.full(len(boxes), np.inf, np.float32)
        else:
            names, distances = self.gallery.match(vectors, self.config.tolerance)
        return Faces(frame.index, boxes, scores, tuple(names), distances, vectors)

    def enroll(
        self,
        name: str,
        image_paths: Iterable[str | Path],
        force: bool = False,
        note: Callable[[str], None] | None = None,
    ) -> list[np.ndarray]:
        """Embed the one face of each image, add the embeddings to the gallery under `name` and return them.

        An image without a frontal face (see MAX_FACE_TURN) is an error naming the file; so is one with several,
        which could enrol a bystander under `name`, unless `force`: then the largest face is taken (the person in
        front) and `note` is told so. Nothing is enrolled unless every image is usable.
        """
        paths = [Path(p) for p in image_paths]
        if not paths:
            raise FaceError(f"enroll({name!r}): no images given")
        vectors = [self._portrait_vector(name, path, force, note) for path in paths]
        self.gallery.add(name, np.stack(vectors))
        return vectors

    def _portrait_vector(self, name: str, path: Path, force: bool, note: Callable[[str], None] | None) -> np.ndarray:
        image = read_image(path)
        boxes, _ = self.frontal_faces(image)
        if len(boxes) == 0:
            raise FaceError(f"enroll({name!r}): no frontal face found in {path}")
        if len(boxes) > 1 and not force:
            raise FaceError(
                f"enroll({name!r}): {path} shows {len(boxes)} faces, not one: crop it to {name}'s face, or pass "
                "--force to take the largest"
            )
        areas = (boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])
        largest = boxes[int(np.argmax(areas))]  # argmax takes the first (highest score) on equal areas
        if len(boxes) > 1 and note is not None:
            note(f"{path}: {len(boxes)} faces, the largest enrolled as {name!r} (--force)")
        return self.encoder.encode(image, largest[None])[0]


def face_distance(a: np.ndarray, b: np.ndarray) -> float:
    """L2 distance of two 128-d embeddings (face_recognition.face_distance for one pair)."""
    return float(math.sqrt(float(np.sum((np.asarray(a, np.float64) - np.asarray(b, np.float64)) ** 2))))
