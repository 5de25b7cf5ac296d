"""A recorded carpe session as a ROS 2 MCAP bag (`export_session`), for `ros2 bag play` and Foxglove users.

- Images, annotations and decisions become sensor_msgs, foxglove_msgs and std_msgs messages, with the session's time
  stamps and the message definitions written here as text in rosbag2's concatenated form (mcap-ros2-support needs
  the `.msg` text to write a bag, and ROS is not installed to provide it).
- A bad session or an existing output is refused with an ExportError (a ValueError), and a half-written bag is never
  left behind: the bag is written through carpe.files.atomic_output, under a hidden temporary name beside the
  output, and only given its name once complete.
"""

from __future__ import annotations

import os
import struct
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path
from typing import Any, BinaryIO

import cv2
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.stream_reader import CRCValidationError
from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification
from mcap_ros2.writer import Writer
from zstandard import ZstdError  # a dependency of mcap, which decompresses zstd chunks with it

from carpe.decisions_io import encode_record
from carpe.errors import OutputError, UsageError
from carpe.files import atomic_output, check_output
from carpe.progress import progress as progress_bar
from recorder import codec
from recorder.format import (
    SCHEMA_VERSION,
    TOPIC_ANNOTATIONS,
    TOPIC_DECISION,
    TOPIC_IMAGE,
    TOPIC_RAW_IMAGE,
    TOPIC_VIDEO,
)
from recorder.mcap_file import file_problem
from recorder.ros2 import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, IMAGE_TYPES
from recorder.schemas import carpe_v1_pb2

TIME_MSGDEF = "int32 sec\nuint32 nanosec\n"
HEADER_MSGDEF = "builtin_interfaces/Time stamp\nstring frame_id\n"
_IMAGE_FIELDS = (
    "std_msgs/Header header\n"
    "uint32 height\n"
    "uint32 width\n"
    "string encoding\n"
    "uint8 is_bigendian\n"
    "uint32 step\n"
    "uint8[] data\n"
)
_COMPRESSED_IMAGE_FIELDS = "std_msgs/Header header\nstring format\nuint8[] data\n"


def concatenated_msgdef(main: str, dependencies: Iterable[tuple[str, str]]) -> str:
    """rosbag2's schema text: the main definition, then each dependency after a `=`*80 and `MSG: pkg/Name` line."""
    parts = [main]
    for name, text in dependencies:
        parts.append(f"{'=' * 80}\nMSG: {name}\n{text}")
    return "".join(parts)


_HEADER_DEPENDENCIES = (("std_msgs/Header", HEADER_MSGDEF), ("builtin_interfaces/Time", TIME_MSGDEF))
IMAGE_MSGDEF = concatenated_msgdef(_IMAGE_FIELDS, _HEADER_DEPENDENCIES)
COMPRESSED_IMAGE_MSGDEF = concatenated_msgdef(_COMPRESSED_IMAGE_FIELDS, _HEADER_DEPENDENCIES)

# What reading a damaged or foreign MCAP file raises (found by damaging bags and sessions byte by byte), in two kinds.
# Types that only the readers raise, caught wherever they come from: mcap's McapError family (bad magic, a record
# longer than the file, no decoder for a channel; mcap_ros2's decode error is one), its CRC error (a ValueError),
# struct.error (a record cut short), zstandard's ZstdError, the ROS 2 schema parser's InvalidSpecification (a message
# definition it refuses), and OSError (an unreadable file, or a seek to a damaged offset).
_FILE_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    CRCValidationError,
    struct.error,
    ZstdError,
    InvalidSpecification,
    OSError,
)
# Built-in types that mean a bug when carpe raises them, caught only when raised inside mcap or mcap_ros2: lz4's
# decompressor raises a bare RuntimeError (from mcap's chunk reader), as does the CDR reader's bounds check; mcap
# looks up a damaged channel or schema id unchecked (KeyError) and reads a damaged length (OverflowError); bytes
# that are not UTF-8 (UnicodeDecodeError), a bad seek or a bad CDR header (ValueError); the schema parser's
# TypeError and NameError on a bad field or constant.
_LIBRARY_ERRORS: tuple[type[Exception], ...] = (
    RuntimeError,
    ValueError,
    KeyError,
    OverflowError,
    TypeError,
    NameError,
)
_READERS = ("mcap", "mcap_ros2")  # the packages whose frames raise _LIBRARY_ERRORS on bad bytes


