"""ROS 2 bags: PETS frames survive a round trip through a rosbag2 MCAP file; broken bags give a SourceError."""

from __future__ import annotations

from itertools import islice
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from mcap.reader import make_reader
from mcap.writer import IndexType
from mcap.writer import Writer as McapWriter
from mcap_ros2.writer import Writer

from carpe.sources import SourceError, VideoSource
from carpe.types import Frame
from recorder.ros2 import COMPRESSED_IMAGE_MSGDEF, COMPRESSED_IMAGE_TYPE, IMAGE_MSGDEF, IMAGE_TYPE, Ros2BagSource
from tests.bags import write_image_bag
from tests.conftest import PETS_VIDEO, needs_pets

NUM_FRAMES = 40


@pytest.fixture(scope="module")
def video_frames() -> list[Frame]:
    return list(islice(VideoSource(PETS_VIDEO), NUM_FRAMES))


@pytest.fixture(scope="module")
def raw_bag(video_frames, tmp_path_factory) -> Path:
    path = tmp_path_factory.mktemp("bags") / "raw.mcap"
    assert write_image_bag(path, video_frames) == NUM_FRAMES
    return path


def _header(stamp_ns: int) -> dict[str, Any]:
    return {"stamp": {"sec": stamp_ns // 10**9, "nanosec": stamp_ns % 10**9}, "frame_id": "camera"}


def _image(stamp_ns: int, pixels: np.ndarray, encoding: str, padding: int = 0) -> dict[str, Any]:
    """A sensor_msgs/Image dict with each row padded by `padding` bytes (as some drivers do)."""
    height, width = pixels.shape[:2]
    rows = pixels.reshape(height, -1)
    padded = np.concatenate([rows, np.full((height, padding), 7, np.uint8)], axis=1)
    return {
        "header": _header(stamp_ns),
        "height": height,
        "width": width,
        "encoding": encoding,
        "is_bigendian": 0,
        "step": padded.shape[1],
        "data": padded.tobytes(),
    }


def _write(path: Path, messages: list[tuple[str, str, dict[str, Any], int]]) -> Path:
    """A bag from (topic, type, message, log_time) tuples, written with mcap_ros2 directly."""
    definitions = {IMAGE_TYPE: IMAGE_MSGDEF, COMPRESSED_IMAGE_TYPE: COMPRESSED_IMAGE_MSGDEF}
    with open(path, "wb") as stream, Writer(stream) as writer:
        schemas: dict[str, Any] = {}
        for topic, kind, message, log_time in messages:
            if kind not in schemas:
                schemas[kind] = writer.register_msgdef(kind, definitions[kind])
            writer.write_message(topic, schemas[kind], message, log_time=log_time)
    return path


def _small_frames(count: int) -> list[Frame]:
    """Synthetic 10 fps frames for the error cases, which do not need real pixels."""
    ramp = np.tile(np.arange(32, dtype=np.uint8)[None, :, None], (24, 1, 3))
    return [Frame(index=i, stamp_ns=round(i * 1e9 / 10), image=ramp + i) for i in range(count)]


@needs_pets
def test_raw_bag_round_trips_pets_frames(video_frames, raw_bag):
    video = VideoSource(PETS_VIDEO)
    source = Ros2BagSource(raw_bag)
    assert source.info.fps == video.fps == 10.0
    assert source.info.num_frames == NUM_FRAMES
    assert (source.info.width, source.info.height) == (video.info.width, video.info.height) == (768, 576)
    assert source.info.description == "ros2:raw.mcap:/camera/image_raw"
    for _ in range(2):  # the file is opened per iteration: a source can be read twice
        frames = list(source)
        assert len(frames) == NUM_FRAMES
        for original, read in zip(video_frames, frames, strict=True):
            assert (read.index, read.stamp_ns) == (original.index, original.stamp_ns)
            assert read.image.dtype == np.uint8 and np.array_equal(read.image, original.image)


@needs_pets
def test_compressed_bag_is_close(video_frames, tmp_path):
    path = tmp_path / "jpeg.mcap"
    assert write_image_bag(path, video_frames, topic="/camera/image_raw/compressed", compressed=True) == NUM_FRAMES
    source = Ros2BagSource(path)
    assert (source.info.fps, source.info.num_frames, source.info.width, source.info.height) == (10.0, 40, 768, 576)
    frames = list(source)
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in video_frames]
    for original, read in zip(video_frames, frames, strict=True):
        assert read.image.shape == original.image.shape
        assert np.abs(read.image.astype(np.int16) - original.image).mean() < 3


@needs_pets
@pytest.mark.parametrize("encoding", ["rgb8", "mono8", "bgra8", "rgba8"])
@pytest.mark.parametrize("padding", [0, 5])
def test_image_encodings_decode_to_bgr(video_frames, tmp_path, encoding, padding):
    bgr = np.ascontiguousarray(video_frames[0].image[200:260, 300:380])  # a crop with people in it
    pixels, expected = {
        "rgb8": (bgr[..., ::-1], bgr),
        "mono8": (cv2.cvtColor(bgr, cv2.COLOR_BGR2GRAY), None),
        "bgra8": (cv2.cvtColor(bgr, cv2.COLOR_BGR2BGRA), bgr),
        "rgba8": (cv2.cvtColor(bgr, cv2.COLOR_BGR2RGBA), bgr),
    }[encoding]
    if expected is None:  # mono: each gray level on all three channels
        expected = np.repeat(pixels[..., None], 3, axis=2)
    stamps = [1_700_000_000_000_000_000, 1_700_000_000_200_000_000]  # header stamps 0.2 s apart
    messages = [("/cam", IMAGE_TYPE, _image(stamp, pixels, encoding, padding), 5 + i) for i, stamp in enumerate(stamps)]
    source = Ros2BagSource(_write(tmp_path / "enc.mcap", messages))
    assert source.info.fps == 5.0 and (source.info.width, source.info.height) == (80, 60)
    frames = list(source)
    assert [f.stamp_ns for f in frames] == stamps  # header stamps, not the log times
    assert all(np.array_equal(f.image, expected) for f in frames)


def test_zero_header_stamp_falls_back_to_log_time(tmp_path):
    pixels = _small_frames(1)[0].image
    messages = [("/cam", IMAGE_TYPE, _image(0, pixels, "bgr8"), 1000 + i * 50_000_000) for i in range(3)]
    source = Ros2BagSource(_write(tmp_path / "zero.mcap", messages))
    assert [f.stamp_ns for f in source] == [1000, 50_001_000, 100_001_000]
    assert source.info.fps == 20.0


def test_unsupported_encoding(tmp_path):
    depth = np.zeros((4, 6, 2), np.uint8)  # 16UC1 bytes
    path = _write(tmp_path / "depth.mcap", [("/depth", IMAGE_TYPE, _image(1, depth, "16UC1"), 1)])
    with pytest.raises(SourceError, match=r"unsupported image encoding '16UC1'.*bgr8, rgb8, mono8, bgra8, rgba8"):
        Ros2BagSource(path, fps=10)


def test_undecodable_compressed_frame_names_its_index(tmp_path):
    _, jpeg = cv2.imencode(".jpg", _small_frames(1)[0].image)
    good = {"header": _header(10), "format": "jpeg", "data": jpeg.tobytes()}
    bad = {"header": _header(20), "format": "jpeg", "data": b"not a jpeg at all"}
    path = _write(
        tmp_path / "bad.mcap", [("/c", COMPRESSED_IMAGE_TYPE, good, 10), ("/c", COMPRESSED_IMAGE_TYPE, bad, 20)]
    )
    source = Ros2BagSource(path)
    with pytest.raises(SourceError, match=r"frame 1: cannot decode CompressedImage"):
        list(source)


def test_two_image_topics_need_a_topic(tmp_path):
    path = tmp_path / "two.mcap"
    pixels = _small_frames(1)[0].image
    _, jpeg = cv2.imencode(".jpg", pixels)
    compressed = {"header": _header(1), "format": "jpeg", "data": jpeg.tobytes()}
    _write(
        path,
        [
            ("/left/image_raw", IMAGE_TYPE, _image(1, pixels, "bgr8"), 1),
            ("/right/image_raw/compressed", COMPRESSED_IMAGE_TYPE, compressed, 1),
        ],
    )
    with pytest.raises(SourceError) as error:
        Ros2BagSource(path, fps=10)
    message = str(error.value)
    assert "2 image topics" in message
    assert f"/left/image_raw ({IMAGE_TYPE})" in message
    assert f"/right/image_raw/compressed ({COMPRESSED_IMAGE_TYPE})" in message
    chosen = Ros2BagSource(path, topic="/right/image_raw/compressed", fps=10)
    assert chosen.info.description == "ros2:two.mcap:/right/image_raw/compressed" and chosen.info.num_frames == 1

    with pytest.raises(SourceError, match=r"no image topic '/front'.*/left/image_raw.*/right/image_raw/compressed"):
        Ros2BagSource(path, topic="/front", fps=10)


def test_fps_needs_two_frames_or_an_explicit_rate(tmp_path):
    path = tmp_path / "one.mcap"
    write_image_bag(path, _small_frames(1))
    with pytest.raises(SourceError, match="pass fps"):
        Ros2BagSource(path)
    assert Ros2BagSource(path, fps=15).info.fps == 15.0


def test_fps_from_median_stamp_step(tmp_path):
    frames = _small_frames(12)
    del frames[5]  # a dropped frame does not move the median
    path = tmp_path / "dropped.mcap"
    write_image_bag(path, frames)
    source = Ros2BagSource(path)
    assert source.info.fps == 10.0 and source.info.num_frames == 11
    assert [f.index for f in source] == list(range(11))


def test_not_a_bag(tmp_path):
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes())
    with pytest.raises(SourceError, match="not an MCAP file"):
        Ros2BagSource(garbage)
    empty = tmp_path / "empty.mcap"
    empty.write_bytes(b"")
    with pytest.raises(SourceError, match="not an MCAP file"):
        Ros2BagSource(empty)
    with pytest.raises(SourceError, match="not found"):
        Ros2BagSource(tmp_path / "missing.mcap")


