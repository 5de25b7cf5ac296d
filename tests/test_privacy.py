"""Privacy: `record.blur_faces` blurs faces in the recorded images, never in what the pipeline decides from.

The target-face rule and the blur's geometry by hand; then real `carpe run --record` sessions of the two-person
Hamilton clip, read back from the MCAP and checked with YuNet and dlib. The target is Lin-Manuel Miranda (on stage,
right, in frames 0-19; in close-up facing the camera from frame 82), the bystander Alex Lacamoire (at the piano, left,
in frames 0-19; in profile close-up in frames 20-50 and 71-81, beside the audience). The target is not followed in
frames 20-81 (at the cut to frame 20 the tracker hands Lin's ID to Alex for one frame, far from the model), so every
face there is blurred. dlib gives a blurred face region 0.6-0.7 from Alex's portrait whoever it was (as it gives most
of the audience's un-blurred faces), so for Alex the distance check cannot have a wide margin: YuNet's is the strong one.
"""

from __future__ import annotations

import json
import threading
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from carpe import models
from carpe.boxes import iou
from carpe.cli import main
from carpe.config import ConfigError, FaceConfig, RecordConfig, load_config
from carpe.perception.faces import DlibFaceEncoder, FaceGallery, YuNetFaceDetector
from carpe.types import Decision, Detections, Faces, Frame, Tracks
from recorder import codec
from recorder.format import TOPIC_DECISION
from recorder.privacy import (
    FOLLOW_GAP,
    PRIVACY_FACES,
    PRIVACY_THREADS,
    WHOLE_FRAME_EVERY,
    FaceBlur,
    blur_region,
    blurred_region,
    face_blur,
    input_side,
    inside_share,
    merged_regions,
    privacy_detector,
    same_face,
    target_face,
    target_known,
)
from recorder.session import Session
from recorder.video import ImageReader
from tests.conftest import FACES, needs_faces

CLIP = FACES / "short_hamilton_clip.mp4"
TARGET, BYSTANDER = "lin-manuel-miranda", "alex-lacamoire"
FRAMES = 90  # the bystanders recording: both on stage (0-19), Alex and the audience (20-81), Lin's close-up (82-89)
SHORT = 22  # the "none" and "all" recordings: the target is picked (frame 0) and kept, then the cut at frame 20
TOLERANCE = 0.6  # face_recognition's: the same person at a distance <= 0.6

needs_yunet = pytest.mark.skipif(
    models.find(FaceConfig().detector_model) is None,
    reason=f"YuNet model {FaceConfig().detector_model} not found (set CARPE_MODELS)",
)


def _decision(box=(100.0, 50.0, 200.0, 350.0), source="mot", distance=0.5, threshold=1.0) -> Decision:
    if box is None:
        return Decision(0, 0, None, None, "none", None, threshold)
    return Decision(0, 0, 7, box, source, distance, threshold)


# --- the rule and the geometry, by hand ---------------------------------------------------------------------


def test_inside_share_and_same_face_by_hand() -> None:
    box = (100, 50, 200, 350)
    faces = np.array([[130, 60, 170, 110], [190, 60, 230, 110], [105, 40, 145, 90], [300, 60, 340, 110]])
    # fully in; 10 of 40 px wide in; 40 of 50 px high in; out
    assert inside_share(faces, box).tolist() == [1.0, 0.25, 0.8, 0.0]
    assert inside_share(np.array([[5, 5, 5, 9]]), box).tolist() == [0.0]  # an empty box
    # a mouth region inside a face is that face; two faces side by side are two
    assert same_face([140, 90, 160, 105], [130, 60, 170, 110]) and same_face([130, 60, 170, 110], [140, 90, 160, 105])
    assert not same_face([130, 60, 170, 110], [165, 60, 205, 110])  # 5 of 40 px overlap


