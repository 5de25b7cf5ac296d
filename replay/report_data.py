"""What `carpe report` shows of a session, read from it: decisions, tracks, crops at each re-identification,
and the figures of `replay.metrics.evaluate` against the ground truth when there is one."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from carpe.boxes import iou
from carpe.types import Decision
from recorder import codec
from recorder.format import TOPIC_TRACKS
from recorder.session import Session, SessionError
from recorder.video import ImageReader
from replay.groundtruth import GroundTruth
from replay.metrics import EvalResult, evaluate

MAX_CROPS = 24  # crops per session: a page stays a few MB even for a long session
CROP_HEIGHT = 128  # pixels
IOU_THRESHOLD = 0.5  # the frame outcome band uses evaluate's default


@dataclass(frozen=True)
class Crop:
    frame: int
    seconds: float
    target_id: int
    distance: float | None
    threshold: float | None
    jpeg: bytes


@dataclass(frozen=True)
class SessionData:
    """One session's decisions, tracks, figures and crops: everything the page shows of it."""

    label: str  # "A" or "B"
    session: Session
    decisions: list[tuple[Decision, str]]
    track_ids: dict[int, tuple[int, ...]]  # frame -> every confirmed track id
    num_frames: int
    result: EvalResult  # with an empty gt when there is none: only the tracking lengths then mean something
    outcomes: list[str] | None  # per frame, with gt (see `frame_outcomes`)
    crops: list[Crop]
    reid_frames: int  # every "reid" event, also those beyond MAX_CROPS

    @property
    def name(self) -> str:
        return self.session.path.name

    @property
    def fps(self) -> float:
        return self.session.fps

    def per_frame_targets(self) -> list[int | None]:
        """The reported target per frame 0 .. num_frames - 1 (None also for a frame without a record)."""
        targets: list[int | None] = [None] * self.num_frames
        for decision, _ in self.decisions:
            targets[decision.frame] = decision.target_id
        return targets


def read_track_ids(session: Session) -> dict[int, tuple[int, ...]]:
    """frame -> the confirmed track ids of that frame (the grey background of the timeline)."""
    ids: dict[int, tuple[int, ...]] = {}
    for _, _, _, message in session.raw_messages([TOPIC_TRACKS]):
        tracks = codec.tracks_from_pb(message)
        ids[tracks.frame_index] = tuple(int(v) for v in tracks.ids)
    return ids


def frame_outcomes(decisions: list[tuple[Decision, str]], gt: GroundTruth, num_frames: int) -> list[str]:
    """Per frame: correct / wrong / missed / "wrong (gt absent)" / "absent" (nothing to find, nothing reported).

    The same rule as `evaluate`, on the same rounded boxes (the decisions-file records), so that the band
    and the metrics table count the same frames."""
    boxes = {d.frame: d.to_json_dict()["box"] for d, _ in decisions}
    outcomes = []
    for t in range(num_frames):
        box, target = boxes.get(t), gt.boxes.get(t)
        if target is None:
            outcomes.append("absent" if box is None else "wrong (gt absent)")
        elif box is None:
            outcomes.append("missed")
        else:
            outcomes.append("correct" if iou(box, target) >= IOU_THRESHOLD else "wrong")
    return outcomes


def _image_or_none(images: ImageReader, frame: int, stamp_ns: int, message) -> np.ndarray | None:
    """The recorded image as BGR pixels, or None when it does not decode (the report shows no crop then)."""
    try:
        return images.image(frame, stamp_ns, message)
    except SessionError:
        return None


def crop_target(image: np.ndarray, box: Sequence[float], height: int = CROP_HEIGHT) -> bytes | None:
    """The box with a 10 % margin, clipped to the image, scaled to `height` pixels, as JPEG bytes."""
    x1, y1, x2, y2 = (float(v) for v in box)
    mx, my = 0.1 * (x2 - x1), 0.1 * (y2 - y1)
    h, w = image.shape[:2]
    left, top = max(0, int(x1 - mx)), max(0, int(y1 - my))
    right, bottom = min(w, int(np.ceil(x2 + mx))), min(h, int(np.ceil(y2 + my)))
    if right - left < 2 or bottom - top < 2:
        return None  # the box lies outside the image
    crop = image[top:bottom, left:right]
    width = max(1, round(crop.shape[1] * height / crop.shape[0]))
    ok, data = cv2.imencode(".jpg", cv2.resize(crop, (width, height), interpolation=cv2.INTER_AREA))
    return data.tobytes() if ok else None


def read_crops(session: Session, decisions: list[tuple[Decision, str]], limit: int = MAX_CROPS) -> list[Crop]:
    """The target crop of the first `limit` re-identifications, decoding only those frames' images."""
    topic = session.image_topic()
    wanted = {d.frame: d for d, event in decisions if event == "reid" and d.box is not None}
    wanted = {frame: wanted[frame] for frame in sorted(wanted)[:limit]}
    if topic is None or not wanted:
        return []
    crops: dict[int, Crop] = {}
    last = max(wanted)
    images = ImageReader(session, topic)  # a video frame decodes from its keyframe: the reader seeks to it
    for _, sequence, stamp, message in session.raw_messages([topic]):
        if sequence > last:
            break  # file order is frame order: nothing wanted is left
        decision = wanted.get(sequence)
        image = None if decision is None or sequence in crops else _image_or_none(images, sequence, stamp, message)
        jpeg = None if image is None else crop_target(image, decision.box)
        if jpeg is not None:
            crops[sequence] = Crop(
                sequence, sequence / session.fps, decision.target_id, decision.distance, decision.threshold, jpeg
            )
    return [crops[frame] for frame in sorted(crops)]


def read_session(path: str | Path, label: str, gt: GroundTruth | None) -> SessionData:
    """Open, read and score one session (SessionError propagates: the caller says what is wrong)."""
    session = Session(path)
    decisions = sorted(session.decisions(), key=lambda item: item[0].frame)
    num_frames = decisions[-1][0].frame + 1 if decisions else 0
    # evaluate with an empty gt is valid: its tracking lengths depend on the decisions alone.
    boxes = gt.boxes if gt is not None else {}
    others = gt.others if gt is not None else None
    result = evaluate([d for d, _ in decisions], boxes, session.fps, num_frames, IOU_THRESHOLD, others)
    return SessionData(
        label=label,
        session=session,
        decisions=decisions,
        track_ids=read_track_ids(session),
        num_frames=num_frames,
        result=result,
        outcomes=None if gt is None else frame_outcomes(decisions, gt, num_frames),
        crops=read_crops(session, decisions),
        reid_frames=sum(1 for _, event in decisions if event == "reid"),
    )