def _raised_by_reader(error: BaseException) -> bool:
    """Whether `error` was raised inside one of _READERS (its innermost frame is theirs), not in carpe."""
    frame = error.__traceback__
    if frame is None:
        return False
    while frame.tb_next is not None:
        frame = frame.tb_next
    return str(frame.tb_frame.f_globals.get("__name__", "")).partition(".")[0] in _READERS


def _damaged_file_error(error: Exception, also: tuple[type[Exception], ...]) -> bool:
    """Whether `error` is what a damaged or foreign file makes the readers raise (or one of `also`)."""
    if isinstance(error, (*_FILE_ERRORS, *also)):
        return True
    return isinstance(error, _LIBRARY_ERRORS) and _raised_by_reader(error)


@contextmanager
def read_errors(what: str, path: Path, error_type: type[Exception], also: tuple[type[Exception], ...] = ()):
    """Turn what mcap and its decoders raise on a damaged or foreign file (and `also`, raised anywhere) into one
    `error_type` naming the file; errors of our own (already `error_type`) pass through with their plain message,
    and any other error (a bug) propagates as it is, traceback and all."""
    try:
        yield
    except error_type:
        raise
    except Exception as error:
        if not _damaged_file_error(error, also):
            raise
        raise error_type(
            f"cannot read {what} {path}: corrupt or unreadable ({type(error).__name__}: {error})"
        ) from error


# foxglove_msgs (the ROS 2 package generated from the same schemas as foxglove_schemas_protobuf, fields in the same
# order), so that Foxglove's Image panel overlays the exported annotations as it does the session's.
IMAGE_ANNOTATIONS_TYPE = "foxglove_msgs/msg/ImageAnnotations"
STRING_TYPE = "std_msgs/msg/String"
POINT2_MSGDEF = "float64 x\nfloat64 y\n"
COLOR_MSGDEF = "float64 r\nfloat64 g\nfloat64 b\nfloat64 a\n"
CIRCLE_ANNOTATION_MSGDEF = (
    "builtin_interfaces/Time timestamp\n"
    "foxglove_msgs/Point2 position\n"
    "float64 diameter\n"
    "float64 thickness\n"
    "foxglove_msgs/Color fill_color\n"
    "foxglove_msgs/Color outline_color\n"
)
POINTS_ANNOTATION_MSGDEF = (
    "builtin_interfaces/Time timestamp\n"
    "uint8 UNKNOWN=0\n"
    "uint8 POINTS=1\n"
    "uint8 LINE_LOOP=2\n"
    "uint8 LINE_STRIP=3\n"
    "uint8 LINE_LIST=4\n"
    "uint8 type\n"
    "foxglove_msgs/Point2[] points\n"
    "foxglove_msgs/Color outline_color\n"
    "foxglove_msgs/Color[] outline_colors\n"
    "foxglove_msgs/Color fill_color\n"
    "float64 thickness\n"
)
TEXT_ANNOTATION_MSGDEF = (
    "builtin_interfaces/Time timestamp\n"
    "foxglove_msgs/Point2 position\n"
    "string text\n"
    "float64 font_size\n"
    "foxglove_msgs/Color text_color\n"
    "foxglove_msgs/Color background_color\n"
)
_IMAGE_ANNOTATIONS_FIELDS = "foxglove_msgs/CircleAnnotation[] circles\nfoxglove_msgs/PointsAnnotation[] points\nfoxglove_msgs/TextAnnotation[] texts\n"
IMAGE_ANNOTATIONS_MSGDEF = concatenated_msgdef(
    _IMAGE_ANNOTATIONS_FIELDS,
    (
        ("foxglove_msgs/CircleAnnotation", CIRCLE_ANNOTATION_MSGDEF),
        ("builtin_interfaces/Time", TIME_MSGDEF),
        ("foxglove_msgs/Point2", POINT2_MSGDEF),
        ("foxglove_msgs/Color", COLOR_MSGDEF),
        ("foxglove_msgs/PointsAnnotation", POINTS_ANNOTATION_MSGDEF),
        ("foxglove_msgs/TextAnnotation", TEXT_ANNOTATION_MSGDEF),
    ),
)
STRING_MSGDEF = "string data\n"

