"""`carpe targets`: the paper's "database" — one crop per track seen at the start, to pick an ID from."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from carpe.config import load_config
from carpe.errors import EnvironmentProblem, InputError
from carpe.sources import open_source

_TILE_W, _TILE_H = 96, 192


def make_contact_sheet(
    source_spec: str, seconds: float, out_path: str | Path, config_path: str | None = None, overrides=()
) -> list[tuple[int, int, int]]:
    """Write a grid of the largest crop of each track in the first `seconds`; return (id, frames, first frame)."""
    from carpe.perception.detector import YoloxDetector
    from carpe.perception.tracker import ByteTracker

    config = load_config(config_path, list(overrides))
    source = open_source(source_spec)
    detector = YoloxDetector(config.detector)
    tracker = ByteTracker(config.tracker, frame_rate=source.info.fps)
    best: dict[int, tuple[float, np.ndarray]] = {}
    seen: dict[int, list[int]] = {}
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
            seen.setdefault(track_id, []).append(frame.index)
            area = float((x2 - x1) * (y2 - y1))
            if track_id not in best or area > best[track_id][0]:
                best[track_id] = (area, frame.image[y1:y2, x1:x2].copy())
    if not best:
        raise InputError(f"no people tracked in the first {seconds:g} s of {source_spec}")
    ids = sorted(best)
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
    Path(out_path).parent.mkdir(parents=True, exist_ok=True)
    if not cv2.imwrite(str(out_path), sheet):
        raise EnvironmentProblem(f"cannot write {out_path}")
    return [(track_id, len(seen[track_id]), seen[track_id][0]) for track_id in ids]
