"""Harvesting training crops from a recorded session: the target where its identity is trustworthy, others beside it.

A frame is *trusted* when the pipeline's own evidence says who the target is:

* the first appearance: the frame the target was initialised on (re-identifier event "init": the person the
  user picked) and, while no adaptive threshold exists yet (lambda_d None), the first `warmup_frames` frames
  from the first frame with a target;
* the target kept its MOT ID (source "mot") with a distance at most `max_distance_ratio * lambda_d`;
* a face match (source "face": the target's enrolled face inside its box), when `face` is on.

A re-identification frame (source "reid") is not trusted on its own: it is the decision a crop would be
checking. In a trusted frame the target's crop is a positive ("target") and the other people are negatives
("distractor"): every other track ("visible") or only the re-identifier's blacklisted ones ("blacklisted"),
hardest (nearest distance) first. Every crop passes quality gates (size, overlap with other tracks, track
score, at most one crop per track every `spacing_frames` frames).

Crops keep the recorded pixels (cropped with the pipeline's `crop_box`, not resized: a trainer resizes) and
their provenance (session, frame, track, label, why it was trusted). The output is a function of the
session and the config: no clock, no RNG, frames in file order and tracks by ascending id.
"""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import sys
from collections import Counter
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from carpe.boxes import box_iou
from carpe.errors import UsageError
from carpe.files import OutputExistsError, atomic_output, partial_name
from carpe.models import sha256_of
from carpe.perception.extractor import crop_box
from carpe.targets import TargetError, parse_target
from carpe.types import Candidate, Decision, Tracks
from recorder import codec
from recorder.format import TOPIC_DECISION, TOPIC_TRACKS
from recorder.session import Session
from recorder.video import ImageReader

LABELS = ("target", "distractor")
NEGATIVE_MODES = ("visible", "blacklisted")
# What a reason string starts with; the summary counts crops by these (a reason carries its numbers).
REASON_KINDS = ("first appearance", "mot", "face", "blacklisted", "visible beside a trusted target")
REASON_FIRST, REASON_BLACKLISTED, REASON_VISIBLE = "first appearance", "blacklisted", "visible beside a trusted target"

JSONL, SUMMARY, CROPS = "harvest.jsonl", "summary.json", "crops"


class HarvestError(UsageError):
    """A session cannot be harvested, or a harvest cannot be written or read as asked."""


@dataclass(frozen=True)
class HarvestConfig:
    """Trust rules and quality gates. Defaults are conservative: a wrong positive teaches the model the wrong person."""

    max_distance_ratio: float = 1.0  # a "mot" frame is trusted when distance <= ratio * lambda_d
    warmup_frames: int = 10  # frames after selection trusted while lambda_d does not exist yet
    face: bool = True  # trust frames decided by the target's face
    min_height: int = 64  # pixels of the crop (the box clipped to the image): smaller people carry little detail
    min_width: int = 24
    max_overlap: float = 0.3  # IoU with any other track box of the frame: above it a crop shows two people
    min_score: float = 0.5  # track score: low scores are partial or false detections
    spacing_frames: int = 5  # per track, at most one crop every N frames (neighbouring frames are near copies)
    negatives: str = "visible"  # "visible": every other track of a trusted frame; "blacklisted": only blacklisted ones
    max_negatives_per_frame: int = 4  # nearest distance first (hard negatives), ties by track id
    jpeg_quality: int = 95  # of the crops written by write_harvest
    crop_size: tuple[int, int] = (
        128,
        256,
    )  # (w, h) a trainer resizes to (the extractor's input); crops are not resized

    def __post_init__(self) -> None:
        if self.negatives not in NEGATIVE_MODES:
            raise HarvestError(f"HarvestConfig.negatives must be one of {NEGATIVE_MODES}, got {self.negatives!r}")
        if self.max_distance_ratio <= 0 or not 0 <= self.max_overlap <= 1:
            raise HarvestError("HarvestConfig: max_distance_ratio must be > 0 and max_overlap within [0, 1]")
        if min(self.warmup_frames, self.min_height, self.min_width, self.max_negatives_per_frame) < 0:
            raise HarvestError("HarvestConfig: frame counts, sizes and max_negatives_per_frame must be >= 0")
        if self.spacing_frames < 1 or not 0 <= self.jpeg_quality <= 100:
            raise HarvestError("HarvestConfig: spacing_frames must be >= 1 and jpeg_quality within [0, 100]")
        if len(self.crop_size) != 2 or min(self.crop_size) < 1:
            raise HarvestError(f"HarvestConfig.crop_size must be (w, h) > 0, got {self.crop_size!r}")

    def to_dict(self) -> dict[str, Any]:
        values = dataclasses.asdict(self)
        values["crop_size"] = list(self.crop_size)
        return values


