"""ROS bags as a source (rosbags' AnyReader): PETS frames survive a round trip through ROS 2 bag folders (sqlite3
and MCAP storage), their storage files on their own and ROS 1 bags, all written with rosbags; broken bags give a
SourceError naming the file."""

from __future__ import annotations

from itertools import islice
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap.writer import IndexType
from mcap.writer import Writer as McapWriter

from carpe.cli import main
from carpe.sources import SourceError, VideoSource, open_source
from carpe.types import Frame
from recorder.ros2 import COMPRESSED_IMAGE_TYPE, IMAGE_TYPE, RosBagSource
from tests.bags import compressed_message, encode, image_message, typestore, write_bag, write_image_bag
from tests.conftest import PETS_VIDEO, needs_pets

NUM_FRAMES = 30

# name -> (bag path relative to the bags folder, write_image_bag arguments); every raw one holds the PETS pixels exactly
RAW_BAGS = {
    "sqlite3-folder-bgr8": ("sqlite3_bgr8", {"storage": "sqlite3", "encoding": "bgr8"}),
    "mcap-folder-rgb8": ("mcap_rgb8", {"storage": "mcap", "encoding": "rgb8"}),
    "ros1-bgra8": ("pets_bgra8.bag", {"encoding": "bgra8"}),
    "db3-file-rgba8": ("pets_rgba8.db3", {"encoding": "rgba8"}),
    "mcap-file-bgr8": ("pets_bgr8.mcap", {"encoding": "bgr8"}),
}
COMPRESSED_BAGS = {
    "png-ros1": ("pets_png.bag", {"compressed": True, "image_format": "png"}),
    "jpeg-mcap-folder": ("mcap_jpeg", {"compressed": True, "image_format": "jpeg", "jpeg_quality": 95}),
}


@pytest.fixture(scope="module")
def video_frames() -> list[Frame]:
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    return list(islice(VideoSource(PETS_VIDEO), NUM_FRAMES))


@pytest.fixture(scope="module")
def bags(video_frames, tmp_path_factory) -> dict[str, Path]:
    """Every bag of RAW_BAGS and COMPRESSED_BAGS, written once for the module from the same decoded frames."""
    folder = tmp_path_factory.mktemp("bags")
    paths = {}
    for name, (relative, arguments) in {**RAW_BAGS, **COMPRESSED_BAGS}.items():
        topic = "/camera/image_raw/compressed" if arguments.get("compressed") else "/camera/image_raw"
        assert write_image_bag(folder / relative, video_frames, topic=topic, **arguments) == NUM_FRAMES
        paths[name] = folder / relative
    return paths


def _small_frames(count: int) -> list[Frame]:
    """Synthetic 10 fps frames for the error cases, which do not need real pixels."""
    ramp = np.tile(np.arange(32, dtype=np.uint8)[None, :, None], (24, 1, 3))
    return [Frame(index=i, stamp_ns=round(i * 1e9 / 10), image=ramp + i) for i in range(count)]


@needs_pets
@pytest.mark.parametrize("name", list(RAW_BAGS))
def test_raw_bags_round_trip_pets_frames(video_frames, bags, name):
    source = open_source(str(bags[name]))  # through the registered kind, as `carpe run BAG` opens it
    assert isinstance(source, RosBagSource)
    prefix = "ros1" if name.startswith("ros1") else "ros2"
    assert source.info.description == f"{prefix}:{bags[name].name}:/camera/image_raw"
    assert (source.info.fps, source.info.num_frames, source.info.width, source.info.height) == (10.0, 30, 768, 576)
    for _ in range(2):  # the bag is opened per iteration: a source can be read twice
        frames = list(source)
        assert len(frames) == NUM_FRAMES
        for original, read in zip(video_frames, frames, strict=True):
            assert (read.index, read.stamp_ns) == (original.index, original.stamp_ns)
            assert read.image.dtype == np.uint8 and np.array_equal(read.image, original.image)


