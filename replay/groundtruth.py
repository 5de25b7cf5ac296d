"""Ground truth of the person followed: one `GroundTruth` value (the target's box per frame, everybody else's
when known) and the loaders of the two files it is read from, a MOT gt.txt with the target's gt ids and a
per-frame boxes file."""

from __future__ import annotations

import re
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path

from carpe.errors import InputError, UsageError

Box = tuple[float, float, float, float]  # x1 y1 x2 y2, pixels


@dataclass(frozen=True)
class GroundTruth:
    """Where the target is in each frame of a session, and (from a MOT gt file) where everybody else is."""

    boxes: dict[int, Box]  # 0-based frame -> the target's x1y1x2y2
    others: dict[int, list[Box]] | None  # everybody else, when known
    description: str  # what it was read from, as a page shows it

    @staticmethod
    def from_mot(path: str | Path, target_ids: Sequence[int]) -> GroundTruth:
        """A MOT gt file: the target is the gt ids `target_ids` (see `load_mot_gt`), the others everybody else."""
        ids = [int(v) for v in target_ids]
        description = f"{Path(path).name}, ids {','.join(map(str, ids))}"
        return GroundTruth(load_mot_gt(path, ids), load_mot_others(path, ids), description)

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
    with Path(path).open(encoding="utf-8") as handle:
        for line_number, line in enumerate(handle, start=1):
            fields = line.strip().split(",")
            if len(fields) < 6:
                if line.strip():
                    raise InputError(f"{path}:{line_number}: expected frame,id,x,y,w,h,..., got {line.strip()!r}")
                continue
            track_id = int(float(fields[1]))
            if track_id not in order:
                continue
            mot_frame = int(float(fields[0]))
            if mot_frame < 1:
                raise InputError(f"{path}:{line_number}: MOT frames are 1-based, got {mot_frame}")
            if (mot_frame, track_id) in seen:
                raise InputError(f"{path}:{line_number}: id {track_id} appears twice in frame {mot_frame}")
            seen.add((mot_frame, track_id))
            x, y, w, h = (float(v) for v in fields[2:6])
            frame, rank = mot_frame - 1, order[track_id]
            if frame in best:
                clashes.add(frame)
                if best[frame][0] < rank:
                    continue
            best[frame] = (rank, (x, y, x + w, y + h))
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
    with Path(path).open(encoding="utf-8") as handle:
        for number, line in enumerate(handle, 1):
            fields = line.strip().split(",")
            if len(fields) < 6:
                continue
            try:
                frame, track_id = int(float(fields[0])), int(float(fields[1]))
                x, y, w, h = (float(v) for v in fields[2:6])
            except ValueError:
                raise InputError(f"{path}:{number}: not a MOT row") from None
            if track_id not in excluded:
                others.setdefault(frame - 1, []).append((x, y, x + w, y + h))
    return others


def load_gt_boxes(path: str | Path) -> dict[int, Box]:
    """Per-frame target boxes, one line per frame: `frame x y w h` (spaces or commas).

    `frame` is 0-based, like the decisions file. A line with w <= 0 or h <= 0 (the file writes zeros)
    means the target is not visible; such frames are absent from the result. Blank lines and lines
    starting with '#' are skipped.
    """
    boxes: dict[int, Box] = {}
    seen: set[int] = set()
    with Path(path).open(encoding="utf-8") as handle:
        for line_number, line in enumerate(handle, start=1):
            text = line.strip()
            if not text or text.startswith("#"):
                continue
            fields = [f for f in re.split(r"[,\s]+", text) if f]
            if len(fields) != 5:
                raise InputError(f"{path}:{line_number}: expected 'frame x y w h', got {text!r}")
            frame = int(fields[0])
            if frame < 0 or frame in seen:
                raise InputError(f"{path}:{line_number}: frame {frame} is negative or repeated")
            seen.add(frame)
            x, y, w, h = (float(v) for v in fields[1:])
            if w > 0 and h > 0:
                boxes[frame] = (x, y, x + w, y + h)
    return boxes