@dataclass(frozen=True, eq=False)
class Crop:
    """One harvested crop and where it came from. `image` (BGR uint8, read-only) is not part of the JSON record."""

    session: str  # file name of the session
    session_sha256: str
    frame: int
    stamp_ns: int
    track_id: int
    label: str  # "target" | "distractor"
    reason: str  # why the label is trusted, e.g. "mot d=0.81<=1.0*lambda 1.42" (kinds: REASON_KINDS)
    box: tuple[float, float, float, float]  # the track box x1 y1 x2 y2 (float32 values, exact)
    score: float  # the track's score
    distance: float | None  # to the target model (None when it was not compared)
    lambda_d: float | None  # the threshold in force in that frame
    image: np.ndarray

    def __post_init__(self) -> None:
        if self.label not in LABELS:
            raise HarvestError(f"Crop.label must be one of {LABELS}, got {self.label!r}")
        image = np.ascontiguousarray(self.image, dtype=np.uint8)
        if image.ndim != 3 or image.shape[2] != 3:
            raise HarvestError(f"Crop.image: expected H x W x 3 BGR uint8, got shape {image.shape}")
        image.setflags(write=False)
        object.__setattr__(self, "image", image)

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Crop):
            return NotImplemented
        return self.to_record() == other.to_record() and np.array_equal(self.image, other.image)

    __hash__ = None  # type: ignore[assignment]  # equality looks at pixels

    @property
    def key(self) -> tuple[str, int, int]:
        """(session sha256, frame, track id): one crop per track and frame."""
        return self.session_sha256, self.frame, self.track_id

    @property
    def file_name(self) -> str:
        return f"{self.frame:06d}_{self.track_id}_{self.label}.jpg"

    def to_record(self) -> dict[str, Any]:
        """The provenance fields in a fixed order (JSON-ready; floats exact)."""
        return {
            "session": self.session,
            "session_sha256": self.session_sha256,
            "frame": int(self.frame),
            "stamp_ns": int(self.stamp_ns),
            "track_id": int(self.track_id),
            "label": self.label,
            "reason": self.reason,
            "box": [float(v) for v in self.box],
            "score": float(self.score),
            "distance": None if self.distance is None else float(self.distance),
            "lambda_d": None if self.lambda_d is None else float(self.lambda_d),
        }

    @staticmethod
    def from_record(record: dict[str, Any], image: np.ndarray) -> Crop:
        return Crop(
            session=record["session"],
            session_sha256=record["session_sha256"],
            frame=int(record["frame"]),
            stamp_ns=int(record["stamp_ns"]),
            track_id=int(record["track_id"]),
            label=record["label"],
            reason=record["reason"],
            box=tuple(float(v) for v in record["box"]),
            score=float(record["score"]),
            distance=None if record["distance"] is None else float(record["distance"]),
            lambda_d=None if record["lambda_d"] is None else float(record["lambda_d"]),
            image=image,
        )


def reason_kind(reason: str) -> str:
    """The kind of a reason ("mot", "face", "first appearance", "blacklisted", ...), without its numbers."""
    for kind in REASON_KINDS:
        if reason == kind or reason.startswith(kind + " "):
            return kind
    return reason


# -- trust and gates ------------------------------------------------------------------------------------


