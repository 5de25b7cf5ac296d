"""ROS camera bags as a source: sensor_msgs images from any ROS 1 or ROS 2 bag as frames (`RosBagSource`).

- Read through rosbags' AnyReader, no ROS install: a ROS 2 bag folder (metadata.yaml; sqlite3 or mcap storage), one
  of its `.db3` / `.mcap` files on its own, or a ROS 1 `.bag`. The message definitions come from the bag itself.
- Stamps come from the bag (header.stamp, else log time), never the wall clock, so a run is a function of its input.
- Every bad bag, topic or image is a SourceError saying what was found, not a traceback from inside rosbags; an error
  that a damaged file cannot cause (a bug) keeps its traceback (`_bag_errors`).
"""

from __future__ import annotations

import struct
from collections.abc import Iterator
from contextlib import contextmanager
from itertools import islice
from pathlib import Path
from typing import Any

import apsw  # rosbags' SQLite binding (its sqlite3 storage raises apsw's errors on a damaged .db3)
import cv2
import numpy as np
from rosbags.highlevel import AnyReader, AnyReaderError
from rosbags.rosbag1 import ReaderError as Rosbag1ReaderError
from rosbags.rosbag2 import ReaderError as Rosbag2ReaderError
from rosbags.serde import SerdeError
from rosbags.typesys import TypesysError

try:  # what rosbags decompresses zstd with: the standard library from Python 3.14, else its backport
    from compression.zstd import ZstdError  # type: ignore[import-not-found]
except ImportError:
    from backports.zstd import ZstdError

from carpe.sources import SourceError, SourceInfo
from carpe.types import Frame
from recorder.mcap_file import file_problem

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
IMAGE_TYPES = (IMAGE_TYPE, COMPRESSED_IMAGE_TYPE)

# encoding -> (channels, cv2 conversion to BGR or None when the bytes already are BGR). All are 8 bits a channel, so
# the byte order (is_bigendian) does not change the pixels.
_ENCODINGS: dict[str, tuple[int, int | None]] = {
    "bgr8": (3, None),
    "rgb8": (3, cv2.COLOR_RGB2BGR),
    "mono8": (1, cv2.COLOR_GRAY2BGR),
    "bgra8": (4, cv2.COLOR_BGRA2BGR),
    "rgba8": (4, cv2.COLOR_RGBA2BGR),
}
SUPPORTED_ENCODINGS = tuple(_ENCODINGS)
STORAGE_SUFFIXES = (".mcap", ".db3")  # a ROS 2 bag's storage file, read on its own

_FPS_SAMPLE = 50  # frames whose stamps give the frame rate: enough for a robust median, cheap to read

# What reading a damaged or foreign bag raises (found by damaging bags of each storage byte by byte, truncating them
# and writing garbage), in two kinds. rosbags' own error types and apsw's (a damaged .db3), caught wherever they come
# from; AnyReader turns most of the others into AnyReaderError, but not those raised while reading messages.
_FILE_ERRORS: tuple[type[Exception], ...] = (
    AnyReaderError,
    Rosbag1ReaderError,
    Rosbag2ReaderError,
    SerdeError,
    TypesysError,
    apsw.Error,
    ZstdError,
    OSError,  # an unreadable file
)
# Built-in types that mean a bug when carpe raises them, caught only when raised inside rosbags: seen on damaged
# bags are OverflowError (a damaged MCAP length), AssertionError (rosbag1's chunk reader), UnicodeDecodeError (a
# ValueError: garbage named .bag); struct.error, IndexError, KeyError (damaged ids) and lz4's bare RuntimeError are
# what its record parsers and decompressors raise on short or bad bytes.
_LIBRARY_ERRORS: tuple[type[Exception], ...] = (
    OverflowError,
    AssertionError,
    ValueError,
    struct.error,
    IndexError,
    KeyError,
    RuntimeError,
)
_READERS = ("rosbags",)  # the package whose frames raise _LIBRARY_ERRORS on bad bytes


def _raised_by_reader(error: BaseException) -> bool:
    """Whether `error` was raised inside rosbags (a frame of the traceback is theirs; rosbags never calls carpe)."""
    frame = error.__traceback__
    while frame is not None:
        if str(frame.tb_frame.f_globals.get("__name__", "")).partition(".")[0] in _READERS:
            return True
        frame = frame.tb_next
    return False


