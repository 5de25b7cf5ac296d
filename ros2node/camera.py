"""`carpe run ros2:/camera/image_raw`: a live ROS 2 image topic as frames, read over DDS (Cyclone DDS) without ROS.

- ROS 2's conventions: ROS_DOMAIN_ID, the `rt/` topic prefix, `pkg::msg::dds_::Name_` types (ros2node.wire); the
  type (sensor_msgs/Image or CompressedImage) is the one the topic's publisher announces in discovery.
- QoS: sensor data (best effort, keep last 5) by default, which matches any camera driver; reliable on request.
- A camera does not wait for the pipeline. By default a reader thread takes every sample as it arrives and keeps the
  newest: each frame the pipeline asks for is the newest one, and the ones it replaced are counted as skipped (the
  recorder notes them as dropped; nothing decided on them, so a replay is exact). `every_frame` instead hands over
  every sample in order (reliable, keep all: a publisher that outruns the pipeline is held back by DDS), for a bag
  played into carpe.
- Frame index = the sample's number on the topic since carpe started listening (skipped samples count), stamp =
  header.stamp as it is (a bag played from time 0 starts at 0). No frame for `wait_s` seconds ends the source
  (`ended` says why); `stop()` ends it at once (Ctrl-C).
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Iterator
from dataclasses import dataclass
from typing import Any

from carpe.sources import SourceError, SourceInfo
from carpe.types import Frame
from ros2node import wire
from ros2node.messages import CompressedImage, Image, nanoseconds_of, ros_type_of

IMAGE_CLASSES = {ros_type_of(cls): cls for cls in (Image, CompressedImage)}
_POLL_S = 0.1  # how often a wait looks at stop() (Ctrl-C) and its deadline
_FPS_PROBE_S = 2.0  # how long the source waits for a second frame to measure the frame rate (no --fps given)
DEFAULT_FPS = 30.0
_BACKLOG = 4  # every-frame mode: samples taken off DDS ahead of the frame loop  # the nominal rate when the topic gives a single frame in _FPS_PROBE_S (as a camera index does)
SPEC_PREFIX = "ros2:"


class Ros2Error(SourceError):
    """The topic cannot be read: no publisher, another type, a bad name."""


@dataclass(frozen=True)
class Publication:
    """A DDS writer seen in discovery, as ROS 2 names it."""

    topic: str  # ROS name, e.g. /camera/image_raw (the DDS name when it is not a ROS topic)
    type_name: str  # ROS name, e.g. sensor_msgs/msg/Image (the DDS name when it is not a ROS type)

    def __str__(self) -> str:
        return f"{self.topic} ({self.type_name})"


def publications(participant: Any, reader: Any = None) -> list[Publication]:
    """Every writer discovery has announced so far (other than the builtin ones), sorted, once each. `reader`: a
    BuiltinDataReader of DCPSPublication made once by a caller that asks again and again (else one is made here)."""
    from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

    reader = reader if reader is not None else BuiltinDataReader(participant, BuiltinTopicDcpsPublication)
    seen = set()
    for sample in reader.read(N=4096):
        topic = getattr(sample, "topic_name", None)
        if not topic or topic.startswith("DCPS"):
            continue
        seen.add(Publication(wire.ros_topic(topic) or topic, wire.ros_type(sample.type_name) or sample.type_name))
    return sorted(seen, key=lambda p: (p.topic, p.type_name))


def describe_publications(found: list[Publication]) -> str:
    return ", ".join(str(p) for p in found) or "none"


@dataclass(frozen=True)
class _Sample:
    message: Any  # ros2node.messages.Image or CompressedImage
    stamp_ns: int


class Ros2CameraSource:
    """Frames from one live ROS 2 image topic (see the module docstring)."""

    def __init__(
        self,
        topic: str,
        fps: float | None = None,
        reliable: bool = False,
        every_frame: bool = False,
        wait_s: float = 10.0,
        participant: Any = None,
    ) -> None:
        from cyclonedds.domain import DomainParticipant

        if fps is not None and fps <= 0:
            raise Ros2Error(f"--fps must be > 0, got {fps}")
        if wait_s < 0:
            raise Ros2Error(f"--ros2-wait must be >= 0 seconds (0: wait for ever), got {wait_s}")
        try:
            self.topic = wire.ros_topic(wire.dds_topic(topic)) or topic
            self.domain = wire.domain_id()
        except ValueError as error:
            raise Ros2Error(f"ros2:{topic}: {error}") from None
        self.every_frame = every_frame
        self.wait_s = wait_s
        self.ended = ""  # why the frames stopped, when they stopped by themselves
        self.skipped = 0  # samples replaced by a newer one before the pipeline took them
        self.frame_id = ""  # the camera's header.frame_id (the first frame's)
        self._stop = threading.Event()
        self.participant = participant if participant is not None else DomainParticipant(self.domain)
        self.message_class = self._discover_type()
        self._reader = self._open_reader(reliable or every_frame)
        self._inbox: deque[_Sample] = deque()
        self._arrived = threading.Condition()
        self._received = 0  # samples taken off the topic (the next one's index)
        self._thread = threading.Thread(target=self._drain, name="carpe-ros2-camera", daemon=True)
        self._thread.start()
        try:
            first = self._first_samples(fps)
            image = self._decode(first[0])
        except BaseException:
            self.stop()
            raise
        self.frame_id = str(first[0].message.header.frame_id)
        self.fps = float(fps) if fps is not None else self._fps_of(first)
        qos = "reliable" if (reliable or every_frame) else "sensor data (best effort)"
        assumed = "" if fps is not None or len(first) > 1 else f", {DEFAULT_FPS:g} fps assumed: pass --fps"
        self.info = SourceInfo(
            f"ros2:{self.topic} ({ros_type_of(self.message_class)}, domain {self.domain}, {qos}{assumed})",
            self.fps,
            int(image.shape[1]),
            int(image.shape[0]),
            None,
        )

    # -- opening ---------------------------------------------------------------------------------------

    def _discover_type(self) -> type:
        """The message class of the topic's publisher, waiting up to wait_s for one to be discovered."""
        from cyclonedds.builtin import BuiltinDataReader, BuiltinTopicDcpsPublication

        discovery = BuiltinDataReader(self.participant, BuiltinTopicDcpsPublication)  # one reader, polled
        deadline = None if self.wait_s == 0 else time.monotonic() + self.wait_s
        while True:
            found = publications(self.participant, discovery)
            on_topic = sorted({p.type_name for p in found if p.topic == self.topic})
            images = [name for name in on_topic if name in IMAGE_CLASSES]
            if images:
                return IMAGE_CLASSES[images[0]]
            if on_topic:
                raise Ros2Error(
                    f"ros2:{self.topic} is published as {', '.join(on_topic)}, not as "
                    f"{' or '.join(IMAGE_CLASSES)}; topics seen: {describe_publications(found)}"
                )
            if self._stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                raise Ros2Error(
                    f"ros2:{self.topic}: no publisher within {self.wait_s:g} s on ROS_DOMAIN_ID {self.domain}; topics "
                    f"seen: {describe_publications(found)} (same domain and network as the robot? --ros2-wait to wait "
                    "longer)"
                )
            time.sleep(_POLL_S)

    def _open_reader(self, reliable: bool) -> Any:
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        topic = Topic(self.participant, wire.dds_topic(self.topic), self.message_class)
        qos = (
            wire.keep_all_reliable_qos()
            if self.every_frame
            else (wire.reliable_qos() if reliable else wire.sensor_qos())
        )
        return DataReader(self.participant, topic, qos=qos)

    def _first_samples(self, fps: float | None) -> list[_Sample]:
        """The first sample (waiting up to wait_s), and without `fps` a second one to measure the rate (up to
        _FPS_PROBE_S more); they stay queued for the frame loop."""
        first = self._peek(1, self.wait_s)
        if not first:
            raise Ros2Error(
                f"ros2:{self.topic}: a {ros_type_of(self.message_class)} publisher was found but sent no frame within "
                f"{self.wait_s:g} s" + ("" if self.every_frame else " (a reliable-only publisher? try --ros2-reliable)")
            )
        return first if fps is not None else (self._peek(2, _FPS_PROBE_S) or first)

    def _peek(self, count: int, seconds: float) -> list[_Sample]:
        deadline = None if seconds == 0 else time.monotonic() + seconds
        with self._arrived:
            while len(self._inbox) < count:
                if self._stop.is_set() or (deadline is not None and time.monotonic() >= deadline):
                    break
                self._arrived.wait(_POLL_S)
            return list(self._inbox)[:count]

    def _fps_of(self, first: list[_Sample]) -> float:
        if len(first) < 2:
            return DEFAULT_FPS
        step = first[1].stamp_ns - first[0].stamp_ns
        if step <= 0:
            raise Ros2Error(f"ros2:{self.topic}: the first two frames' stamps do not increase: pass --fps")
        return round(1e9 / step, 3)

    # -- reading ---------------------------------------------------------------------------------------

    def _accept(self, sample: Any) -> None:
        info = getattr(sample, "sample_info", None)
        if info is not None and not info.valid_data:
            return  # an instance's disposal or a writer going away, not a frame
        stamp = sample.header.stamp
        self._inbox.append(_Sample(sample, nanoseconds_of(stamp)))

    def _drain(self) -> None:
        """Take samples as they arrive. Newest-frame mode: the inbox holds what the frame loop has not taken yet (it
        takes the newest). Every-frame mode: at most _BACKLOG; past that the samples stay in DDS (keep all), whose
        flow control then holds the publisher back."""
        from cyclonedds.core import InstanceState, ReadCondition, SampleState, ViewState, WaitSet
        from cyclonedds.util import duration

        condition = ReadCondition(self._reader, SampleState.Any | ViewState.Any | InstanceState.Any)
        waitset = WaitSet(self.participant)
        waitset.attach(condition)
        while not self._stop.is_set():
            room = _BACKLOG - len(self._inbox) if self.every_frame else 64
            if room <= 0:
                with self._arrived:
                    self._arrived.wait(_POLL_S)  # the frame loop notifies when it takes one
                continue
            waitset.wait(duration(seconds=_POLL_S))
            samples = self._reader.take(N=room)
            if samples:
                with self._arrived:
                    for sample in samples:
                        self._accept(sample)
                    self._arrived.notify_all()

    def __iter__(self) -> Iterator[Frame]:
        while True:
            taken = self._next_sample()
            if taken is None:
                return
            index, sample, skipped = taken
            yield Frame(index=index, stamp_ns=sample.stamp_ns, image=self._decode(sample), skipped=skipped)

    def _next_sample(self) -> tuple[int, _Sample, tuple[int, ...]] | None:
        """(index, sample, stamps of the samples it replaced), waiting up to wait_s; None when the source ends."""
        deadline = None if self.wait_s == 0 else time.monotonic() + self.wait_s
        with self._arrived:
            while True:
                if self._inbox:
                    break
                if self._stop.is_set():
                    return None
                if deadline is not None and time.monotonic() >= deadline:
                    last = f"after frame {self._received - 1}" if self._received else "before any frame"
                    self.ended = f"no frame on ros2:{self.topic} for {self.wait_s:g} s {last} (its publisher stopped?)"
                    return None
                self._arrived.wait(_POLL_S)
            if self.every_frame:  # in order, none skipped
                pending = [self._inbox.popleft()]
                self._arrived.notify_all()  # room for the reader thread
            else:  # the newest; the others were replaced by it
                pending = list(self._inbox)
                self._inbox.clear()
        *older, newest = pending
        self.skipped += len(older)
        index = self._received + len(older)
        self._received = index + 1
        return index, newest, tuple(sample.stamp_ns for sample in older)

    def _decode(self, sample: _Sample):
        from recorder.ros2 import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, image_to_bgr

        kind = COMPRESSED_IMAGE_TYPE if self.message_class is CompressedImage else IMAGE_TYPE
        return image_to_bgr(kind, sample.message, f"ros2:{self.topic} frame {self._received}")

    def stop(self) -> None:
        """End the frames now (Ctrl-C): a wait returns within a tenth of a second."""
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join()
