"""The video side of LeRobot datasets, through PyAV (which bundles its own FFmpeg): which encoders an export can use,
an MP4 encoded frame by frame as lerobot encodes one (`VideoEncoder`, and what lerobot records of it in
meta/info.json and the episodes' metadata), and an episode's camera frames decoded at the dataset's timestamps, one
frame at a time.

- Encoding is lerobot 0.4.4's streaming encoder's (video_utils._CameraEncoderThread, as LeRobotDataset.create starts
  it): the same PyAV calls with the same options, so the same encoder gives the same pixels (tests/test_lerobot.py
  compares them with lerobot's own). lerobot itself is not imported: importing it imports torch.

- Decoding is PyAV's and not torchcodec's (LeRobot's own reader): torchcodec loads the system's FFmpeg libraries,
  so its pixels would depend on which FFmpeg a machine has, and it cannot decode at all where there is none. PyAV's
  FFmpeg is in its pinned wheel: the same frames on every machine, so a run on a dataset is reproducible anywhere.
- Frame i is the frame LeRobot's loader gives for row i: the one whose presentation time is the episode's
  `from_timestamp` in the video file plus the row's `timestamp`, within the dataset's tolerance (LeRobot raises
  when there is none; so does this, naming the file and the time).
- Frames are decoded in order from the keyframe before the episode's first one, and each is converted and handed
  on before the next is decoded: memory does not grow with the video's length.
"""

from __future__ import annotations

import os
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from fractions import Fraction
from pathlib import Path
from typing import Any

import av
import numpy as np

from carpe.errors import EnvironmentProblem
from carpe.sources import SourceError

# The software encoders lerobot's export accepts by name (lerobot.datasets.video_utils.VALID_VIDEO_CODECS, less
# the hardware ones): libsvtav1 (AV1, lerobot's default and its community's usual), h264 and hevc (libx264 / x265).
EXPORT_CODECS = ("libsvtav1", "h264", "hevc")
DEFAULT_EXPORT_CODEC = "libsvtav1"
# lerobot 0.4.4's encoder settings: LeRobotDataset.create's StreamingVideoEncoder(pix_fmt="yuv420p", g=2, crf=30,
# preset=None), and video_utils._get_codec_options' preset 12 for libsvtav1 when none is given.
LEROBOT_PIX_FMT = "yuv420p"
LEROBOT_GOP = 2
LEROBOT_CRF = 30
LEROBOT_SVTAV1_PRESET = 12


class VideoCodecUnavailable(EnvironmentProblem):
    """PyAV's FFmpeg has no encoder (export) or decoder (source) for a video's codec."""


@dataclass(frozen=True)
class EpisodeVideo:
    """Where one episode's frames of one camera are: a video file (several episodes may share it) and the episode's
    start in it, in seconds (LeRobot's `videos/<key>/from_timestamp`), and the codec its meta/info.json declares
    (`video.codec`; for messages only, the file says what it is)."""

    path: Path
    from_timestamp: float
    declared_codec: str | None = None


def check_encoder(codec: str) -> None:
    """Raise VideoCodecUnavailable unless PyAV's FFmpeg can encode with `codec`."""
    try:
        av.codec.Codec(codec, "w")
    except (av.error.FFmpegError, ValueError):  # PyAV: UnknownCodecError, a ValueError
        raise VideoCodecUnavailable(
            f"video codec {codec!r}: PyAV {av.__version__}'s FFmpeg has no such encoder; choose one of "
            f"{', '.join(name for name in EXPORT_CODECS if _has_encoder(name)) or 'none'}"
        ) from None


def _has_encoder(codec: str) -> bool:
    try:
        av.codec.Codec(codec, "w")
    except (av.error.FFmpegError, ValueError):
        return False
    return True