@contextmanager
def _bag_errors(what: str, path: Path):
    """Turn what rosbags raises on a damaged or foreign file into one SourceError naming the file; our own
    SourceErrors pass through, and any other error (a bug) propagates as it is, traceback and all."""
    try:
        yield
    except SourceError:
        raise
    except Exception as error:
        if not (isinstance(error, _FILE_ERRORS) or (isinstance(error, _LIBRARY_ERRORS) and _raised_by_reader(error))):
            raise
        raise SourceError(
            f"cannot read {what} {path}: corrupt or unreadable ({type(error).__name__}: {error})"
        ) from error


def _mcap_profile(path: Path) -> str | None:
    """The profile of an MCAP file's header record (after the 8 magic bytes: opcode 1, uint64 length, then the
    uint32-length-prefixed profile), or None when the header does not parse."""
    with open(path, "rb") as stream:
        head = stream.read(8 + 1 + 8 + 4)
        if len(head) < 21 or head[8] != 0x01:
            return None
        (size,) = struct.unpack_from("<I", head, 17)
        profile = stream.read(size) if size <= 256 else b""
    return profile.decode("utf-8", "replace") if len(profile) == size else None


def _not_ros2_mcap(path: Path) -> str | None:
    """Why an MCAP file is not a ROS 2 bag (a carpe session, or another profile), or None."""
    profile = _mcap_profile(path)
    if profile is None or profile == "ros2":
        return None
    if profile == "carpe":
        return f"{path} is a carpe session, not a ROS 2 bag: replay it with `carpe replay {path}`"
    return f"{path} is an MCAP file but not a ROS 2 bag (MCAP profile {profile!r}, not 'ros2')"


def _stamp_ns(message: Any, log_time: int) -> int:
    """header.stamp in nanoseconds; a zero stamp (publisher did not set it) falls back to the bag's log time."""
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
        return np.ascontiguousarray(pixels)
    return cv2.cvtColor(np.ascontiguousarray(pixels), conversion)


def _compressed_to_bgr(message: Any, where: str) -> np.ndarray:
    """A sensor_msgs/CompressedImage decoded by OpenCV, which reads jpeg/png whatever `format` says."""
    data = np.frombuffer(message.data, dtype=np.uint8)
    image = cv2.imdecode(data, cv2.IMREAD_COLOR) if data.size else None
    if image is None:
        raise SourceError(f"{where}: cannot decode CompressedImage data (format {message.format!r}, {data.size} bytes)")
    return image


def image_to_bgr(message_type: str, message: Any, where: str) -> np.ndarray:
    """A sensor_msgs Image or CompressedImage (any object with their fields) as H x W x 3 BGR, or a SourceError."""
    if message_type == COMPRESSED_IMAGE_TYPE:
        return _compressed_to_bgr(message, where)
    return _raw_to_bgr(message, where)


Topics = dict[str, tuple[str, int]]  # topic -> (message type, message count)


def _topics(reader: AnyReader) -> Topics:
    """Every topic of the bag with its type and message count, from its index (no message is read)."""
    return {name: (info.msgtype or "(several types)", int(info.msgcount)) for name, info in reader.topics.items()}


def _describe(topics: Topics) -> str:
    return (
        ", ".join(
            f"{topic} ({kind}, {count} message{'' if count == 1 else 's'})"
            for topic, (kind, count) in sorted(topics.items())
        )
        or "none"
    )


