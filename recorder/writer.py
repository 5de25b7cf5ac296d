"""Sessions to MCAP: `SessionWriter` (synchronous, one thread) and `Recorder` (what the frame loop talks to).

The split follows rosbag2's recorder / storage separation: the frame loop hands each frame's stage
outputs (frozen values, shared without copying) to a bounded queue; a background thread encodes the
image, builds every message and writes chunks. A full queue either blocks the loop or drops the frame
(`record.backpressure`); a dropped frame is written as a `carpe.v1.DroppedFrame` message and counted
in the closing metadata, never silent.

Crash safety: the file is written unbuffered, and the mcap writer builds each chunk in memory and
writes it whole (then its message indexes), so a recorder killed at any moment leaves every finished
chunk on disk; `carpe recover` rebuilds the indexes and summary from them.
"""

from __future__ import annotations

import dataclasses
import datetime
import json
import os
import platform
import queue
import threading
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING

from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import register_schema

from carpe import __version__
from carpe.config import PipelineConfig, RecordConfig
from carpe.cpu import cpu_features
from carpe.errors import EnvironmentProblem
from carpe.models import sha256_of
from carpe.pipeline import FrameResult
from carpe.sources import SourceInfo
from carpe.swap import WeightSwap
from carpe.types import Frame
from recorder import codec, foxglove
from recorder.completion import EVERY_TRACK, TrackCompletion, completes
from recorder.format import (
    PROFILE,
    SCHEMA_PACKAGE,
    SCHEMA_VERSION,
    TOPIC_ANNOTATIONS,
    TOPIC_BASELINE,
    TOPIC_DECISION,
    TOPIC_DETECTIONS,
    TOPIC_DROPPED,
    TOPIC_EMBEDDINGS,
    TOPIC_FACES,
    TOPIC_IMAGE,
    TOPIC_POSE,
    TOPIC_RAW_IMAGE,
    TOPIC_STATE,
    TOPIC_SWAP,
    TOPIC_SWITCH,
    TOPIC_TRACKS,
    TOPIC_VIDEO,
    cpu_record,
    part_path,
)
from recorder.index import INDEX_RECORD, SessionIndex
from recorder.schemas import carpe_v1_pb2 as pb

if TYPE_CHECKING:  # built only when record.blur_faces asks for it: recorder.privacy loads YuNet (OpenCV, dlib)
    from recorder.privacy import FaceBlur
    from recorder.video import VideoEncoder

# Re-identifier events after which the state is snapshotted (besides every record.snapshot_every frames).
SNAPSHOT_EVENTS = frozenset({"init", "reid", "face-switch", "drop", "reject"})

# where a replay's copied image message goes, by its type
_IMAGE_TOPIC_OF = {CompressedVideo: TOPIC_VIDEO, CompressedImage: TOPIC_IMAGE, RawImage: TOPIC_RAW_IMAGE}

_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}


class RecorderError(EnvironmentProblem):
    """The session cannot be written (unwritable path, full disk, ...)."""


@dataclass(frozen=True)
class SessionInfo:
    """What a session file says about where it came from (written as metadata, never read by a decision)."""

    source: str
    fps: float
    width: int
    height: int
    num_frames: int | None
    target: str
    config: PipelineConfig
    models: dict[str, Path]  # model name -> weights file used
    gallery: Path | None = None  # face gallery, attached when present: replaying faces needs it
    attach_models: bool = False
    model_hashes: dict[str, str] = field(default_factory=dict)  # models whose outputs were reused (replays)
    lineage: dict[str, str] | None = None  # a replay's input session, variant and start stage
    # which tracks' embeddings the session holds: recorder.completion.EVERY_TRACK or NEEDED
    embedded: str = "needed"

    @staticmethod
    def of(source: SourceInfo, target: str, config: PipelineConfig, models: dict[str, Path], **extra) -> SessionInfo:
        """From a source's own description (`carpe.sources.SourceInfo`)."""
        return SessionInfo(
            source.description,
            source.fps,
            source.width,
            source.height,
            source.num_frames,
            target,
            config,
            models,
            **extra,
        )

    def metadata(self, part: int, started_at: str) -> dict[str, dict[str, str]]:
        session = {
            "schema_version": str(SCHEMA_VERSION),
            "schema_package": SCHEMA_PACKAGE,
            "carpe_version": __version__,
            "source": self.source,
            "fps": repr(self.fps),
            "width": str(self.width),
            "height": str(self.height),
            "num_frames": "" if self.num_frames is None else str(self.num_frames),
            "target": self.target,
            "part": str(part),
            # Wall-clock time, as data only: no decision reads it (replays are functions of the file).
            "started_at": started_at,
            "embedded": self.embedded,
            "python": platform.python_version(),
            "platform": platform.platform(),
        }
        config = {"json": self.config.to_json()}
        config.update(_flatten(self.config.to_dict()))
        models = dict(self.model_hashes)
        for name, path in self.models.items():
            models[name] = sha256_of(path)
            models[f"{name}.file"] = path.name
        records = {"carpe.session": session, "carpe.config": config, "carpe.models": dict(sorted(models.items()))}
        # the CPU features that select the models' kernels: a replay that re-embeds elsewhere can say it may differ
        records["carpe.cpu"] = cpu_record(cpu_features())
        if self.lineage is not None:
            records["carpe.lineage"] = self.lineage
        return records


