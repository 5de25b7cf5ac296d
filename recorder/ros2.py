"""ROS 2 camera bags: read sensor_msgs images from a rosbag2 MCAP file as frames, write frames as one, and
export a recorded carpe session as one (`export_session`) for `ros2 bag play` users.

- No ROS install needed: mcap + mcap_ros2 decode CDR with the schemas stored in the bag itself.
- Stamps come from the bag (header.stamp, else log time), never the wall clock, so a run is a function of its input.
- Message definitions are text constants in rosbag2's concatenated form, so `ros2 bag` and Foxglove read our bags.
- Every bad bag, topic or image is a SourceError saying what was found, not a traceback from inside mcap.
- An export refuses a bad session or an existing output with an ExportError (a ValueError), and never leaves
  a half-written bag: it writes a hidden temporary file and gives it its name once complete.
"""

from __future__ import annotations

import os
import secrets
import struct
from collections.abc import Callable, Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from itertools import islice
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from google.protobuf.message import DecodeError
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.summary import Summary
from mcap_ros2.decoder import DecoderFactory
from mcap_ros2.writer import Writer
from tqdm import tqdm
from zstandard import ZstdError  # a dependency of mcap, which decompresses zstd chunks with it

from carpe.decisions_io import encode_record
from carpe.sources import SourceError, SourceInfo
from carpe.types import Frame
from recorder import codec
from recorder.format import SCHEMA_VERSION, TOPIC_ANNOTATIONS, TOPIC_DECISION, TOPIC_IMAGE, TOPIC_RAW_IMAGE
from recorder.mcap_file import file_problem
from recorder.schemas import carpe_v1_pb2

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)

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


def _concatenated(main: str, dependencies: Iterable[tuple[str, str]]) -> str:
    """rosbag2's schema text: the main definition, then each dependency after a `=`*80 and `MSG: pkg/Name` line."""
    parts = [main]
    for name, text in dependencies:
        parts.append(f"{'=' * 80}\nMSG: {name}\n{text}")
    return "".join(parts)


_HEADER_DEPENDENCIES = (("std_msgs/Header", HEADER_MSGDEF), ("builtin_interfaces/Time", TIME_MSGDEF))
IMAGE_MSGDEF = _concatenated(_IMAGE_FIELDS, _HEADER_DEPENDENCIES)
COMPRESSED_IMAGE_MSGDEF = _concatenated(_COMPRESSED_IMAGE_FIELDS, _HEADER_DEPENDENCIES)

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
IMAGE_ANNOTATIONS_MSGDEF = _concatenated(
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

# encoding -> (channels, cv2 conversion to BGR or None when the bytes already are BGR)
_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "bgr8": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
}
SUPPORTED_ENCODINGS = tuple(_ENCODINGS)

_FPS_SAMPLE = 50  # frames whose stamps give the frame rate: enough for a robust median, cheap to read

# What mcap and its decompressors raise on a broken file: bad magic, short reads, offsets past the end, bad chunks
# (lz4 raises RuntimeError, zstandard its own ZstdError). SourceError, itself a RuntimeError, is let through.
_BAG_ERRORS: tuple[type[Exception], ...] = (
    McapError,
    ZstdError,
    struct.error,
    EOFError,
    OSError,
    ValueError,
    KeyError,
    IndexError,
    RuntimeError,
)


@contextmanager
def _read_errors(what: str, path: Path, error_type: type[Exception], caught: tuple[type[Exception], ...]):
    """Turn what mcap and its decoders raise on a broken file into one `error_type` naming the file; errors of
    our own (already `error_type`) pass through with their plain message."""
    try:
        yield
    except error_type:
        raise
    except caught as error:
        raise error_type(
            f"cannot read {what} {path}: corrupt or unreadable ({type(error).__name__}: {error})"
        ) from error


def _bag_errors(path: Path):
    return _read_errors("ROS 2 bag", path, SourceError, _BAG_ERRORS)