def trust_reason(
    decision: Decision, event: str, selected_at: int | None, config: HarvestConfig, face_name: str | None = None
) -> str | None:
    """Why this frame's target is trusted, or None when it is not (see the module docstring)."""
    if decision.target_id is None:
        return None
    if decision.source == "face":
        return (f"face {face_name}" if face_name else "face") if config.face else None
    if decision.source != "mot":
        return None  # a re-identification is what a crop would check, not evidence
    in_warmup = selected_at is not None and 0 <= decision.frame - selected_at < config.warmup_frames
    if event == "init" or (decision.threshold is None and in_warmup):
        return REASON_FIRST
    if decision.distance is None or decision.threshold is None:
        return None
    if decision.distance <= config.max_distance_ratio * decision.threshold:
        return f"mot d={decision.distance:.2f}<={float(config.max_distance_ratio)}*lambda {decision.threshold:.2f}"
    return None


def passes_gates(tracks: Tracks, row: int, width: int, height: int, config: HarvestConfig) -> bool:
    """Size (of the crop the pipeline would take), overlap with the frame's other tracks, score."""
    box = tracks.boxes[row]
    if not np.all(np.isfinite(box)) or float(tracks.scores[row]) < config.min_score:
        return False
    x1, y1, x2, y2 = crop_box(box, width, height)
    if x2 - x1 < config.min_width or y2 - y1 < config.min_height:
        return False
    others = np.delete(tracks.boxes, row, axis=0)
    return not (len(others) and float(box_iou(box, others).max()) > config.max_overlap)


def _negative_rows(decision: Decision, tracks: Tracks, config: HarvestConfig) -> list[tuple[int, Candidate | None]]:
    """(row in tracks, its candidate) of every possible negative of a trusted frame, ascending track id."""
    candidates = {c.track_id: c for c in decision.candidates}
    rows = []
    for row, track_id in enumerate(tracks.ids.tolist()):
        if track_id == decision.target_id:
            continue
        candidate = candidates.get(track_id)
        if config.negatives == "blacklisted" and not (candidate is not None and candidate.blacklisted):
            continue
        rows.append((row, candidate))
    return rows


def _hardness(candidate: Candidate | None, track_id: int) -> tuple[float, int]:
    """Sort key: nearest to the target model first (not compared: last), ties by track id."""
    distance = None if candidate is None else candidate.distance
    return (float("inf") if distance is None else distance, track_id)


# -- the pass over a session ------------------------------------------------------------------------------


def _image_topic(session: Session) -> str:
    topic = session.image_topic()
    if topic is None:
        raise HarvestError(
            f"{session.path} has no images (recorded with record.image_format=none?): crops need the frames; "
            "record with record.image_format=h264 (the default), jpeg or raw"
        )
    return topic


def _target_face_name(session: Session) -> str | None:
    try:
        spec = parse_target(session.session.get("target", ""))
    except TargetError:
        return None
    return spec.name if spec.kind == "face" else None