def _flatten(values: dict, prefix: str = "") -> dict[str, str]:
    """Dotted keys for the human view of the config (Foxglove and `carpe info` show metadata as a table)."""
    flat: dict[str, str] = {}
    for key, value in values.items():
        if isinstance(value, dict):
            flat.update(_flatten(value, f"{prefix}{key}."))
        else:
            flat[f"{prefix}{key}"] = json.dumps(value)
    return flat


class _UnbufferedFile:
    """A write-only file with no user-space buffer: what the mcap writer hands over reaches the OS at once.

    The mcap writer keeps the chunk being built in memory and writes it whole in one call (its message
    indexes in the next), so the file on disk always ends at a record boundary or inside the one record
    being written.
    """

    def __init__(self, path: Path, overwrite: bool) -> None:
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            self._fd = os.open(path, flags, 0o644)
        except FileExistsError:
            raise RecorderError(f"{path} exists: pass --overwrite to replace it, or choose another name") from None
        except OSError as error:
            raise RecorderError(f"cannot create {path}: {error.strerror}") from None
        self._position = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self._fd, view)
            self._position += written
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        return self._position

    def flush(self) -> None:
        pass

    def close(self) -> None:
        if self._fd >= 0:
            os.close(self._fd)
            self._fd = -1


@dataclass
class RecordingSummary:
    paths: list[Path] = field(default_factory=list)
    frames: int = 0
    dropped: int = 0  # frames the session does not hold, whatever the cause (DroppedFrame messages)
    skipped_by_source: int = 0  # of those, the frames a live source skipped (the pipeline took a newer one)
    messages: int = 0
    bytes: int = 0
    ended: str = ""
    faces_blurred: int | None = None  # in the images this writer encoded (record.blur_faces); None: blurs nothing

    def describe(self) -> str:
        files = ", ".join(str(p) for p in self.paths)
        blurred = f", faces blurred {self.faces_blurred}" if self.faces_blurred is not None else ""
        skipped = f", {self.skipped_by_source} of them skipped by the source" if self.skipped_by_source else ""
        return (
            f"recorded {self.frames} frames ({self.dropped} dropped{skipped}), {self.messages} messages, "
            f"{self.bytes / 1e6:.1f} MB{blurred}: {files}"
        )


