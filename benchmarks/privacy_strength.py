"""How strongly `record.blur_faces` must blur: YuNet on blurred faces of the two-person Hamilton clip.

    python benchmarks/privacy_strength.py [--step 2] [--protection]

Every --step-th frame of faces/short_hamilton_clip.mp4. The faces are those the privacy detector finds (YuNet at
recorder.privacy.PRIVACY_SCORE_THRESHOLD, 0.3, no minimum size); "all" of them are blurred, the image is JPEG-encoded
at the recorder's default quality and decoded, as a recording is read back.

Table 1, the blur's margin and sigma (one blur, no second search): the highest score YuNet (at 0.05) gives anything
on a blurred face (a detection overlapping the face's box by IoU > 0.2, or centred in it), and how many such
detections reach 0.3 (what the privacy detector would find). The chosen values are recorder.privacy.BLUR_MARGIN and
BLUR_SIGMA.

Table 2, the searches (recorder.privacy.FaceBlur with MAX_SEARCHES = 1, 2, 3, the chosen blur): what YuNet at 0.3
still finds anywhere in the recorded image (faces blurring brought up, or spots), how much of it lies on a face
found before blurring, and the time per frame on this machine (YuNet on one OpenCV thread).

--protection (instead of the tables): what a recording shows, with FaceBlur where it searches (the whole frame every
WHOLE_FRAME_EVERY-th frame, else regions). The pipeline runs as `carpe run` does (target face:lin-manuel-miranda,
both portraits enrolled) over the whole clip, then "bystanders" blurs every frame in order, JPEG as recorded; YuNet
at 0.3 on the whole recorded frame counts the frames still showing two faces or more (faces merged as
`same_face`: the target's is left, so one is expected), the bystander faces of the un-blurred frame found again,
and whether the target's face still matches its portrait (dlib, 0.6) where it did un-blurred. Then PETS09-S2L1
(200 frames, target box, faces off: person boxes only), "all": the faces YuNet finds before and after.
"""

from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from types import SimpleNamespace

import cv2
import numpy as np

import recorder.privacy as privacy
from carpe.boxes import iou
from carpe.config import FaceConfig, RecordConfig
from carpe.perception.faces import DlibFaceEncoder, FaceRecognizer, YuNetFaceDetector
from carpe.types import Decision, Frame

TARGET, BYSTANDER = "lin-manuel-miranda", "alex-lacamoire"

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
CLIP = DATA / "faces" / "short_hamilton_clip.mp4"
PETS = DATA / "pets09-s2l1" / "vtest.avi"
BLURS = [(0.25, 0.10), (0.25, 0.15), (0.25, 0.25), (0.4, 0.05), (0.4, 0.10), (0.4, 0.15), (0.4, 0.25), (0.5, 0.25)]
NOBODY = Decision(0, 0, None, None, "none", None, None)


def as_recorded(image: np.ndarray) -> np.ndarray:
    ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, RecordConfig().jpeg_quality])
    assert ok
    return cv2.imdecode(data, cv2.IMREAD_COLOR)


def on_face(detection, face) -> bool:
    x1, y1, x2, y2 = (float(v) for v in face)
    cx, cy = (detection[0] + detection[2]) / 2, (detection[1] + detection[3]) / 2
    return iou(detection, face) > 0.2 or (x1 <= cx <= x2 and y1 <= cy <= y2)


def distinct_faces(boxes) -> int:
    """Faces among detections: one that is `same_face` as one counted before is that face (a mouth, an eye)."""
    counted: list = []
    for box in boxes:
        if not any(privacy.same_face(box, face) for face in counted):
            counted.append(box)
    return len(counted)


def _results(source: str, target: str, overrides: list[str], frames: int | None) -> list:
    from carpe.runner import run_pipeline

    results: list = []
    run_pipeline(source, target, overrides=overrides, max_frames=frames, progress=False, on_frame=results.append)
    return results


def _blurred(mode: str, results: list) -> tuple[list, float]:
    """Every frame through one FaceBlur in order (as the recorder), and the blur's CPU seconds per frame."""
    blur = privacy.FaceBlur(mode, privacy.privacy_detector())
    started = time.process_time()
    done = [blur.apply(result) for result in results]
    return done, (time.process_time() - started) / len(results)


