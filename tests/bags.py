"""ROS camera bag writers for the tests and benchmarks, written with rosbags: frames as the bags RosBagSource reads.

- `write_image_bag(path, frames, ...)`: frames as Image (several encodings) or CompressedImage (jpeg, png) messages.
- `write_bag(path, messages)`: any (topic, type, message, log time) tuples, the messages built with `image_message`,
  `compressed_message` or the typestore of `typestore(ros1)`.
- The kind of bag follows the path: `X.bag` a ROS 1 bag; `X.mcap` / `X.db3` a ROS 2 bag's storage file on its own
  (without metadata.yaml); anything else a ROS 2 bag folder, with `storage` "mcap" (default) or "sqlite3".

Benchmarks import it by path (benchmarks/ros2_agreement.py puts the project root on sys.path).
"""

from __future__ import annotations

import shutil
import tempfile
from collections.abc import Iterable
from functools import cache
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from rosbags.rosbag1 import Writer as Writer1
from rosbags.rosbag2 import StoragePlugin
from rosbags.rosbag2 import Writer as Writer2
from rosbags.typesys import Stores, get_typestore

from carpe.types import Frame

IMAGE_TYPE = "sensor_msgs/msg/Image"
COMPRESSED_IMAGE_TYPE = "sensor_msgs/msg/CompressedImage"
STORAGES = {"mcap": StoragePlugin.MCAP, "sqlite3": StoragePlugin.SQLITE3}

Message = tuple[str, str, Any, int]  # topic, message type, message, log time (ns)


@cache
def typestore(ros1: bool = False):
    """rosbags' message types of ROS 1 Noetic or ROS 2 Humble (their definitions go into the bag)."""
    return get_typestore(Stores.ROS1_NOETIC if ros1 else Stores.ROS2_HUMBLE)


def is_ros1(path: str | Path) -> bool:
    return str(path).lower().endswith(".bag")


def header(stamp_ns: int, frame_id: str = "camera", ros1: bool = False, seq: int = 0) -> Any:
    types = typestore(ros1).types
    sec, nanosec = divmod(int(stamp_ns), 1_000_000_000)
    stamp = types["builtin_interfaces/msg/Time"](sec=sec, nanosec=nanosec)
    extra = {"seq": seq} if ros1 else {}  # ROS 1 headers carry a sequence number
    return types["std_msgs/msg/Header"](stamp=stamp, frame_id=frame_id, **extra)


def image_message(
    stamp_ns: int,
    pixels: np.ndarray,
    encoding: str = "bgr8",
    padding: int = 0,
    is_bigendian: int = 0,
    ros1: bool = False,
    frame_id: str = "camera",
    seq: int = 0,
) -> Any:
    """A sensor_msgs/Image of `pixels` (already in `encoding`'s channel order), each row padded by `padding` bytes
    (as some drivers do)."""
    height, width = pixels.shape[:2]
    rows = np.ascontiguousarray(pixels).reshape(height, -1)
    if padding:
        rows = np.concatenate([rows, np.full((height, padding), 7, np.uint8)], axis=1)
    return typestore(ros1).types[IMAGE_TYPE](
        header=header(stamp_ns, frame_id, ros1, seq),
        height=height,
        width=width,
        encoding=encoding,
        is_bigendian=is_bigendian,
        step=rows.shape[1],
        data=np.ascontiguousarray(rows).reshape(-1),
    )


def compressed_message(
    stamp_ns: int, data: bytes, format: str = "jpeg", ros1: bool = False, frame_id: str = "camera", seq: int = 0
) -> Any:
    return typestore(ros1).types[COMPRESSED_IMAGE_TYPE](
        header=header(stamp_ns, frame_id, ros1, seq), format=format, data=np.frombuffer(data, np.uint8)
    )


def encode(image: np.ndarray, format: str = "jpeg", jpeg_quality: int = 95) -> bytes:
    """A BGR image as jpeg (at `jpeg_quality`) or png bytes."""
    params = [cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality)] if format == "jpeg" else []
    ok, encoded = cv2.imencode(".jpg" if format == "jpeg" else ".png", image, params)
    if not ok:
        raise ValueError(f"{format} encoding failed")
    return encoded.tobytes()