def test_target_face_rule_by_hand() -> None:
    known = _decision()  # box 100-200 x 50-350: its top centre is (150, 50)
    face = [130, 60, 170, 110]  # centre (150, 85): 35 px from the top centre
    assert target_face(np.array([face]), known).tolist() == [0]
    # partly in (a quarter of its area): not the target's face, and the target's is still found
    assert target_face(np.array([[190, 60, 230, 110]]), known).tolist() == []
    assert target_face(np.array([[190, 60, 230, 110], face]), known).tolist() == [1]
    # 80 % in (the top of the head above the box): in
    assert target_face(np.array([[105, 40, 145, 90]]), known).tolist() == [0]
    assert target_face(np.array([[300, 60, 340, 110]]), known).tolist() == []  # outside
    # two faces in the box: a hand low in it (centre (125, 170), 122.6 px away) leaves the nearest the target's ...
    assert target_face(np.array([[110, 150, 140, 190], face]), known).tolist() == [1]
    # ... one at 54.1 px (> 1.5 x 35 = 52.5) too; one at 39.1 px (< 52.5) is a second head: both blurred
    assert target_face(np.array([face, [160, 70, 200, 120]]), known).tolist() == [0]
    assert target_face(np.array([face, [165, 55, 195, 95]]), known).tolist() == []
    # a part of the target's face found beside it (a mouth) is the target's face too
    assert target_face(np.array([face, [140, 90, 160, 105]]), known).tolist() == [0, 1]
    # no target, or a target in doubt: nobody's face is spared
    assert target_face(np.array([face]), _decision(None)).tolist() == []
    assert not target_known(_decision(distance=2.0, threshold=1.0))  # the kept ID far from the model
    assert target_face(np.array([face]), _decision(distance=2.0, threshold=1.0)).tolist() == []
    # ... unless the target's face was recognised in the box, or there is no model or threshold yet
    assert target_face(np.array([face]), _decision(source="face", distance=2.0)).tolist() == [0]
    assert target_face(np.array([face]), _decision(threshold=None)).tolist() == [0]
    assert target_face(np.array([face]), _decision(distance=None)).tolist() == [0]
    assert target_face(np.zeros((0, 4)), known).tolist() == []


def test_blurred_region_by_hand() -> None:
    # 20 x 40 box grown by 0.4 of each side: 8 px left and right, 16 px up and down
    assert blurred_region((10, 20, 30, 60), 100, 100) == (2, 4, 38, 76)
    assert blurred_region((0, 0, 10, 10), 100, 100) == (0, 0, 14, 14)  # clipped to the image
    assert blurred_region((90.5, 95, 99.5, 100), 100, 100) == (86, 93, 100, 100)  # 9 x 5: grown 3.6 and 2, rounded out


def test_blur_region_changes_only_its_region() -> None:
    rng = np.random.default_rng(3)
    image = rng.integers(0, 256, (60, 80, 3), dtype=np.uint8)
    before = image.copy()
    blur_region(image, (10, 20, 50, 40))
    outside = np.ones(image.shape[:2], bool)
    outside[20:40, 10:50] = False
    assert np.array_equal(image[outside], before[outside])
    # the region is a smooth blob: a noise image's pixel-to-pixel steps shrink twentyfold or more
    inside_steps = np.abs(np.diff(image[20:40, 10:50].astype(int), axis=1)).mean()
    assert inside_steps * 20 < np.abs(np.diff(before[20:40, 10:50].astype(int), axis=1)).mean()
    blur_region(image, (5, 5, 5, 9))  # an empty region changes nothing
    assert np.array_equal(image[outside], before[outside])


def test_blur_faces_is_validated() -> None:
    assert RecordConfig().blur_faces == "none"  # today's recordings, unchanged
    assert load_config(overrides=["record.blur_faces=bystanders"]).record.blur_faces == "bystanders"
    with pytest.raises(ConfigError, match="record.blur_faces must be one of none, bystanders, all"):
        RecordConfig(blur_faces="faces")
    assert face_blur(RecordConfig()) is None


# --- FaceBlur on a real portrait -------------------------------------------------------------------------------


class _CountingDetector(YuNetFaceDetector):
    calls = 0

    def detect(self, image_bgr):
        self.calls += 1
        return super().detect(image_bgr)


def _counting_privacy_detector() -> _CountingDetector:
    return _CountingDetector(PRIVACY_FACES, threads=PRIVACY_THREADS)


