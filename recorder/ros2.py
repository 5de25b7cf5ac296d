"""ROS 2 camera bags: read sensor_msgs images from a rosbag2 MCAP file as frames, write frames as one, and
export a recorded carpe session as one (`export_session`) for `ros2 bag play` users.

- No ROS install needed: mcap + mcap_ros2 decode CDR with the schemas stored in the bag itself.
- Stamps come from the bag (header.stamp, else log time), never the wall clock, so a run is a function of its input.
- Message definitions are text constants in rosbag2's concatenated form, so `ros2 bag` and Foxglove read our bags.
- Every bad bag, topic or image is a SourceError saying what was found, not a traceback from inside mcap.
"""

from __future__ import annotations

import os
import secrets
import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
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
from recorder.mcap_file import file_problem
from recorder.schemas.carpe_v1_pb2 import Decision
from recorder.writer import TOPIC_ANNOTATIONS, TOPIC_DECISION, TOPIC_IMAGE, TOPIC_RAW_IMAGE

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
_IMAGE_ANNOTATIONS_FIELDS = (
    "foxglove_msgs/CircleAnnotation[] circles\nfoxglove_msgs/PointsAnnotation[] points\nfoxglove_msgs/TextAnnotation[] texts\n"
)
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
def _bag_errors(path: Path) -> Iterator[None]:
    """Turn an mcap failure into a SourceError naming the file, so callers see one kind of error."""
    try:
        yield
    except SourceError:
        raise
    except _BAG_ERRORS as error:
        raise SourceError(
            f"cannot read ROS 2 bag {path}: corrupt or unreadable ({type(error).__name__}: {error})"
        ) from error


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