_TO_ENCODING = {
    "bgr8": None,
    "rgb8": cv2.COLOR_BGR2RGB,
    "mono8": cv2.COLOR_BGR2GRAY,
    "bgra8": cv2.COLOR_BGR2BGRA,
    "rgba8": cv2.COLOR_BGR2RGBA,
}


def to_encoding(bgr: np.ndarray, encoding: str) -> np.ndarray:
    """A BGR image in `encoding`'s channel layout."""
    conversion = _TO_ENCODING[encoding]
    return bgr if conversion is None else cv2.cvtColor(bgr, conversion)


def write_bag(path: str | Path, messages: Iterable[Message], storage: str = "mcap") -> int:
    """Write (topic, type, message, log_time) tuples as a bag of the kind `path` names (see the module docstring);
    one connection a topic. Returns the number of messages written."""
    path = Path(path)
    if is_ros1(path):
        return _write_ros1(path, messages)
    suffix = path.suffix.lower()
    if suffix not in (".mcap", ".db3"):
        return _write_ros2(path, messages, STORAGES[storage])
    # A storage file on its own: written as a bag folder beside it, then taken out of it (without metadata.yaml).
    with tempfile.TemporaryDirectory(dir=path.parent) as folder:
        bag = Path(folder) / path.stem
        count = _write_ros2(bag, messages, StoragePlugin.MCAP if suffix == ".mcap" else StoragePlugin.SQLITE3)
        (written,) = [file for file in bag.iterdir() if file.suffix == suffix]
        shutil.move(written, path)
    return count


def _write_ros2(path: Path, messages: Iterable[Message], storage: StoragePlugin) -> int:
    store = typestore(False)
    with Writer2(path, version=9, storage_plugin=storage) as writer:
        return _write_all(writer, store, store.serialize_cdr, messages)


def _write_ros1(path: Path, messages: Iterable[Message]) -> int:
    store = typestore(True)
    with Writer1(path) as writer:
        return _write_all(writer, store, store.serialize_ros1, messages)


def _write_all(writer, store, serialize, messages: Iterable[Message]) -> int:
    """Every message through an open rosbags writer, a connection per topic; the count written."""
    connections: dict[str, Any] = {}
    count = 0
    for topic, kind, message, log_time in messages:
        if topic not in connections:
            connections[topic] = writer.add_connection(topic, kind, typestore=store)
        writer.write(connections[topic], int(log_time), serialize(message, kind))
        count += 1
    return count


def write_image_bag(
    path: str | Path,
    frames: Iterable[Frame],
    topic: str = "/camera/image_raw",
    compressed: bool = False,
    jpeg_quality: int = 95,
    frame_id: str = "camera",
    storage: str = "mcap",
    encoding: str = "bgr8",
    image_format: str = "jpeg",
) -> int:
    """Write frames to a bag (see the module docstring for the kinds) as Image messages in `encoding` (rows
    unpadded) or, `compressed`, CompressedImage messages in `image_format` (jpeg at `jpeg_quality`, or png); returns
    the number written.

    The log time and header.stamp are both the frame's stamp, so reading the bag back gives the same stamps.
    """
    ros1 = is_ros1(path)

    def messages():
        for seq, frame in enumerate(frames):
            if frame.stamp_ns < 0:
                raise ValueError(f"frame {frame.index}: bag log times are unsigned, got stamp {frame.stamp_ns}")
            if compressed:
                data = encode(frame.image, image_format, jpeg_quality)
                message = compressed_message(frame.stamp_ns, data, image_format, ros1, frame_id, seq)
                yield topic, COMPRESSED_IMAGE_TYPE, message, frame.stamp_ns
            else:
                pixels = to_encoding(frame.image, encoding)
                message = image_message(frame.stamp_ns, pixels, encoding, ros1=ros1, frame_id=frame_id, seq=seq)
                yield topic, IMAGE_TYPE, message, frame.stamp_ns

    return write_bag(path, messages(), storage)
