"""Face detection, embedding, gallery and recognition on the face_recognition library's example data.

The data lives outside the project (see shared/data/README.md): $CARPE_DATA/faces, by default
<repo>/../shared/data/faces. Tests that need it, or the YuNet model, skip with the reason.
"""

from __future__ import annotations

import json
import time
from pathlib import Path

import cv2
import numpy as np
import pytest

from carpe import models
from carpe.config import FaceConfig
from carpe.perception.faces import (
    FACE_VECTOR_DIM,
    DlibFaceEncoder,
    FaceError,
    FaceGallery,
    FaceRecognizer,
    GalleryError,
    YuNetFaceDetector,
    face_turn,
    read_image,
)
from carpe.types import Frame
from tests.conftest import FACES, needs_faces

KNN = FACES / "knn_examples"
CLIP = FACES / "short_hamilton_clip.mp4"
LIN, ALEX = "lin-manuel-miranda", "alex-lacamoire"

needs_yunet = pytest.mark.skipif(
    models.find(FaceConfig().detector_model) is None,
    reason=f"YuNet model {FaceConfig().detector_model} not found (set CARPE_MODELS)",
)


def _unit(seed: int) -> np.ndarray:
    vector = np.random.default_rng(seed).normal(size=FACE_VECTOR_DIM)
    return (vector / np.linalg.norm(vector) * 0.5).astype(np.float32)


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    w = max(0.0, min(a[2], b[2]) - max(a[0], b[0]))
    h = max(0.0, min(a[3], b[3]) - max(a[1], b[1]))
    inter = w * h
    union = (a[2] - a[0]) * (a[3] - a[1]) + (b[2] - b[0]) * (b[3] - b[1]) - inter
    return float(inter / union) if union > 0 else 0.0


# --- gallery: no data needed ---------------------------------------------------------------------


def test_gallery_nearest_embedding_per_name_and_tolerance() -> None:
    gallery = FaceGallery(tolerance=0.6)
    gallery.add("bob", np.stack([_unit(1), _unit(2)]))
    gallery.add("amy", _unit(3))
    names, distances = gallery.match(np.stack([_unit(2) + 0.01, _unit(3), _unit(4)]))
    assert names[:2] == ["bob", "amy"]
    assert distances[0] == pytest.approx(0.01 * np.sqrt(FACE_VECTOR_DIM), rel=1e-4)
    assert distances[1] == 0.0
    assert names[2] is None and distances[2] > 0.6  # two random half-unit vectors are ~0.7 apart
    assert gallery.match(np.zeros((0, FACE_VECTOR_DIM)))[0] == []


def test_gallery_ties_go_to_the_first_sorted_name() -> None:
    gallery = FaceGallery()
    gallery.add("zoe", _unit(5))
    gallery.add("adam", _unit(5))
    assert gallery.names == ("adam", "zoe")
    assert gallery.match(_unit(5))[0] == ["adam"]


def test_gallery_save_load_round_trip_is_exact(tmp_path: Path) -> None:
    gallery = FaceGallery()
    gallery.add("bob", np.stack([_unit(1), _unit(2)]))
    gallery.add("amy", _unit(3))
    path = tmp_path / "gallery.json"
    gallery.save(path)
    data = json.loads(path.read_text())
    assert data["format"] == "carpe.face_gallery" and data["version"] == 1
    assert sorted(data["people"]) == ["amy", "bob"] and len(data["people"]["bob"]) == 2
    loaded = FaceGallery.load(path)
    assert loaded.names == gallery.names
    for name in gallery.names:
        assert np.array_equal(loaded.vectors_of(name), gallery.vectors_of(name))