def lerobot_codec_options(vcodec: str, encoder_threads: int | None) -> dict[str, str]:
    """The encoder options lerobot 0.4.4 gives `vcodec` (video_utils._get_codec_options, then the encoder thread's
    thread count: SVT-AV1's `lp`, the others' `threads`), for the software encoders of EXPORT_CODECS."""
    options = {"g": str(LEROBOT_GOP), "crf": str(LEROBOT_CRF)}
    if vcodec == "libsvtav1":
        options["preset"] = str(LEROBOT_SVTAV1_PRESET)
    if encoder_threads is not None:
        if vcodec == "libsvtav1":
            options["svtav1-params"] = f"lp={encoder_threads}"
        else:
            options["threads"] = str(encoder_threads)
    return options


class VideoEncoder:
    """An MP4 of one video stream written one H x W x 3 uint8 RGB frame at a time, as lerobot 0.4.4's streaming
    encoder writes an episode's: frame i at pts i in a 1/fps time base, lerobot's options (lerobot_codec_options),
    yuv420p. Only the encoder's own frames wait in memory. `close` flushes the encoder and finishes the file;
    `abort` drops it after an error."""

    def __init__(self, path: Path, fps: int, vcodec: str, width: int, height: int, encoder_threads: int | None):
        check_encoder(vcodec)
        if vcodec == "libsvtav1":
            os.environ.setdefault("SVT_LOG", "1")  # SVT-AV1 prints its whole configuration to stderr; errors only
        self.path, self.frames = Path(path), 0
        self._time_base = Fraction(1, fps)
        self._container = av.open(str(self.path), "w")
        try:
            stream = self._container.add_stream(vcodec, fps, options=lerobot_codec_options(vcodec, encoder_threads))
            stream.pix_fmt = LEROBOT_PIX_FMT
            stream.width, stream.height = width, height
            stream.time_base = self._time_base
        except BaseException:
            self._container.close()
            raise
        self._stream = stream

    def encode(self, rgb: np.ndarray) -> None:
        # lerobot goes through PIL (VideoFrame.from_image), which hands PyAV the same rgb24 bytes
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24")
        frame.pts, frame.time_base = self.frames, self._time_base
        self._container.mux(self._stream.encode(frame))
        self.frames += 1

    def close(self) -> None:
        self._container.mux(self._stream.encode())  # the frames the encoder still holds
        self._container.close()

    def abort(self) -> None:
        try:
            self._container.close()
        except av.error.FFmpegError:
            pass