class FrameHarvester:
    """The per-session state of one pass: when the target was selected, when each track last gave a crop.

    `frame_crops` takes one frame's decision and tracks, so it works on a recorded session (`harvest`) and
    inside a live frame loop (online adaptation) alike. `name` and `sha256` are the provenance the crops get.
    """

    def __init__(
        self, config: HarvestConfig, name: str, sha256: str, width: int, height: int, face_name: str | None = None
    ) -> None:
        self.config = config
        self.name = name
        self.sha256 = sha256
        self.face_name = face_name
        self.width, self.height = int(width), int(height)
        self.selected_at: int | None = None
        self.last_crop: dict[int, int] = {}  # track id -> frame of its last crop (looked up, never iterated)

    @classmethod
    def for_session(cls, session: Session, config: HarvestConfig) -> FrameHarvester:
        width, height = int(session.session["width"]), int(session.session["height"])
        return cls(config, session.path.name, sha256_of(session.path), width, height, _target_face_name(session))

    def frame_crops(self, decision: Decision, event: str, tracks: Tracks, image_of) -> list[Crop]:
        """The crops of one frame, by ascending track id; `image_of()` decodes the frame only when one is kept."""
        if self.selected_at is None and decision.target_id is not None:
            self.selected_at = decision.frame
        reason = trust_reason(decision, event, self.selected_at, self.config, self.face_name)
        if reason is None:
            return []
        target_rows = np.flatnonzero(tracks.ids == decision.target_id)
        if not len(target_rows):
            return []  # the decision names a track the frame does not have: nothing is sure
        picked: list[tuple[int, str, str, float | None]] = []  # (row, label, reason, distance)
        row = int(target_rows[0])
        if self._keeps(decision.frame, tracks, row):
            picked.append((row, "target", reason, decision.distance))
        negatives = [
            (r, c) for r, c in _negative_rows(decision, tracks, self.config) if self._keeps(decision.frame, tracks, r)
        ]
        negatives.sort(key=lambda item: _hardness(item[1], int(tracks.ids[item[0]])))
        for row, candidate in negatives[: self.config.max_negatives_per_frame]:
            why = REASON_BLACKLISTED if candidate is not None and candidate.blacklisted else REASON_VISIBLE
            picked.append((row, "distractor", why, None if candidate is None else candidate.distance))
        if not picked:
            return []
        image = image_of()
        if image.shape[:2] != (self.height, self.width):
            raise HarvestError(
                f"frame {decision.frame}: image {image.shape[1]}x{image.shape[0]}, "
                f"the session says {self.width}x{self.height}"
            )
        picked.sort(key=lambda item: int(tracks.ids[item[0]]))
        return [self._crop(decision, tracks, row, label, why, dist, image) for row, label, why, dist in picked]

    def _keeps(self, frame: int, tracks: Tracks, row: int) -> bool:
        return self._spaced(frame, int(tracks.ids[row])) and passes_gates(
            tracks, row, self.width, self.height, self.config
        )

    def _spaced(self, frame: int, track_id: int) -> bool:
        last = self.last_crop.get(int(track_id))
        return last is None or frame - last >= self.config.spacing_frames

    def _crop(
        self, decision: Decision, tracks: Tracks, row: int, label: str, why: str, distance: float | None, image
    ) -> Crop:
        track_id = int(tracks.ids[row])
        self.last_crop[track_id] = decision.frame
        box = tracks.boxes[row]
        x1, y1, x2, y2 = crop_box(box, self.width, self.height)
        return Crop(
            session=self.name,
            session_sha256=self.sha256,
            frame=decision.frame,
            stamp_ns=decision.stamp_ns,
            track_id=track_id,
            label=label,
            reason=why,
            box=tuple(float(v) for v in box),
            score=float(tracks.scores[row]),
            distance=distance,
            lambda_d=decision.threshold,
            image=image[y1:y2, x1:x2].copy(),
        )


def harvest(
    session: Session | str | Path, config: HarvestConfig = HarvestConfig(), progress: bool = False
) -> Iterator[Crop]:
    """Every crop of a recorded session, in frame order then track id order (one pass over the file).

    The session is opened and checked now (a session without images raises HarvestError here, not at the
    first crop); the crops come lazily, so a long session is never held in memory."""
    session = session if isinstance(session, Session) else Session(session)
    image_topic = _image_topic(session)
    for topic in (TOPIC_DECISION, TOPIC_TRACKS):
        if not session.count(topic):
            raise HarvestError(f"{session.path} has no {topic} messages: nothing says who the target is")
    return _crops(session, FrameHarvester.for_session(session, config), image_topic, progress)


def _crops(session: Session, harvester: FrameHarvester, image_topic: str, progress: bool) -> Iterator[Crop]:
    from carpe.progress import progress as progress_bar

    topics = [TOPIC_DECISION, TOPIC_TRACKS, image_topic]
    images = ImageReader(session, image_topic)  # only the frames with crops decode (video: from their keyframe)
    with progress_bar(session.count(TOPIC_DECISION), "carpe harvest", "frame", enabled=progress) as bar:
        for index, stamp, bundle in session.frames(topics):
            bar.update(1)
            if TOPIC_DECISION not in bundle or TOPIC_TRACKS not in bundle:
                continue  # a frame cut short (a recovered file's last chunk): no decision to trust
            decision, event = codec.decision_from_pb(bundle[TOPIC_DECISION])
            tracks = codec.tracks_from_pb(bundle[TOPIC_TRACKS])

            def image_of(bundle=bundle, index=index, stamp=stamp) -> np.ndarray:
                image = images.image(index, stamp, bundle[image_topic]) if image_topic in bundle else None
                if image is None:
                    raise HarvestError(f"{session.path}: frame {index} is trusted but has no image that decodes")
                return image

            yield from harvester.frame_crops(decision, event, tracks, image_of)


