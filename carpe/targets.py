"""How a user says whom to follow, and how that becomes a MOT ID.

Frames count from 0, as in the decisions file (MOT's gt.txt counts from 1: its frame 1 is frame 0 here).

`--target 7`                 follow MOT ID 7 (as the paper's user picks from the database, `carpe targets`)
`--target auto`              the largest person in the first frame that has people
`--target face:NAME`         whoever shows NAME's enrolled face (eqs. 5-8 of Kuroiwa et al.)
`--target box:X,Y,W,H@F`     the person on this box at frame F (left, top, width, height: MOT's convention), followed
                             by their track until they stand clear of others (for evaluation against ground truth: a
                             person picked at first appearance); never whoever comes to the box's place later
`--target xyxy:X1,Y1,X2,Y2@F` the same pick given by its corners (the one other box convention, only spelled out)
`--target point:X,Y@F`       the person under this image point at frame F (a click on the image): of the
                             tracks whose box holds it, the one whose feet are lowest in the image, who
                             stands in front of the others

A live run can be told to follow someone else mid-run (`TargetSwitch`, e.g. from a ROS 2 topic): the switch
applies before the frame it names, and is recorded so that a replay makes it at the same frame.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from carpe.boxes import box_iou
from carpe.errors import UsageError
from carpe.types import Tracks


class TargetError(UsageError):
    """A target spec is malformed or cannot be resolved."""


@dataclass(frozen=True)
class TargetSpec:
    kind: str  # "id" | "auto" | "face" | "box" | "point"
    track_id: int | None = None
    name: str | None = None
    box: tuple[float, float, float, float] | None = None  # x1 y1 x2 y2; for "point", the point twice (x y x y)
    frame: int = 0

    @property
    def placed(self) -> bool:
        """A pick by a place in one frame's image (box or point), resolved against that frame's tracks."""
        return self.kind in ("box", "point")

    def at_frame(self, frame: int) -> TargetSpec:
        """The same pick made on `frame` (a live switch names the frame it applies to)."""
        return replace(self, frame=frame) if self.placed else self

    def __str__(self) -> str:
        if self.kind == "id":
            return str(self.track_id)
        if self.kind == "face":
            return f"face:{self.name}"
        if self.kind == "box":
            assert self.box is not None
            x1, y1, x2, y2 = self.box
            return box_spec(x1, y1, x2 - x1, y2 - y1, self.frame)
        if self.kind == "point":
            assert self.box is not None
            return f"point:{self.box[0]:g},{self.box[1]:g}@{self.frame}"
        return "auto"


TARGET_FORMS = "an ID, auto, face:NAME, box:X,Y,W,H@FRAME, xyxy:X1,Y1,X2,Y2@FRAME or point:X,Y@FRAME"


def box_spec(x: float, y: float, width: float, height: float, frame: int) -> str:
    """The --target spec of a pick on a box (x, y, w, h) at `frame`, as `carpe targets` prints it."""
    return f"box:{x:g},{y:g},{width:g},{height:g}@{frame}"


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
    kind, _, body = text.partition(":")
    if kind == "box":
        x, y, w, h, frame = _numbers_at_frame(text, body, 4, "box:X,Y,W,H@FRAME")
        if w <= 0 or h <= 0:
            raise TargetError(f"--target {text!r}: width and height must be > 0 (box: is X,Y,W,H)")
        return TargetSpec("box", box=(x, y, x + w, y + h), frame=frame)
    if kind == "xyxy":
        x1, y1, x2, y2, frame = _numbers_at_frame(text, body, 4, "xyxy:X1,Y1,X2,Y2@FRAME")
        if x2 <= x1 or y2 <= y1:
            raise TargetError(f"--target {text!r}: need X2 > X1 and Y2 > Y1 (xyxy: is two corners)")
        return TargetSpec("box", box=(x1, y1, x2, y2), frame=frame)
    if kind == "point":
        x, y, frame = _numbers_at_frame(text, body, 2, "point:X,Y@FRAME")
        return TargetSpec("point", box=(x, y, x, y), frame=frame)
    raise TargetError(f"--target {text!r}: expected {TARGET_FORMS}")


def _numbers_at_frame(text: str, body: str, count: int, form: str) -> tuple:
    """`count` finite numbers and a frame >= 0 (default 0) from `N,N,...@FRAME`; the error names the form."""
    numbers_part, _, frame_part = body.partition("@")
    values = numbers_part.split(",")
    if len(values) != count:
        raise TargetError(f"--target {text!r}: expected {form}: {count} numbers, got {len(values)}")
    try:
        numbers = [float(v) for v in values]
        frame = int(frame_part) if frame_part.strip() else 0
    except ValueError:
        raise TargetError(f"--target {text!r}: expected {form} with numbers and an integer FRAME") from None
    if not all(np.isfinite(numbers)):
        raise TargetError(f"--target {text!r}: the numbers must be finite")
    if frame < 0:
        raise TargetError(f"--target {text!r}: FRAME must be >= 0 (frames count from 0)")
    return (*numbers, frame)


@dataclass(frozen=True)
class TargetSwitch:
    """Follow `target` from frame `frame` on (before that frame's decision), as `origin` asked during a live run
    (e.g. "ros2:/carpe/select_target"). What was following is forgotten: the new target starts afresh."""

    frame: int
    target: TargetSpec
    origin: str = ""


@dataclass
class _Stayer:
    """A track that has stood on the pick's box, above every other track, in each frame it was tracked."""

    since: int  # first frame it was tracked (on the box)
    last: int  # last frame it was tracked


class TargetResolver:
    """Turns a spec into a MOT ID, frame by frame, until it succeeds.

    A box spec names whoever stands on the box at its frame F; the box is a place, and only at F does that
    place say who the person is. So a box pick follows the person, by the tracker's identities, through the
    frames it waits, and never takes a track that merely stands where the box once was:

    * a track is a candidate if it was first tracked within `box_gap` frames of F (ByteTrack confirms a new
      person on their second detection) on the box (IoU >= `box_min_iou`, the criterion `carpe eval` scores
      with: a lower bar picks the occluder of a half-hidden person) and above every other track;
    * it stays one while, in every frame it is tracked, it is still on the box and above every other track,
      and it is not untracked for more than `box_gap` frames in a row (a re-found track may be someone else);
    * the pick is the first candidate alone on the box (no other track overlaps it by >= `box_rival_iou`: a
      person half hidden behind another is not taken while the occluder's box covers theirs too).

    A track that was tracked beside the box, or first after F + `box_gap`, and comes onto it later is someone
    who walked into the place: never a candidate. Once no candidate is left (after F + `box_gap`) the pick
    fails at once, with the frame and why; past F + `box_window` it fails as before. The result depends only on
    the tracks of frames F.. (what a replay reads from a recording), so replays reproduce it.
    """

    def __init__(
        self,
        spec: TargetSpec,
        box_min_iou: float = 0.5,
        box_window: int = 20,
        box_rival_iou: float = 0.3,
        box_gap: int = 2,
    ) -> None:
        self.spec = spec
        self.box_min_iou = box_min_iou
        self.box_window = box_window
        # A second track overlapping the box by this much makes the frame ambiguous (a person half hidden
        # behind another: the occluder's box covers the pick too). Such frames are passed over.
        self.box_rival_iou = box_rival_iou
        self.box_gap = min(box_gap, box_window)
        self.ambiguous: list[tuple[int, tuple[tuple[int, float], ...]]] = []  # (frame, ((track, IoU), ...))
        self._stayers: dict[int, _Stayer] = {}
        self._seen: dict[int, str] = {}  # every track seen from F on -> why it is no candidate ("" while it is)
        self._dropped: list[str] = []  # candidates that stopped being one, and why
        self._refused: list[str] = []  # tracks alone on the box that were no candidate, and why
        self._watched: int | None = None  # the last frame seen (from F on)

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
            return self._resolve_box(tracks)
        if spec.kind == "point":
            return self._resolve_point(tracks)
        return None  # face targets are resolved by face fusion

    def _resolve_point(self, tracks: Tracks) -> int | None:
        """The track under the point at its frame: of the boxes that hold it, the lowest bottom edge (the person in
        front: on a floor seen from above the feet of whoever is nearer lie lower in the image); ties, the lower id."""
        spec = self.spec
        frame = tracks.frame_index
        if frame < spec.frame:
            return None
        assert spec.box is not None
        x, y = spec.box[0], spec.box[1]
        boxes = tracks.boxes
        under = (boxes[:, 0] <= x) & (x <= boxes[:, 2]) & (boxes[:, 1] <= y) & (y <= boxes[:, 3])
        if frame > spec.frame or not under.any():
            raise TargetError(f"--target {spec}: no tracked person under the point at frame {spec.frame}")
        candidates = np.flatnonzero(under)
        front = candidates[np.argsort(-boxes[candidates, 3], kind="stable")[0]]  # tracks are sorted: lower id first
        return int(tracks.ids[front])

    def _resolve_box(self, tracks: Tracks) -> int | None:
        spec = self.spec
        frame = tracks.frame_index
        if frame < spec.frame:
            return None
        if self._watched is None and frame > spec.frame:
            raise TargetError(
                f"--target {spec}: a box pick is followed from its frame {spec.frame} on, but this run's first frame "
                f"is {frame} (a replay restored from a state snapshot taken while the pick was pending: start at or "
                f"before frame {spec.frame})"
            )
        self._watched = frame
        if frame > spec.frame + self.box_window:
            raise TargetError(self.unresolved())
        assert spec.box is not None
        ious = box_iou(np.asarray(spec.box, dtype=np.float64), tracks.boxes.astype(np.float64))
        order = np.argsort(-ious, kind="stable")  # best first; ties: the lower id (tracks are sorted)
        ids = [int(i) for i in tracks.ids]
        top = float(ious[order[0]]) if len(ids) else 0.0
        top_id = ids[int(order[0])] if len(ids) else None
        for index, track in enumerate(ids):
            self._watch(track, float(ious[index]), top, top_id, frame)
        for track, stayer in list(self._stayers.items()):
            if frame - stayer.last > self.box_gap:
                self._drop(track, f"was not tracked after frame {stayer.last}")
        if len(ids) and top >= self.box_min_iou:
            rivals = [int(i) for i in order[1:] if ious[i] >= self.box_rival_iou]
            if not rivals:
                assert top_id is not None
                if top_id in self._stayers:
                    return top_id
                self._refused.append(f"track {top_id}, alone on it at frame {frame}, {self._seen[top_id]}")
            else:
                self.ambiguous.append(
                    (frame, tuple((ids[i], round(float(ious[i]), 2)) for i in order if ious[i] >= self.box_rival_iou))
                )
        if frame > spec.frame + self.box_gap and not self._stayers:
            raise TargetError(self._lost(frame))
        return None

    def _watch(self, track: int, overlap: float, top: float, top_id: int | None, frame: int) -> None:
        """One track of a frame from F on: a candidate stays one, or stops being one (and why); a track seen for
        the first time becomes one, or is recorded as no candidate (and why)."""
        on = overlap >= self.box_min_iou
        if track in self._stayers:
            if not on:
                self._drop(track, f"left it at frame {frame} (IoU {overlap:.2f})")
            elif overlap < top:
                self._drop(track, f"was overlapped more by track {top_id} at frame {frame} (two people on it)")
            else:
                self._stayers[track].last = frame
            return
        if track in self._seen:
            return
        last_start = self.spec.frame + self.box_gap
        if frame > last_start:
            self._seen[track] = f"was first tracked at frame {frame}, after frame {last_start}"
        elif not on:
            self._seen[track] = f"was beside it at frame {frame} (IoU {overlap:.2f})"
        elif overlap < top:
            self._seen[track] = f"was behind track {top_id} on it at frame {frame}"
        else:
            self._stayers[track] = _Stayer(frame, frame)
            self._seen[track] = ""

    def _drop(self, track: int, why: str) -> None:
        stayer = self._stayers.pop(track)
        self._seen[track] = f"had stood on it from frame {stayer.since}, then {why}"
        self._dropped.append(f"track {track} (on it from frame {stayer.since}) {why}")

    def _lost(self, frame: int) -> str:
        spec = self.spec
        if self._dropped:
            why = "; ".join(self._dropped[-2:])
        else:
            why = (
                f"no track was on it (IoU >= {self.box_min_iou}) above the others by frame {spec.frame + self.box_gap}"
            )
        text = f"--target {spec}: the person on the box was lost at frame {frame}: {why}"
        if self._refused:
            text += f"; {self._refused[-1]}, so it came to where the box was and is not taken"
        return text + ": pick a frame where the person stands clear and is tracked"

    def unresolved(self) -> str:
        """Why the spec has not been resolved (yet), for an error or the run's summary."""
        spec = self.spec
        if spec.kind == "box":
            text = (
                f"--target {spec}: no track overlaps the box alone (IoU >= {self.box_min_iou}, and no other track "
                f">= {self.box_rival_iou}) within {self.box_window} frames of frame {spec.frame}"
            )
            if self._stayers:
                named = ", ".join(f"track {t} (from frame {s.since})" for t, s in sorted(self._stayers.items()))
                text += f"; still on it, never alone: {named}"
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
        if spec.kind == "point":
            return f"--target {spec}: the source ended before frame {spec.frame}"
        return f"--target {spec}: nobody was detected"