def protection() -> int:
    import tempfile

    finder = privacy.privacy_detector()
    with tempfile.TemporaryDirectory(prefix="carpe-privacy-") as tmp:
        gallery_path = Path(tmp) / "gallery.json"
        recognizer = FaceRecognizer(FaceConfig())
        for name in (TARGET, BYSTANDER):
            recognizer.enroll(name, [DATA / "faces" / f"{name}.png"])
        recognizer.gallery.save(gallery_path)
        results = _results(str(CLIP), f"face:{TARGET}", [f"faces.gallery={gallery_path}"], None)
    done, seconds = _blurred("bystanders", results)
    encoder, portraits = DlibFaceEncoder(), recognizer.gallery
    lin = portraits.names.index(TARGET)
    shown_two = before_two = found_again = matched = still = 0
    for result, blurred in zip(results, done, strict=True):
        source = result.frame.image
        faces = finder.detect(source)[0]
        recorded = as_recorded(blurred.image)
        found = finder.detect(recorded)[0]
        before_two += distinct_faces(finder.detect(as_recorded(source))[0]) >= 2
        shown_two += distinct_faces(found) >= 2
        spared = privacy.target_face(faces, result.decision)
        for i, face in enumerate(faces):
            if i not in spared and any(privacy.same_face(face, box) or iou(face, box) >= 0.3 for box in found):
                found_again += 1
        if len(spared):
            face = faces[spared[:1]]
            _, before = portraits.distances(encoder.encode(as_recorded(source), face))
            if before[0, lin] <= 0.6:
                matched += 1
                still += portraits.distances(encoder.encode(recorded, face))[1][0, lin] <= 0.6
    whole = sum(blurred.whole_frame for blurred in done)
    print(
        f"Hamilton clip, {len(results)} frames, bystanders (whole frame searched on {whole}): frames showing two "
        f"faces or more {shown_two} (un-blurred {before_two}); bystander faces found again {found_again}; the "
        f"target's face matches in {still} of the {matched} frames it matched un-blurred; blur "
        f"{seconds * 1000:.1f} ms CPU/frame"
    )
    results = _results(str(PETS), "box:633,242,42,81@0", [], 200)
    done, seconds = _blurred("all", results)
    before = [len(finder.detect(as_recorded(r.frame.image))[0]) for r in results]
    after = [len(finder.detect(as_recorded(blurred.image))[0]) for blurred in done]
    whole = sum(blurred.whole_frame for blurred in done)
    print(
        f"PETS09-S2L1, {len(results)} frames, all (whole frame searched on {whole}): faces found {sum(before)} in "
        f"{sum(n > 0 for n in before)} frames un-blurred, {sum(after)} in {sum(n > 0 for n in after)} blurred; "
        f"blur {seconds * 1000:.1f} ms CPU/frame"
    )
    return 0


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--step", type=int, default=2, help="every STEP-th frame of the clip (default 2)")
    parser.add_argument("--protection", action="store_true", help="what recordings show (see the docstring)")
    args = parser.parse_args()
    if not CLIP.is_file():
        print(f"clip not found: {CLIP} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.protection:
        return protection()
    capture = cv2.VideoCapture(str(CLIP))
    frames = []
    while True:
        ok, image = capture.read()
        if not ok:
            break
        frames.append(image)
    frames = frames[:: args.step]
    finder = privacy.privacy_detector()
    anything = YuNetFaceDetector(FaceConfig(score_threshold=0.05, min_face_size=0), threads=privacy.PRIVACY_THREADS)
    faces = [finder.detect(image)[0] for image in frames]
    print(f"{len(frames)} frames, {sum(len(f) for f in faces)} faces found at {privacy.PRIVACY_SCORE_THRESHOLD}")

    print("\nmargin  sigma  highest YuNet score on a blurred face  detections >= 0.3 on one")
    for margin, sigma in BLURS:
        highest, found = 0.0, 0
        for image, boxes in zip(frames, faces, strict=True):
            if len(boxes) == 0:
                continue
            blurred = image.copy()
            height, width = image.shape[:2]
            for box in boxes:
                privacy.blur_region(blurred, privacy.blurred_region(box, width, height, margin), sigma)
            detections, scores, _ = anything.detect(as_recorded(blurred))
            for detection, score in zip(detections, scores, strict=True):
                if any(on_face(detection, face) for face in boxes):
                    highest = max(highest, float(score))
                    found += score >= privacy.PRIVACY_SCORE_THRESHOLD
        chosen = " (chosen)" if (margin, sigma) == (privacy.BLUR_MARGIN, privacy.BLUR_SIGMA) else ""
        print(f"{margin:6.2f}  {sigma:5.2f}  {highest:37.3f}  {found:24d}{chosen}")

    print("\nsearches  found at 0.3 afterwards (highest)  of them on a face found before  ms/frame")
    chosen_searches = privacy.MAX_SEARCHES
    try:
        for passes in (1, 2, 3):
            privacy.MAX_SEARCHES = passes
            blur = privacy.FaceBlur("all", privacy.privacy_detector())
            left, highest, on_faces, seconds = 0, 0.0, 0, 0.0
            for index, (image, boxes) in enumerate(zip(frames, faces, strict=True)):
                started = time.perf_counter()
                shown = blur.image_of(SimpleNamespace(frame=Frame(index, index, image), decision=NOBODY))
                seconds += time.perf_counter() - started
                detections, scores, _ = finder.detect(as_recorded(shown))
                left += len(detections)
                highest = max([highest, *scores.tolist()])
                on_faces += sum(any(on_face(d, face) for face in boxes) for d in detections)
            chosen = " (chosen)" if passes == chosen_searches else ""
            print(
                f"{passes:8d}  {left:21d} ({highest:.2f})  {on_faces:30d}  {seconds / len(frames) * 1000:8.1f}{chosen}"
            )
    finally:
        privacy.MAX_SEARCHES = chosen_searches
    return 0


if __name__ == "__main__":
    sys.exit(main())