@needs_pets
@pytest.mark.parametrize("name", list(COMPRESSED_BAGS))
def test_compressed_bags(video_frames, bags, name):
    source = RosBagSource(bags[name])
    assert (source.info.fps, source.info.num_frames, source.info.width, source.info.height) == (10.0, 30, 768, 576)
    frames = list(source)
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in video_frames]
    for original, read in zip(video_frames, frames, strict=True):
        if name.startswith("png"):  # lossless
            assert np.array_equal(read.image, original.image)
        else:
            assert read.image.shape == original.image.shape
            assert np.abs(read.image.astype(np.int16) - original.image).mean() < 3


@needs_pets
@pytest.mark.parametrize("encoding", ["rgb8", "mono8", "bgra8", "rgba8"])
@pytest.mark.parametrize(("padding", "is_bigendian"), [(0, 0), (5, 0), (3, 1)])
def test_image_encodings_decode_to_bgr(video_frames, tmp_path, encoding, padding, is_bigendian):
    """Each encoding, with rows padded (`step` > width * channels); 8-bit channels read the same in either byte
    order, so the big-endian flag changes nothing."""
    bgr = np.ascontiguousarray(video_frames[0].image[200:260, 300:380])  # a crop with people in it
    pixels = {
        "rgb8": bgr[..., ::-1],
        "mono8": bgr.mean(axis=2).astype(np.uint8),
        "bgra8": np.dstack([bgr, np.full(bgr.shape[:2], 200, np.uint8)]),
        "rgba8": np.dstack([bgr[..., ::-1], np.full(bgr.shape[:2], 200, np.uint8)]),
    }[encoding]
    expected = np.repeat(pixels[..., None], 3, axis=2) if encoding == "mono8" else bgr
    stamps = [1_700_000_000_000_000_000, 1_700_000_000_200_000_000]  # header stamps 0.2 s apart
    messages = [
        ("/cam", IMAGE_TYPE, image_message(stamp, pixels, encoding, padding, is_bigendian), 5 + i)
        for i, stamp in enumerate(stamps)
    ]
    write_bag(tmp_path / "enc", messages, storage="sqlite3")
    source = RosBagSource(tmp_path / "enc")
    assert source.info.fps == 5.0 and (source.info.width, source.info.height) == (80, 60)
    frames = list(source)
    assert [f.stamp_ns for f in frames] == stamps  # header stamps, not the log times
    assert all(np.array_equal(f.image, expected) for f in frames)


@pytest.mark.parametrize("bag", ["zero", "zero.bag"], ids=["ros2-folder", "ros1"])
def test_zero_header_stamp_falls_back_to_log_time(tmp_path, bag):
    ros1 = bag.endswith(".bag")
    pixels = _small_frames(1)[0].image
    log_times = [1000 + i * 50_000_000 for i in range(3)]
    # The second message has a header stamp: it is used; the others (zero) take their log time.
    stamps = [0, 50_000_500, 0]
    messages = [
        ("/cam", IMAGE_TYPE, image_message(stamp, pixels, ros1=ros1), log_time)
        for stamp, log_time in zip(stamps, log_times, strict=True)
    ]
    write_bag(tmp_path / bag, messages)
    source = RosBagSource(tmp_path / bag)
    assert [f.stamp_ns for f in source] == [1000, 50_000_500, 100_001_000]
    assert source.info.fps == 20.0


def test_unsupported_encoding(tmp_path):
    depth = np.zeros((4, 6, 2), np.uint8)  # 16UC1 bytes
    write_bag(tmp_path / "depth", [("/depth", IMAGE_TYPE, image_message(1, depth, "16UC1"), 1)])
    with pytest.raises(SourceError, match=r"unsupported image encoding '16UC1'.*bgr8, rgb8, mono8, bgra8, rgba8"):
        RosBagSource(tmp_path / "depth", fps=10)


def test_undecodable_compressed_frame_names_its_index(tmp_path):
    good = compressed_message(10, encode(_small_frames(1)[0].image), ros1=True)
    bad = compressed_message(20, b"not a jpeg at all", ros1=True)
    write_bag(tmp_path / "bad.bag", [("/c", COMPRESSED_IMAGE_TYPE, good, 10), ("/c", COMPRESSED_IMAGE_TYPE, bad, 20)])
    source = RosBagSource(tmp_path / "bad.bag")
    with pytest.raises(SourceError, match=r"frame 1: cannot decode CompressedImage"):
        list(source)