def lerobot_video_info(path: Path) -> dict[str, Any]:
    """What lerobot 0.4.4 records of a video file in meta/info.json, the feature's "info" (video_utils.get_video_info
    of a file without audio), in its key order."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if container.streams.audio:
            raise ValueError(f"{path} has an audio stream: not a video this export writes")
        return {
            "video.height": stream.height,
            "video.width": stream.width,
            "video.codec": stream.codec.canonical_name,
            "video.pix_fmt": stream.pix_fmt,
            "video.is_depth_map": False,
            "video.fps": int(stream.base_rate),
            "video.channels": _pixel_channels(stream.pix_fmt),
            "has_audio": False,
        }


def _pixel_channels(pix_fmt: str) -> int:
    """video_utils.get_video_pixel_channels."""
    if "gray" in pix_fmt or "depth" in pix_fmt or "monochrome" in pix_fmt:
        return 1
    if "rgba" in pix_fmt or "yuva" in pix_fmt:
        return 4
    if "rgb" in pix_fmt or "yuv" in pix_fmt:
        return 3
    raise ValueError(f"unknown pixel format {pix_fmt!r}")


def video_duration_s(path: Path) -> float:
    """A video's duration in seconds as lerobot 0.4.4 reads it for an episode's `to_timestamp`
    (video_utils.get_video_duration_in_s): the stream's, else the container's."""
    with av.open(str(path)) as container:
        stream = container.streams.video[0]
        if stream.duration is not None:
            return float(stream.duration * stream.time_base)
        return float(container.duration / av.time_base)


def count_frames(path: Path) -> int:
    """The number of frames a video file's (first) video stream declares (an MP4's sample table)."""
    with av.open(str(path)) as container:
        return int(container.streams.video[0].frames)


def decode_frames_at(
    video: EpisodeVideo, timestamps: Sequence[float], tolerance_s: float, where: str
) -> Iterator[np.ndarray]:
    """The frames at `timestamps` (seconds from the episode's start, ascending as a dataset's are; a step back seeks
    again) as H x W x 3 uint8 BGR, one at a time. `where` names the dataset and camera in errors.

    Raises SourceError for a missing, unreadable or damaged video file, and for a time with no frame within
    `tolerance_s`; VideoCodecUnavailable when PyAV's FFmpeg cannot decode the video's codec."""
    if not timestamps:
        return
    path = video.path
    try:
        container = av.open(str(path))
    except FileNotFoundError:
        raise SourceError(f"{where}: video {path} is missing") from None
    except av.error.FFmpegError as error:
        raise SourceError(
            f"{where}: cannot open video {path} ({_reason(error)}): truncated, damaged or not a video"
        ) from None
    try:
        if not container.streams.video:
            raise SourceError(f"{where}: video {path} has no video stream")
        stream = container.streams.video[0]
        _check_decoder(stream, video, where)
        stream.thread_type = "AUTO"  # speed only: a decoder's output does not depend on its thread count
        decoded: Iterator[av.VideoFrame] | None = None
        frame: av.VideoFrame | None = None
        for offset in timestamps:
            wanted = video.from_timestamp + float(offset)
            if decoded is None or (frame is not None and _time(frame) > wanted + tolerance_s):
                decoded, frame = _decode_from(container, stream, wanted, tolerance_s), None
            while frame is None or _time(frame) < wanted - tolerance_s:
                try:
                    frame = next(decoded, None)
                except av.error.FFmpegError as error:
                    raise SourceError(
                        f"{where}: video {path} is damaged before its frame at {wanted:.4f} s ({_reason(error)})"
                    ) from None
                if frame is None:
                    raise SourceError(
                        f"{where}: video {path} ends before {wanted:.4f} s: truncated or damaged, "
                        "or the dataset's timestamps are not this video's"
                    )
            if abs(_time(frame) - wanted) >= tolerance_s:
                raise SourceError(
                    f"{where}: video {path} has no frame at {wanted:.4f} s (the nearest is at {_time(frame):.4f} s, "
                    f"tolerance {tolerance_s} s): a damaged video, or timestamps that are not this video's"
                )
            try:
                yield frame.to_ndarray(format="bgr24")
            except av.error.FFmpegError as error:
                raise SourceError(f"{where}: video {path}: frame at {wanted:.4f} s: {_reason(error)}") from None
    finally:
        container.close()


def _decode_from(
    container: av.container.InputContainer, stream: av.VideoStream, at: float, tolerance_s: float
) -> Iterator[av.VideoFrame]:
    """The stream's frames (with a presentation time) in order from the keyframe at or before `at` seconds."""
    if at > tolerance_s:
        container.seek(int((at - tolerance_s) / stream.time_base), stream=stream, backward=True)
    for packet in container.demux(stream):
        for frame in packet.decode():
            if frame.pts is not None:  # none in a valid stream; such a frame cannot be placed in time
                yield frame


def _check_decoder(stream: av.VideoStream, video: EpisodeVideo, where: str) -> None:
    """PyAV opens a stream whose codec its FFmpeg does not know, or knows without a decoder, with no codec context."""
    if stream.codec_context is None:
        declared = f" (meta/info.json says {video.declared_codec})" if video.declared_codec else ""
        raise VideoCodecUnavailable(
            f"{where}: video {video.path} is in a codec{declared} that PyAV {av.__version__}'s FFmpeg cannot decode"
        )


def _time(frame: av.VideoFrame) -> float:
    return float(frame.pts * frame.time_base)


def _reason(error: av.error.FFmpegError) -> str:
    return getattr(error, "strerror", None) or str(error)
