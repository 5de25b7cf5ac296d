"""Exporting a recorded session as a ROS 2 bag: every image, annotation and decision survives, bytes for bytes."""

from __future__ import annotations

import json
from itertools import islice
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import pytest
from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
from foxglove_schemas_protobuf.ImageAnnotations_pb2 import ImageAnnotations
from foxglove_schemas_protobuf.RawImage_pb2 import RawImage
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from carpe.runner import run_pipeline
from carpe.sources import SourceError, VideoSource
from recorder import codec, ros2_export
from recorder.format import TOPIC_ANNOTATIONS, TOPIC_DECISION, TOPIC_IMAGE, TOPIC_RAW_IMAGE
from recorder.ros2 import Ros2BagSource
from recorder.ros2_export import ExportError, export_session
from recorder.schemas.carpe_v1_pb2 import Decision
from recorder.writer import recorder_factory
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets

pytestmark = needs_pets

FRAMES = 25
IMAGE_TOPIC = "/camera/image_raw/compressed"
RAW_TOPIC = "/camera/image_raw"
ANNOTATIONS = "/camera/annotations"
DECISIONS = "/carpe/decision"
_CLASSES = {
    TOPIC_IMAGE: CompressedImage,
    TOPIC_RAW_IMAGE: RawImage,
    TOPIC_ANNOTATIONS: ImageAnnotations,
    TOPIC_DECISION: Decision,
}


def _record(path: Path, frames: int, overrides: list[str] | None = None) -> Path:
    run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        overrides=overrides,
        max_frames=frames,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET, False, False),
    )
    return path


