"""Score a decisions file against the ground truth of the one person being followed.

Per frame (t in 0 .. num_frames - 1, 0-based like the decisions file):

* TP     : the target is visible in the gt and the reported box has IoU >= iou_threshold with it;
* TN     : the target is not in the gt and nothing is reported;
* wrong  : a box is reported that is not the target (visible but IoU < threshold, or gt absent);
* missed : the target is visible and nothing is reported.

correct = TP + TN. A frame with no decision record counts as "nothing reported".
See `evaluate` for the sequence-level figures (switches, re-ID delay, tracking lengths).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import asdict, dataclass, replace
from typing import Any, Literal

from carpe.boxes import iou
from carpe.errors import InputError, UsageError
from carpe.types import Decision

# --- evaluation -----------------------------------------------------------------------------------------


@dataclass(frozen=True)
class Wait:
    """One wait for the target to be followed again, in 0-based frames.

    kind "reappear": the gt target became visible after being absent; "lost": it was followed (TP) in
    the previous frame and is visible but not followed in `start`. `end` is the first TP frame, or None
    when it was never recovered: `reason` then says whether the target left the view ("left_view") or
    the sequence ended ("end"), and `frames` is how long it stayed open. `untracked` (only when the tracks are
    known): of those frames, the first ones in which no track was on the target (all of them if none was), the
    perception's share of the wait; the rest, `frames - untracked`, is the re-identifier's.
    """

    kind: Literal["reappear", "lost"]
    start: int
    end: int | None
    frames: int
    reason: Literal["recovered", "left_view", "end"]
    untracked: int | None = None

    @property
    def tracked_frames(self) -> int | None:
        """`frames - untracked`: the re-identifier's share of the wait (None: the tracks are not known)."""
        return None if self.untracked is None else self.frames - self.untracked


