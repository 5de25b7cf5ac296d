"""A ROS 2 camera bag writer for the tests and benchmarks: frames as a rosbag2 MCAP file that Ros2BagSource reads.

Benchmarks import it by path (benchmarks/ros2_agreement.py puts the project root on sys.path).
"""

from __future__ import annotations

from collections.abc import Iterable
from pathlib import Path
from typing import Any

import cv2
from mcap_ros2.writer import Writer

from carpe.types import Frame
from recorder.ros2 import COMPRESSED_IMAGE_MSGDEF, COMPRESSED_IMAGE_TYPE, IMAGE_MSGDEF, IMAGE_TYPE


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