class RosBagSource:
    """Camera frames from one image topic of a ROS 1 or ROS 2 bag, in log-time order, stamped from the bag."""

    def __init__(self, path: str | Path, topic: str | None = None, fps: float | None = None) -> None:
        self.path = Path(path)
        self.ros1 = self.path.suffix.lower() == ".bag" and not self.path.is_dir()
        self.what = "ROS 1 bag" if self.ros1 else "ROS 2 bag"
        if not self.path.exists():
            raise SourceError(f"{self.what} not found: {self.path}")
        if self.path.is_dir() and not (self.path / "metadata.yaml").is_file():
            raise SourceError(f"{self.path} is not a ROS 2 bag folder: it has no metadata.yaml")
        if self.path.is_file() and not self.ros1 and self.path.suffix.lower() not in STORAGE_SUFFIXES:
            raise SourceError(
                f"{self.path} is not a ROS bag: expected a ROS 2 bag folder, a .mcap or .db3 file or a ROS 1 .bag"
            )
        if fps is not None and fps <= 0:
            raise SourceError(f"fps must be > 0, got {fps}")
        if self.path.is_file() and self.path.suffix.lower() == ".mcap":
            problem = file_problem(self.path) or _not_ros2_mcap(self.path)  # said plainly, before rosbags trips
            if problem is not None:
                raise SourceError(problem)
        with self._errors(), AnyReader([self.path]) as reader:
            all_topics = _topics(reader)
            images = {name: value for name, value in all_topics.items() if value[0] in IMAGE_TYPES}
            self.topic = self._choose_topic(images, all_topics, topic)
            self.message_type, num_frames = images[self.topic]
            # Only the first messages: the frame rate and the image size, without reading the whole bag.
            sample = list(islice(self._messages(reader), _FPS_SAMPLE))
        if not sample:
            raise SourceError(f"{self.what} {self.path}: topic {self.topic} has no messages")
        first = image_to_bgr(self.message_type, sample[0][1], f"{self.path.name}:{self.topic} frame 0")
        self.fps = float(fps) if fps is not None else self._fps_from_stamps([stamp for stamp, _ in sample])
        prefix = "ros1" if self.ros1 else "ros2"
        self.info = SourceInfo(
            f"{prefix}:{self.path.name}:{self.topic}", self.fps, int(first.shape[1]), int(first.shape[0]), num_frames
        )

    def __iter__(self) -> Iterator[Frame]:
        # The bag is open only while iterating, so a source can be iterated again.
        with self._errors(), AnyReader([self.path]) as reader:
            for index, (stamp, message) in enumerate(self._messages(reader)):
                where = f"{self.path.name}:{self.topic} frame {index}"
                yield Frame(index=index, stamp_ns=stamp, image=image_to_bgr(self.message_type, message, where))

    def _errors(self):
        return _bag_errors(self.what, self.path)

    def _messages(self, reader: AnyReader) -> Iterator[tuple[int, Any]]:
        """(stamp_ns, decoded message) of the topic, in log-time order."""
        connections = [connection for connection in reader.connections if connection.topic == self.topic]
        for connection, log_time, raw in reader.messages(connections=connections):
            message = reader.deserialize(raw, connection.msgtype)
            yield _stamp_ns(message, log_time), message

    def _choose_topic(self, images: Topics, all_topics: Topics, topic: str | None) -> str:
        """The requested image topic, or the only one; the error lists what there is to choose from."""
        where = f"{self.what} {self.path}"
        if not images:
            raise SourceError(f"{where}: no {' or '.join(IMAGE_TYPES)} topic; topics found: {_describe(all_topics)}")
        if topic is None and len(images) == 1:
            return next(iter(images))
        if topic is None:
            raise SourceError(
                f"{where}: {len(images)} image topics, pass one with --topic; image topics found: {_describe(images)}"
            )
        if topic not in images:
            found = f"{topic!r} is a {all_topics[topic][0]} topic" if topic in all_topics else f"no topic {topic!r}"
            raise SourceError(f"{where}: no image topic {topic!r} ({found}); image topics found: {_describe(images)}")
        return topic

    def _fps_from_stamps(self, stamps: list[int]) -> float:
        """1e9 / median stamp step: the median ignores a dropped or late frame."""
        if len(stamps) < 2:
            raise SourceError(
                f"{self.what} {self.path}:{self.topic}: {len(stamps)} frame(s), cannot infer a frame rate; pass fps"
            )
        step = float(np.median(np.diff(np.asarray(stamps, dtype=np.int64))))
        if step <= 0:
            raise SourceError(f"{self.what} {self.path}:{self.topic}: stamps do not increase; pass fps")
        return round(1e9 / step, 3)


Ros2BagSource = RosBagSource  # the name before ROS 1 bags and rosbag2 folders were read