EXPORT_IMAGE_TOPIC = "/camera/image_raw/compressed"  # the image_transport name; raw images drop "/compressed"
EXPORT_ANNOTATIONS_TOPIC = "/camera/annotations"
EXPORT_DECISION_TOPIC = "/carpe/decision"


class ExportError(UsageError):
    """A session cannot be exported: missing, not a readable carpe session, or the output already exists."""


_INT32_LIMIT = 2**31


def _time(stamp: Any) -> dict[str, int]:
    """google.protobuf.Timestamp -> builtin_interfaces/Time (int32 seconds, as in ROS 2)."""
    if not -_INT32_LIMIT <= stamp.seconds < _INT32_LIMIT:
        raise ExportError(f"time stamp {stamp.seconds} s does not fit builtin_interfaces/Time (int32 seconds)")
    return {"sec": int(stamp.seconds), "nanosec": int(stamp.nanos)}


def _image_header(image: CompressedImage | CompressedVideo | RawImage) -> dict[str, Any]:
    return {"stamp": _time(image.timestamp), "frame_id": image.frame_id}


def _point(point: Any) -> dict[str, float]:
    return {"x": point.x, "y": point.y}


def _color(color: Any) -> dict[str, float]:
    return {"r": color.r, "g": color.g, "b": color.b, "a": color.a}


def _compressed_image_message(image: CompressedImage) -> dict[str, Any]:
    return {"header": _image_header(image), "format": image.format, "data": image.data}


# sensor_msgs has no video message that `ros2 bag play` users can view: the video's frames go out as JPEG at the
# recorder's default quality
VIDEO_JPEG_QUALITY = 90


def _video_frames(width: int, height: int) -> Callable[[CompressedVideo, int], dict[str, Any] | None]:
    """foxglove.CompressedVideo messages, in order, -> sensor_msgs/CompressedImage (each frame decoded and JPEG
    encoded); None for a frame that does not decode (its references were lost: a recovered file)."""
    from recorder.video import VideoDecoder  # PyAV: only an export of video loads it

    decoder = VideoDecoder(width, height)

    def convert(video: CompressedVideo, frame: int) -> dict[str, Any] | None:
        image = decoder.decode(frame, video.data)
        if image is None:
            return None
        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, VIDEO_JPEG_QUALITY])
        if not ok:
            raise ExportError(f"frame {frame}: JPEG encoding failed")
        return {"header": _image_header(video), "format": "jpeg", "data": data.tobytes()}

    return convert


def _raw_image_message(image: RawImage) -> dict[str, Any]:
    return {
        "header": _image_header(image),
        "height": image.height,
        "width": image.width,
        "encoding": image.encoding,
        "is_bigendian": 0,
        "step": image.step,
        "data": image.data,
    }


def _annotations_message(annotations: ImageAnnotations) -> dict[str, Any]:
    """foxglove.ImageAnnotations -> foxglove_msgs/ImageAnnotations, field for field."""
    circles = [
        {
            "timestamp": _time(c.timestamp),
            "position": _point(c.position),
            "diameter": c.diameter,
            "thickness": c.thickness,
            "fill_color": _color(c.fill_color),
            "outline_color": _color(c.outline_color),
        }
        for c in annotations.circles
    ]
    points = [
        {
            "timestamp": _time(p.timestamp),
            "type": int(p.type),
            "points": [_point(point) for point in p.points],
            "outline_color": _color(p.outline_color),
            "outline_colors": [_color(color) for color in p.outline_colors],
            "fill_color": _color(p.fill_color),
            "thickness": p.thickness,
        }
        for p in annotations.points
    ]
    texts = [
        {
            "timestamp": _time(t.timestamp),
            "position": _point(t.position),
            "text": t.text,
            "font_size": t.font_size,
            "text_color": _color(t.text_color),
            "background_color": _color(t.background_color),
        }
        for t in annotations.texts
    ]
    return {"circles": circles, "points": points, "texts": texts}


def _decision_message(message: Any) -> dict[str, str]:
    """The frame's decisions-file record (same JSON, same key order, no newline) as std_msgs/String."""
    decision, _ = codec.decision_from_pb(message)
    return {"data": encode_record(decision.to_json_dict()).rstrip("\n")}