@needs_faces
@needs_yunet
def test_face_blur_on_a_portrait_copies_memoises_and_is_shared_between_threads() -> None:
    image = cv2.imread(str(FACES / "two_people.jpg"))
    result = SimpleNamespace(frame=Frame(5, 1000, image), decision=_decision(None))
    before = result.frame.image.copy()
    finder = privacy_detector()
    faces, scores, _ = finder.detect(image)
    assert len(faces) == 4 and np.sum(scores >= 0.7) == 2  # the two people, and two spots YuNet scores 0.3-0.5

    blur = FaceBlur("all", _counting_privacy_detector())
    shown = [None] * 4
    threads = [threading.Thread(target=lambda i=i: shown.__setitem__(i, blur.image_of(result))) for i in range(4)]
    for thread in threads:
        thread.start()
    for thread in threads:
        thread.join()
    assert all(image is shown[0] for image in shown)  # one blurred image for every consumer ...
    searches = blur.detector.calls
    assert searches == blur.apply(result).searches >= 2  # ... from one search of the frame, and one of the blur
    assert blur.apply(result).whole_frame  # (a frame not in a sequence: the whole frame, each time)
    assert np.array_equal(result.frame.image, before)  # the frame loop's image is untouched
    assert not shown[0].flags.writeable
    assert len(finder.detect(shown[0])[0]) == 0 and blur.apply(result).faces_blurred == 4

    # another Frame with the same index and stamp (another run) is searched, not taken for the first
    other = SimpleNamespace(frame=Frame(5, 1000, np.zeros_like(image)), decision=result.decision)
    assert blur.apply(other).faces_blurred == 0 and blur.detector.calls == searches + 1

    # "bystanders": the face in the target's box is left as it is, the other blurred
    left = min(faces[scores >= 0.7].tolist())
    x1, y1, x2, y2 = left
    target_box = (x1 - 20, y1 - 10, x2 + 20, y2 + 2 * (y2 - y1))  # holds the left person's face and nobody else's
    spared = FaceBlur("bystanders", privacy_detector()).apply(
        SimpleNamespace(frame=result.frame, decision=_decision(target_box, source="face"))
    )
    assert spared.faces_blurred == 3 and np.allclose(spared.kept, [left])
    found = finder.detect(spared.image)[0]
    assert len(found) == 1 and iou(found[0], left) > 0.9


def test_regions_by_hand() -> None:
    # overlapping regions are joined (transitively), touching ones are not; the order given does not matter
    joined = merged_regions([(50, 0, 60, 10), (0, 0, 10, 10), (5, 5, 20, 20), (18, 0, 30, 4), (60, 0, 70, 10)])
    assert joined == [(0, 0, 30, 20), (50, 0, 60, 10), (60, 0, 70, 10)]
    assert merged_regions([(60, 0, 70, 10), (18, 0, 30, 4), (5, 5, 20, 20), (0, 0, 10, 10)])[0] == (0, 0, 30, 20)
    assert merged_regions([(5, 5, 5, 9)]) == []
    # a region input's side: multiples of 32, then of 64 from 256, of 128 from 512
    assert [input_side(p) for p in (1, 32, 33, 256, 257, 300, 512, 513)] == [32, 32, 64, 256, 320, 320, 512, 640]


def _sequence_frame(image: np.ndarray, index: int, faces: np.ndarray) -> SimpleNamespace:
    """A frame of a run: a person box below each of `faces` (the pipeline's detections and tracks), no target and
    no face recognition."""
    people = np.array([[x1 - 20, y1 - 10, x2 + 20, y2 + 3 * (y2 - y1)] for x1, y1, x2, y2 in faces], np.float32)
    scores = np.ones(len(people), np.float32)
    return SimpleNamespace(
        frame=Frame(index, 1000 * (index + 1), image),
        detections=Detections(index, people, scores),
        tracks=Tracks(index, np.arange(1, len(people) + 1), people, scores),
        faces=Faces.empty(index),
        faces_ran=False,
        decision=_decision(None),
    )


