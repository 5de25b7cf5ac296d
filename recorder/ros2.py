"""ROS 2 camera bags as a source: read sensor_msgs images from a rosbag2 MCAP file as frames (`Ros2BagSource`).

- No ROS install needed: mcap + mcap_ros2 decode CDR with the schemas stored in the bag itself.
- Stamps come from the bag (header.stamp, else log time), never the wall clock, so a run is a function of its input.
- Message definitions are text constants in rosbag2's concatenated form, so `ros2 bag` and Foxglove read our bags
  (recorder/ros2_export.py writes a session as such a bag with them).
- Every bad bag, topic or image is a SourceError saying what was found, not a traceback from inside mcap; an error
  that a damaged file cannot cause (a bug) keeps its traceback (`read_errors`).
"""

from __future__ import annotations

import struct
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from itertools import islice
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from mcap.exceptions import McapError
from mcap.reader import McapReader, make_reader
from mcap.stream_reader import CRCValidationError
from mcap.summary import Summary
from mcap_ros2._vendor.rosidl_adapter.parser import InvalidSpecification
from mcap_ros2.decoder import DecoderFactory
from zstandard import ZstdError  # a dependency of mcap, which decompresses zstd chunks with it

from carpe.sources import SourceError, SourceInfo
from carpe.types import Frame
from recorder.mcap_file import file_problem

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


def concatenated_msgdef(main: str, dependencies: Iterable[tuple[str, str]]) -> str:
    """rosbag2's schema text: the main definition, then each dependency after a `=`*80 and `MSG: pkg/Name` line."""
    parts = [main]
    for name, text in dependencies:
        parts.append(f"{'=' * 80}\nMSG: {name}\n{text}")
    return "".join(parts)


_HEADER_DEPENDENCIES = (("std_msgs/Header", HEADER_MSGDEF), ("builtin_interfaces/Time", TIME_MSGDEF))
IMAGE_MSGDEF = concatenated_msgdef(_IMAGE_FIELDS, _HEADER_DEPENDENCIES)
COMPRESSED_IMAGE_MSGDEF = concatenated_msgdef(_COMPRESSED_IMAGE_FIELDS, _HEADER_DEPENDENCIES)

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


def _bag_errors(path: Path):
    return read_errors("ROS 2 bag", path, SourceError)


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