class SessionWriter:
    """Writes frames' stage outputs as MCAP messages, one file or numbered parts. Not thread-safe: one writer thread."""

    def __init__(
        self,
        path: str | Path,
        info: SessionInfo,
        overwrite: bool = False,
        started_at: str | None = None,
        face_blur: FaceBlur | None = None,
    ) -> None:
        """`started_at`: the wall-clock start to record; a replay passes its input's, so its output is a
        function of its inputs. `face_blur`: the `record.blur_faces` blur to use (one shared with a live view);
        without one it is built on the first frame whose image this writer encodes (a replay copies the recorded
        images as they are and never builds it)."""
        self.path = Path(path)
        self.info = info
        self.config: RecordConfig = info.config.record
        self.overwrite = overwrite
        self._face_blur = face_blur
        self.splitting = self.config.split_size_mb > 0 or self.config.split_duration_s > 0
        if started_at is None:
            started_at = datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds")
        self.started_at = started_at
        self.summary = RecordingSummary()
        self._metadata_cache: dict[str, dict[str, str]] | None = None
        self._part = -1
        self._file: _UnbufferedFile | None = None
        self._mcap: McapWriter | None = None
        self._channels: dict[str, int] = {}
        self._part_start_ns: int | None = None
        self._last_frame: tuple[int, int] | None = None
        self._last_swap: WeightSwap | None = None
        self._swap_attachments: set[str] = set()
        self._last_result: FrameResult | None = None  # for the closing state snapshot
        self._video: VideoEncoder | None = None  # record.image_format = "h264", built on the first frame
        if not self.path.parent.is_dir():
            raise RecorderError(f"cannot record to {self.path}: folder {self.path.parent} does not exist")
        self._open_part()

    # -- files --------------------------------------------------------------------------------------

    def _open_part(self) -> None:
        self._part += 1
        path = part_path(self.path, self._part, self.splitting)
        self._file = _UnbufferedFile(path, self.overwrite)
        self.summary.paths.append(path)
        self._mcap = McapWriter(
            self._file,
            chunk_size=self.config.chunk_size,
            compression=_COMPRESSION[self.config.compression],
            index_types=IndexType.ALL,
        )
        self._mcap.start(profile=PROFILE, library=f"carpe {__version__}")
        self._channels = {}
        self._part_start_ns = None
        self._index = SessionIndex()  # this part's counts and snapshots (carpe.index, written at its close)
        if self._metadata_cache is None:
            self._metadata_cache = self.info.metadata(0, self.started_at)
        for name, values in self._metadata_cache.items():
            values = dict(values, part=str(self._part)) if name == "carpe.session" else values
            self._mcap.add_metadata(name, values)
        for name, data in self._attachments():
            self._mcap.add_attachment(create_time=0, log_time=0, name=name, media_type=_media_type(name), data=data)
        self._swap_attachments: set[str] = set()
        if self._last_swap is not None:  # a later part holds the weights in force too
            self._add_swap_attachment(self._last_swap, 0)

    def _attachments(self):
        """Files a replay needs and the recording machine had: the gallery always, the weights on request."""
        if self.info.gallery is not None:
            yield f"gallery/{self.info.gallery.name}", self.info.gallery.read_bytes()
        if self.info.attach_models:
            for name, path in sorted(self.info.models.items()):
                yield f"models/{name}/{path.name}", path.read_bytes()

    def _close_part(self, ended: str) -> None:
        assert self._mcap is not None and self._file is not None
        if self._last_result is not None:
            self._write_state(self._last_result, "split" if ended == "split" else "final")
        recording = {
            "frames": str(self.summary.frames),
            "dropped_frames": str(self.summary.dropped),
            "skipped_by_source": str(self.summary.skipped_by_source),
            "backpressure": self.config.backpressure,
            "queue_frames": str(self.config.queue_frames),
            "ended": ended,
            "parts": str(self._part + 1),
        }
        if self.summary.faces_blurred is not None:
            recording.update(blur_faces=self.config.blur_faces, faces_blurred=str(self.summary.faces_blurred))
        self._mcap.add_metadata("carpe.recording", recording)
        self._mcap.add_metadata(INDEX_RECORD, self._index.to_metadata())
        self._mcap.finish()
        self.summary.bytes += self._file.tell()
        self._file.close()
        self._mcap = None

    def _maybe_split(self, stamp_ns: int) -> None:
        if not self.splitting or self._part_start_ns is None:
            return
        assert self._file is not None
        too_big = self.config.split_size_mb > 0 and self._file.tell() >= self.config.split_size_mb * 1e6
        too_long = (
            self.config.split_duration_s > 0 and stamp_ns - self._part_start_ns >= self.config.split_duration_s * 1e9
        )
        if too_big or too_long:
            self._close_part("split")
            self._open_part()

    # -- messages -----------------------------------------------------------------------------------

    def write_message(self, topic: str, message, stamp_ns: int, sequence: int) -> None:
        assert self._mcap is not None
        channel = self._channels.get(topic)
        if channel is None:
            schema = register_schema(self._mcap, type(message))
            channel = self._mcap.register_channel(topic, MessageEncoding.Protobuf, schema)
            self._channels[topic] = channel
        self._mcap.add_message(channel, stamp_ns, message.SerializeToString(), stamp_ns, sequence & 0xFFFFFFFF)
        self.summary.messages += 1

    def _write_state(self, result: FrameResult, reason: str) -> None:
        frame = result.frame
        message = codec.state_to_pb(result.state, result.selected, frame.index, frame.stamp_ns, reason)
        self.write_state(message, frame.stamp_ns)

    def write_state(self, message: pb.ReidState, stamp_ns: int) -> None:
        """A state snapshot (a replay's output writes its range's "resume" one itself), listed in the index."""
        self.write_message(TOPIC_STATE, message, stamp_ns, int(message.frame))
        self._index.add_snapshot(int(message.frame), stamp_ns, message.reason)

    def write_swap(self, swap: WeightSwap, stamp_ns: int) -> None:
        """A weight swap: its weights as an attachment (once per file part) and the swap message."""
        self._add_swap_attachment(swap, stamp_ns)
        self._last_swap = swap
        self.write_message(TOPIC_SWAP, codec.swap_to_pb(swap, stamp_ns), stamp_ns, swap.frame)

    def _add_swap_attachment(self, swap: WeightSwap, stamp_ns: int) -> None:
        assert self._mcap is not None
        name = swap.attachment_name
        if name not in self._swap_attachments:
            self._mcap.add_attachment(
                create_time=0, log_time=stamp_ns, name=name, media_type="application/octet-stream", data=swap.checkpoint
            )
            self._swap_attachments.add(name)

    def write_dropped(self, frame_index: int, stamp_ns: int, cause: str = "recorder") -> None:
        """A frame the session does not hold: the recorder's queue was full, or (cause "source") a live source
        skipped it."""
        self._maybe_split(stamp_ns)
        queue_size = self.config.queue_frames if cause == "recorder" else 0
        message = pb.DroppedFrame(frame=frame_index, stamp_ns=stamp_ns, queue_size=queue_size, cause=cause)
        self.write_message(TOPIC_DROPPED, message, stamp_ns, frame_index)
        self.summary.dropped += 1
        self.summary.skipped_by_source += cause == "source"

    def write_frame(self, result: FrameResult, image=None) -> None:
        """Every message of one frame, all at the frame's source time stamp. `image`: a recorded
        foxglove image or video message to write as it is (a replay's), instead of encoding `result.frame`."""
        frame = result.frame
        stamp, index = frame.stamp_ns, frame.index
        for back, skipped_stamp in enumerate(frame.skipped):
            self.write_dropped(index - len(frame.skipped) + back, skipped_stamp, cause="source")
        self._maybe_split(stamp)
        first_of_part = self._part_start_ns is None
        if first_of_part:
            self._part_start_ns = stamp
        if image is not None:
            self.write_message(_IMAGE_TOPIC_OF[type(image)], image, stamp, index)
        elif self.config.image_format == "h264":
            if self._video is None:
                from recorder.video import video_encoder  # PyAV: loaded only by a writer that encodes video

                self._video = video_encoder(self.config, self.info.fps)
            # a part starts with a keyframe: each file decodes on its own
            message = self._video.encode(self._shown_frame(result), keyframe=first_of_part)
            self.write_message(TOPIC_VIDEO, message, stamp, index)
        elif self.config.image_format == "jpeg":
            shown = self._shown_frame(result)
            self.write_message(TOPIC_IMAGE, foxglove.compressed_image(shown, self.config.jpeg_quality), stamp, index)
        elif self.config.image_format == "raw":
            self.write_message(TOPIC_RAW_IMAGE, foxglove.raw_image(self._shown_frame(result)), stamp, index)
        if result.swap is not None:
            self.write_swap(result.swap, stamp)
        if result.switch is not None:
            self.write_message(TOPIC_SWITCH, codec.switch_to_pb(result.switch, stamp), stamp, index)
        faces = result.faces if result.faces_ran else None
        self.write_message(
            TOPIC_ANNOTATIONS, foxglove.annotations(frame, result.tracks, result.decision, faces), stamp, index
        )
        self.write_message(TOPIC_DETECTIONS, codec.detections_to_pb(result.detections, stamp), stamp, index)
        self.write_message(TOPIC_TRACKS, codec.tracks_to_pb(result.tracks, stamp), stamp, index)
        self.write_message(TOPIC_EMBEDDINGS, codec.embeddings_to_pb(result.embeddings, stamp), stamp, index)
        if faces is not None:
            self.write_message(TOPIC_FACES, codec.faces_to_pb(faces, stamp), stamp, index)
        self.write_message(TOPIC_DECISION, codec.decision_to_pb(result.decision, result.event), stamp, index)
        decision = result.decision
        self._index.add_decision(index, decision.target_id is not None, decision.source, result.event)
        if result.baseline is not None:
            self.write_message(TOPIC_BASELINE, codec.decision_to_pb(result.baseline, ""), stamp, index)
        if result.decision.pose is not None:
            self.write_message(TOPIC_POSE, codec.pose_to_pb(result.decision), stamp, index)
        reason = snapshot_reason(result, first_of_part, self.config.snapshot_every)
        if reason:
            self._write_state(result, reason)
        self._last_result = result
        self.summary.frames += 1

    def _shown_frame(self, result: FrameResult) -> Frame:
        """The frame as it is recorded: its faces blurred as `record.blur_faces` says (a copy: the frame loop's
        image, which the pipeline decided from, is never changed)."""
        if self.config.blur_faces == "none":
            return result.frame
        if self._face_blur is None:
            from recorder.privacy import face_blur

            self._face_blur = face_blur(self.config)
        blurred = self._face_blur.apply(result)
        self.summary.faces_blurred = (self.summary.faces_blurred or 0) + blurred.faces_blurred
        if blurred.image is result.frame.image:
            return result.frame
        return dataclasses.replace(result.frame, image=blurred.image)

    def close(self, ended: str) -> RecordingSummary:
        if self._mcap is not None:
            self._close_part(ended)
        self.summary.ended = ended
        return self.summary

    def abandon(self) -> None:
        """After a write error: close the file as it is (every finished chunk stays recoverable)."""
        if self._file is not None:
            self._file.close()
        self._mcap = None