def test_gallery_errors(tmp_path: Path) -> None:
    with pytest.raises(GalleryError, match="empty"):
        FaceGallery().match(_unit(1))
    with pytest.raises(GalleryError, match="not found"):
        FaceGallery.load(tmp_path / "missing.json")
    corrupt = tmp_path / "corrupt.json"
    corrupt.write_text('{"format": "carpe.face_gallery", "version": 1, "people": {"bob": [[0.1, ')
    with pytest.raises(GalleryError, match="not valid JSON"):
        FaceGallery.load(corrupt)
    wrong_format = tmp_path / "wrong_format.json"
    wrong_format.write_text(json.dumps({"format": "something.else", "version": 1, "people": {}}))
    with pytest.raises(GalleryError, match="not a face gallery"):
        FaceGallery.load(wrong_format)
    wrong_version = tmp_path / "wrong_version.json"
    wrong_version.write_text(json.dumps({"format": "carpe.face_gallery", "version": 99, "people": {}}))
    with pytest.raises(GalleryError, match="version"):
        FaceGallery.load(wrong_version)
    short = tmp_path / "short.json"
    short.write_text(json.dumps({"format": "carpe.face_gallery", "version": 1, "people": {"bob": [[0.1] * 127]}}))
    with pytest.raises(GalleryError, match="length 128"):
        FaceGallery.load(short)
    with pytest.raises(GalleryError, match="length 128"):
        FaceGallery().add("bob", np.zeros(64))
    with pytest.raises(GalleryError, match="NaN"):
        FaceGallery().add("bob", np.full(FACE_VECTOR_DIM, np.nan))


def test_dlib_rectangle_squares_the_yunet_box() -> None:
    rect = DlibFaceEncoder.dlib_rectangle((100.0, 50.0, 200.0, 190.0))  # 100 wide, 140 tall
    assert rect.width() == rect.height() == 110
    assert (rect.left() + rect.right()) / 2 == pytest.approx(150, abs=1)
    assert (rect.top() + rect.bottom()) / 2 == pytest.approx(120 + 0.06 * 140, abs=1)


def test_face_turn_is_zero_for_a_frontal_face_and_grows_with_yaw() -> None:
    frontal = np.array([[40, 50, 60, 50, 50, 60, 42, 70, 58, 70]], np.float32)
    turned = frontal.copy()
    turned[0, 4] = 58  # nose tip towards the left eye
    assert face_turn(frontal)[0] == pytest.approx(0.0)
    assert face_turn(turned)[0] == pytest.approx(0.4)


# --- real data -----------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def config() -> FaceConfig:
    return FaceConfig()


@pytest.fixture(scope="module")
def knn_recognizer(config: FaceConfig) -> FaceRecognizer:
    """Four of the five knn_examples people enrolled; kit_harington is left out as the unknown person."""
    recognizer = FaceRecognizer(config)
    for folder in sorted(p for p in (KNN / "train").iterdir() if p.is_dir() and p.name != "kit_harington"):
        images = sorted(p for p in folder.iterdir() if p.suffix.lower() in (".jpg", ".jpeg", ".png"))
        vectors = recognizer.enroll(folder.name, images)
        assert len(vectors) == len(images) and all(v.shape == (FACE_VECTOR_DIM,) for v in vectors)
    return recognizer


def _recognize(recognizer: FaceRecognizer, path: Path):
    return recognizer.recognize(Frame(0, 0, read_image(path)))


@needs_faces
@needs_yunet
def test_same_person_across_enrolment_images_is_well_under_tolerance(knn_recognizer: FaceRecognizer) -> None:
    for name in ("obama", "biden", "rose_leslie"):
        first, second = knn_recognizer.gallery.vectors_of(name)
        assert np.linalg.norm(first - second) < 0.5, name
    obama, biden = knn_recognizer.gallery.vectors_of("obama")[0], knn_recognizer.gallery.vectors_of("biden")[0]
    assert np.linalg.norm(obama - biden) > 0.7


@needs_faces
@needs_yunet
@pytest.mark.parametrize(
    ("image", "expected"),
    [
        ("obama1.jpg", {"obama"}),
        ("alex_lacamoire1.jpg", {"alex_lacamoire"}),
        ("obama_and_biden.jpg", {"obama", "biden"}),  # a third face, turned away in the background, is not embedded
        ("kit_with_rose.jpg", {"rose_leslie"}),  # Kit Harington is not enrolled
        ("johnsnow_test1.jpg", set()),  # Kit Harington again
    ],
)
def test_knn_test_images_are_recognised(knn_recognizer: FaceRecognizer, image: str, expected: set[str]) -> None:
    faces = _recognize(knn_recognizer, KNN / "test" / image)
    named = [n for n in faces.names if n is not None]
    assert set(named) == expected and len(named) == len(expected)
    assert faces.vectors is not None and faces.vectors.shape == (len(faces), FACE_VECTOR_DIM)
    for name, distance in zip(faces.names, faces.distances, strict=True):
        assert (distance <= 0.6) == (name is not None)


