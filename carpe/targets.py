"""How a user says whom to follow, and how that becomes a MOT ID.

`--target 7`                 follow MOT ID 7 (as the paper's user picks from the database)
`--target auto`              the largest person in the first frame that has people
`--target face:NAME`         whoever shows NAME's enrolled face (eqs. 5-8 of Kuroiwa et al.)
`--target box:X,Y,W,H@F`     the track that best overlaps this box at frame F (for evaluation
                             against ground truth: a person picked at first appearance)
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from carpe.boxes import box_iou
from carpe.errors import UsageError
from carpe.types import Tracks


class TargetError(UsageError):
    """A target spec is malformed or cannot be resolved."""


@dataclass(frozen=True)
class TargetSpec:
    kind: str  # "id" | "auto" | "face" | "box"
    track_id: int | None = None
    name: str | None = None
    box: tuple[float, float, float, float] | None = None  # x1 y1 x2 y2
    frame: int = 0

    def __str__(self) -> str:
        if self.kind == "id":
            return str(self.track_id)
        if self.kind == "face":
            return f"face:{self.name}"
        if self.kind == "box":
            assert self.box is not None
            x1, y1, x2, y2 = self.box
            return f"box:{x1:g},{y1:g},{x2 - x1:g},{y2 - y1:g}@{self.frame}"
        return "auto"


def parse_target(text: str) -> TargetSpec:
    text = text.strip()
    if text == "auto":
        return TargetSpec("auto")
    if text.isdigit():
        return TargetSpec("id", track_id=int(text))
    if text.startswith("face:"):
        name = text[len("face:") :].strip()
        if not name:
            raise TargetError("--target face:NAME needs a name")
        return TargetSpec("face", name=name)
    if text.startswith("box:"):
        body = text[len("box:") :]
        box_part, _, frame_part = body.partition("@")
        try:
            x, y, w, h = (float(v) for v in box_part.split(","))
            frame = int(frame_part) if frame_part else 0
        except ValueError:
            raise TargetError(f"--target {text!r}: expected box:X,Y,W,H@FRAME with numbers") from None
        if w <= 0 or h <= 0 or frame < 0:
            raise TargetError(f"--target {text!r}: width and height must be > 0 and FRAME >= 0")
        return TargetSpec("box", box=(x, y, x + w, y + h), frame=frame)
    raise TargetError(f"--target {text!r}: expected an ID, auto, face:NAME or box:X,Y,W,H@FRAME")


class TargetResolver:
    """Turns a spec into a MOT ID, frame by frame, until it succeeds.

    A box spec looks from its frame on (at most `box_window` frames): ByteTrack confirms a new track on
    its second detection, so a person who appears at frame F may get a track only at F + 1, and a
    person half hidden at F may be detected only later. The track must overlap the box by IoU >= 0.5,
    the criterion `carpe eval` scores with: a lower bar picks the occluder of a half-hidden person.
    """

    def __init__(
        self, spec: TargetSpec, box_min_iou: float = 0.5, box_window: int = 20, box_rival_iou: float = 0.3
    ) -> None:
        self.spec = spec
        self.box_min_iou = box_min_iou
        self.box_window = box_window
        # A second track overlapping the box by this much makes the frame ambiguous (a person half hidden
        # behind another: the occluder's box covers the pick too). Such frames are passed over.
        self.box_rival_iou = box_rival_iou
        self.ambiguous: list[tuple[int, tuple[tuple[int, float], ...]]] = []  # (frame, ((track, IoU), ...))

    def resolve(self, tracks: Tracks) -> int | None:
        spec = self.spec
        if spec.kind == "id":
            return spec.track_id if spec.track_id in set(tracks.ids.tolist()) else None
        if spec.kind == "auto":
            if len(tracks) == 0:
                return None
            areas = (tracks.boxes[:, 2] - tracks.boxes[:, 0]) * (tracks.boxes[:, 3] - tracks.boxes[:, 1])
            return int(tracks.ids[int(np.argmax(areas))])  # argmax takes the first (lowest id) on ties
        if spec.kind == "box":
            if tracks.frame_index < spec.frame:
                return None
            if tracks.frame_index > spec.frame + self.box_window:
                raise TargetError(self.unresolved())
            if len(tracks) == 0:
                return None
            assert spec.box is not None
            ious = box_iou(np.asarray(spec.box, dtype=np.float64), tracks.boxes.astype(np.float64))
            order = np.argsort(-ious, kind="stable")  # best first; ties: the lower id (tracks are sorted)
            best = int(order[0])
            if ious[best] < self.box_min_iou:
                return None
            if len(order) > 1 and ious[int(order[1])] >= self.box_rival_iou:
                rivals = tuple(
                    (int(tracks.ids[i]), round(float(ious[i]), 2)) for i in order if ious[i] >= self.box_rival_iou
                )
                self.ambiguous.append((tracks.frame_index, rivals))
                return None
            return int(tracks.ids[best])
        return None  # face targets are resolved by face fusion

    def unresolved(self) -> str:
        """Why the spec has not been resolved (yet), for an error or the run's summary."""
        spec = self.spec
        if spec.kind == "box":
            text = (
                f"--target {spec}: no track overlaps the box alone (IoU >= {self.box_min_iou}, and no other track "
                f">= {self.box_rival_iou}) within {self.box_window} frames of frame {spec.frame}"
            )
            if self.ambiguous:
                frame, rivals = self.ambiguous[-1]
                named = ", ".join(f"track {t} (IoU {v:.2f})" for t, v in rivals)
                text += (
                    f"; in {len(self.ambiguous)} frame(s) several tracks overlapped it, e.g. frame {frame}: {named}"
                    " (a person half hidden behind another): pick a frame where the person stands clear"
                )
            return text
        if spec.kind == "face":
            return f"--target {spec}: the face was never recognised inside a person box"
        if spec.kind == "id":
            return f"--target {spec}: MOT ID {spec.track_id} never appeared"
        return f"--target {spec}: nobody was detected"