def snapshot_reason(result: FrameResult, first_of_part: bool, every: int) -> str:
    if first_of_part:
        return "start"
    if result.event in SNAPSHOT_EVENTS:
        return "event"
    if result.swap is not None:
        return "swap"  # the re-identifier was re-calibrated to new weights
    if result.switch is not None:
        return "switch"  # the re-identifier starts afresh on another target
    if result.frame.index % every == 0:
        return "periodic"
    return ""


def _media_type(name: str) -> str:
    return "application/json" if name.endswith(".json") else "application/octet-stream"


# -- the frame loop's side ----------------------------------------------------------------------------

_STOP = object()


class Recorder:
    """Takes each frame's FrameResult from the frame loop and writes it on a background thread.

    `record()` costs the frame loop one queue operation. Errors of the writer thread (a full disk) are
    raised by the next `record()` or by `close()`, as RecorderError.
    """

    def __init__(
        self,
        path: str | Path,
        info: SessionInfo,
        overwrite: bool = False,
        face_blur: FaceBlur | None = None,
        completion: TrackCompletion | None = None,
    ) -> None:
        """`face_blur`: the `record.blur_faces` blur, when one is shared (with a live view of the run); else it is
        built here, so that a missing model fails before the first frame. Its detector is named in the metadata.
        `completion`: embeds, on the writer thread, the tracks a frame's decisions did not need."""
        self.completion = completion
        self.config = info.config.record
        if face_blur is None and self.config.blur_faces != "none":
            from recorder.privacy import face_blur as build_face_blur

            face_blur = build_face_blur(self.config)
        self.face_blur = face_blur  # for other consumers of the run's frames (a live view): one search a frame
        if face_blur is not None:
            info = dataclasses.replace(info, models={**info.models, **face_blur.model_files})
        self.writer = SessionWriter(path, info, overwrite, face_blur=face_blur)
        self._queue: queue.Queue = queue.Queue(maxsize=self.config.queue_frames)
        # frames dropped since the last queued one, (index, stamp, cause) (frame loop only)
        self._dropped: list[tuple[int, int, str]] = []
        self._error: BaseException | None = None
        self._closed = False
        self._thread = threading.Thread(target=self._work, name="carpe-recorder", daemon=True)
        self._thread.start()

    def record(self, result: FrameResult) -> None:
        self._raise_if_failed()
        item = (result, tuple(self._dropped))
        if self.config.backpressure == "block":
            self._queue.put(item)
            return
        try:
            self._queue.put_nowait(item)
            self._dropped.clear()
        except queue.Full:
            frame = result.frame
            first = frame.index - len(frame.skipped)
            self._dropped.extend((first + back, stamp, "source") for back, stamp in enumerate(frame.skipped))
            self._dropped.append((frame.index, frame.stamp_ns, "recorder"))

    def _work(self) -> None:
        while True:
            item = self._queue.get()
            if item is _STOP:
                return
            if self._error is not None:
                continue  # keep draining so that the frame loop never blocks on a dead writer
            result, dropped = item
            try:
                for index, stamp, cause in dropped:
                    self.writer.write_dropped(index, stamp, cause)
                if self.completion is not None:
                    result = self.completion.complete(result)
                self.writer.write_frame(result)
            except BaseException as error:  # reported to the frame loop by record() / close()
                self._error = error
                self.writer.abandon()

    def _raise_if_failed(self) -> None:
        if self._error is not None:
            error = self._error
            paths = ", ".join(str(p) for p in self.writer.summary.paths)
            reason = error.strerror if isinstance(error, OSError) and error.strerror else str(error)
            raise RecorderError(
                f"recording to {paths} failed: {reason}. Every chunk written before the failure can be "
                f"rebuilt into a valid file with `carpe recover {self.writer.summary.paths[-1]} FIXED.mcap`."
            ) from error

    def close(self, ended: str = "end of source") -> RecordingSummary:
        """Write what is queued, the frames dropped since the last written one, the closing metadata and summary."""
        if self._closed:
            return self.writer.summary
        self._closed = True
        self._queue.put(_STOP)
        self._thread.join()
        self._raise_if_failed()
        try:
            for index, stamp, cause in self._dropped:
                self.writer.write_dropped(index, stamp, cause)
            return self.writer.close(ended)
        except OSError as error:
            self._error = error
            self.writer.abandon()
            self._raise_if_failed()
            raise

    def __enter__(self) -> Recorder:
        return self

    def __exit__(self, kind, error, traceback) -> None:
        if kind is None:
            self.close()
        elif not self._closed:
            # The run failed: keep what was recorded, and say in the file how it ended.
            try:
                self.close(f"error: {kind.__name__}")
            except RecorderError:
                if error is None or isinstance(error, RecorderError):
                    raise


