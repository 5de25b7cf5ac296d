"""Typed, frozen values passed between pipeline stages.

Frame -> Detections -> Tracks -> Embeddings (+ Faces) -> Decision.

Every array is made read-only on construction so that a stage cannot change
what an earlier stage produced (replay relies on upstream values being exactly
what was recorded).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np

DecisionSource = Literal["mot", "face", "reid", "none"]
DECISION_SOURCES: tuple[str, ...] = ("mot", "face", "reid", "none")


def _frozen_array(value, dtype, shape_tail: tuple[int, ...], name: str) -> np.ndarray:
    """Copy `value` into a read-only C-contiguous array of `dtype` and check its trailing shape."""
    array = np.array(value, dtype=dtype, copy=True, order="C")
    if shape_tail:
        if array.size == 0:
            array = array.reshape((0, *shape_tail))
        if array.ndim != 1 + len(shape_tail) or array.shape[1:] != shape_tail:
            raise ValueError(f"{name}: expected shape (N, {', '.join(map(str, shape_tail))}), got {array.shape}")
    elif array.ndim != 1:
        raise ValueError(f"{name}: expected shape (N,), got {array.shape}")
    array.setflags(write=False)
    return array


def _freeze(obj, name: str, value) -> None:
    object.__setattr__(obj, name, value)


_NO_BOXES = _frozen_array(np.zeros((0, 4)), np.float32, (4,), "boxes")
_NO_VALUES = _frozen_array(np.zeros(0), np.float32, (), "values")


def _empty(cls, **values):
    """An empty stage value of `cls` (`Detections.empty`, `Faces.empty`: values that pass its checks, with shared
    read-only arrays), built without __post_init__'s checks and copies: hot paths make one per frame."""
    value = object.__new__(cls)
    for name, item in values.items():
        object.__setattr__(value, name, item)
    return value


@dataclass(frozen=True)
class Frame:
    """One image from a source. `stamp_ns` comes from the source (index / fps or the bag), never the wall clock."""

    index: int
    stamp_ns: int
    image: np.ndarray  # H x W x 3, uint8, BGR
    depth: np.ndarray | None = None  # H x W, metres (float32), when the source has depth
    # stamps of the frames a live source skipped just before this one (the pipeline was busy: it took the newest),
    # frames index - len(skipped) .. index - 1; nothing decided on them, the recorder notes them
    skipped: tuple[int, ...] = ()

    def __post_init__(self) -> None:
        image = np.ascontiguousarray(self.image, dtype=np.uint8)
        if image.ndim != 3 or image.shape[2] != 3:
            raise ValueError(f"Frame.image: expected H x W x 3 uint8 BGR, got shape {image.shape}")
        image.setflags(write=False)
        _freeze(self, "image", image)
        if self.depth is not None:
            depth = np.ascontiguousarray(self.depth, dtype=np.float32)
            if depth.shape != image.shape[:2]:
                raise ValueError(f"Frame.depth: expected shape {image.shape[:2]}, got {depth.shape}")
            depth.setflags(write=False)
            _freeze(self, "depth", depth)

    @property
    def width(self) -> int:
        return int(self.image.shape[1])

    @property
    def height(self) -> int:
        return int(self.image.shape[0])


@dataclass(frozen=True)
class Detections:
    """Person boxes of one frame, x1 y1 x2 y2 in pixels of the original frame."""

    frame_index: int
    boxes: np.ndarray  # N x 4 float32
    scores: np.ndarray  # N float32

    def __post_init__(self) -> None:
        _freeze(self, "boxes", _frozen_array(self.boxes, np.float32, (4,), "Detections.boxes"))
        _freeze(self, "scores", _frozen_array(self.scores, np.float32, (), "Detections.scores"))
        if len(self.boxes) != len(self.scores):
            raise ValueError("Detections: boxes and scores differ in length")

    def __len__(self) -> int:
        return len(self.boxes)

    @staticmethod
    def empty(frame_index: int) -> Detections:
        """No detections: the same value as `Detections(frame_index, np.zeros((0, 4)), np.zeros(0))`."""
        return _empty(Detections, frame_index=frame_index, boxes=_NO_BOXES, scores=_NO_VALUES)


@dataclass(frozen=True)
class Tracks:
    """Confirmed tracks of one frame: MOT ids with their boxes (x1 y1 x2 y2), ids unique, sorted ascending."""

    frame_index: int
    ids: np.ndarray  # N int64
    boxes: np.ndarray  # N x 4 float32
    scores: np.ndarray  # N float32

    def __post_init__(self) -> None:
        ids = _frozen_array(self.ids, np.int64, (), "Tracks.ids")
        boxes = _frozen_array(self.boxes, np.float32, (4,), "Tracks.boxes")
        scores = _frozen_array(self.scores, np.float32, (), "Tracks.scores")
        if not (len(ids) == len(boxes) == len(scores)):
            raise ValueError("Tracks: ids, boxes and scores differ in length")
        if len(ids) > 1 and not (ids[1:] > ids[:-1]).all():  # np.diff(ids) > 0 without its overflow, cheaper
            # A fixed order is part of determinism: every consumer iterates tracks by ascending id.
            order = np.argsort(ids, kind="stable")
            if len(np.unique(ids)) != len(ids):
                raise ValueError(f"Tracks: duplicate ids {ids.tolist()}")
            ids, boxes, scores = (
                _frozen_array(a[order], a.dtype, a.shape[1:], n)
                for a, n in ((ids, "ids"), (boxes, "boxes"), (scores, "scores"))
            )
        _freeze(self, "ids", ids)
        _freeze(self, "boxes", boxes)
        _freeze(self, "scores", scores)

    def __len__(self) -> int:
        return len(self.ids)

    def box_of(self, track_id: int) -> np.ndarray | None:
        hits = np.flatnonzero(self.ids == track_id)
        return self.boxes[hits[0]] if len(hits) else None

    def only(self, keep: np.ndarray) -> Tracks:
        """The tracks where the bool mask `keep` is set (itself when it keeps all)."""
        if keep.all():
            return self
        return Tracks(self.frame_index, self.ids[keep], self.boxes[keep], self.scores[keep])