# -- writing and reading a harvest ------------------------------------------------------------------------


@dataclass(frozen=True)
class HarvestSummary:
    out_dir: Path
    crops: int
    positives: int
    distractors: int
    by_reason: dict[str, int]  # reason kind -> crops, sorted by kind
    sessions: tuple[tuple[str, str], ...]  # (file name, sha256), sorted

    def describe(self) -> str:
        text = (
            f"harvested {self.crops} crops ({self.positives} target, {self.distractors} distractor) to {self.out_dir}"
        )
        return text + ("; no positives: nothing to train the target on" if self.positives == 0 else "")

    def to_dict(self, config: HarvestConfig | None) -> dict[str, Any]:
        values: dict[str, Any] = {
            "crops": self.crops,
            "by_label": {"target": self.positives, "distractor": self.distractors},
            "by_reason": dict(self.by_reason),
            "sessions": [{"name": name, "sha256": sha} for name, sha in self.sessions],
            "config": None if config is None else config.to_dict(),
        }
        if self.positives == 0:
            values["warning"] = "no positives harvested: nothing to train the target on"
        return values


def is_harvest(folder: Path) -> bool:
    """Whether `folder` holds a written harvest (what `overwrite` may replace: never any other folder)."""
    return (folder / JSONL).is_file() and (folder / SUMMARY).is_file()


def check_out_dir(out_dir: str | Path, overwrite: bool = False) -> None:
    """Before any work: `out_dir` is free (missing or an empty folder), or with `overwrite` a harvest to replace;
    its parent folder exists and is writable."""
    out_dir = Path(out_dir)
    taken = out_dir.exists() and (not out_dir.is_dir() or any(out_dir.iterdir()))
    if taken and not overwrite:
        raise HarvestError(f"--out {out_dir}: exists (pass --overwrite to replace it)")
    if taken and not (out_dir.is_dir() and is_harvest(out_dir)):
        raise HarvestError(f"--out {out_dir}: not a harvest, so --overwrite does not replace it: choose another")
    parent = out_dir.parent
    if not parent.is_dir():
        raise HarvestError(f"--out {out_dir}: its folder {parent} does not exist")
    if not os.access(parent, os.W_OK | os.X_OK):
        raise HarvestError(f"--out {out_dir}: its folder {parent} is not writable")