@pytest.fixture(scope="module")
def two_topic_bag(tmp_path_factory) -> Path:
    """Two image topics (2 Image, 1 CompressedImage) and a String topic, in a ROS 2 sqlite3 folder."""
    path = tmp_path_factory.mktemp("two") / "two"
    pixels = _small_frames(1)[0].image
    text = typestore().types["std_msgs/msg/String"](data="hello")
    write_bag(
        path,
        [
            ("/left/image_raw", IMAGE_TYPE, image_message(1, pixels), 1),
            ("/left/image_raw", IMAGE_TYPE, image_message(2, pixels), 2),
            ("/right/image_raw/compressed", COMPRESSED_IMAGE_TYPE, compressed_message(1, encode(pixels, "png")), 1),
            ("/chatter", "std_msgs/msg/String", text, 1),
        ],
        storage="sqlite3",
    )
    return path


def test_topic_errors_list_the_image_topics(two_topic_bag):
    listing = (
        f"/left/image_raw ({IMAGE_TYPE}, 2 messages), /right/image_raw/compressed ({COMPRESSED_IMAGE_TYPE}, 1 message)"
    )
    with pytest.raises(SourceError) as error:  # ambiguous
        RosBagSource(two_topic_bag, fps=10)
    assert "2 image topics, pass one with --topic; image topics found: " + listing in str(error.value)
    assert "/chatter" not in str(error.value)
    with pytest.raises(SourceError) as error:  # absent
        RosBagSource(two_topic_bag, topic="/front", fps=10)
    assert "no image topic '/front' (no topic '/front'); image topics found: " + listing in str(error.value)
    with pytest.raises(SourceError) as error:  # not an image
        RosBagSource(two_topic_bag, topic="/chatter", fps=10)
    assert "'/chatter' is a std_msgs/msg/String topic" in str(error.value) and listing in str(error.value)

    chosen = RosBagSource(two_topic_bag, topic="/right/image_raw/compressed", fps=10)
    assert chosen.info.description == "ros2:two:/right/image_raw/compressed" and chosen.info.num_frames == 1
    assert RosBagSource(two_topic_bag, topic="/left/image_raw").info.fps == 1e9


def test_no_image_topic(tmp_path):
    text = typestore(True).types["std_msgs/msg/String"](data="hello")
    write_bag(tmp_path / "strings.bag", [("/chatter", "std_msgs/msg/String", text, 1)])
    with pytest.raises(
        SourceError,
        match=r"ROS 1 bag .*strings.bag: no sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage topic; "
        r"topics found: /chatter \(std_msgs/msg/String, 1 message\)",
    ):
        RosBagSource(tmp_path / "strings.bag")


def test_fps_needs_two_frames_or_an_explicit_rate(tmp_path):
    path = tmp_path / "one.bag"
    write_image_bag(path, _small_frames(1))
    with pytest.raises(SourceError, match="pass fps"):
        RosBagSource(path)
    assert RosBagSource(path, fps=15).info.fps == 15.0


def test_fps_from_median_stamp_step(tmp_path):
    frames = _small_frames(12)
    del frames[5]  # a dropped frame does not move the median
    write_image_bag(tmp_path / "dropped", frames)
    source = RosBagSource(tmp_path / "dropped")
    assert source.info.fps == 10.0 and source.info.num_frames == 11
    assert [f.index for f in source] == list(range(11))


def test_claims_are_path_checks(tmp_path):
    from recorder.source_kinds import ROS2_BAG

    write_image_bag(tmp_path / "folder", _small_frames(2))
    assert ROS2_BAG.name == "ROS bag"
    for spec in ("x.mcap", "x.db3", "X.BAG", str(tmp_path / "folder")):
        assert ROS2_BAG.claims(spec), spec
    for spec in ("x.avi", str(tmp_path), "0"):  # a folder without metadata.yaml stays an image sequence
        assert not ROS2_BAG.claims(spec), spec