@needs_faces
@needs_yunet
def test_unknown_person_is_not_matched(knn_recognizer: FaceRecognizer) -> None:
    faces = _recognize(knn_recognizer, KNN / "test" / "johnsnow_test1.jpg")
    assert len(faces) == 1 and faces.names == (None,) and faces.distances[0] > 0.6


@needs_faces
@needs_yunet
def test_two_people_gives_two_faces(config: FaceConfig) -> None:
    boxes, scores, landmarks = YuNetFaceDetector(config).detect(read_image(FACES / "two_people.jpg"))
    assert boxes.shape == (2, 4) and scores.shape == (2,) and landmarks.shape == (2, 10)
    assert boxes.dtype == np.float32 and np.all(scores >= config.score_threshold)
    assert np.all(boxes[:, 2] > boxes[:, 0]) and np.all(boxes[:, 3] > boxes[:, 1])


@needs_faces
@needs_yunet
def test_min_face_size_and_clipping(config: FaceConfig) -> None:
    image = read_image(FACES / "two_people.jpg")
    assert len(YuNetFaceDetector(FaceConfig(min_face_size=10_000)).detect(image)[0]) == 0
    shifted = image[60:, 300:]  # cut the top of both heads off
    boxes, _, _ = YuNetFaceDetector(config).detect(shifted)
    assert len(boxes) >= 1 and np.any(boxes[:, 1] == 0)  # a box that reached above the image, clipped
    assert (
        np.all(boxes >= 0)
        and np.all(boxes[:, [0, 2]] <= shifted.shape[1])
        and np.all(boxes[:, [1, 3]] <= shifted.shape[0])
    )


@needs_faces
@needs_yunet
def test_embeddings_are_deterministic(knn_recognizer: FaceRecognizer, config: FaceConfig) -> None:
    image = read_image(KNN / "test" / "obama_and_biden.jpg")
    first = knn_recognizer.recognize(Frame(0, 0, image))
    second = knn_recognizer.recognize(Frame(0, 0, image.copy()))
    fresh = FaceRecognizer(config, knn_recognizer.gallery).recognize(Frame(0, 0, image))
    for other in (second, fresh):
        assert np.array_equal(first.boxes, other.boxes) and np.array_equal(first.vectors, other.vectors)
        assert first.names == other.names and np.array_equal(first.distances, other.distances)


@needs_faces
@needs_yunet
def test_enrolment_errors_name_the_file(config: FaceConfig, tmp_path: Path) -> None:
    recognizer = FaceRecognizer(config)
    blank = tmp_path / "blank.png"
    cv2.imwrite(str(blank), np.full((240, 320, 3), 127, np.uint8))
    with pytest.raises(FaceError, match="no frontal face found in .*blank.png"):
        recognizer.enroll("nobody", [blank])
    garbage = tmp_path / "garbage.jpg"
    garbage.write_text("not an image")
    with pytest.raises(FaceError, match="cannot read image .*garbage.jpg"):
        recognizer.enroll("nobody", [garbage])
    with pytest.raises(FaceError, match="cannot read image .*missing.jpg"):
        recognizer.enroll("nobody", [tmp_path / "missing.jpg"])
    with pytest.raises(FaceError, match="no images"):
        recognizer.enroll("nobody", [])
    assert len(recognizer.gallery) == 0  # nothing half-enrolled
    # several faces: refused (a bystander could be enrolled), unless forced; then the largest is enrolled
    with pytest.raises(FaceError, match="two_people.jpg shows 2 faces, not one"):
        recognizer.enroll("largest", [FACES / "two_people.jpg"])
    assert len(recognizer.gallery) == 0
    notes: list[str] = []
    vectors = recognizer.enroll("largest", [FACES / "two_people.jpg"], force=True, note=notes.append)
    assert notes == [f"{FACES / 'two_people.jpg'}: 2 faces, the largest enrolled as 'largest' (--force)"]
    boxes, _ = recognizer.frontal_faces(read_image(FACES / "two_people.jpg"))
    largest = int(np.argmax((boxes[:, 2] - boxes[:, 0]) * (boxes[:, 3] - boxes[:, 1])))
    expected = recognizer.encoder.encode(read_image(FACES / "two_people.jpg"), boxes[largest : largest + 1])[0]
    assert np.array_equal(vectors[0], expected)


