"""`carpe run --live [HOST:]PORT`: a run's channels served as they happen, over Foxglove's WebSocket protocol.

The server is foxglove-sdk's (`foxglove.start_server`). It serves the topics and protobuf schemas the recorder
writes (recorder.format, recorder.foxglove, recorder.codec): the image, its annotations, the decision, the target
pose and the re-identifier state, so a layout made for a recorded session works live, and a client decodes the
messages with the schemas the server advertises (FileDescriptorSets, as in the recorded file).

The camera loop never waits on a client. The frame loop hands each FrameResult to a small bounded queue
(`LiveView.record`, one `put_nowait`: a full queue drops the frame, counted as "publisher behind"); one publisher
thread encodes and publishes. foxglove-sdk keeps one bounded outbox per client (`message_backlog_size` messages)
and drops a slow client's oldest messages when it is full, so one client that does not read never delays the
others or the loop. The sdk does not report how many it drops for each client (it logs "outbox for client ...
full" at most every 30 s), so what is counted here is the frames the publisher dropped and the frames published.

Nothing is built for a channel no client subscribes to: with nobody watching, a frame costs one queue operation
and a few checks, and the JPEG is encoded only while some client subscribes to the image. The image and its
annotations go out at most LIVE_IMAGE_HZ a second (the JPEG is most of the live view's cost), the decisions every
frame.
"""

from __future__ import annotations

import dataclasses
import queue
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

import numpy as np
from foxglove import Channel, Context, Schema, start_server
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from mcap_protobuf.schema import build_file_descriptor_set

from carpe.errors import EnvironmentProblem, UsageError
from carpe.pipeline import FrameResult
from recorder import codec
from recorder.format import TOPIC_ANNOTATIONS, TOPIC_DECISION, TOPIC_IMAGE, TOPIC_POSE, TOPIC_STATE
from recorder.foxglove import annotations as image_annotations
from recorder.foxglove import compressed_image
from recorder.schemas import carpe_v1_pb2 as pb
from recorder.writer import snapshot_reason

DEFAULT_HOST = "127.0.0.1"  # a bare PORT serves this machine only; 0.0.0.0:PORT serves the network
# The live stream's JPEG quality (the recording's is record.jpeg_quality, 90): a lighter image for the network, 68 KB
# a PETS frame against 94 KB at 90, for the same encoding time (about 1.2 ms of one core at either).
LIVE_JPEG_QUALITY = 80
# Images (with their annotations) the live view sends a second at most, 0: every frame. The JPEG is most of what the
# live view costs (1.3 of 1.6 ms of one core a frame), which a camera loop that keeps both cores busy pays in frames/s
# (benchmarks/live_overhead.py); 10 a second is a smooth view of people walking. The decisions go out every frame.
LIVE_IMAGE_HZ = 10.0
QUEUE_FRAMES = 4  # frames waiting for the publisher; more would only make the live view later, not smoother
# Messages foxglove-sdk holds per client before it drops that client's oldest (its default is 1024): about 16 frames of
# 3-4 messages, so a client that falls behind is shown frames about a second old (plus what the socket buffers hold),
# not twenty seconds old.
BACKLOG_MESSAGES = 64
CLOSING_GRACE_S = 0.5  # at the end of a run, while a client is subscribed (see LiveView.close)
STOP_WAIT_S = 2.0  # the longest the end of a run waits for the server to stop (see LiveServer.stop)

# What the live view serves: the recorder's topics and message types for a person looking at the run.
LIVE_TOPICS: dict[str, type] = {
    TOPIC_IMAGE: CompressedImage,
    TOPIC_ANNOTATIONS: ImageAnnotations,
    TOPIC_DECISION: pb.Decision,
    TOPIC_POSE: pb.TargetPose,
    TOPIC_STATE: pb.ReidState,
}

ImageOf = Callable[[FrameResult], np.ndarray]  # the image to show for a frame (H x W x 3 uint8 BGR)


class LiveError(EnvironmentProblem):
    """The live view cannot be served (the port is taken, the host is not this machine's)."""


@dataclass(frozen=True)
class LiveAddress:
    """Where `--live [HOST:]PORT` serves: a bare PORT is DEFAULT_HOST; port 0 picks a free one."""

    host: str
    port: int

    @staticmethod
    def parse(text: str) -> LiveAddress:
        host, colon, port_text = text.strip().rpartition(":")
        if not colon:
            host = DEFAULT_HOST
        if host.startswith("[") and host.endswith("]"):  # [::1]:8765
            host = host[1:-1]
        if not host or not port_text.isdigit() or not 0 <= int(port_text) <= 65535:
            raise UsageError(f"--live {text!r}: expected [HOST:]PORT, e.g. 8765 or 0.0.0.0:8765 (port 0..65535)")
        return LiveAddress(host, int(port_text))

    def url(self, port: int | None = None) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port if port is None else port}"