def test_not_a_bag(tmp_path):
    garbage = np.random.default_rng(0).integers(0, 256, 4096, dtype=np.uint8).tobytes()
    (tmp_path / "garbage.mcap").write_bytes(garbage)
    with pytest.raises(SourceError, match="not an MCAP file"):
        RosBagSource(tmp_path / "garbage.mcap")
    (tmp_path / "empty.mcap").write_bytes(b"")
    with pytest.raises(SourceError, match="not an MCAP file"):
        RosBagSource(tmp_path / "empty.mcap")
    for name in ("garbage.bag", "garbage.db3", "empty.bag"):
        (tmp_path / name).write_bytes(b"" if name.startswith("empty") else garbage)
        with pytest.raises(SourceError, match=rf"cannot read ROS [12] bag .*{name}: corrupt or unreadable"):
            RosBagSource(tmp_path / name)
    with pytest.raises(SourceError, match="not found"):
        RosBagSource(tmp_path / "missing.bag")
    with pytest.raises(SourceError, match="no metadata.yaml"):
        RosBagSource(tmp_path)
    write_image_bag(tmp_path / "broken", _small_frames(2))
    (tmp_path / "broken" / "metadata.yaml").write_text("rosbag2_bagfile_information: [\n")
    with pytest.raises(SourceError, match=r"cannot read ROS 2 bag .*broken: corrupt or unreadable"):
        RosBagSource(tmp_path / "broken")


def test_other_mcap_files_are_refused_plainly(tmp_path):
    for profile, expected in (("carpe", "is a carpe session, not a ROS 2 bag: replay it"), ("", "MCAP profile ''")):
        path = tmp_path / f"{profile or 'none'}.mcap"
        with open(path, "wb") as stream:
            writer = McapWriter(stream)
            writer.start(profile=profile)
            writer.finish()
        with pytest.raises(SourceError, match=expected):
            RosBagSource(path)


