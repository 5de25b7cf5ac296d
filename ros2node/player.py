"""`carpe ros2 play SOURCE --topic /camera/image_raw`: any carpe source (a video, an image sequence, a bag) published
as a ROS 2 camera topic over DDS, to try carpe's ROS 2 side without a robot or a ROS installation.

- sensor_msgs/Image (bgr8) or CompressedImage (jpeg), the sensor-data QoS by default (what camera drivers use),
  reliable on request; header.stamp = the publication time (as a driver stamps a capture; a subscriber on the same
  machine reads its latency from it) or the source's own stamps.
- Paced at the source's frame rate (or --fps; 0: as fast as DDS takes them). `window` holds the player back until
  carpe has decided on all but `window - 1` of the frames sent (it reads carpe's <ns>/tracks, whose stamps are the
  frames'): a publisher that never outruns the pipeline, so every frame is decided.
- Waits for a reader of the topic before the first frame (frames sent to nobody are lost).
"""

from __future__ import annotations

import itertools
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np

from carpe.errors import UsageError
from ros2node import wire
from ros2node.messages import CompressedImage, Detection2DArray, Header, Image, nanoseconds_of, time_of

_POLL_S = 0.05


@dataclass
class PlaySummary:
    topic: str
    frames: int = 0
    seconds: float = 0.0
    decided: int = 0  # frames carpe reported on <ns>/tracks (with a window)

    def describe(self) -> str:
        rate = self.frames / self.seconds if self.seconds > 0 else 0.0
        decided = f", {self.decided} decided by carpe" if self.decided else ""
        return f"published {self.frames} frames on {self.topic} in {self.seconds:.1f} s ({rate:.1f} frames/s){decided}"


def image_message(image: np.ndarray, stamp_ns: int, frame_id: str, compressed: bool, quality: int = 90) -> Any:
    """A BGR frame as the message a camera driver publishes."""
    header = Header(stamp=time_of(stamp_ns), frame_id=frame_id)
    if compressed:
        import cv2

        ok, data = cv2.imencode(".jpg", image, [cv2.IMWRITE_JPEG_QUALITY, quality])
        if not ok:
            raise UsageError("cannot encode a frame as JPEG")
        return CompressedImage(header=header, format="jpeg", data=data.reshape(-1))
    height, width = image.shape[:2]
    return Image(header=header, height=height, width=width, encoding="bgr8", is_bigendian=0, step=width * 3, data=image)


class _Decided:
    """carpe's <ns>/tracks read in a thread: the newest stamp decided, for the player's window."""

    def __init__(self, participant: Any, namespace: str) -> None:
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        topic = Topic(participant, wire.dds_topic(wire.namespaced(namespace, "tracks")), Detection2DArray)
        self._reader = DataReader(participant, topic, qos=wire.reliable_qos(100))
        self.count = 0
        self.newest_ns = -1
        self._changed = threading.Condition()
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, name="carpe-ros2-play-window", daemon=True)
        self._thread.start()

    def _work(self) -> None:
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.util import duration

        waitset = WaitSet(self._reader.participant)
        waitset.attach(ReadCondition(self._reader, SampleState.Any | ViewState.Any | InstanceState.Any))
        while not self._stop.is_set():
            waitset.wait(duration(milliseconds=100))
            samples = self._reader.take(N=100)
            if not samples:
                continue
            with self._changed:
                for sample in samples:
                    stamp = sample.header.stamp
                    self.newest_ns = max(self.newest_ns, nanoseconds_of(stamp))
                    self.count += 1
                self._changed.notify_all()

    def wait_until(self, ready: Callable[[], bool], timeout_s: float) -> bool:
        deadline = time.monotonic() + timeout_s
        with self._changed:
            while not ready():
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._changed.wait(min(left, _POLL_S))
        return True

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def play(
    source: Any,
    topic: str,
    fps: float | None = None,
    reliable: bool = False,
    compressed: bool = False,
    stamps: str = "now",
    frame_id: str = "camera_optical_frame",
    window: int = 0,
    namespace: str = "/carpe",
    max_frames: int | None = None,
    wait_reader_s: float = 30.0,
    preload: bool = False,
    participant: Any = None,
    on_sent: Callable[[int, int], None] | None = None,
) -> PlaySummary:
    """Publish `source`'s frames on `topic` (see the module docstring). `on_sent(index, stamp_ns)` after each.
    `preload`: decode every frame (and encode it, compressed) before the first is sent, so that the player's own
    work is only DDS's, as a camera driver's is (for measuring carpe, not the video decoder)."""
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    if stamps not in ("now", "source"):
        raise UsageError(f"--stamps {stamps!r}: expected now or source")
    participant = participant if participant is not None else DomainParticipant(wire.domain_id())
    message_class = CompressedImage if compressed else Image
    qos = wire.reliable_qos() if reliable else wire.sensor_qos()
    writer = DataWriter(participant, Topic(participant, wire.dds_topic(topic), message_class), qos=qos)
    decided = _Decided(participant, namespace) if window > 0 else None
    rate = source.info.fps if fps is None else fps
    summary = PlaySummary(topic)
    try:
        if not _wait(lambda: len(writer.get_matched_subscriptions()) > 0, wait_reader_s):
            raise UsageError(f"{topic}: no reader within {wait_reader_s:g} s")
        frames = source if max_frames is None else itertools.islice(source, max_frames)
        if preload:
            frames = [(f, image_message(f.image, 0, frame_id, compressed)) for f in frames]
        else:
            frames = ((f, None) for f in frames)
        started = time.monotonic()
        sent_stamps: list[int] = []
        for index, (frame, ready) in enumerate(frames):
            if decided is not None:  # hold back while `window` frames wait for carpe's decision
                outstanding = lambda: sum(s > decided.newest_ns for s in sent_stamps[-window:]) < window  # noqa: E731
                if not decided.wait_until(outstanding, 60.0):
                    raise UsageError(f"carpe decided nothing on {namespace}/tracks for 60 s after frame {index - 1}")
            if rate and rate > 0:
                _sleep_until(started + index / rate)
            stamp_ns = time.time_ns() if stamps == "now" else int(frame.stamp_ns)
            if ready is None:
                writer.write(image_message(frame.image, stamp_ns, frame_id, compressed))
            else:
                ready.header.stamp = time_of(stamp_ns)
                writer.write(ready)
            sent_stamps.append(stamp_ns)
            summary.frames += 1
            if on_sent is not None:
                on_sent(index, stamp_ns)
        if decided is not None:
            decided.wait_until(lambda: decided.newest_ns >= sent_stamps[-1], 60.0) if sent_stamps else None
        summary.seconds = time.monotonic() - started
    finally:
        if decided is not None:
            summary.decided = decided.count
            decided.close()
    return summary


def _wait(ready: Callable[[], bool], seconds: float) -> bool:
    deadline = time.monotonic() + seconds
    while not ready():
        if time.monotonic() >= deadline:
            return False
        time.sleep(_POLL_S)
    return True


def _sleep_until(moment: float) -> None:
    left = moment - time.monotonic()
    if left > 0:
        time.sleep(left)
