"""Ground truth of the person followed: one `GroundTruth` value (the target's box per frame, everybody else's
when known) and the loaders of the two files it is read from, a MOT gt.txt with the target's gt ids and a
per-frame boxes file.

Frames: carpe counts them from 0 (the CLI, the decisions file, a session); a MOT gt.txt counts them from 1. The
offset is taken here, where a gt file is read, and nowhere else: MOT frame f is carpe frame f - 1. A per-frame
boxes file counts from 0, like the decisions.

`mismatch` says when a gt is not of the video some decisions were made on (another sequence's gt)."""

from __future__ import annotations

import configparser
import re
import warnings
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from carpe.boxes import iou
from carpe.errors import InputError, UsageError

Box = tuple[float, float, float, float]  # x1 y1 x2 y2, pixels
SEQINFO = "seqinfo.ini"  # a MOT sequence's SEQ/seqinfo.ini, beside SEQ/gt/gt.txt
GT_SPILL = 0.1  # a gt box's centre may lie this share of the image outside it (people leaving the view)


@dataclass(frozen=True)
class SequenceInfo:
    """What a MOT sequence's seqinfo.ini says of the video its gt annotates."""

    width: int
    height: int
    frames: int


@dataclass(frozen=True)
class GroundTruth:
    """Where the target is in each frame of a session, and (from a MOT gt file) where everybody else is."""

    boxes: dict[int, Box]  # 0-based frame -> the target's x1y1x2y2
    others: dict[int, list[Box]] | None  # everybody else, when known
    description: str  # what it was read from, as a page shows it
    length: int | None = None  # frames the gt covers (seqinfo's seqLength, else to its last row); None: not known
    sequence: SequenceInfo | None = None  # the seqinfo.ini beside a MOT gt, when there is one

    @staticmethod
    def from_mot(path: str | Path, target_ids: Sequence[int]) -> GroundTruth:
        """A MOT gt file: the target is the gt ids `target_ids` (see `load_mot_gt`), the others everybody else."""
        ids = [int(v) for v in target_ids]
        description = f"{Path(path).name}, ids {','.join(map(str, ids))}"
        boxes, others = load_mot_gt(path, ids), load_mot_others(path, ids)
        sequence = read_seqinfo(path)
        last = max([*boxes, *others], default=-1)
        length = sequence.frames if sequence is not None else last + 1
        return GroundTruth(boxes, others, description, length, sequence)

    @staticmethod
    def from_boxes(path: str | Path) -> GroundTruth:
        """A per-frame boxes file (see `load_gt_boxes`): the target only."""
        return GroundTruth(load_gt_boxes(path), None, Path(path).name)


def load_ground_truth(
    gt: str | Path | None, target_ids: Sequence[int] | None, gt_boxes: str | Path | None
) -> GroundTruth | None:
    """The target's boxes from a MOT gt file (with its target ids) or a per-frame boxes file; None without."""
    if gt is not None and gt_boxes is not None:
        raise UsageError("give gt (with target_ids) or gt_boxes, not both")
    if gt is not None:
        if not target_ids:
            raise UsageError("gt needs target_ids (the gt ids of the target person, e.g. 1,19)")
        return GroundTruth.from_mot(gt, target_ids)
    if gt_boxes is not None:
        return GroundTruth.from_boxes(gt_boxes)
    return None


# -- reading the files -------------------------------------------------------------------------------------------


def _text_lines(path: str | Path) -> Iterator[tuple[int, str]]:
    """(1-based line number, line) of a text file; a file that is not UTF-8 text is one InputError."""
    try:
        with Path(path).open(encoding="utf-8") as handle:
            yield from enumerate(handle, start=1)
    except UnicodeDecodeError:
        raise InputError(f"{path}: not a text file (a ground-truth file has one box per line)") from None


def _shown(text: str, limit: int = 60) -> str:
    """A line as an error quotes it: a binary file's 'line' can be megabytes long."""
    text = text.strip()
    return repr(text if len(text) <= limit else text[:limit] + "...")