class _Subscribers:
    """foxglove-sdk's ServerListener: which clients subscribed to anything (called from the sdk's threads)."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._seen: set[int] = set()

    def on_subscribe(self, client, channel) -> None:
        with self._lock:
            self._seen.add(client.id)

    def on_unsubscribe(self, client, channel) -> None:
        pass

    @property
    def seen(self) -> int:
        with self._lock:
            return len(self._seen)


class LiveServer:
    """The WebSocket server and its channels, started and advertised before the models load, so that a client can
    connect and subscribe while they do and receive the run from its first frame."""

    def __init__(self, address: LiveAddress, backlog_messages: int = BACKLOG_MESSAGES) -> None:
        self.address = address
        self._context = Context()  # its own, so that two live views in one process never share a channel
        self._subscribers = _Subscribers()
        try:
            self._server = start_server(
                name="carpe",
                host=address.host,
                port=address.port,
                context=self._context,
                server_listener=self._subscribers,
                message_backlog_size=backlog_messages,
            )
        except RuntimeError as error:  # what foxglove-sdk raises for a port in use or a host it cannot bind
            reason = str(error).removeprefix("FoxgloveError: ")
            raise LiveError(f"--live {address.host}:{address.port}: cannot serve the live view: {reason}") from None
        self.port = self._server.port  # the one it listens on (port 0 asks for a free one)
        self.url = address.url(self.port)
        self.channels = {
            topic: Channel(
                topic,
                schema=Schema(
                    name=kind.DESCRIPTOR.full_name,
                    encoding="protobuf",
                    data=build_file_descriptor_set(kind).SerializeToString(),
                ),
                message_encoding="protobuf",
                context=self._context,
            )
            for topic, kind in LIVE_TOPICS.items()
        }

    @property
    def clients_seen(self) -> int:
        return self._subscribers.seen

    def stop(self) -> None:
        """Stop serving. foxglove-sdk's stop waits until every client has taken a closing message, which a client
        that stopped reading (a dead link) never does: after STOP_WAIT_S it is left to finish on its thread, which
        the process's exit does not wait for."""
        stopping = threading.Thread(target=self._server.stop, name="carpe-live-stop", daemon=True)
        stopping.start()
        stopping.join(STOP_WAIT_S)


@dataclass
class LiveSummary:
    """What the live view reports on closing (the run summary prints `describe()`)."""

    url: str
    frames: int = 0  # handed over by the frame loop
    published: int = 0  # taken by the publisher: each message handed to every client subscribed to its channel
    with_image: int = 0  # published with a JPEG (some client subscribed to the image)
    dropped: int = 0  # the publisher's queue was full: the frame was published to nobody
    clients_seen: int = 0  # clients that subscribed to at least one channel

    def describe(self) -> str:
        return (
            f"live: {self.url}, {self.published} frames published ({self.with_image} with an image), "
            f"{self.dropped} dropped (publisher behind), clients seen {self.clients_seen}"
        )


_STOP = object()