@dataclass(frozen=True)
class EvalResult:
    """Figures of one decisions file. Ratios are None when their denominator is zero."""

    fps: float
    iou_threshold: float
    frames: int  # frames evaluated
    undecided_frames: int  # frames without a decision record (counted as nothing reported)
    visible_frames: int  # gt target visible
    reported_frames: int  # a box was reported
    correct: int  # true_positives + true_negatives
    true_positives: int
    true_negatives: int
    wrong: int  # wrong-person frames: wrong_visible + wrong_absent
    wrong_visible: int  # target visible, reported box IoU < threshold
    wrong_absent: int  # target not visible, a box reported
    missed: int  # target visible, nothing reported
    visible_correct_pct: float | None  # 100 * TP / visible
    precision: float | None  # TP / reported
    recall: float | None  # TP / visible
    f1: float | None
    wrong_pct_of_reported: float | None  # 100 * wrong / reported
    wrong_pct_of_frames: float | None  # 100 * wrong / frames
    wrong_on_other_person: int | None  # wrong frames whose box is another gt person's (None: not known)
    id_switches: int  # reported target_id changed to a different id (null gaps ignored)
    reidentifications: int  # frames with source "reid"
    reid_delay_count: int  # recovered waits
    reid_delay_mean_s: float | None
    reid_delay_max_s: float | None
    unrecovered_waits: int
    unrecovered_durations_s: tuple[float, ...]
    waits: tuple[Wait, ...]
    tracking_lengths_s: tuple[float, ...]  # runs of one reported non-null target_id, in order
    tracking_length_mean_s: float | None
    tracking_length_max_s: float | None
    # the mean over recovered waits of their re-identifier's share, (frames - untracked) / fps: the delay counted
    # from the first frame a track was on the target (only with `tracks`; None: not known or nothing recovered)
    reid_delay_tracked_mean_s: float | None = None
    # 100 * visible frames in which some track is on the target (see `evaluate`) / visible: about the most a
    # decision layer can follow from these tracks (only with `tracks`; None: not known)
    tracked_visible_pct: float | None = None
    # the same with the detections the tracker was given (only with `detections`): a visible frame with no
    # detection on the target is the detector's to lose, one with a detection but no track the tracker's
    detected_visible_pct: float | None = None
    # the frames counted in wrong_on_other_person, each with the decision's source ("reid": adopted by
    # re-identification that frame, "mot": a kept ID), in frame order
    on_other_frames: tuple[tuple[int, str], ...] = ()

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready: tuples become lists, waits become dicts."""
        data = asdict(self)
        for key, value in data.items():
            if isinstance(value, tuple):
                data[key] = list(value)
        return data


def _ratio(numerator: float, denominator: float, scale: float = 1.0) -> float | None:
    return None if denominator == 0 else scale * numerator / denominator


def _record(decision: Mapping[str, Any] | Decision) -> Mapping[str, Any]:
    return decision.to_json_dict() if isinstance(decision, Decision) else decision


def _waits(visible: list[bool], tp: list[bool], on_track: list[bool] | None = None) -> list[Wait]:
    """The re-ID waits of a sequence (see Wait). At most one is open at a time.

    A wait that is open when the target leaves the view is closed as unrecovered ("left_view"):
    counting the time the target is out of sight as re-identification delay would charge the
    re-identifier for frames in which nobody could find the target. Its reappearance opens a new
    wait. Frame 0 never opens a wait: acquiring the target at the start is not a re-identification.
    `on_track` (per frame: a track is on the target) gives each wait its `untracked` frames.
    """
    waits = _open_and_close(visible, tp)
    if on_track is None:
        return waits
    return [replace(w, untracked=_untracked(w, on_track)) for w in waits]


def _untracked(wait: Wait, on_track: list[bool]) -> int:
    """The frames of `wait`, from its start, before the first one with a track on the target."""
    for offset in range(wait.frames):
        if on_track[wait.start + offset]:
            return offset
    return wait.frames


def _open_and_close(visible: list[bool], tp: list[bool]) -> list[Wait]:
    """`_waits` without their `untracked` frames."""
    waits: list[Wait] = []
    open_wait: tuple[Literal["reappear", "lost"], int] | None = None
    for t in range(len(visible)):
        if open_wait is not None and not visible[t]:
            waits.append(Wait(open_wait[0], open_wait[1], None, t - open_wait[1], "left_view"))
            open_wait = None
        if open_wait is None and t > 0 and visible[t]:
            if not visible[t - 1]:
                open_wait = ("reappear", t)
            elif tp[t - 1] and not tp[t]:
                open_wait = ("lost", t)
        if open_wait is not None and tp[t]:
            waits.append(Wait(open_wait[0], open_wait[1], t, t - open_wait[1], "recovered"))
            open_wait = None
    if open_wait is not None:
        waits.append(Wait(open_wait[0], open_wait[1], None, len(visible) - open_wait[1], "end"))
    return waits


def _on_target(
    target: Sequence[float], tracks: Sequence[Sequence[float]], others: Sequence[Sequence[float]], threshold: float
) -> bool:
    """Some box of `tracks` (tracks or detections) is on the target: IoU >= threshold with its box, and no other
    annotated person's box overlaps that box more (in a crossing, one box over two people is the front one's)."""
    for track in tracks:
        overlap = iou(track, target)
        if overlap >= threshold and all(iou(track, other) <= overlap for other in others):
            return True
    return False


def evaluate(
    decisions: Sequence[Mapping[str, Any] | Decision],
    gt: Mapping[int, Sequence[float]],
    fps: float,
    num_frames: int | None = None,
    iou_threshold: float = 0.5,
    others: Mapping[int, Sequence[Sequence[float]]] | None = None,
    tracks: Mapping[int, Sequence[Sequence[float]]] | None = None,
    detections: Mapping[int, Sequence[Sequence[float]]] | None = None,
) -> EvalResult:
    """Score `decisions` (records of `read_decisions`, or Decisions) against `gt` {0-based frame: x1y1x2y2}.

    Frames evaluated: 0 .. num_frames - 1; by default up to the last frame that has a decision or a
    gt box, so that a run that stopped early is charged with the target frames it never saw.

    Sequence figures:

    * id_switches: over the reported target_ids in frame order with nulls dropped, the number of
      neighbours that differ (5, null, 5 -> 0; 5, null, 7 -> 1);
    * reidentifications: frames whose source is "reid";
    * re-ID delay: see `_waits`; a recovered wait's delay is (end - start) / fps seconds (0 when the
      target is followed in the frame it reappears); unrecovered waits are counted apart, with how
      long they were open;
    * tracking lengths: runs of consecutive frames reporting the same non-null target_id, broken by a
      null, another id or a frame without a record; length = frames / fps seconds.
    * wrong_on_other_person (only with `others`, {frame: boxes of everybody else in the gt}): the wrong
      frames whose box is another person's (IoU >= iou_threshold with one of theirs), as opposed to a
      box on the target that overlaps its gt box too little (occlusion) or a box on nobody annotated.
    * tracked_visible_pct (only with `tracks`, {frame: boxes of every track}): the visible frames in which a
      track is on the target (IoU >= iou_threshold, and, with `others`, no other person's box overlapping it
      more), the perception's bound on visible_correct_pct: a frame without such a track cannot be followed,
      whatever the re-identifier decides. With it, each wait's `untracked` frames (see Wait) and
      reid_delay_tracked_mean_s, the re-ID delay counted from the first frame a track is on the target: a
      wait in which the tracker had nobody on the target is the perception's, not the re-identifier's.
    * detected_visible_pct (only with `detections`, {frame: boxes of every detection}): the same with the
      detections: of the visible frames without a track on the target, those without a detection on it either
      are the detector's (no tracker could have followed them), the rest the tracker's.
    """
    if not fps > 0:
        raise UsageError(f"evaluate: fps must be positive, got {fps}")
    by_frame: dict[int, Mapping[str, Any]] = {}
    for decision in decisions:
        record = _record(decision)
        frame = int(record["frame"])
        if frame < 0 or frame in by_frame:
            raise InputError(f"evaluate: frame {frame} is negative or has two decisions")
        by_frame[frame] = record
    if num_frames is None:
        num_frames = 1 + max([*by_frame, *gt], default=-1)
    beyond = [frame for frame in by_frame if frame >= num_frames]
    if beyond:
        raise InputError(f"evaluate: decisions for frames {sorted(beyond)[:5]} lie beyond num_frames={num_frames}")

    visible: list[bool] = []
    tp: list[bool] = []
    ids: list[int | None] = []
    counts = dict(tp=0, tn=0, wrong_visible=0, wrong_absent=0, missed=0, tracked=0, detected=0)
    on_other: list[tuple[int, str]] = []
    on_track: list[bool] = []  # per frame: some track is on the target (known only with `tracks`)
    for t in range(num_frames):
        record = by_frame.get(t)
        box = None if record is None else record["box"]
        target = gt.get(t)
        hit = target is not None and box is not None and iou(box, target) >= iou_threshold
        if target is None:
            counts["tn" if box is None else "wrong_absent"] += 1
        elif box is None:
            counts["missed"] += 1
        else:
            counts["tp" if hit else "wrong_visible"] += 1
        everybody_else = () if others is None else others.get(t, ())
        if box is not None and not hit and any(iou(box, other) >= iou_threshold for other in everybody_else):
            on_other.append((t, str(record["source"])))
        if target is not None and detections is not None:
            counts["detected"] += _on_target(target, detections.get(t, ()), everybody_else, iou_threshold)
        tracked = (
            target is not None
            and tracks is not None
            and _on_target(target, tracks.get(t, ()), everybody_else, iou_threshold)
        )
        counts["tracked"] += tracked
        on_track.append(tracked)
        visible.append(target is not None)
        tp.append(hit)
        ids.append(None if record is None else record["target_id"])

    reported_ids = [i for i in ids if i is not None]
    id_switches = sum(1 for a, b in zip(reported_ids, reported_ids[1:], strict=False) if a != b)
    reidentifications = sum(1 for record in by_frame.values() if record["source"] == "reid")

    waits = _waits(visible, tp, on_track if tracks is not None else None)
    delays = [w.frames / fps for w in waits if w.end is not None]
    tracked_delays = [w.tracked_frames / fps for w in waits if w.end is not None and w.tracked_frames is not None]
    unrecovered = tuple(w.frames / fps for w in waits if w.end is None)

    runs: list[int] = []
    for t, track_id in enumerate(ids):
        if track_id is None:
            continue
        if t > 0 and ids[t - 1] == track_id:
            runs[-1] += 1
        else:
            runs.append(1)
    lengths = tuple(n / fps for n in runs)

    tp_n, visible_n = counts["tp"], sum(visible)
    wrong = counts["wrong_visible"] + counts["wrong_absent"]
    reported = tp_n + wrong
    precision = _ratio(tp_n, reported)
    recall = _ratio(tp_n, visible_n)
    return EvalResult(
        fps=float(fps),
        iou_threshold=float(iou_threshold),
        frames=num_frames,
        undecided_frames=num_frames - len(by_frame),
        visible_frames=visible_n,
        reported_frames=reported,
        correct=tp_n + counts["tn"],
        true_positives=tp_n,
        true_negatives=counts["tn"],
        wrong=wrong,
        wrong_visible=counts["wrong_visible"],
        wrong_absent=counts["wrong_absent"],
        missed=counts["missed"],
        visible_correct_pct=_ratio(tp_n, visible_n, 100.0),
        precision=precision,
        recall=recall,
        # 2PR / (P + R) = 2 TP / (reported + visible); defined whenever either is non-zero.
        f1=_ratio(2 * tp_n, reported + visible_n),
        wrong_pct_of_reported=_ratio(wrong, reported, 100.0),
        wrong_pct_of_frames=_ratio(wrong, num_frames, 100.0),
        wrong_on_other_person=None if others is None else len(on_other),
        id_switches=id_switches,
        reidentifications=reidentifications,
        reid_delay_count=len(delays),
        reid_delay_mean_s=sum(delays) / len(delays) if delays else None,
        reid_delay_max_s=max(delays) if delays else None,
        unrecovered_waits=len(unrecovered),
        unrecovered_durations_s=unrecovered,
        waits=tuple(waits),
        tracking_lengths_s=lengths,
        tracking_length_mean_s=sum(lengths) / len(lengths) if lengths else None,
        tracking_length_max_s=max(lengths) if lengths else None,
        reid_delay_tracked_mean_s=sum(tracked_delays) / len(tracked_delays) if tracked_delays else None,
        tracked_visible_pct=None if tracks is None else _ratio(counts["tracked"], visible_n, 100.0),
        detected_visible_pct=None if detections is None else _ratio(counts["detected"], visible_n, 100.0),
        on_other_frames=tuple(on_other),
    )


# --- report -----------------------------------------------------------------------------------------------

TABLE_ROWS: tuple[tuple[str, str, str], ...] = (
    # (label, EvalResult field, format)
    ("frames", "frames", "d"),
    ("visible frames", "visible_frames", "d"),
    ("reported frames", "reported_frames", "d"),
    ("correct", "correct", "d"),
    ("wrong (box not on the target)", "wrong", "d"),
    ("missed", "missed", "d"),
    ("visible frames correct %", "visible_correct_pct", ".1f"),
    ("  a track on the target %", "tracked_visible_pct", ".1f"),
    ("  a detection on the target %", "detected_visible_pct", ".1f"),
    ("precision", "precision", ".3f"),
    ("recall", "recall", ".3f"),
    ("F1", "f1", ".3f"),
    ("wrong % of reported", "wrong_pct_of_reported", ".1f"),
    ("wrong % of frames", "wrong_pct_of_frames", ".1f"),
    ("  of them on another person", "wrong_on_other_person", "d"),
    ("target id switches", "id_switches", "d"),
    ("re-identifications", "reidentifications", "d"),
    ("re-ID delay count", "reid_delay_count", "d"),
    ("re-ID delay mean s", "reid_delay_mean_s", ".2f"),
    ("re-ID delay max s", "reid_delay_max_s", ".2f"),
    ("  from a track on the target, mean s", "reid_delay_tracked_mean_s", ".2f"),
    ("waits never recovered", "unrecovered_waits", "d"),
    ("tracking runs", "tracking_lengths_s", "len"),
    ("tracking length mean s", "tracking_length_mean_s", ".2f"),
    ("tracking length max s", "tracking_length_max_s", ".2f"),
)


# rows shown only when a result knows them: the bounds need the tracks and detections, which a decisions file or a run
# does not keep
KNOWN_ONLY = frozenset({"tracked_visible_pct", "detected_visible_pct", "reid_delay_tracked_mean_s"})


def format_cell(value: Any, fmt: str) -> str:
    if fmt == "len":
        return str(len(value))
    return "-" if value is None else format(value, fmt)


def format_table(results: Mapping[str, EvalResult]) -> str:
    """A plain-text table, one column per named result (e.g. {"CARPE-ID": a, "MOT only": b})."""
    names = list(results)
    header = ["metric", *names]
    shown = [
        (label, field, fmt)
        for label, field, fmt in TABLE_ROWS
        if field not in KNOWN_ONLY or any(getattr(results[n], field) is not None for n in names)
    ]
    rows = [[label, *(format_cell(getattr(results[n], field), fmt) for n in names)] for label, field, fmt in shown]
    widths = [max(len(row[i]) for row in [header, *rows]) for i in range(len(header))]

    def line(cells: list[str]) -> str:
        first = cells[0].ljust(widths[0])
        rest = (cell.rjust(width) for cell, width in zip(cells[1:], widths[1:], strict=True))
        return "  ".join([first, *rest]).rstrip()

    rule = "  ".join("-" * w for w in widths)
    return "\n".join([line(header), rule, *(line(row) for row in rows)]) + "\n"