@needs_pets
def test_truncated_and_corrupt_bags(raw_bag, tmp_path):
    data = raw_bag.read_bytes()
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match="truncated"):
        Ros2BagSource(truncated)
    # Same length, both magics intact, but a chunk overwritten: mcap fails inside; we still say which file.
    corrupt = bytearray(data)
    corrupt[len(data) // 3 : len(data) // 3 + 4096] = bytes(4096)
    path = tmp_path / "corrupt.mcap"
    path.write_bytes(bytes(corrupt))
    with pytest.raises(SourceError, match="corrupt.mcap"):
        list(Ros2BagSource(path))


def test_bag_without_summary_or_image_topics(tmp_path):
    source_bag = tmp_path / "source.mcap"
    write_image_bag(source_bag, _small_frames(2))
    with open(source_bag, "rb") as stream:
        reader = make_reader(stream)
        schema, channel, message = next(reader.iter_messages())
    # Everything the summary section holds switched off, as a recorder that died before writing it would leave.
    bare = tmp_path / "bare.mcap"
    with open(bare, "wb") as stream:
        writer = McapWriter(
            stream,
            index_types=IndexType.NONE,
            repeat_channels=False,
            repeat_schemas=False,
            use_statistics=False,
            use_summary_offsets=False,
        )
        writer.start(profile="ros2")
        schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_id = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
        writer.add_message(channel_id, message.log_time, message.data, message.publish_time)
        writer.finish()
    with pytest.raises(SourceError, match="no summary"):
        Ros2BagSource(bare)

    strings = tmp_path / "strings.mcap"
    with open(strings, "wb") as stream, Writer(stream) as writer:
        text = writer.register_msgdef("std_msgs/msg/String", "string data")
        writer.write_message("/chatter", text, {"data": "hello"}, log_time=1)
    with pytest.raises(
        SourceError,
        match=r"no sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage topic; topics found: "
        r"/chatter \(std_msgs/msg/String\)",
    ):
        Ros2BagSource(strings)


def test_a_bug_is_not_reported_as_a_bad_bag(tmp_path, monkeypatch):
    """Only what a damaged file raises becomes "corrupt or unreadable": the same error types from carpe's own code
    (here a KeyError and a RuntimeError, which mcap and lz4 also raise on bad bytes) keep their traceback."""
    import recorder.ros2 as ros2

    path = tmp_path / "good.mcap"
    write_image_bag(path, _small_frames(3))
    for error in (KeyError("bug"), RuntimeError("bug")):

        def broken(*args, error=error):
            raise error

        monkeypatch.setattr(ros2, "_to_bgr", broken)
        with pytest.raises(type(error), match="bug"):
            Ros2BagSource(path)


# -- end to end: `carpe run BAG.mcap --topic ...` -------------------------------------------------

E2E_FRAMES = 150  # the target's first re-identifications happen within these


@pytest.fixture(scope="module")
def video_decisions(tmp_path_factory) -> list[dict]:
    from carpe.decisions_io import read_decisions
    from tests.test_cli import run_pets

    path = tmp_path_factory.mktemp("video") / "video.jsonl"
    result = run_pets(E2E_FRAMES, "--decisions", str(path))
    assert result.exit_code == 0, result.output
    return read_decisions(path)


@needs_pets
@pytest.mark.parametrize("compressed", [False, True], ids=["Image", "CompressedImage"])
def test_carpe_run_on_a_bag_decides_as_on_the_video(video_decisions, tmp_path, compressed):
    from carpe.decisions_io import read_decisions
    from tests.test_cli import run_pets_source

    bag, decisions = tmp_path / "pets.mcap", tmp_path / "bag.jsonl"
    topic = "/camera/image/compressed" if compressed else "/camera/image_raw"
    # JPEG at quality 100: at 95 the re-identifications shift by a few frames and agreement drops to about
    # 86 % over the whole video (benchmarks/ros2_agreement.py prints the figures; see README).
    frames = islice(VideoSource(PETS_VIDEO), E2E_FRAMES)
    write_image_bag(bag, frames, topic=topic, compressed=compressed, jpeg_quality=100)
    result = run_pets_source(str(bag), E2E_FRAMES, "--topic", topic, "--decisions", str(decisions))
    assert result.exit_code == 0, result.output
    assert f"ros2:pets.mcap:{topic}" in result.output
    from_bag = read_decisions(decisions)
    assert len(from_bag) == len(video_decisions) == E2E_FRAMES
    assert [d["stamp_ns"] for d in from_bag] == [d["stamp_ns"] for d in video_decisions]  # stamps from the bag
    if not compressed:
        assert from_bag == video_decisions  # the same pixels: exactly the same decisions
    else:
        # Track ids are the tracker's numbering and may differ; agreeing = the same person (box IoU >= 0.5) or none.
        same = sum(_same_target(a, b) for a, b in zip(from_bag, video_decisions, strict=True))
        assert same >= 0.95 * E2E_FRAMES, f"JPEG frames agree on {same} of {E2E_FRAMES} frames"


def _same_target(a: dict, b: dict) -> bool:
    from carpe.boxes import box_iou

    if a["box"] is None or b["box"] is None:
        return a["box"] is None and b["box"] is None
    return bool(box_iou(np.array(a["box"]), np.array([b["box"]]))[0] >= 0.5)