def mot_rows(path: str | Path) -> Iterator[tuple[int, int, int, Box]]:
    """(line number, 0-based frame, gt id, x1y1x2y2) per row of a MOT gt file (`frame,id,x,y,w,h,...`, frames
    1-based: MOT frame f is carpe frame f - 1). Blank lines are skipped; anything else that is not such a row is
    an InputError naming the line."""
    for number, line in _text_lines(path):
        fields = line.strip().split(",")
        if not line.strip():
            continue
        if len(fields) < 6:
            raise InputError(f"{path}:{number}: expected frame,id,x,y,w,h,..., got {_shown(line)}")
        try:
            mot_frame, track_id = int(float(fields[0])), int(float(fields[1]))
            x, y, w, h = (float(v) for v in fields[2:6])
        except ValueError:
            raise InputError(f"{path}:{number}: expected numbers frame,id,x,y,w,h,..., got {_shown(line)}") from None
        if mot_frame < 1:
            raise InputError(f"{path}:{number}: MOT frames are 1-based, got {mot_frame}")
        yield number, mot_frame - 1, track_id, (x, y, x + w, y + h)


def load_mot_gt(path: str | Path, target_ids: Sequence[int]) -> dict[int, Box]:
    """The target's boxes from a MOT gt file (`frame,id,x,y,w,h,...`, frames 1-based).

    Returns {0-based frame: (x1, y1, x2, y2)}: MOT frame f is decision frame f - 1. Several ids are
    one person (MOT gt gives a person who leaves and comes back a new id). If two of them are in
    the same frame, the first in `target_ids` order wins and a warning lists those frames. Rows are
    not filtered by the conf column: the ids are chosen by hand. Coordinates are used as written
    (no 1-pixel shift; it changes IoU by well under 0.5 %).
    """
    order = {int(track_id): rank for rank, track_id in enumerate(target_ids)}
    if not order:
        raise UsageError("load_mot_gt: target_ids is empty")
    best: dict[int, tuple[int, Box]] = {}  # frame -> (rank of the id, box)
    seen: set[tuple[int, int]] = set()
    clashes: set[int] = set()
    for line_number, frame, track_id, box in mot_rows(path):
        if track_id not in order:
            continue
        if (frame, track_id) in seen:
            raise InputError(f"{path}:{line_number}: id {track_id} appears twice in frame {frame + 1}")
        seen.add((frame, track_id))
        rank = order[track_id]
        if frame in best:
            clashes.add(frame)
            if best[frame][0] < rank:
                continue
        best[frame] = (rank, box)
    found = {track_id for _, track_id in seen}
    missing = [track_id for track_id in order if track_id not in found]
    if missing:
        raise UsageError(f"{path}: target id(s) {missing} do not occur in the file")
    if clashes:
        shown = sorted(clashes)[:10]
        warnings.warn(
            f"{path}: {len(clashes)} frame(s) hold more than one of the ids {list(order)}; the first listed id "
            f"was used (0-based frames {shown}{' ...' if len(clashes) > 10 else ''})",
            stacklevel=2,
        )
    return {frame: best[frame][1] for frame in sorted(best)}


def load_mot_others(path: str | Path, target_ids: Sequence[int]) -> dict[int, list[Box]]:
    """Everybody but the target in a MOT gt file: {0-based frame: [x1y1x2y2, ...]} (rows in file order)."""
    excluded = {int(track_id) for track_id in target_ids}
    others: dict[int, list[Box]] = {}
    for _, frame, track_id, box in mot_rows(path):
        if track_id not in excluded:
            others.setdefault(frame, []).append(box)
    return others


def load_gt_boxes(path: str | Path) -> dict[int, Box]:
    """Per-frame target boxes, one line per frame: `frame x y w h` (spaces or commas).

    `frame` is 0-based, like the decisions file. A line with w <= 0 or h <= 0 (the file writes zeros)
    means the target is not visible; such frames are absent from the result. Blank lines and lines
    starting with '#' are skipped.
    """
    boxes: dict[int, Box] = {}
    seen: set[int] = set()
    for line_number, line in _text_lines(path):
        text = line.strip()
        if not text or text.startswith("#"):
            continue
        fields = [f for f in re.split(r"[,\s]+", text) if f]
        try:
            if len(fields) != 5:
                raise ValueError
            frame = int(fields[0])
            x, y, w, h = (float(v) for v in fields[1:])
        except ValueError:
            raise InputError(f"{path}:{line_number}: expected 'frame x y w h', got {_shown(text)}") from None
        if frame < 0 or frame in seen:
            raise InputError(f"{path}:{line_number}: frame {frame} is negative or repeated")
        seen.add(frame)
        if w > 0 and h > 0:
            boxes[frame] = (x, y, x + w, y + h)
    return boxes


