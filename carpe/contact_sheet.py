"""`carpe targets`: the paper's "database" — one crop per track seen at the start, to pick an ID from."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from carpe.config import load_config
from carpe.errors import EnvironmentProblem, InputError, OutputError
from carpe.files import atomic_output
from carpe.sources import open_source
from carpe.targets import box_spec

_TILE_W, _TILE_H = 96, 192
SHEET_EXTENSIONS = (".jpg", ".jpeg", ".png")


@dataclass
class TrackSeen:
    """One track of the sheet: its box (x, y, w, h, whole pixels, inside the image) at its first frame, and the
    frames it was tracked in (counted from 0)."""

    track_id: int
    box: tuple[int, int, int, int]
    first_frame: int
    last_frame: int
    frames: int

    @property
    def spec(self) -> str:
        """A --target that picks this person at their first frame, ready to paste."""
        return box_spec(*self.box, self.first_frame)

    def to_json_dict(self) -> dict:
        return {
            "id": self.track_id,
            "target": self.spec,
            "box_xywh": list(self.box),
            "first_frame": self.first_frame,
            "last_frame": self.last_frame,
            "frames": self.frames,
        }


def check_sheet_path(out_path: str | Path) -> None:
    """The sheet is an image OpenCV can encode by its extension (checked before any work)."""
    if Path(out_path).suffix.lower() not in SHEET_EXTENSIONS:
        raise OutputError(f"--out {out_path}: the contact sheet is an image: name it {', '.join(SHEET_EXTENSIONS)}")


def make_contact_sheet(
    source_spec: str,
    seconds: float,
    out_path: str | Path,
    config_path: str | None = None,
    overrides=(),
    overwrite: bool = False,
) -> list[TrackSeen]:
    """Write a grid of the largest crop of each track in the first `seconds`; return the tracks by id."""
    from carpe.perception.detector import YoloxDetector
    from carpe.perception.tracker import ByteTracker

    check_sheet_path(out_path)
    config = load_config(config_path, list(overrides))
    source = open_source(source_spec)
    detector = YoloxDetector(config.detector)
    tracker = ByteTracker(config.tracker, frame_rate=source.info.fps)
    best: dict[int, tuple[float, np.ndarray]] = {}
    seen: dict[int, TrackSeen] = {}
    limit = max(1, int(round(seconds * source.info.fps)))
    for frame in source:
        if frame.index >= limit:
            break
        tracks = tracker.update(detector.detect(frame))
        for track_id, box in zip(tracks.ids.tolist(), tracks.boxes, strict=True):
            x1, y1, x2, y2 = (int(round(float(v))) for v in box)
            x1, y1 = max(0, x1), max(0, y1)
            x2, y2 = min(frame.width, x2), min(frame.height, y2)
            if x2 - x1 < 2 or y2 - y1 < 2:
                continue
            _note(seen, track_id, (x1, y1, x2 - x1, y2 - y1), frame.index)
            area = float((x2 - x1) * (y2 - y1))
            if track_id not in best or area > best[track_id][0]:
                best[track_id] = (area, frame.image[y1:y2, x1:x2].copy())
    if not best:
        raise InputError(f"no people tracked in the first {seconds:g} s of {source_spec}")
    ids = sorted(best)
    _write_image(out_path, _sheet(ids, best), overwrite)
    return [seen[track_id] for track_id in ids]


def _note(seen: dict[int, TrackSeen], track_id: int, box: tuple[int, int, int, int], frame: int) -> None:
    if track_id in seen:
        seen[track_id].last_frame = frame
        seen[track_id].frames += 1
    else:
        seen[track_id] = TrackSeen(track_id, box, frame, frame, 1)


def _sheet(ids: list[int], best: dict[int, tuple[float, np.ndarray]]) -> np.ndarray:
    columns = min(8, len(ids))
    rows = (len(ids) + columns - 1) // columns
    sheet = np.full((rows * (_TILE_H + 24), columns * _TILE_W, 3), 255, np.uint8)
    for n, track_id in enumerate(ids):
        crop = best[track_id][1]
        scale = min(_TILE_W / crop.shape[1], _TILE_H / crop.shape[0])
        tile = cv2.resize(crop, (max(1, int(crop.shape[1] * scale)), max(1, int(crop.shape[0] * scale))))
        top, left = (n // columns) * (_TILE_H + 24), (n % columns) * _TILE_W
        sheet[top + 24 : top + 24 + tile.shape[0], left : left + tile.shape[1]] = tile
        cv2.putText(
            sheet, f"id {track_id}", (left + 4, top + 17), cv2.FONT_HERSHEY_SIMPLEX, 0.55, (0, 0, 200), 1, cv2.LINE_AA
        )
    return sheet


def _write_image(out_path: str | Path, sheet: np.ndarray, overwrite: bool) -> None:
    ok, encoded = cv2.imencode(Path(out_path).suffix.lower(), sheet)
    if not ok:
        raise EnvironmentProblem(f"cannot encode the contact sheet as {out_path}")
    with atomic_output(out_path, overwrite=overwrite) as temporary:
        temporary.write_bytes(encoded.tobytes())