def _check_magic(path: Path) -> None:
    """Name the common failures plainly before mcap trips on them: not MCAP at all, and a recording cut short."""
    problem = file_problem(path)
    if problem is not None:
        raise SourceError(problem)


def _stamp_ns(message: Any, log_time: int) -> int:
    """header.stamp in nanoseconds; a zero stamp (publisher did not set it) falls back to the MCAP log time."""
    stamp = message.header.stamp
    ns = int(stamp.sec) * 1_000_000_000 + int(stamp.nanosec)
    return ns if ns != 0 else int(log_time)


def _raw_to_bgr(message: Any, where: str) -> np.ndarray:
    """A sensor_msgs/Image as H x W x 3 BGR; rows are `step` bytes apart (drivers may pad them)."""
    encoding = str(message.encoding).lower()
    if encoding not in _ENCODINGS:
        raise SourceError(
            f"{where}: unsupported image encoding {message.encoding!r}; supported: {', '.join(SUPPORTED_ENCODINGS)}"
        )
    channels, conversion = _ENCODINGS[encoding]
    height, width, step = int(message.height), int(message.width), int(message.step)
    data = np.frombuffer(message.data, dtype=np.uint8)
    if height <= 0 or width <= 0 or step < width * channels or data.size < height * step:
        raise SourceError(
            f"{where}: inconsistent Image: {width}x{height} {encoding}, step {step}, {data.size} data bytes"
        )
    pixels = data[: height * step].reshape(height, step)[:, : width * channels].reshape(height, width, channels)
    if conversion is None:
        return pixels
    return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)