def _encode(crop: Crop, quality: int) -> bytes:
    ok, data = cv2.imencode(".jpg", crop.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise HarvestError(f"frame {crop.frame}, track {crop.track_id}: JPEG encoding failed")
    return data.tobytes()


def _write_into(folder: Path, crops: Iterable[Crop], quality: int) -> Counter:
    """Crops and records into `folder`; returns the counts by (label, reason kind) and session."""
    (folder / CROPS).mkdir()
    counts: Counter = Counter()
    names: set[str] = set()
    with (folder / JSONL).open("w", encoding="utf-8", newline="\n") as records:
        for crop in crops:
            name = crop.file_name
            if name in names:
                raise HarvestError(f"two crops would be written as {name} (several sessions in one harvest?)")
            names.add(name)
            (folder / CROPS / name).write_bytes(_encode(crop, quality))
            records.write(json.dumps({**crop.to_record(), "image": name}) + "\n")
            counts[("label", crop.label)] += 1
            counts[("reason", reason_kind(crop.reason))] += 1
            counts[("session", crop.session, crop.session_sha256)] += 1
    return counts


def write_harvest(
    crops: Iterable[Crop], out_dir: str | Path, config: HarvestConfig | None = None, overwrite: bool = False
) -> HarvestSummary:
    """`out_dir/crops/<frame:06d>_<track>_<label>.jpg`, `out_dir/harvest.jsonl` (one record per crop, fixed key
    order) and `out_dir/summary.json`. Written into a temporary sibling folder, renamed into place at the end:
    an existing non-empty `out_dir` is refused (with `overwrite`, a harvest is replaced once the new one is
    whole; any other folder is refused still) and a failed harvest leaves nothing that looks complete.
    `config` (the harvest's) sets the JPEG quality and is recorded in the summary."""
    out_dir = Path(out_dir)
    check_out_dir(out_dir, overwrite)
    if out_dir.is_dir() and any(out_dir.iterdir()):  # a harvest (checked): the new one is written beside it
        staged = partial_name(out_dir)
        summary = _write_harvest_at(staged, out_dir, crops, config)
        _replace_folder(out_dir, staged)
        return summary
    return _write_harvest_at(out_dir, out_dir, crops, config)


def _replace_folder(out_dir: Path, staged: Path) -> None:
    """`staged` (a whole harvest) takes the name of the harvest `out_dir`, whose files are then removed."""
    old = partial_name(out_dir)
    os.rename(out_dir, old)
    os.rename(staged, out_dir)
    shutil.rmtree(old, ignore_errors=True)


def _write_harvest_at(
    target: Path, out_dir: Path, crops: Iterable[Crop], config: HarvestConfig | None
) -> HarvestSummary:
    """The harvest written to `target` (atomically), its summary naming `out_dir`, the name it is for."""
    quality = (config or HarvestConfig()).jpeg_quality
    try:
        with atomic_output(target, overwrite=False) as temporary:
            temporary.mkdir()
            counts = _write_into(temporary, crops, quality)
            summary = HarvestSummary(
                out_dir=out_dir,
                crops=sum(n for key, n in counts.items() if key[0] == "label"),
                positives=counts[("label", "target")],
                distractors=counts[("label", "distractor")],
                by_reason={key[1]: counts[key] for key in sorted(k for k in counts if k[0] == "reason")},
                sessions=tuple(sorted(key[1:] for key in counts if key[0] == "session")),
            )
            text = json.dumps(summary.to_dict(config), indent=2, sort_keys=True) + "\n"
            (temporary / SUMMARY).write_text(text, encoding="utf-8")
    except OutputExistsError:  # it appeared while the session was read
        check_out_dir(target)
        raise
    return summary


_NO_PIXELS = np.zeros((1, 1, 3), dtype=np.uint8)  # to check a record with Crop.from_record, nothing decoded


def harvest_records(out_dir: str | Path) -> Iterator[tuple[str, Crop, dict[str, Any], Path]]:
    """Each record of a written harvest, in order, checked as a Crop without its pixels:
    (where, e.g. "DIR/harvest.jsonl:3"; the crop; its JSON record; its JPEG file). Nothing is decoded."""
    out_dir = Path(out_dir)
    path = out_dir / JSONL
    if not path.is_file():
        raise HarvestError(f"{out_dir} is not a harvest (no {JSONL})")
    with path.open(encoding="utf-8") as lines:
        for number, line in enumerate(lines, start=1):
            where = f"{path}:{number}"
            try:
                record = json.loads(line)
                for field in ("session", "session_sha256"):  # one string per session, not one per crop
                    record[field] = sys.intern(record[field])
                crop = Crop.from_record(record, _NO_PIXELS)  # after interning: crop.key shares the string
                crop_path = out_dir / CROPS / record["image"]
            except (ValueError, KeyError, TypeError) as error:
                raise HarvestError(f"{where}: not a crop record ({type(error).__name__}: {error})") from None
            yield where, crop, record, crop_path


def read_harvest(out_dir: str | Path) -> list[Crop]:
    """The crops of a written harvest, in the order they were written (images decoded from their JPEG files)."""
    crops = []
    for where, _, record, crop_path in harvest_records(out_dir):
        image = cv2.imread(str(crop_path), cv2.IMREAD_COLOR)
        if image is None:
            raise HarvestError(f"{where}: image {record['image']} is missing or does not decode")
        crops.append(Crop.from_record(record, image))
    return crops


def harvest_session(
    session: Session | str | Path,
    out_dir: str | Path,
    config: HarvestConfig = HarvestConfig(),
    progress: bool = False,
    overwrite: bool = False,
) -> HarvestSummary:
    """What `carpe harvest SESSION.mcap --out DIR` does: harvest and write (out_dir is checked before reading;
    `overwrite` replaces an earlier harvest there)."""
    check_out_dir(out_dir, overwrite)
    return write_harvest(harvest(session, config, progress), out_dir, config, overwrite)