@needs_faces
@needs_yunet
def test_empty_gallery_gives_unnamed_faces(config: FaceConfig) -> None:
    faces = FaceRecognizer(config).recognize(Frame(3, 0, read_image(FACES / "two_people.jpg")))
    assert faces.frame_index == 3 and len(faces) == 2
    assert faces.names == (None, None) and np.all(np.isinf(faces.distances))


# --- the Hamilton clip ---------------------------------------------------------------------------


class _TimedDetector(YuNetFaceDetector):
    seconds, calls = 0.0, 0

    def detect(self, image_bgr: np.ndarray):
        started = time.perf_counter()
        try:
            return super().detect(image_bgr)
        finally:
            self.seconds += time.perf_counter() - started
            self.calls += 1


class _TimedEncoder(DlibFaceEncoder):
    seconds, faces = 0.0, 0

    def encode(self, image_bgr: np.ndarray, boxes: np.ndarray) -> np.ndarray:
        started = time.perf_counter()
        try:
            return super().encode(image_bgr, boxes)
        finally:
            self.seconds += time.perf_counter() - started
            self.faces += len(boxes)


@pytest.fixture(scope="module")
def hamilton(config: FaceConfig) -> list:
    """Faces of every frame of the clip with both portraits enrolled; prints the timings."""
    if not CLIP.is_file():
        pytest.skip(f"clip not found: {CLIP}")
    detector, encoder = _TimedDetector(config), _TimedEncoder()
    recognizer = FaceRecognizer(config, detector=detector, encoder=encoder)
    recognizer.enroll(LIN, [FACES / "lin-manuel-miranda.png"])
    recognizer.enroll(ALEX, [FACES / "alex-lacamoire.png"])
    detector.seconds, detector.calls, encoder.seconds, encoder.faces = 0.0, 0, 0.0, 0
    capture = cv2.VideoCapture(str(CLIP))
    results = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        assert image.shape == (360, 640, 3)
        results.append(recognizer.recognize(Frame(len(results), len(results) * 33_366_667, image)))
    capture.release()
    assert len(results) == 275
    print(
        f"\nYuNet {detector.seconds / detector.calls * 1000:.1f} ms/frame (640x360), "
        f"dlib {encoder.seconds / max(encoder.faces, 1) * 1000:.1f} ms/face over {encoder.faces} faces"
    )
    return results


@needs_faces
@needs_yunet
@pytest.mark.slow
def test_hamilton_both_names_recognised(hamilton: list) -> None:
    lin_frames = [f.frame_index for f in hamilton if LIN in f.names]
    alex_frames = [f.frame_index for f in hamilton if ALEX in f.names]
    # Lin-Manuel sings facing the camera in frames ~82-210; Alex is small at the piano in the first
    # frames and otherwise in profile (not embedded), so he is named rarely.
    assert len(lin_frames) >= 100
    assert sum(82 <= i <= 210 for i in lin_frames) >= 100
    assert 1 <= len(alex_frames) and all(i < 20 for i in alex_frames)
    # the audience shot at the end shows nobody enrolled
    assert not any(n for f in hamilton[215:] for n in f.names)


@needs_faces
@needs_yunet
@pytest.mark.slow
def test_hamilton_never_two_names_on_one_face(hamilton: list) -> None:
    for faces in hamilton:
        named = [n for n in faces.names if n is not None]
        assert len(named) == len(set(named)), f"frame {faces.frame_index}: a name on two faces"
    # Follow each face through the clip by overlap with the previous frame; a followed face keeps one name.
    chains: list[set[str]] = []
    previous: list[tuple[np.ndarray, int]] = []
    for faces in hamilton:
        current = []
        for box, name in zip(faces.boxes, faces.names, strict=True):
            link = max(previous, key=lambda p: _iou(p[0], box), default=None)
            chain = link[1] if link is not None and _iou(link[0], box) > 0.3 else len(chains)
            if chain == len(chains):
                chains.append(set())
            if name is not None:
                chains[chain].add(name)
            current.append((box, chain))
        previous = current
    assert all(len(names) <= 1 for names in chains), [sorted(c) for c in chains if len(c) > 1]