class LiveView:
    """Takes each frame's FrameResult from the frame loop (`record`, never blocking) and publishes it on a thread.

    `image_of(result)`: the image to serve for a frame (None: the camera's, `result.frame.image`); e.g. one with
    the bystanders' faces blurred. Errors of the publisher thread are raised by the next `record()` or `close()`.
    """

    def __init__(
        self,
        server: LiveServer,
        *,
        snapshot_every: int,
        jpeg_quality: int = LIVE_JPEG_QUALITY,
        image_hz: float = LIVE_IMAGE_HZ,
        image_of: ImageOf | None = None,
        queue_frames: int = QUEUE_FRAMES,
    ) -> None:
        if not 1 <= jpeg_quality <= 100:
            raise UsageError(f"live view: JPEG quality must be 1..100, got {jpeg_quality}")
        if not image_hz >= 0:
            raise UsageError(f"live view: images a second must be >= 0 (0: every frame), got {image_hz}")
        self.server = server
        self.snapshot_every = snapshot_every
        self.jpeg_quality = jpeg_quality
        self.image_of = image_of
        self.image_hz = image_hz
        self._image_credit = 1.0  # images owed at image_hz (see _image_due)
        self._credit_at: float | None = None
        self.summary = LiveSummary(url=server.url)
        self._queue: queue.Queue = queue.Queue(maxsize=queue_frames)
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="carpe-live", daemon=True)
        self._thread.start()

    def record(self, result: FrameResult) -> None:
        self._raise_if_failed()
        self.summary.frames += 1
        try:
            self._queue.put_nowait(result)
        except queue.Full:
            self.summary.dropped += 1

    def _work(self) -> None:
        first = True
        while True:
            result = self._queue.get()
            if result is _STOP:
                return
            if self._error is not None:
                continue  # keep draining, so that the frame loop never fills the queue of a dead publisher
            try:
                self._publish(result, first)
                first = False
            except BaseException as error:  # raised in the frame loop by record() / close()
                self._error = error

    def _publish(self, result: FrameResult, first: bool) -> None:
        frame = result.frame
        stamp = frame.stamp_ns
        channels = self.server.channels

        def send(topic: str, build: Callable[[], object]) -> bool:
            channel = channels[topic]
            if not channel.has_sinks():  # nobody subscribed: build nothing
                return False
            channel.log(build().SerializeToString(), log_time=stamp)
            return True

        # The image and its annotations go together (Foxglove's Image panel draws the annotations of the image's time
        # stamp), at most image_hz a second; the decision, pose and state of every frame.
        watched = channels[TOPIC_IMAGE].has_sinks() or channels[TOPIC_ANNOTATIONS].has_sinks()
        if watched and self._image_due():
            if send(TOPIC_IMAGE, lambda: compressed_image(self._image_frame(result), self.jpeg_quality)):
                self.summary.with_image += 1
            faces = result.faces if result.faces_ran else None
            send(TOPIC_ANNOTATIONS, lambda: image_annotations(frame, result.tracks, result.decision, faces))
        send(TOPIC_DECISION, lambda: codec.decision_to_pb(result.decision, result.event))
        if result.decision.pose is not None:
            send(TOPIC_POSE, lambda: codec.pose_to_pb(result.decision))
        reason = snapshot_reason(result, first, self.snapshot_every)  # the recorder's snapshots, "start" the first
        if reason:
            send(TOPIC_STATE, lambda: codec.state_to_pb(result.state, result.selected, frame.index, stamp, reason))
        self.summary.published += 1

    def _image_due(self) -> bool:
        """Whether this frame's image and annotations go out, at image_hz on average: a credit that grows with the
        time passed (the live view's pace is the viewer's, the wall clock's: no decision reads it). A frame a little
        early (a camera at exactly image_hz, with its jitter) is not skipped: the next one pays its debt."""
        if self.image_hz == 0:
            return True
        now = time.monotonic()
        elapsed = 0.0 if self._credit_at is None else now - self._credit_at
        self._credit_at = now
        self._image_credit = min(1.0, self._image_credit + elapsed * self.image_hz)
        if self._image_credit < 0.75:
            return False
        self._image_credit -= 1.0
        return True

    def _image_frame(self, result: FrameResult):
        if self.image_of is None:
            return result.frame
        return dataclasses.replace(result.frame, image=self.image_of(result))

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            raise self._error

    def close(self, ended: str = "end of source") -> LiveSummary:
        """Publish what is queued, then stop the server (its clients are disconnected). `ended` is the recorder
        protocol's (carpe.runner.RecorderFactory); a live view has nothing to say about how the run ended."""
        self._shut_down()
        self._raise_if_failed()
        return self.summary

    def _shut_down(self) -> None:
        if self._closed:
            return
        self._closed = True
        self._queue.put(_STOP)  # the publisher drains the queue, so this waits at most for QUEUE_FRAMES frames
        self._thread.join()
        self.summary.clients_seen = self.server.clients_seen
        if any(channel.has_sinks() for channel in self.server.channels.values()):
            # foxglove-sdk drops what a client's outbox holds when the server stops, and cannot be asked whether
            # it is empty: give a reading client the time to receive the last frames.
            time.sleep(CLOSING_GRACE_S)
        self.server.stop()

    def __enter__(self) -> LiveView:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        else:
            self._shut_down()  # the run's own error is the one to report, not a publisher's after it


@dataclass(frozen=True)
class LiveViewFactory:
    """What `carpe run --live` hands `run_pipeline` (a carpe.runner.RecorderFactory): the server is started when
    the factory is made, so a port in use fails before the models load and clients can connect while they do; the
    LiveView is built once the pipeline's config exists. A run that fails before that leaves the server to the
    process's exit (foxglove-sdk stops it then)."""

    server: LiveServer
    image_of: ImageOf | None = None
    jpeg_quality: int = LIVE_JPEG_QUALITY
    image_hz: float = LIVE_IMAGE_HZ
    # How the `record.blur_faces` blur is built (recorder.privacy.one_face_blur() shares one with the recorder, so a
    # frame is searched once); None: the live view builds its own. Used when `image_of` is None.
    face_blurs: Callable[[Any], Any] | None = None

    @staticmethod
    def serving(address: LiveAddress, **options) -> LiveViewFactory:
        return LiveViewFactory(LiveServer(address), **options)

    def __call__(self, pipeline, info, config) -> LiveView:
        image_of = self.image_of
        if image_of is None:  # the stream shows what a recording would: record.blur_faces applies, recorded or not
            from recorder.privacy import face_blur

            blur = (self.face_blurs or face_blur)(config.record)
            image_of = blur.image_of if blur is not None else None
        return LiveView(
            self.server,
            snapshot_every=config.record.snapshot_every,
            jpeg_quality=self.jpeg_quality,
            image_hz=self.image_hz,
            image_of=image_of,
        )
