"""carpe values -> Foxglove's standard schemas, so that Foxglove's Image panel shows a session with no plugin.

The image and its annotations share the frame_id and time stamp: Foxglove overlays an ImageAnnotations
message on the image of the same time. Colours follow the annotated MP4 (`carpe.annotate`).
"""

from __future__ import annotations

import cv2
from foxglove_schemas_protobuf.Color_pb2 import Color
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.Point2_pb2 import Point2
from foxglove_schemas_protobuf.PointsAnnotation_pb2 import PointsAnnotation
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from foxglove_schemas_protobuf.TextAnnotation_pb2 import TextAnnotation
from google.protobuf.timestamp_pb2 import Timestamp

from carpe.annotate import decision_text
from carpe.types import Decision, Faces, Frame, Tracks

FRAME_ID = "camera"

_TARGET = Color(r=1.0, g=0.1, b=0.1, a=1.0)
_OTHER = Color(r=0.8, g=0.8, b=0.8, a=1.0)
_BLACKLISTED = Color(r=0.45, g=0.45, b=0.45, a=1.0)
_FACE = Color(r=0.0, g=0.8, b=1.0, a=1.0)
_BACKGROUND = Color(r=0.0, g=0.0, b=0.0, a=0.6)
_SOURCE_COLOUR = {
    "mot": Color(r=0.0, g=0.8, b=0.0, a=1.0),
    "face": Color(r=0.0, g=0.8, b=1.0, a=1.0),
    "reid": Color(r=1.0, g=0.65, b=0.0, a=1.0),
    "none": Color(r=0.6, g=0.6, b=0.6, a=1.0),
}


def timestamp(stamp_ns: int) -> Timestamp:
    stamp = Timestamp()
    stamp.FromNanoseconds(stamp_ns)
    return stamp


def compressed_image(frame: Frame, quality: int) -> CompressedImage:
    ok, data = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, quality])
    if not ok:
        raise ValueError(f"frame {frame.index}: JPEG encoding failed")
    return CompressedImage(timestamp=timestamp(frame.stamp_ns), frame_id=FRAME_ID, data=data.tobytes(), format="jpeg")


def raw_image(frame: Frame) -> RawImage:
    height, width = frame.image.shape[:2]
    return RawImage(
        timestamp=timestamp(frame.stamp_ns),
        frame_id=FRAME_ID,
        width=width,
        height=height,
        encoding="bgr8",
        step=width * 3,
        data=frame.image.tobytes(),
    )


def _box_outline(box, colour: Color, thickness: float, stamp: Timestamp) -> PointsAnnotation:
    x1, y1, x2, y2 = (float(v) for v in box)
    return PointsAnnotation(
        timestamp=stamp,
        type=PointsAnnotation.LINE_LOOP,
        points=[Point2(x=x1, y=y1), Point2(x=x2, y=y1), Point2(x=x2, y=y2), Point2(x=x1, y=y2)],
        outline_color=colour,
        thickness=thickness,
    )


def _label(x: float, y: float, text: str, colour: Color, stamp: Timestamp, size: float = 14.0) -> TextAnnotation:
    return TextAnnotation(
        timestamp=stamp,
        position=Point2(x=x, y=y),
        text=text,
        font_size=size,
        text_color=colour,
        background_color=_BACKGROUND,
    )


def annotations(frame: Frame, tracks: Tracks, decision: Decision, faces: Faces | None) -> ImageAnnotations:
    """Every track's box and ID, the target in red and thicker, faces with their names, the decision as text."""
    stamp = timestamp(frame.stamp_ns)
    blacklisted = {c.track_id for c in decision.candidates if c.blacklisted}
    points, texts = [], []
    for track_id, box in zip(tracks.ids.tolist(), tracks.boxes, strict=True):
        is_target = track_id == decision.target_id
        colour = _TARGET if is_target else (_BLACKLISTED if track_id in blacklisted else _OTHER)
        points.append(_box_outline(box, colour, 4.0 if is_target else 1.5, stamp))
        label = f"TARGET {track_id}" if is_target else str(track_id)
        texts.append(_label(float(box[0]), max(0.0, float(box[1]) - 16.0), label, colour, stamp, 12.0))
    if faces is not None:
        for box, name in zip(faces.boxes, faces.names, strict=True):
            points.append(_box_outline(box, _FACE, 1.5, stamp))
            if name:
                texts.append(_label(float(box[0]), float(box[3]) + 2.0, name, _FACE, stamp, 12.0))
    texts.append(_label(6.0, 6.0, decision_text(decision), _SOURCE_COLOUR[decision.source], stamp))
    return ImageAnnotations(points=points, texts=texts)
