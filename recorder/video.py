"""The camera channel as H.264 video (`record.image_format = "h264"`), and the one reader of every kind of image.

Written as `foxglove.CompressedVideo`, format "h264": Annex B, one message per frame, no B-frames (each message
decodes to its own frame), SPS and PPS with every keyframe (IDR), so that Foxglove can start at any keyframe.
Keyframes come at every frame index that is a multiple of `record.keyframe_every` (and at the first frame of each
file part), so that a range replay or a damaged chunk costs at most that many frames of decoding.

Each message also carries a small SEI NAL (user data unregistered, which decoders ignore) naming the frame index of
its keyframe and of the frame it was encoded after: a reader can then find where to start decoding a frame in the
middle, and tell a frame whose references were lost (after a chunk `carpe recover` dropped) from one it can decode.
H.264 itself does not say so: a decoder fed a frame after a gap silently returns garbage.

`ImageReader` reads the images of a session whatever their format: JPEG and raw frames one by one, video in order
with one decoder, and a frame out of order from the keyframe before it.
"""

from __future__ import annotations

from collections.abc import Callable
from fractions import Fraction

import av
import cv2
import numpy as np
from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo

from carpe.types import Frame
from recorder.format import TOPIC_VIDEO
from recorder.foxglove import FRAME_ID, timestamp
from recorder.session import Session, SessionError, decode_image

FORMAT = "h264"
# libx264's cheapest preset that meets the size budget at PETS (README, "Recording sessions"); zerolatency: no
# B-frames, no lookahead, one packet out per frame in.
PRESET = "superfast"
THREADS = 1  # the writer thread shares 2 cores with the pipeline: a second encoder thread bought no wall time

# SEI user_data_unregistered (payload type 5): this UUID, then ASCII "carpe KEYFRAME PREVIOUS". No zero byte in it,
# so it needs no emulation prevention.
_LINK_UUID = bytes.fromhex("6361727065a1b2c3d4e5f6a7b8c9dafe")
_START = b"\x00\x00\x01"
_NAL_IDR, _NAL_SPS = 5, 7


def _nal_types(data: bytes) -> list[tuple[int, int]]:
    """(start offset, NAL type) of each NAL unit up to and including the first slice (VCL NAL, types 1-5)."""
    found = []
    position = data.find(_START)
    while position >= 0:
        nal_type = data[position + 3] & 0x1F if position + 3 < len(data) else 0
        start = position - 1 if position > 0 and data[position - 1] == 0 else position
        found.append((start, nal_type))
        if 1 <= nal_type <= 5:
            break
        position = data.find(_START, position + 3)
    return found


def is_keyframe(data: bytes) -> bool:
    """An IDR frame: decodable on its own (carpe's carry their SPS and PPS)."""
    return any(nal_type == _NAL_IDR for _, nal_type in _nal_types(data))


def video_link(data: bytes) -> tuple[int, int] | None:
    """(keyframe index, previous index) of a carpe video message (previous -1 for a keyframe), or None for video
    carpe did not write."""
    at = data.find(_LINK_UUID)
    if at < 0:
        return None
    end = data.find(b"\x80", at)
    words = bytes(data[at + len(_LINK_UUID) : end]).split()
    if len(words) != 3 or words[0] != b"carpe":
        return None
    return int(words[1]), int(words[2])


def _with_link(data: bytes, keyframe: int, previous: int) -> bytes:
    payload = _LINK_UUID + f"carpe {keyframe} {previous}".encode()
    sei = b"\x00\x00\x00\x01\x06\x05" + bytes([len(payload)]) + payload + b"\x80"
    slice_start = _nal_types(data)[-1][0]  # after SPS, PPS and x264's own SEI: an SEI precedes the slice
    return data[:slice_start] + sei + data[slice_start:]