@dataclass(frozen=True)
class _Export:
    """How one session topic is exported: its protobuf schema and class, and the ROS 2 topic, type and conversion."""

    schema: str
    cls: type
    topic: str
    ros_type: str
    msgdef: str
    convert: Callable[[Any], dict[str, Any]] | None
    # instead of `convert`, for a stream whose messages depend on the ones before (video): (message, frame index) ->
    # ROS message, or None to leave the frame out
    convert_frame: Callable[[Any, int], dict[str, Any] | None] | None = None


def _plan(image_topic: str, size: tuple[int, int] = (0, 0)) -> dict[str, _Export]:
    """`size`: the session's width and height (a video frame is cropped to it)."""
    raw_topic = image_topic.removesuffix("/compressed")
    return {
        TOPIC_VIDEO: _Export(
            "foxglove.CompressedVideo",
            CompressedVideo,
            image_topic,
            COMPRESSED_IMAGE_TYPE,
            COMPRESSED_IMAGE_MSGDEF,
            None,
            _video_frames(*size) if size[0] else None,
        ),
        TOPIC_IMAGE: _Export(
            "foxglove.CompressedImage",
            CompressedImage,
            image_topic,
            COMPRESSED_IMAGE_TYPE,
            COMPRESSED_IMAGE_MSGDEF,
            _compressed_image_message,
        ),
        TOPIC_RAW_IMAGE: _Export(
            "foxglove.RawImage", RawImage, raw_topic, IMAGE_TYPE, IMAGE_MSGDEF, _raw_image_message
        ),
        TOPIC_ANNOTATIONS: _Export(
            "foxglove.ImageAnnotations",
            ImageAnnotations,
            EXPORT_ANNOTATIONS_TOPIC,
            IMAGE_ANNOTATIONS_TYPE,
            IMAGE_ANNOTATIONS_MSGDEF,
            _annotations_message,
        ),
        TOPIC_DECISION: _Export(
            "carpe.v1.Decision",
            carpe_v1_pb2.Decision,
            EXPORT_DECISION_TOPIC,
            STRING_TYPE,
            STRING_MSGDEF,
            _decision_message,
        ),
    }


def _session_errors(path: Path):
    """What a damaged session raises (see read_errors; protobuf's DecodeError besides) as an
    ExportError."""
    return read_errors("session", path, ExportError, also=(DecodeError,))


def _session_topics(path: Path, reader: McapReader, plan: dict[str, _Export]) -> dict[str, int]:
    """The exported topics the session has, with their message counts; refuses what is not a carpe session."""
    summary = reader.get_summary()
    if summary is None or summary.statistics is None:
        raise ExportError(f"{path} has no summary section; `carpe recover {path} FIXED.mcap` rebuilds one")
    metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    session = metadata.get("carpe.session")
    if session is None:
        raise ExportError(f"{path} is an MCAP file but not a carpe session (no carpe.session metadata)")
    if session.get("schema_version") != str(SCHEMA_VERSION):
        raise ExportError(
            f"{path} was recorded with carpe schema version {session.get('schema_version', '?')}; "
            f"this carpe reads version {SCHEMA_VERSION}"
        )
    counts: dict[str, int] = {}
    for channel in summary.channels.values():
        export = plan.get(channel.topic)
        if export is None:
            continue
        schema = summary.schemas.get(channel.schema_id)
        found = schema.name if schema is not None else "(no schema)"
        if found != export.schema or channel.message_encoding != "protobuf":
            raise ExportError(
                f"{path}: topic {channel.topic} has {found} ({channel.message_encoding}), expected {export.schema}"
            )
        count = summary.statistics.channel_message_counts.get(channel.id, 0)
        counts[channel.topic] = counts.get(channel.topic, 0) + count
    return counts


def _session_messages(path: Path, reader: McapReader, plan: dict[str, _Export]) -> Iterator[tuple[Any, Any, Any]]:
    """(channel, MCAP message, decoded protobuf message) of the exported topics, in log-time order."""
    with _session_errors(path):
        for _, channel, record in reader.iter_messages(topics=list(plan), log_time_order=True):
            yield channel, record, plan[channel.topic].cls.FromString(record.data)


