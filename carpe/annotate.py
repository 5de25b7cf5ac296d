"""Annotated MP4 output: every track, the target highlighted, decision source and d / lambda_d printed."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from carpe.errors import EnvironmentProblem
from carpe.types import Decision, Faces, Tracks

_TARGET = (0, 0, 255)  # BGR red
_OTHER = (200, 200, 200)
_FACE = (255, 200, 0)
_SOURCE_COLOUR = {"mot": (0, 200, 0), "face": (255, 200, 0), "reid": (0, 165, 255), "none": (128, 128, 128)}


def decision_text(decision: Decision) -> str:
    """One line: frame, target, decision source, distance and threshold."""
    d = "-" if decision.distance is None else f"{decision.distance:.2f}"
    lam = "-" if decision.threshold is None else f"{decision.threshold:.2f}"
    target = "-" if decision.target_id is None else str(decision.target_id)
    return f"frame {decision.frame}  target {target}  source {decision.source}  d {d}  lambda {lam}"


def draw(image: np.ndarray, tracks: Tracks, decision: Decision, faces: Faces | None = None) -> np.ndarray:
    canvas = image.copy()
    for track_id, box in zip(tracks.ids.tolist(), tracks.boxes, strict=True):
        is_target = track_id == decision.target_id
        colour = _TARGET if is_target else _OTHER
        x1, y1, x2, y2 = (int(round(float(v))) for v in box)
        cv2.rectangle(canvas, (x1, y1), (x2, y2), colour, 3 if is_target else 1)
        cv2.putText(canvas, str(track_id), (x1, max(12, y1 - 4)), cv2.FONT_HERSHEY_SIMPLEX, 0.5, colour, 1, cv2.LINE_AA)
    if faces is not None:
        for box, name in zip(faces.boxes, faces.names, strict=True):
            x1, y1, x2, y2 = (int(round(float(v))) for v in box)
            cv2.rectangle(canvas, (x1, y1), (x2, y2), _FACE, 1)
            if name:
                cv2.putText(canvas, name, (x1, y2 + 14), cv2.FONT_HERSHEY_SIMPLEX, 0.45, _FACE, 1, cv2.LINE_AA)
    text = decision_text(decision)
    cv2.rectangle(canvas, (0, 0), (canvas.shape[1], 24), (0, 0, 0), -1)
    cv2.putText(canvas, text, (6, 17), cv2.FONT_HERSHEY_SIMPLEX, 0.5, _SOURCE_COLOUR[decision.source], 1, cv2.LINE_AA)
    return canvas


class AnnotatedVideoWriter:
    def __init__(self, path: str | Path, fps: float, width: int, height: int) -> None:
        self.path = Path(path)
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self.writer = cv2.VideoWriter(str(self.path), cv2.VideoWriter_fourcc(*"mp4v"), fps, (width, height))
        if not self.writer.isOpened():
            raise EnvironmentProblem(f"cannot write video {self.path}")

    def write(self, image: np.ndarray, tracks: Tracks, decision: Decision, faces: Faces | None = None) -> None:
        self.writer.write(draw(image, tracks, decision, faces))

    def close(self) -> None:
        self.writer.release()

    def __enter__(self) -> AnnotatedVideoWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