def _compressed_to_bgr(message: Any, where: str) -> np.ndarray:
    """A sensor_msgs/CompressedImage decoded by OpenCV, which reads jpeg/png whatever `format` says."""
    data = np.frombuffer(message.data, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise SourceError(f"{where}: cannot decode CompressedImage data (format {message.format!r}, {data.size} bytes)")
    return image


def _to_bgr(schema_name: str, message: Any, where: str) -> np.ndarray:
    if schema_name == COMPRESSED_IMAGE_TYPE:
        return _compressed_to_bgr(message, where)
    return _raw_to_bgr(message, where)


Topics = dict[str, tuple[str, int | None]]  # topic -> (message type, message count; None without statistics)


def _topics(summary: Summary) -> Topics:
    """Every topic of the bag with its type and message count, from the summary (no message is read)."""
    counts = summary.statistics.channel_message_counts if summary.statistics else None
    topics: Topics = {}
    for channel in summary.channels.values():
        schema = summary.schemas.get(channel.schema_id)
        kind = schema.name if schema is not None else "(no schema)"
        count = None if counts is None else counts.get(channel.id, 0)
        if channel.topic in topics:  # one topic on several channels (re-registered publisher): add up
            previous = topics[channel.topic][1]
            count = None if previous is None or count is None else previous + count
        topics[channel.topic] = (kind, count)
    return topics


def _describe(topics: Topics) -> str:
    return ", ".join(f"{topic} ({kind})" for topic, (kind, _) in sorted(topics.items())) or "none"


class Ros2BagSource:
    """Camera frames from one image topic of a ROS 2 MCAP bag, in log-time order, stamped from the bag."""

    def __init__(self, path: str | Path, topic: str | None = None, fps: float | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise SourceError(f"ROS 2 bag not found: {self.path}")
        if fps is not None and fps <= 0:
            raise SourceError(f"fps must be > 0, got {fps}")
        with _bag_errors(self.path):
            _check_magic(self.path)
        with _bag_errors(self.path), open(self.path, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            summary = reader.get_summary()
            if summary is None:
                raise SourceError(
                    f"ROS 2 bag {self.path} has no summary section (recording not closed cleanly?); "
                    "rewrite it with `mcap recover`"
                )
            all_topics = _topics(summary)
            images = {name: value for name, value in all_topics.items() if value[0] in IMAGE_TYPES}
            self.topic = self._choose_topic(images, all_topics, topic)
            self.message_type, num_frames = images[self.topic]
            # Only the first messages: the frame rate and the image size, without reading the whole bag.
            sample = list(islice(self._messages(reader), _FPS_SAMPLE))
        if not sample:
            raise SourceError(f"ROS 2 bag {self.path}: topic {self.topic} has no messages")
        first = _to_bgr(self.message_type, sample[0][1], f"{self.path.name}:{self.topic} frame 0")
        self.fps = float(fps) if fps is not None else self._fps_from_stamps([stamp for stamp, _ in sample])
        self.info = SourceInfo(
            f"ros2:{self.path.name}:{self.topic}", self.fps, int(first.shape[1]), int(first.shape[0]), num_frames
        )

    def __iter__(self) -> Iterator[Frame]:
        # The file is open only while iterating, so a source can be iterated again.
        with _bag_errors(self.path), open(self.path, "rb") as stream:
            reader = make_reader(stream, decoder_factories=[DecoderFactory()])
            for index, (stamp, message) in enumerate(self._messages(reader)):
                where = f"{self.path.name}:{self.topic} frame {index}"
                yield Frame(index=index, stamp_ns=stamp, image=_to_bgr(self.message_type, message, where))

    def _messages(self, reader: McapReader) -> Iterator[tuple[int, Any]]:
        """(stamp_ns, decoded message) of the topic, in log-time order."""
        for _, _, record, message in reader.iter_decoded_messages(topics=[self.topic], log_time_order=True):
            yield _stamp_ns(message, record.log_time), message

    def _choose_topic(self, images: Topics, all_topics: Topics, topic: str | None) -> str:
        """The requested image topic, or the only one; the error lists what there is to choose from."""
        if not images:
            raise SourceError(
                f"ROS 2 bag {self.path}: no {' or '.join(IMAGE_TYPES)} topic; topics found: {_describe(all_topics)}"
            )
        if topic is None and len(images) == 1:
            return next(iter(images))
        if topic is None:
            raise SourceError(
                f"ROS 2 bag {self.path}: {len(images)} image topics, pass one; image topics found: {_describe(images)}"
            )
        if topic not in images:
            raise SourceError(
                f"ROS 2 bag {self.path}: no image topic {topic!r}; image topics found: {_describe(images)}"
            )
        return topic

    def _fps_from_stamps(self, stamps: list[int]) -> float:
        """1e9 / median stamp step: the median ignores a dropped or late frame."""
        if len(stamps) < 2:
            raise SourceError(
                f"ROS 2 bag {self.path}:{self.topic}: {len(stamps)} frame(s), cannot infer a frame rate; pass fps"
            )
        step = float(np.median(np.diff(np.asarray(stamps, dtype=np.int64))))
        if step <= 0:
            raise SourceError(f"ROS 2 bag {self.path}:{self.topic}: stamps do not increase; pass fps")
        return round(1e9 / step, 3)


def _header(stamp_ns: int, frame_id: str) -> dict[str, Any]:
    sec, nanosec = divmod(stamp_ns, 1_000_000_000)
    return {"stamp": {"sec": sec, "nanosec": nanosec}, "frame_id": frame_id}


def _image_message(frame: Frame, frame_id: str, compressed: bool, jpeg_quality: int) -> dict[str, Any]:
    """A frame as an Image (bgr8, rows unpadded) or CompressedImage (jpeg) message dict for mcap_ros2's encoder."""
    header = _header(frame.stamp_ns, frame_id)
    if compressed:
        ok, encoded = cv2.imencode(".jpg", frame.image, [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)])
        if not ok:
            raise ValueError(f"frame {frame.index}: JPEG encoding failed")
        return {"header": header, "format": "jpeg", "data": encoded.tobytes()}
    return {
        "header": header,
        "height": frame.height,
        "width": frame.width,
        "encoding": "bgr8",
        "is_bigendian": 0,
        "step": frame.width * 3,
        "data": frame.image.tobytes(),
    }


def write_image_bag(
    path: str | Path,
    frames: Iterable[Frame],
    topic: str = "/camera/image_raw",
    compressed: bool = False,
    jpeg_quality: int = 95,
    frame_id: str = "camera",
) -> int:
    """Write frames to a ROS 2 MCAP bag as bgr8 Image (or jpeg CompressedImage); returns the number written.

    log_time, publish_time and header.stamp are all the frame's stamp, so reading the bag back gives the same stamps.
    """
    kind, definition = (COMPRESSED_IMAGE_TYPE, COMPRESSED_IMAGE_MSGDEF) if compressed else (IMAGE_TYPE, IMAGE_MSGDEF)
    count = 0
    with open(path, "wb") as stream, Writer(stream) as writer:
        schema = writer.register_msgdef(kind, definition)
        for frame in frames:
            if frame.stamp_ns < 0:
                raise ValueError(f"frame {frame.index}: MCAP log times are unsigned, got stamp {frame.stamp_ns}")
            message = _image_message(frame, frame_id, compressed, jpeg_quality)
            writer.write_message(
                topic, schema, message, log_time=frame.stamp_ns, publish_time=frame.stamp_ns, sequence=count
            )
            count += 1
    return count


# -- a carpe session as a ROS 2 bag -------------------------------------------------------------------

EXPORT_IMAGE_TOPIC = "/camera/image_raw/compressed"  # the image_transport name; raw images drop "/compressed"
EXPORT_ANNOTATIONS_TOPIC = "/camera/annotations"
EXPORT_DECISION_TOPIC = "/carpe/decision"


class ExportError(ValueError):
    """A session cannot be exported: missing, not a readable carpe session, or the output already exists."""


# What mcap, its decompressors and protobuf raise on a broken session (see _BAG_ERRORS).
_SESSION_ERRORS: tuple[type[Exception], ...] = (*_BAG_ERRORS, DecodeError)
_INT32_LIMIT = 2**31


def _time(stamp: Any) -> dict[str, int]:
    """google.protobuf.Timestamp -> builtin_interfaces/Time (int32 seconds, as in ROS 2)."""
    if not -_INT32_LIMIT <= stamp.seconds < _INT32_LIMIT:
        raise ExportError(f"time stamp {stamp.seconds} s does not fit builtin_interfaces/Time (int32 seconds)")
    return {"sec": int(stamp.seconds), "nanosec": int(stamp.nanos)}


def _image_header(image: CompressedImage | RawImage) -> dict[str, Any]:
    return {"stamp": _time(image.timestamp), "frame_id": image.frame_id}


def _point(point: Any) -> dict[str, float]:
    return {"x": point.x, "y": point.y}


def _color(color: Any) -> dict[str, float]:
    return {"r": color.r, "g": color.g, "b": color.b, "a": color.a}


def _compressed_image_message(image: CompressedImage) -> dict[str, Any]:
    return {"header": _image_header(image), "format": image.format, "data": image.data}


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
    convert: Callable[[Any], dict[str, Any]]


def _plan(image_topic: str) -> dict[str, _Export]:
    raw_topic = image_topic.removesuffix("/compressed")
    return {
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
    return _read_errors("session", path, ExportError, _SESSION_ERRORS)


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


def _create_partial(out: Path) -> tuple[Path, int]:
    """A new hidden file beside `out`, named so that it never looks like a finished bag."""
    partial = out.with_name(f".{out.name}.{secrets.token_hex(6)}.partial")
    try:
        return partial, os.open(partial, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
    except OSError as error:
        raise ExportError(f"cannot write {out}: {error.strerror}") from None


def _publish(partial: Path, out: Path) -> None:
    """Give the finished file its name, never replacing a file that appeared at `out` meanwhile."""
    try:
        os.link(partial, out)  # fails if `out` exists, unlike a rename
    except FileExistsError:
        raise ExportError(f"{out} exists (created during the export); not overwritten") from None
    except OSError:  # a file system without hard links
        if out.exists():
            raise ExportError(f"{out} exists (created during the export); not overwritten") from None
        os.replace(partial, out)
        return
    partial.unlink()


def export_session(
    session: str | Path,
    out: str | Path,
    *,
    image_topic: str = EXPORT_IMAGE_TOPIC,
    progress: bool = False,
) -> dict[str, int]:
    """Write a carpe session as a new ROS 2 MCAP bag that `ros2 bag play` and Foxglove read; returns counts per topic.

    - images: foxglove.CompressedImage -> sensor_msgs/CompressedImage on `image_topic` (the same JPEG bytes),
      foxglove.RawImage -> sensor_msgs/Image on `image_topic` less "/compressed" (the same pixel bytes);
      header.stamp and frame_id are the image's;
    - /camera/annotations: foxglove_msgs/ImageAnnotations, field for field;
    - /carpe/decision: std_msgs/String holding the frame's decisions-file JSON record.

    log_time and publish_time are the session message's log time. The counts always name the image topic (0 for a
    session recorded without images), /camera/annotations and /carpe/decision. An existing `out` is refused; the bag
    is written beside it under a hidden temporary name and renamed when complete, so a failure leaves nothing behind.
    Raises ExportError (a ValueError) for a missing, non-MCAP, truncated or non-carpe session and an existing `out`.
    """
    session, out = Path(session), Path(out)
    problem = file_problem(session)
    if problem is not None:
        raise ExportError(problem)
    if out.exists() or out.is_symlink():
        raise ExportError(f"{out} exists: remove it or choose another name (export never overwrites)")
    if not out.parent.is_dir():
        raise ExportError(f"cannot write {out}: folder {out.parent} does not exist")
    plan = _plan(image_topic)
    with open(session, "rb") as stream:
        reader = make_reader(stream, validate_crcs=True)  # a damaged chunk is an error, not a bad frame
        with _session_errors(session):
            present = _session_topics(session, reader, plan)
        plan = {topic: export for topic, export in plan.items() if topic in present}
        topics = [export.topic for export in plan.values()]
        if not image_topic.startswith("/") or len(set(topics)) != len(topics):
            raise ExportError(
                f"image topic {image_topic!r}: need a topic name starting with '/' that no other exported topic "
                f"has (exported topics: {', '.join(topics)})"
            )
        counts = {export.topic: 0 for export in plan.values() if export.ros_type in IMAGE_TYPES} or {image_topic: 0}
        counts.update({EXPORT_ANNOTATIONS_TOPIC: 0, EXPORT_DECISION_TOPIC: 0})
        partial, fd = _create_partial(out)
        try:
            with os.fdopen(fd, "wb") as output:
                writer = Writer(output)
                schemas = {topic: writer.register_msgdef(e.ros_type, e.msgdef) for topic, e in plan.items()}
                bar = tqdm(
                    total=sum(present[t] for t in plan),
                    unit="msg",
                    desc=f"exporting {session.name}",
                    disable=not progress,
                )
                with bar:
                    for channel, record, message in _session_messages(session, reader, plan):
                        export = plan[channel.topic]
                        writer.write_message(
                            export.topic,
                            schemas[channel.topic],
                            export.convert(message),
                            log_time=record.log_time,
                            publish_time=record.log_time,
                            sequence=record.sequence,
                        )
                        counts[export.topic] += 1
                        bar.update()
                writer.finish()
                output.flush()
                os.fsync(output.fileno())
            _publish(partial, out)
        except BaseException:
            partial.unlink(missing_ok=True)
            raise
    return counts