@needs_pets
def test_truncated_and_corrupt_bags(bags, tmp_path):
    data = bags["mcap-file-bgr8"].read_bytes()
    (tmp_path / "truncated.mcap").write_bytes(data[: len(data) // 2])
    with pytest.raises(SourceError, match="truncated"):
        RosBagSource(tmp_path / "truncated.mcap")
    # Same length, both magics intact, but the start of the second chunk overwritten: rosbags fails inside; we still
    # say which file. (rosbags writes chunks without a CRC, so damaged pixels alone would go unnoticed.)
    with open(bags["mcap-file-bgr8"], "rb") as stream:
        chunk = sorted(index.chunk_start_offset for index in make_reader(stream).get_summary().chunk_indexes)[1]
    corrupt = bytearray(data)
    corrupt[chunk : chunk + 64] = bytes(64)
    (tmp_path / "corrupt.mcap").write_bytes(bytes(corrupt))
    with pytest.raises(SourceError, match="corrupt.mcap: corrupt or unreadable"):
        list(RosBagSource(tmp_path / "corrupt.mcap"))
    for name in ("ros1-bgra8", "db3-file-rgba8"):
        data = bags[name].read_bytes()
        cut = tmp_path / f"cut{bags[name].suffix}"
        cut.write_bytes(data[: len(data) // 2])
        with pytest.raises(SourceError, match=rf"{cut.name}: corrupt or unreadable"):
            list(RosBagSource(cut))


def test_bag_without_summary_is_read(tmp_path):
    """An MCAP bag whose recorder died before the summary: rosbags scans it, as `ros2 bag` does not."""
    source_bag = tmp_path / "source.mcap"
    write_image_bag(source_bag, _small_frames(3))
    with open(source_bag, "rb") as stream:
        header = make_reader(stream).get_header()
        stream.seek(0)
        records = list(make_reader(stream).iter_messages())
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
        writer.start(profile=header.profile)
        schema, channel, _ = records[0]
        schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
        channel_id = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
        for _, _, message in records:
            writer.add_message(channel_id, message.log_time, message.data, message.publish_time)
        writer.finish()
    source = RosBagSource(bare)
    assert source.info.num_frames == 3 and source.info.fps == 10.0
    assert [f.stamp_ns for f in source] == [0, 100_000_000, 200_000_000]


def test_a_bug_is_not_reported_as_a_bad_bag(tmp_path, monkeypatch):
    """Only what a damaged file raises becomes "corrupt or unreadable": the same error types from carpe's own code
    (here a KeyError and a RuntimeError, which rosbags and lz4 also raise on bad bytes) keep their traceback."""
    import recorder.ros2 as ros2

    write_image_bag(tmp_path / "good", _small_frames(3))
    for error in (KeyError("bug"), RuntimeError("bug")):

        def broken(*args, error=error):
            raise error

        monkeypatch.setattr(ros2, "image_to_bgr", broken)
        with pytest.raises(type(error), match="bug"):
            RosBagSource(tmp_path / "good")


# -- end to end: `carpe run BAG [--topic ...]` ------------------------------------------------------


def test_carpe_run_on_a_damaged_bag_says_so_in_one_line(tmp_path, two_topic_bag):
    damaged = tmp_path / "damaged.bag"
    damaged.write_bytes(b"#ROSBAG V2.0\n" + bytes(300))
    result = CliRunner().invoke(main, ["run", str(damaged), "--quiet"])
    assert result.exit_code == 1, result.output
    assert "Traceback" not in result.output and len(result.output.strip().splitlines()) == 1
    assert f"cannot read ROS 1 bag {damaged}: corrupt or unreadable" in result.output

    result = CliRunner().invoke(main, ["run", str(two_topic_bag), "--quiet"])
    assert result.exit_code == 1 and "Traceback" not in result.output
    assert "2 image topics, pass one with --topic" in result.output and "/right/image_raw/compressed" in result.output


@pytest.fixture(scope="module")
def video_decisions(tmp_path_factory) -> list[dict]:
    from carpe.decisions_io import read_decisions
    from tests.test_cli import run_pets

    path = tmp_path_factory.mktemp("video") / "video.jsonl"
    result = run_pets(NUM_FRAMES, "--decisions", str(path))
    assert result.exit_code == 0, result.output
    return read_decisions(path)


@needs_pets
@pytest.mark.parametrize(
    "name", ["sqlite3-folder-bgr8", "mcap-folder-rgb8", "ros1-bgra8", "png-ros1", "jpeg-mcap-folder"]
)
def test_carpe_run_on_a_bag_decides_as_on_the_video(video_decisions, bags, tmp_path, name):
    from carpe.decisions_io import read_decisions
    from tests.test_cli import run_pets_source

    decisions = tmp_path / "bag.jsonl"
    topic = "/camera/image_raw/compressed" if name in COMPRESSED_BAGS else "/camera/image_raw"
    result = run_pets_source(str(bags[name]), NUM_FRAMES, "--topic", topic, "--decisions", str(decisions))
    assert result.exit_code == 0, result.output
    assert f":{bags[name].name}:{topic}" in result.output
    from_bag = read_decisions(decisions)
    assert len(from_bag) == len(video_decisions) == NUM_FRAMES
    assert [d["stamp_ns"] for d in from_bag] == [d["stamp_ns"] for d in video_decisions]  # stamps from the bag
    if not name.startswith("jpeg"):
        assert from_bag == video_decisions  # the same pixels: exactly the same decisions
    else:
        # Track ids are the tracker's numbering and may differ; agreeing = the same person (box IoU >= 0.5) or none.
        same = sum(_same_target(a, b) for a, b in zip(from_bag, video_decisions, strict=True))
        assert same >= 0.95 * NUM_FRAMES, f"JPEG frames agree on {same} of {NUM_FRAMES} frames"


def _same_target(a: dict, b: dict) -> bool:
    from carpe.boxes import box_iou

    if a["box"] is None or b["box"] is None:
        return a["box"] is None and b["box"] is None
    return bool(box_iou(np.array(a["box"]), np.array([b["box"]]))[0] >= 0.5)
