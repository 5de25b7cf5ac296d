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
from carpe.types import Tracks


class TargetError(ValueError):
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

    def __init__(self, spec: TargetSpec, box_min_iou: float = 0.5, box_window: int = 20) -> None:
        self.spec = spec
        self.box_min_iou = box_min_iou
        self.box_window = box_window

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
                raise TargetError(
                    f"--target {spec}: no track overlaps the box (IoU >= {self.box_min_iou}) "
                    f"within {self.box_window} frames of frame {spec.frame}"
                )
            if len(tracks) == 0:
                return None
            assert spec.box is not None
            ious = box_iou(np.asarray(spec.box, dtype=np.float64), tracks.boxes.astype(np.float64))
            best = int(np.argmax(ious))
            return int(tracks.ids[best]) if ious[best] >= self.box_min_iou else None
        return None  # face targets are resolved by face fusion