class VideoEncoder:
    """BGR frames -> CompressedVideo messages through PyAV's libx264 (one instance per output stream)."""

    def __init__(self, fps: float, keyframe_every: int, crf: int) -> None:
        self.fps, self.keyframe_every, self.crf = fps, keyframe_every, crf
        self._context: av.VideoCodecContext | None = None
        self._size: tuple[int, int] = (0, 0)
        self._last: int | None = None  # frame index last encoded
        self._keyframe = -1  # frame index of the last keyframe
        self._count = 0

    def _open(self, width: int, height: int) -> av.VideoCodecContext:
        context = av.CodecContext.create("libx264", "w")
        # 4:2:0 needs even sizes: an odd one is padded here and cropped by the reader (the session has the size)
        context.width, context.height = width + width % 2, height + height % 2
        context.pix_fmt = "yuv420p"
        rate = Fraction(self.fps).limit_denominator(1001) if self.fps > 0 else Fraction(10)
        context.framerate, context.time_base = rate, 1 / rate
        context.gop_size = self.keyframe_every
        context.max_b_frames = 0
        context.thread_count = THREADS
        context.options = {
            "preset": PRESET,
            "tune": "zerolatency",
            "crf": str(self.crf),
            "forced-idr": "1",  # a forced keyframe is an IDR (random access), not just an I-frame
            "x264-params": "scenecut=0",  # keyframes where we put them: predictable sizes and seek points
        }
        context.open()
        self._size = (width, height)
        return context

    def encode(self, frame: Frame, keyframe: bool = False) -> CompressedVideo:
        """Frame -> its message; `keyframe` forces one (a new file part). Frames come in index order."""
        height, width = frame.image.shape[:2]
        if self._context is None:
            self._context = self._open(width, height)
        elif (width, height) != self._size:
            raise ValueError(f"frame {frame.index} is {width} x {height}, the video {self._size[0]} x {self._size[1]}")
        image = frame.image
        if width % 2 or height % 2:
            image = cv2.copyMakeBorder(image, 0, height % 2, 0, width % 2, cv2.BORDER_REPLICATE)
        # OpenCV's BT.601 limited-range I420 (what decoders assume for an unlabelled stream), faster than swscale
        picture = av.VideoFrame.from_ndarray(cv2.cvtColor(image, cv2.COLOR_BGR2YUV_I420), format="yuv420p")
        picture.pts = self._count
        self._count += 1
        block = frame.index // self.keyframe_every
        if keyframe or self._last is None or block != self._last // self.keyframe_every:
            picture.pict_type = av.video.frame.PictureType.I
        packets = self._context.encode(picture)
        if len(packets) != 1:  # zerolatency without B-frames: one packet per frame, at once
            raise RuntimeError(f"frame {frame.index}: the encoder gave {len(packets)} packets for one frame")
        data = bytes(packets[0])
        previous = -1
        if is_keyframe(data):
            self._keyframe = frame.index
        else:
            previous = self._last if self._last is not None else -1
        self._last = frame.index
        data = _with_link(data, self._keyframe, previous)
        return CompressedVideo(timestamp=timestamp(frame.stamp_ns), frame_id=FRAME_ID, data=data, format=FORMAT)

    def close(self) -> None:
        self._context = None


def video_encoder(config, fps: float) -> VideoEncoder:
    """The encoder `record.keyframe_every` and `record.video_crf` describe (`config`: a RecordConfig)."""
    return VideoEncoder(fps, config.keyframe_every, config.video_crf)


class VideoDecoder:
    """CompressedVideo messages in stream order -> BGR images; None for a frame whose references it has not seen."""

    def __init__(self, width: int, height: int) -> None:
        self.width, self.height = width, height
        self._context = None
        self.last: int | None = None  # index of the last frame decoded

    def follows(self, index: int, data: bytes) -> bool:
        """Whether the frame decodes after what this decoder has seen (a keyframe always does)."""
        link = video_link(data)
        if link is None:  # not carpe's: trust the stream order
            return is_keyframe(data) or self.last is not None
        keyframe, previous = link
        return keyframe == index or (self.last is not None and previous == self.last)

    def decode(self, index: int, data: bytes) -> np.ndarray | None:
        if not self.follows(index, data):
            self.last, self._context = None, None  # the chain is broken until the next keyframe
            return None
        if self._context is None:
            self._context = av.CodecContext.create("h264", "r")
            self._context.thread_count = 1  # frame threads would hold frames back
        try:
            pictures = self._context.decode(av.Packet(data))
        except av.error.FFmpegError as error:
            raise SessionError(f"frame {index}: the recorded video does not decode ({error})") from None
        if len(pictures) != 1:
            raise SessionError(f"frame {index}: the recorded video gave {len(pictures)} pictures for one message")
        self.last = index
        yuv = pictures[0].to_ndarray(format="yuv420p")
        return cv2.cvtColor(yuv, cv2.COLOR_YUV2BGR_I420)[: self.height, : self.width]