@dataclass(frozen=True)
class Embeddings:
    """Appearance vectors of the tracks of one frame, row i belongs to `ids[i]`."""

    frame_index: int
    ids: np.ndarray  # N int64
    vectors: np.ndarray  # N x D float32
    weights_hash: str = ""  # sha256 of the extractor weights that produced them

    def __post_init__(self) -> None:
        ids = _frozen_array(self.ids, np.int64, (), "Embeddings.ids")
        vectors = np.array(self.vectors, dtype=np.float32, copy=True, order="C")
        if vectors.size == 0:
            vectors = vectors.reshape((0, vectors.shape[-1] if vectors.ndim == 2 else 0))
        if vectors.ndim != 2 or len(vectors) != len(ids):
            raise ValueError(f"Embeddings: expected {len(ids)} x D vectors, got shape {vectors.shape}")
        vectors.setflags(write=False)
        _freeze(self, "ids", ids)
        _freeze(self, "vectors", vectors)

    def __len__(self) -> int:
        return len(self.ids)

    @property
    def dim(self) -> int:
        return int(self.vectors.shape[1])

    def vector_of(self, track_id: int) -> np.ndarray | None:
        hits = np.flatnonzero(self.ids == track_id)
        return self.vectors[hits[0]] if len(hits) else None


@dataclass(frozen=True)
class Faces:
    """Faces found in one frame: boxes (x1 y1 x2 y2), detector scores, and the gallery match of each.

    `names[i]` is the enrolled name whose embedding is nearest to face i when that distance is within
    the tolerance, else None; `distances[i]` is that nearest distance (inf when the gallery is empty).
    """

    frame_index: int
    boxes: np.ndarray  # M x 4 float32
    scores: np.ndarray  # M float32
    names: tuple[str | None, ...]
    distances: np.ndarray  # M float32
    vectors: np.ndarray | None = None  # M x 128 float32 face embeddings, when computed

    def __post_init__(self) -> None:
        _freeze(self, "boxes", _frozen_array(self.boxes, np.float32, (4,), "Faces.boxes"))
        _freeze(self, "scores", _frozen_array(self.scores, np.float32, (), "Faces.scores"))
        _freeze(self, "distances", _frozen_array(self.distances, np.float32, (), "Faces.distances"))
        _freeze(self, "names", tuple(self.names))
        if self.vectors is not None:
            _freeze(self, "vectors", _frozen_array(self.vectors, np.float32, (128,), "Faces.vectors"))
        if not (len(self.boxes) == len(self.scores) == len(self.names) == len(self.distances)):
            raise ValueError("Faces: boxes, scores, names and distances differ in length")

    def __len__(self) -> int:
        return len(self.boxes)

    @staticmethod
    def empty(frame_index: int) -> Faces:
        """No faces (every frame that face recognition skips has these): the same value as
        `Faces(frame_index, np.zeros((0, 4)), np.zeros(0), (), np.zeros(0))`, built by `_empty`."""
        return _empty(
            Faces,
            frame_index=frame_index,
            boxes=_NO_BOXES,
            scores=_NO_VALUES,
            names=(),
            distances=_NO_VALUES,
            vectors=None,
        )


@dataclass(frozen=True)
class Candidate:
    """A track considered by the re-identifier in one frame, with its statistical distance (eq. 1)."""

    track_id: int
    distance: float | None  # None when it was not compared (blacklisted, or no embedding)
    blacklisted: bool = False
    face_name: str | None = None


@dataclass(frozen=True)
class TargetPose:
    """Where the target is relative to the camera, for following (second paper, section 2)."""

    bearing_rad: float  # positive to the right of the optical axis
    distance_m: float | None  # None when it cannot be computed (box touches the image bottom, no depth)
    method: Literal["ground_plane", "depth", "none"] = "ground_plane"


@dataclass(frozen=True)
class Decision:
    """The pipeline's answer for one frame: who the target is and why."""

    frame: int
    stamp_ns: int
    target_id: int | None
    box: tuple[float, float, float, float] | None
    source: DecisionSource
    distance: float | None
    threshold: float | None
    candidates: tuple[Candidate, ...] = field(default_factory=tuple)
    pose: TargetPose | None = None

    def __post_init__(self) -> None:
        if self.source not in DECISION_SOURCES:
            raise ValueError(f"Decision.source must be one of {DECISION_SOURCES}, got {self.source!r}")
        if (self.target_id is None) != (self.box is None):
            raise ValueError("Decision: target_id and box are both set or both None")
        if (self.target_id is None) != (self.source == "none"):
            raise ValueError("Decision: source is 'none' exactly when there is no target")

    def to_json_dict(self) -> dict:
        """The stable decisions-file record (see README, 'Decisions file')."""
        record = {
            "frame": int(self.frame),
            "stamp_ns": int(self.stamp_ns),
            "target_id": None if self.target_id is None else int(self.target_id),
            "box": None if self.box is None else [round(float(v), 2) for v in self.box],
            "source": self.source,
            "distance": None if self.distance is None else round(float(self.distance), 6),
            "threshold": None if self.threshold is None else round(float(self.threshold), 6),
        }
        if self.pose is not None:
            record["bearing_rad"] = round(float(self.pose.bearing_rad), 6)
            record["distance_m"] = None if self.pose.distance_m is None else round(float(self.pose.distance_m), 4)
        return record