def read_seqinfo(gt_path: str | Path) -> SequenceInfo | None:
    """The image size and length of the sequence a MOT gt annotates, from SEQ/seqinfo.ini beside SEQ/gt/gt.txt;
    None where the gt is not laid out so or the file does not say (then nothing is compared with it)."""
    gt_path = Path(gt_path)
    path = gt_path.parent.parent / SEQINFO
    if gt_path.parent.name != "gt" or not path.is_file():
        return None
    parser = configparser.ConfigParser()
    try:
        parser.read(path, encoding="utf-8")
        section = parser["Sequence"]
        return SequenceInfo(int(section["imWidth"]), int(section["imHeight"]), int(section["seqLength"]))
    except (configparser.Error, KeyError, ValueError, UnicodeDecodeError):
        return None


# -- does a gt belong to these decisions? --------------------------------------------------------------------------


def _centre(box: Sequence[float]) -> tuple[float, float]:
    return (box[0] + box[2]) / 2, (box[1] + box[3]) / 2


def _outside(box: Sequence[float], width: float, height: float, spill: float = 0.0) -> bool:
    """Whether a box's centre lies outside a width x height image by more than `spill` of its size."""
    x, y = _centre(box)
    return not (-spill * width <= x <= (1 + spill) * width and -spill * height <= y <= (1 + spill) * height)


def _source_size(source: Mapping[str, Any]) -> tuple[int, int] | None:
    try:
        return int(source["width"]), int(source["height"])
    except (KeyError, TypeError, ValueError):
        return None


def _source_frames(source: Mapping[str, Any]) -> int | None:
    try:
        return int(source["num_frames"]) or None
    except (KeyError, TypeError, ValueError):
        return None  # a camera's "": not known


def mismatch(gt: GroundTruth, decisions: Sequence[Mapping[str, Any]], source: Mapping[str, Any] | None) -> str | None:
    """Why `gt` is not the ground truth of the video `decisions` (records of a decisions file or a session) were
    made on, or None when nothing says so. `source`: the session's `carpe.session` metadata (width, height,
    num_frames), None for a decisions file. The rule, each part only where both sides are known:

    * the session's image size or its source's frame count differs from the gt's seqinfo.ini;
    * a decision lies past the gt's last frame (seqinfo's seqLength, else the last frame a gt row names);
    * a reported box's centre lies outside the gt's images (seqinfo's size): a detection is always inside its own;
    * without a seqinfo.ini, a gt box's centre lies outside the session's images (by more than GT_SPILL)."""
    sequence = gt.sequence
    size = _source_size(source) if source is not None else None
    frames = _source_frames(source) if source is not None else None
    if sequence is not None and size is not None and size != (sequence.width, sequence.height):
        return f"the session's images are {size[0]}x{size[1]}, the gt's {sequence.width}x{sequence.height} ({SEQINFO})"
    if sequence is not None and frames is not None and frames != sequence.frames:
        return f"the session's source has {frames} frames, the gt's {sequence.frames} ({SEQINFO})"
    last = max((int(record["frame"]) for record in decisions), default=None)
    if gt.length is not None and last is not None and last >= gt.length:
        return f"the decisions reach frame {last}, past the gt's last frame {gt.length - 1} (frames from 0)"
    if sequence is not None:
        for record in decisions:
            if record["box"] is not None and _outside(record["box"], sequence.width, sequence.height):
                return (
                    f"frame {record['frame']}'s box {list(record['box'])} lies outside the gt's "
                    f"{sequence.width}x{sequence.height} images"
                )
    elif size is not None:
        for frame, box in _every_gt_box(gt):
            if _outside(box, *size, spill=GT_SPILL):
                return (
                    f"the gt's box {list(box)} of frame {frame} lies outside the session's {size[0]}x{size[1]} images"
                )
    return None


def _every_gt_box(gt: GroundTruth) -> Iterator[tuple[int, Box]]:
    yield from gt.boxes.items()
    for frame, boxes in (gt.others or {}).items():
        for box in boxes:
            yield frame, box


def ids_on(path: str | Path, frame: int, box: Sequence[float], min_iou: float = 0.5) -> list[tuple[int, float]]:
    """(gt id, IoU) of the MOT gt rows of 0-based `frame` that overlap `box` (x1y1x2y2) by `min_iou`, best first:
    which gt id a reported target is."""
    found = [(track_id, iou(box, row)) for _, f, track_id, row in mot_rows(path) if f == frame]
    return sorted(((track_id, value) for track_id, value in found if value >= min_iou), key=lambda item: -item[1])