@needs_faces
@needs_yunet
def test_the_sequence_searches_regions_between_whole_frames_and_a_live_view_never_changes_it() -> None:
    # the portrait at half size in a corner of a frame of its size: faces (and the regions around them) a small
    # part of the frame, as a camera's are (close-ups make regions of most of the frame: the whole frame is searched)
    portrait = cv2.imread(str(FACES / "two_people.jpg"))
    image = np.zeros_like(portrait)
    small = cv2.resize(portrait, (portrait.shape[1] // 2, portrait.shape[0] // 2), interpolation=cv2.INTER_AREA)
    image[: small.shape[0], : small.shape[1]] = small
    finder = privacy_detector()
    people = finder.detect(image)[0]  # the two people, whose person boxes the frames give
    x1, y1, x2, y2 = (int(v) for v in people[0])
    image[400 : 400 + y2 - y1, 800 : 800 + x2 - x1] = image[y1:y2, x1:x2]  # a face outside every person box
    faces = finder.detect(image)[0]
    assert len(people) == 2 and len(faces) == 3
    indices = [0, 1, 2, 3, 3 + FOLLOW_GAP + 1, 3 + FOLLOW_GAP + 2, WHOLE_FRAME_EVERY, WHOLE_FRAME_EVERY + 1]
    frames = [_sequence_frame(image, index, people) for index in indices]

    alone = FaceBlur("all", privacy_detector())
    recorded = [alone.apply(result) for result in frames]
    # the whole frame first on frame 0, after a gap of more than FOLLOW_GAP frames, and every WHOLE_FRAME_EVERY-th
    assert [done.whole_frame for done in recorded] == [True, False, False, False, True, False, True, False]
    for done in recorded:  # between them, the person boxes and the faces followed (the third): every face, blurred
        assert done.faces_blurred == 3 and len(finder.detect(done.image)[0]) == 0

    # a live view asking for frames ahead of the recorder (and skipping some) searches the whole frame itself and
    # does not change what the recorder blurs: the same boxes, in the same order
    shared = FaceBlur("all", privacy_detector())
    for number, result in enumerate(frames):
        if number + 2 < len(frames):
            shared.image_of(frames[number + 2])
        done = shared.apply(result)
        assert (
            np.array_equal(done.blurred, recorded[number].blurred) and done.whole_frame == recorded[number].whole_frame
        )
    assert shared.image_of(frames[3]) is shared.apply(frames[3]).image  # behind: the recorder's plan, not a search


# --- real recordings of the Hamilton clip --------------------------------------------------------------------


@pytest.fixture(scope="module")
def gallery(tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("privacy") / "gallery.json"
    for name in (TARGET, BYSTANDER):
        result = CliRunner().invoke(main, ["faces", "enroll", name, str(FACES / f"{name}.png"), "--gallery", str(path)])
        assert result.exit_code == 0, result.output
    return path


def _record(gallery: Path, path: Path, mode: str, frames: int) -> Path:
    """`carpe run CLIP --target face:TARGET --record PATH --set record.blur_faces=MODE`, the real command."""
    args = ["run", str(CLIP), "--target", f"face:{TARGET}", "--gallery", str(gallery), "--max-frames", str(frames)]
    args += ["--record", str(path), "--set", f"record.blur_faces={mode}", "--quiet"]
    # JPEG, as `_as_recorded_unblurred` encodes: each 8 x 8 block on its own, so what is blurred elsewhere does not
    # move the target's face by the codec (H.264's rate control does, by up to 0.045 at the clip's frames 8 and 14:
    # over the 0.6 of a match from 0.57-0.59)
    args += ["--set", "record.image_format=jpeg"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    return path


@pytest.fixture(scope="module")
def recordings(gallery, tmp_path_factory) -> dict[str, Path]:
    if not CLIP.is_file():
        pytest.skip(f"clip not found: {CLIP}")
    folder = tmp_path_factory.mktemp("privacy")
    return {
        "bystanders": _record(gallery, folder / "bystanders.mcap", "bystanders", FRAMES),
        "none": _record(gallery, folder / "none.mcap", "none", SHORT),
        "all": _record(gallery, folder / "all.mcap", "all", SHORT),
    }


@pytest.fixture(scope="module")
def source_frames() -> list[np.ndarray]:
    """The clip's frames as the camera loop saw them (un-blurred)."""
    capture = cv2.VideoCapture(str(CLIP))
    frames = []
    while len(frames) < FRAMES:
        ok, image = capture.read()
        assert ok
        frames.append(image)
    capture.release()
    return frames


def _recorded_images(path: Path) -> list[np.ndarray]:
    session = Session(path)
    topic = session.image_topic()
    images = ImageReader(session, topic)
    return [images.image(index, stamp, bundle[topic]) for index, stamp, bundle in session.frames([topic])]


def _as_recorded_unblurred(image: np.ndarray) -> np.ndarray:
    """The frame as a `record.blur_faces=none` session records it: JPEG at the default quality, decoded."""
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, RecordConfig().jpeg_quality])
    assert ok
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


def _distinct_faces(boxes: np.ndarray) -> int:
    """Faces among detections: one that is `same_face` as one counted before (a mouth, an eye) is that face."""
    counted: list = []
    for box in boxes:
        if not any(same_face(box, face) for face in counted):
            counted.append(box)
    return len(counted)


def _found_again(face, found: np.ndarray) -> bool:
    """Whether a face of the un-blurred frame is among the faces found in the recorded one."""
    return any(same_face(face, box) or iou(face, box) >= 0.3 for box in found)


@needs_faces
@needs_yunet
@pytest.mark.slow
def test_bystanders_faces_are_not_found_nor_recognised_the_targets_still_is(recordings, source_frames, gallery):
    session = Session(recordings["bystanders"])
    recorded = _recorded_images(recordings["bystanders"])
    assert len(recorded) == FRAMES
    decisions = [codec.decision_from_pb(m)[0] for _, _, m in session.messages([TOPIC_DECISION])]
    finder = privacy_detector()  # the same YuNet at the same threshold as what blurred them (0.3)
    encoder, portraits = DlibFaceEncoder(), FaceGallery.load(gallery)

    others_found = target_kept = shown_two = 0
    before_blurring = []  # per frame: the faces found in the camera's frame, their scores, the target's among them
    for index in range(FRAMES):
        faces, scores, _ = finder.detect(source_frames[index])
        spared = target_face(faces, decisions[index])
        before_blurring.append((faces, scores, spared))
        found, _, _ = finder.detect(recorded[index])
        shown_two += _distinct_faces(found) >= 2  # the target's face is left: one face may be found
        for i, face in enumerate(faces):
            if i not in spared:  # every face but the target's: not found in the recorded frame
                others_found += 1
                assert not _found_again(face, found), f"frame {index}: a face at {face.round()} is found again"
        target_kept += len(spared) > 0
    # the target is followed and sure in frames 0-19 and 82-89 (not at the cut, frame 20): its face is left there
    assert target_kept == 28 and others_found >= 150
    # YuNet on the whole recorded frame finds two faces or more in at most one (un-blurred: in 82): a spot of
    # 0.3-0.4 beside the target's face, no bystander's (those were checked above; benchmarks/privacy_strength.py
    # --protection counts the clip's 275 frames)
    assert shown_two <= 1

    # Alex, wherever he is (hand-checked on the clip: the face left of x = 150 at the piano in frames 0-19, the one
    # wider than 120 px in the profile close-up of frames 20-81): no longer his face
    alex_column, lin_column = portraits.names.index(BYSTANDER), portraits.names.index(TARGET)
    alex_frames = alex_matched = 0
    for index in range(82):
        faces, scores, _ = before_blurring[index]
        at_the_piano = (faces[:, 2] < 150) & (scores >= 0.7)
        in_close_up = faces[:, 2] - faces[:, 0] > 120
        alex = faces[at_the_piano if index < 20 else in_close_up]
        if len(alex) == 0:
            continue
        alex_frames += 1
        _, after = portraits.distances(encoder.encode(recorded[index], alex))
        assert np.all(after[:, alex_column] > TOLERANCE), (index, after[:, alex_column])
        if 25 <= index <= 42:  # where his profile matches his portrait un-blurred (0.54-0.60; elsewhere 0.60-0.78)
            _, before = portraits.distances(encoder.encode(_as_recorded_unblurred(source_frames[index]), alex))
            alex_matched += int(np.any(before[:, alex_column] <= TOLERANCE))
    # blurred: 0.605-0.71 from his portrait; un-blurred his profile matched it in 9 of those frames (hand-checked)
    assert alex_frames >= 60 and alex_matched >= 8

    # Lin, in every frame where his face matched his portrait un-blurred (as recorded without blurring): still does
    lin_matched = 0
    for index in range(FRAMES):
        faces, _, spared = before_blurring[index]
        if len(spared) == 0:
            continue
        face = faces[spared[:1]]
        _, before = portraits.distances(encoder.encode(_as_recorded_unblurred(source_frames[index]), face))
        if before[0, lin_column] > TOLERANCE:
            continue
        lin_matched += 1
        _, after = portraits.distances(encoder.encode(recorded[index], face))
        assert after[0, lin_column] <= TOLERANCE, (index, before[0, lin_column], after[0, lin_column])
    assert lin_matched >= 18  # on stage in 0-9 and 12-14, in close-up from 82 (hand-checked on the clip)

    # what was done is on record (faces, not detections: a face found twice in a frame counts once)
    assert int(session.recording["faces_blurred"]) >= 0.95 * others_found
    assert session.recording["blur_faces"] == "bystanders"
    assert FaceConfig().detector_model in session.models  # the privacy detector, though face fusion's is the same


@needs_faces
@needs_yunet
@pytest.mark.slow
def test_all_leaves_no_face_to_find(recordings, source_frames):
    recorded = _recorded_images(recordings["all"])
    assert len(recorded) == SHORT
    carpe_faces = YuNetFaceDetector(FaceConfig())  # what face recognition finds faces with (score 0.7)
    finder = privacy_detector()
    faces_before = 0
    for index, image in enumerate(recorded):
        assert len(carpe_faces.detect(image)[0]) == 0, f"frame {index}: a face found"
        before, _, _ = finder.detect(source_frames[index])
        faces_before += len(before)
        found, _, _ = finder.detect(image)  # at 0.3 something may be found, but on no face of the frame
        assert not any(_found_again(face, found) for face in before), f"frame {index}"
    assert faces_before >= 2 * SHORT


@needs_faces
@pytest.mark.slow
def test_blurring_never_reaches_the_decisions(recordings):
    """The same decisions with every face blurred (the target's too: had the pipeline seen that, it would never
    have recognised Lin), with bystanders blurred, and with nothing blurred."""
    none = Session(recordings["none"]).decision_records()
    assert len(none) == SHORT and sum(r["source"] == "face" for r in none) >= 3
    assert Session(recordings["all"]).decision_records() == none
    assert Session(recordings["bystanders"]).decision_records()[:SHORT] == none
    assert "faces_blurred" not in Session(recordings["none"]).recording  # "none" blurs nothing, says nothing


@needs_faces
@pytest.mark.slow
def test_a_replay_writes_the_recorded_blurred_images_as_they_are(recordings, tmp_path):
    source = recordings["bystanders"]
    out = tmp_path / "replayed.mcap"
    result = CliRunner().invoke(main, ["replay", str(source), "--out", str(out), "--set", "reid.threshold_k=2.5"])
    assert result.exit_code == 0, result.output
    topic = Session(source).image_topic()
    original = [m.data for _, _, m in Session(source).messages([topic])]
    assert [m.data for _, _, m in Session(out).messages([topic])] == original
    assert json.loads(Session(out).metadata["carpe.config"]["json"])["record"]["blur_faces"] == "bystanders"
    # a replay cannot blur or un-blur: asking is an error, not a session whose metadata says what it is not
    refused = CliRunner().invoke(
        main, ["replay", str(source), "--out", str(tmp_path / "x.mcap"), "--set", "record.blur_faces=none"]
    )
    assert refused.exit_code == 1 and "record.blur_faces: a replay writes the recorded images" in refused.output
    assert not (tmp_path / "x.mcap").exists()