def recorder_factory(
    path: str | Path,
    target_text: str,
    overwrite: bool = False,
    attach_models: bool = False,
    face_blurs: Callable[[RecordConfig], FaceBlur | None] | None = None,
):
    """What `carpe run --record` hands `run_pipeline`: checks the path now (before the models load), and
    builds the Recorder from the pipeline, its source and config once they exist. `face_blurs`: how the
    `record.blur_faces` blur is built (`recorder.privacy.one_face_blur()` shares one with a live view); by default
    the Recorder builds its own."""
    path = Path(path)
    if path.exists() and not overwrite:
        raise RecorderError(f"{path} exists: pass --overwrite to replace it, or choose another name")
    if not path.parent.is_dir():
        raise RecorderError(f"cannot record to {path}: folder {path.parent} does not exist")

    def build(pipeline, info: SourceInfo, config: PipelineConfig) -> Recorder:
        session = SessionInfo.of(
            info,
            target_text,
            config,
            pipeline.model_files(),
            gallery=Path(config.faces.gallery) if pipeline.face_recognizer is not None else None,
            attach_models=attach_models,
        )
        blur = face_blurs(config.record) if face_blurs is not None else None
        completion = TrackCompletion(pipeline) if completes(config) else None
        if completion is not None or config.reid.embed_others_every == 0:
            session = dataclasses.replace(session, embedded=EVERY_TRACK)
        return Recorder(path, session, overwrite=overwrite, face_blur=blur, completion=completion)

    return build