@pytest.fixture(scope="module")
def folder(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("export")


@pytest.fixture(scope="module")
def session(folder) -> Path:
    return _record(folder / "session.mcap", FRAMES, ["record.image_format=jpeg"])  # the same JPEG bytes out


@pytest.fixture(scope="module")
def exported(session, folder) -> tuple[Path, dict[str, int]]:
    out = folder / "exported.mcap"
    counts = export_session(session, out)
    return out, counts


def _session(path: Path) -> dict[str, list[tuple[int, Any]]]:
    """topic -> [(log time, protobuf message)] of the exported topics, read with the generated classes."""
    messages: dict[str, list[tuple[int, Any]]] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(topics=list(_CLASSES), log_time_order=True):
            decoded = _CLASSES[channel.topic].FromString(message.data)
            messages.setdefault(channel.topic, []).append((message.log_time, decoded))
    return messages


def _bag(path: Path) -> dict[str, list[tuple[str, Any, Any]]]:
    """topic -> [(schema name, MCAP message, decoded ROS 2 message)] of a ROS 2 bag."""
    messages: dict[str, list[tuple[str, Any, Any]]] = {}
    with open(path, "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(log_time_order=True):
            messages.setdefault(channel.topic, []).append((schema.name, message, decoded))
    return messages


def _stamp(time: Any) -> int:
    return time.sec * 1_000_000_000 + time.nanosec


def _colour(colour: Any) -> tuple[float, ...]:
    return (colour.r, colour.g, colour.b, colour.a)


def _others(folder: Path, *keep: Path) -> list[Path]:
    """Files in `folder` besides `keep`: a failed export must leave none (no partial file either)."""
    return sorted(p for p in folder.iterdir() if p not in keep)


def test_counts_topics_and_types(session, exported):
    out, counts = exported
    assert counts == {IMAGE_TOPIC: FRAMES, ANNOTATIONS: FRAMES, DECISIONS: FRAMES}
    with open(out, "rb") as stream:
        reader = make_reader(stream)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
    assert summary is not None and summary.statistics is not None
    found = {
        c.topic: (
            summary.schemas[c.schema_id].name,
            c.message_encoding,
            summary.statistics.channel_message_counts[c.id],
        )
        for c in summary.channels.values()
    }
    assert found == {
        IMAGE_TOPIC: ("sensor_msgs/msg/CompressedImage", "cdr", FRAMES),
        ANNOTATIONS: ("foxglove_msgs/msg/ImageAnnotations", "cdr", FRAMES),
        DECISIONS: ("std_msgs/msg/String", "cdr", FRAMES),
    }


def test_images_are_the_sessions_jpegs(session, exported):
    recorded = _session(session)[TOPIC_IMAGE]
    images = _bag(exported[0])[IMAGE_TOPIC]
    assert len(images) == len(recorded) == FRAMES
    for (log_time, original), (schema, record, image) in zip(recorded, images, strict=True):
        assert schema == "sensor_msgs/msg/CompressedImage"
        assert image.data == original.data and image.format == "jpeg"
        assert _stamp(image.header.stamp) == log_time and image.header.frame_id == original.frame_id == "camera"
        assert record.log_time == record.publish_time == log_time


def test_annotations_are_the_sessions(session, exported):
    recorded = _session(session)[TOPIC_ANNOTATIONS]
    annotations = _bag(exported[0])[ANNOTATIONS]
    assert len(annotations) == len(recorded) == FRAMES
    boxes = 0
    for (log_time, original), (schema, record, exported_message) in zip(recorded, annotations, strict=True):
        assert schema == "foxglove_msgs/msg/ImageAnnotations"
        assert record.log_time == record.publish_time == log_time
        assert len(exported_message.circles) == len(original.circles) == 0
        assert len(exported_message.points) == len(original.points) > 0
        for mine, theirs in zip(exported_message.points, original.points, strict=True):
            assert mine.type == theirs.type == 2  # LINE_LOOP
            assert [(p.x, p.y) for p in mine.points] == [(p.x, p.y) for p in theirs.points]
            assert mine.thickness == theirs.thickness
            assert _colour(mine.outline_color) == _colour(theirs.outline_color)
            assert _colour(mine.fill_color) == _colour(theirs.fill_color)
            assert [_colour(c) for c in mine.outline_colors] == [_colour(c) for c in theirs.outline_colors]
            assert _stamp(mine.timestamp) == theirs.timestamp.ToNanoseconds() == log_time
            boxes += 1
        assert len(exported_message.texts) == len(original.texts)
        for mine, theirs in zip(exported_message.texts, original.texts, strict=True):
            assert (mine.text, mine.font_size) == (theirs.text, theirs.font_size)
            assert (mine.position.x, mine.position.y) == (theirs.position.x, theirs.position.y)
            assert _colour(mine.text_color) == _colour(theirs.text_color)
            assert _colour(mine.background_color) == _colour(theirs.background_color)
            assert _stamp(mine.timestamp) == log_time
    assert boxes >= FRAMES


def test_decisions_are_the_decisions_file_records(session, exported):
    recorded = _session(session)[TOPIC_DECISION]
    strings = _bag(exported[0])[DECISIONS]
    assert len(strings) == len(recorded) == FRAMES
    expected = [codec.decision_from_pb(message)[0].to_json_dict() for _, message in recorded]
    assert [json.loads(s.data) for _, _, s in strings] == expected
    assert [s.data for _, _, s in strings] == [json.dumps(r, separators=(",", ":")) for r in expected]
    assert [record.log_time for _, record, _ in strings] == [log_time for log_time, _ in recorded]
    assert {schema for schema, _, _ in strings} == {"std_msgs/msg/String"}
    assert any(r["target_id"] is not None for r in expected)


def test_bag_plays_back_as_the_sessions_frames(session, exported):
    recorded = _session(session)[TOPIC_IMAGE]
    source = Ros2BagSource(exported[0], topic=IMAGE_TOPIC)
    assert (source.info.fps, source.info.num_frames, source.info.width, source.info.height) == (10.0, FRAMES, 768, 576)
    frames = list(source)
    assert [f.stamp_ns for f in frames] == [log_time for log_time, _ in recorded]
    for frame, (_, image) in zip(frames, recorded, strict=True):
        assert np.array_equal(frame.image, cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR))


def test_raw_session_exports_sensor_msgs_image(folder):
    session = _record(folder / "raw.mcap", 5, ["record.image_format=raw"])
    out = folder / "raw_exported.mcap"
    assert export_session(session, out) == {RAW_TOPIC: 5, ANNOTATIONS: 5, DECISIONS: 5}
    images = _bag(out)[RAW_TOPIC]
    assert {schema for schema, _, _ in images} == {"sensor_msgs/msg/Image"}
    assert {(image.encoding, image.step, image.width, image.height) for _, _, image in images} == {
        ("bgr8", 768 * 3, 768, 576)
    }
    video = list(islice(VideoSource(PETS_VIDEO), 5))
    frames = list(Ros2BagSource(out, topic=RAW_TOPIC))
    assert [f.stamp_ns for f in frames] == [f.stamp_ns for f in video]
    assert all(np.array_equal(mine.image, theirs.image) for mine, theirs in zip(frames, video, strict=True))


def test_session_without_images_exports_the_rest(folder):
    session = _record(folder / "none.mcap", 3, ["record.image_format=none"])
    out = folder / "none_exported.mcap"
    assert export_session(session, out, image_topic="/cam/compressed") == {
        "/cam/compressed": 0,
        ANNOTATIONS: 3,
        DECISIONS: 3,
    }
    assert set(_bag(out)) == {ANNOTATIONS, DECISIONS}
    with pytest.raises(SourceError, match="no sensor_msgs/msg/Image or sensor_msgs/msg/CompressedImage topic"):
        Ros2BagSource(out)


def test_existing_out_is_refused_and_untouched(session, tmp_path):
    out = tmp_path / "out.mcap"
    out.write_bytes(b"keep me")
    with pytest.raises(ExportError, match="exists"):
        export_session(session, out)
    assert out.read_bytes() == b"keep me"
    assert _others(tmp_path, out) == []


def test_bad_sessions_give_plain_errors(session, exported, tmp_path):
    out = tmp_path / "out.mcap"
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"this is not an MCAP file at all" * 10)
    truncated = tmp_path / "truncated.mcap"
    truncated.write_bytes(session.read_bytes()[: session.stat().st_size // 2])
    cases = [
        (tmp_path / "missing.mcap", "does not exist"),
        (garbage, "is not an MCAP file"),
        (truncated, "is truncated.*carpe recover"),
        (exported[0], "not a carpe session"),  # a ROS 2 bag is MCAP too
        (session, "exists"),  # out == session: refused like any existing file
    ]
    for path, message in cases:
        with pytest.raises(ValueError, match=message) as raised:  # the CLI turns a ValueError into one line
            export_session(path, path if path == session else out)
        assert isinstance(raised.value, ExportError) and "\n" not in str(raised.value)
        assert "corrupt or unreadable" not in str(raised.value)  # said plainly, not as a read failure
    assert _others(tmp_path, garbage, truncated) == []
    with pytest.raises(ExportError, match="folder .* does not exist"):
        export_session(session, tmp_path / "nowhere" / "out.mcap")
    with pytest.raises(ExportError, match="image topic '/carpe/decision'"):
        export_session(session, out, image_topic=DECISIONS)
    assert _others(tmp_path, garbage, truncated) == []


def test_damaged_chunk_is_an_error_and_leaves_nothing(session, tmp_path):
    """A chunk damaged in the middle of a complete-looking file: mcap's CRC check catches it."""
    with open(session, "rb") as stream:
        summary = make_reader(stream).get_summary()
    assert summary is not None
    chunk = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)[len(summary.chunk_indexes) // 2]
    data = bytearray(session.read_bytes())
    middle = chunk.chunk_start_offset + chunk.chunk_length // 2
    data[middle : middle + 64] = bytes(64)
    damaged = tmp_path / "damaged.mcap"
    damaged.write_bytes(bytes(data))
    with pytest.raises(ExportError, match="corrupt or unreadable"):
        export_session(damaged, tmp_path / "out.mcap")
    assert _others(tmp_path, damaged) == []


def test_a_bug_is_not_reported_as_a_bad_session(session, tmp_path, monkeypatch):
    """A KeyError raised by carpe's own code while reading is a bug and keeps its traceback: only one raised by
    mcap on a damaged file becomes "corrupt or unreadable"."""

    def broken(*args):
        raise KeyError("bug")

    monkeypatch.setattr(ros2_export, "_session_topics", broken)
    with pytest.raises(KeyError, match="bug"):
        export_session(session, tmp_path / "out.mcap")
    assert _others(tmp_path) == []


def test_failure_while_writing_leaves_nothing(session, tmp_path, monkeypatch):
    written = 0
    convert = ros2_export._decision_message

    def failing(message):
        nonlocal written
        written += 1
        if written > 10:
            raise OSError(28, "No space left on device")
        return convert(message)

    monkeypatch.setattr(ros2_export, "_decision_message", failing)
    with pytest.raises(OSError, match="No space left"):
        export_session(session, tmp_path / "out.mcap", progress=True)
    assert written == 11
    assert _others(tmp_path) == []