def export_session(
    session: str | Path,
    out: str | Path,
    *,
    image_topic: str = EXPORT_IMAGE_TOPIC,
    progress: bool = False,
    overwrite: bool = False,
) -> dict[str, int]:
    """Write a carpe session as a new ROS 2 MCAP bag that `ros2 bag play` and Foxglove read; returns counts per topic.

    - images: foxglove.CompressedImage -> sensor_msgs/CompressedImage on `image_topic` (the same JPEG bytes),
      foxglove.CompressedVideo (H.264) -> sensor_msgs/CompressedImage on `image_topic` (each frame decoded, then
      JPEG at VIDEO_JPEG_QUALITY; a frame that does not decode, after lost data, is left out),
      foxglove.RawImage -> sensor_msgs/Image on `image_topic` less "/compressed" (the same pixel bytes);
      header.stamp and frame_id are the image's;
    - /camera/annotations: foxglove_msgs/ImageAnnotations, field for field;
    - /carpe/decision: std_msgs/String holding the frame's decisions-file JSON record.

    log_time and publish_time are the session message's log time. The counts always name the image topic (0 for a
    session recorded without images), /camera/annotations and /carpe/decision. An existing `out` is refused unless
    `overwrite` (never the session itself); the bag is written beside it under a hidden temporary name and renamed
    when complete, so a failure leaves nothing behind (and an overwritten bag whole).
    Raises ExportError (a ValueError) for a missing, non-MCAP, truncated or non-carpe session and an existing `out`.
    """
    session, out = Path(session), Path(out)
    problem = file_problem(session)
    if problem is not None:
        raise ExportError(problem)
    _check_out(session, out, overwrite)
    plan = _plan(image_topic)
    with open(session, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)  # a damaged chunk is an error, not a bad frame
        with _session_errors(session):
            present = _session_topics(session, reader, plan)
        if TOPIC_VIDEO in present:  # the video's decoder needs the frame size
            info = next((dict(m.metadata) for m in reader.iter_metadata() if m.name == "carpe.session"), {})
            plan = _plan(image_topic, (int(info.get("width", 0)), int(info.get("height", 0))))
        plan = {topic: export for topic, export in plan.items() if topic in present}
        topics = [export.topic for export in plan.values()]
        if not image_topic.startswith("/") or len(set(topics)) != len(topics):
            raise ExportError(
                f"image topic {image_topic!r}: need a topic name starting with '/' that no other exported topic "
                f"has (exported topics: {', '.join(topics)})"
            )
        counts = {export.topic: 0 for export in plan.values() if export.ros_type in IMAGE_TYPES} or {image_topic: 0}
        counts.update({EXPORT_ANNOTATIONS_TOPIC: 0, EXPORT_DECISION_TOPIC: 0})
        try:
            with atomic_output(out, overwrite=overwrite) as partial, _open_new(partial, out) as output:
                writer = Writer(output)
                schemas = {topic: writer.register_msgdef(e.ros_type, e.msgdef) for topic, e in plan.items()}
                total = sum(present[t] for t in plan)
                bar = progress_bar(total=total, desc=f"exporting {session.name}", unit="msg", enabled=progress)
                with bar:
                    for channel, record, message in _session_messages(session, reader, plan):
                        export = plan[channel.topic]
                        if export.convert_frame is not None:
                            converted = export.convert_frame(message, record.sequence)
                        else:
                            assert export.convert is not None
                            converted = export.convert(message)
                        bar.update()
                        if converted is None:
                            continue
                        writer.write_message(
                            export.topic,
                            schemas[channel.topic],
                            converted,
                            log_time=record.log_time,
                            publish_time=record.log_time,
                            sequence=record.sequence,
                        )
                        counts[export.topic] += 1
                writer.finish()
        except FileExistsError:  # from atomic_output: a file appeared at `out` during the export
            raise ExportError(
                f"--out {out}: exists (created during the export; pass --overwrite to replace it)"
            ) from None
    return counts


def _check_out(session: Path, out: Path, overwrite: bool) -> None:
    """Before any work: `out` can be written (carpe.files.check_output's rule), and is not the session itself."""
    try:
        check_output(out, "--out", overwrite)
    except OutputError as error:
        raise ExportError(str(error)) from None
    if out.is_symlink() and not overwrite:
        raise ExportError(f"--out {out}: exists (pass --overwrite to replace it)")
    if out.exists() and out.resolve() == session.resolve():
        raise ExportError(f"--out {out}: is the session being exported: choose another name")


def _open_new(partial: Path, out: Path) -> BinaryIO:
    """The temporary file that becomes `out`, created for writing (never one that exists)."""
    try:
        descriptor = os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except OSError as error:
        raise ExportError(f"cannot write {out}: {error.strerror}") from None
    return os.fdopen(descriptor, "wb")