class ImageReader:
    """The images of one session, whatever their format: `image(index, stamp_ns, message)` for each frame wanted.

    JPEG and raw images decode on their own. Video decodes in order with one decoder; a frame that does not follow
    the last one decoded (a range's first frame, a thumbnail, a crop) is decoded from its keyframe, whose messages
    are read from the file around the frame's time. None: the frame cannot be decoded, its references were lost
    (a recovered file, until the next keyframe)."""

    def __init__(self, session: Session, topic: str | None = None) -> None:
        self.session = session
        self.topic = topic if topic is not None else session.image_topic()
        self.video = self.topic == TOPIC_VIDEO
        info = session.session
        self._decoder = VideoDecoder(int(info["width"]), int(info["height"]))
        self._period_ns = 1e9 / session.fps if session.fps > 0 else 1e8
        self._last: tuple[int, np.ndarray | None] | None = None

    @property
    def lossy(self) -> bool:
        return self.topic == TOPIC_VIDEO or self.topic is not None and self.topic.endswith("/compressed")

    def image(self, index: int, stamp_ns: int, message) -> np.ndarray | None:
        if not self.video:
            return decode_image(message)
        if self._last is not None and self._last[0] == index:
            return self._last[1]
        data = message.data
        if not self._decoder.follows(index, data):
            link = video_link(data)
            if link is None or not self._preroll(link[0], index, stamp_ns):
                self._decoder.last = None
        image = self._decoder.decode(index, data)
        self._last = (index, image)
        return image

    def _preroll(self, keyframe: int, index: int, stamp_ns: int) -> bool:
        """Decode the frames from `keyframe` up to `index` (excluded); False when one of them is missing."""
        chain = self._messages(keyframe, index, stamp_ns)
        if not chain or chain[0][0] != keyframe:
            return False
        self._decoder.last = None
        for at, data in chain:
            if self._decoder.decode(at, data) is None:
                return False
        return True

    def _messages(self, keyframe: int, index: int, stamp_ns: int) -> list[tuple[int, bytes]]:
        """The video messages of frames keyframe..index-1, read from a little before the keyframe's estimated time
        (further back while that misses it: a chunk-level seek, see `Session.raw_messages`)."""
        span = (index - keyframe + 1) * self._period_ns
        while True:
            since = int(stamp_ns - 2 * span)
            if since <= self.session.statistics.message_start_time:
                since = None
            chain: list[tuple[int, bytes]] = []
            late = False
            messages = self.session.raw_messages([self.topic], since_ns=since, undecoded=[self.topic])
            for _, sequence, _, raw in messages:
                if sequence < keyframe:
                    continue
                if sequence >= index:
                    break
                if not chain and sequence != keyframe:
                    late = True
                    break
                chain.append((sequence, CompressedVideo.FromString(raw).data))
            messages.close()
            if not late or since is None:
                return chain
            span *= 4


def copier(config, fps: float) -> Callable[[Frame, CompressedVideo, Callable[[], np.ndarray | None]], CompressedVideo]:
    """What a replay writes for each recorded video message: the message itself while the output's messages form an
    unbroken chain from a keyframe, else (a range that starts between keyframes, a frame left out) the frame
    re-encoded from its decoded pixels, until the next recorded keyframe: the output starts with a decodable frame.
    A frame that cannot be decoded either (after lost data) is copied as it was recorded."""
    encoder = video_encoder(config, fps)
    state = {"last": None, "encoding": False}

    def message(frame: Frame, recorded: CompressedVideo, pixels: Callable[[], np.ndarray | None]) -> CompressedVideo:
        link = video_link(recorded.data)
        keyframe = link is not None and link[0] == frame.index
        chained = link is not None and not state["encoding"] and link[1] == state["last"] and state["last"] is not None
        if keyframe or chained or link is None:
            state["last"], state["encoding"] = frame.index, False
            return recorded
        image = pixels()
        if image is None:
            state["last"] = None
            return recorded
        fresh = encoder.encode(Frame(frame.index, frame.stamp_ns, image), keyframe=not state["encoding"])
        state["last"], state["encoding"] = None, True
        return fresh

    return message
