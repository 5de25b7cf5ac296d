"""Recording a real PETS09 run: the file reads back through the plain mcap reader and equals the live run."""

from __future__ import annotations

import json
import threading
import time
from dataclasses import replace
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.reader import make_reader
from mcap_protobuf.decoder import DecoderFactory

from carpe import models
from carpe.cli import main
from carpe.config import RecordConfig, load_config
from carpe.decisions_io import read_decisions
from carpe.runner import run_pipeline
from recorder import codec
from recorder.format import (
    PER_FRAME_TOPICS,
    TOPIC_ANNOTATIONS,
    TOPIC_BASELINE,
    TOPIC_DETECTIONS,
    TOPIC_DROPPED,
    TOPIC_EMBEDDINGS,
    TOPIC_RAW_IMAGE,
    TOPIC_STATE,
    TOPIC_TRACKS,
    TOPIC_VIDEO,
)
from recorder.session import Session, SessionError, message_class
from recorder.video import ImageReader
from recorder.writer import Recorder, RecorderError, SessionInfo, SessionWriter, recorder_factory
from tests.conftest import FACES, PETS_TARGET, PETS_VIDEO, needs_faces, needs_pets

pytestmark = needs_pets

FRAMES = 120  # includes the target's first re-identifications (frames 60-80)


@pytest.fixture(scope="module")
def live(tmp_path_factory):
    """One recorded PETS run: the session, the decisions file of the same run, and every live FrameResult."""
    folder = tmp_path_factory.mktemp("recorded")
    session, decisions = folder / "pets.mcap", folder / "pets.jsonl"
    results = []
    summary = run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        decisions_path=str(decisions),
        baseline_path=str(folder / "baseline.jsonl"),
        max_frames=FRAMES,
        progress=False,
        on_frame=results.append,
        recorder_factory=recorder_factory(session, PETS_TARGET, overwrite=False, attach_models=True),
    )
    return {"session": session, "decisions": decisions, "results": results, "summary": summary}


def _messages_by_topic(path: Path) -> dict[str, list]:
    """(log_time, publish_time, sequence, decoded) per topic, read with the bare mcap reader and generated classes."""
    by_topic: dict[str, list] = {}
    with open(path, "rb") as stream:
        for schema, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            decoded = message_class(schema.name).FromString(message.data)
            by_topic.setdefault(channel.topic, []).append(
                (message.log_time, message.publish_time, message.sequence, decoded)
            )
    return by_topic


def test_every_message_decodes_from_the_schemas_in_the_file(live):
    """The file describes itself: mcap_protobuf builds every class from the embedded descriptors."""
    counts: dict[str, int] = {}
    with open(live["session"], "rb") as stream:
        reader = make_reader(stream, decoder_factories=[DecoderFactory()])
        for schema, channel, _, decoded in reader.iter_decoded_messages():
            assert decoded.DESCRIPTOR.full_name == schema.name
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        summary = reader.get_summary()
    assert {counts[topic] for topic in PER_FRAME_TOPICS} == {FRAMES}
    assert counts[TOPIC_BASELINE] == FRAMES
    assert summary.statistics.message_count == sum(counts.values())
    assert summary.chunk_indexes and all(index.compression == "zstd" for index in summary.chunk_indexes)
    foxglove = {summary.schemas[c.schema_id].name for c in summary.channels.values() if c.topic.startswith("/camera")}
    assert foxglove == {"foxglove.CompressedVideo", "foxglove.ImageAnnotations"}


def test_recorded_stage_outputs_equal_the_live_run(live):
    by_topic = _messages_by_topic(live["session"])
    results = live["results"]
    for topic in PER_FRAME_TOPICS:
        stamps = [(log, pub, seq) for log, pub, seq, _ in by_topic[topic]]
        assert stamps == [(r.frame.stamp_ns, r.frame.stamp_ns, r.frame.index) for r in results], topic
    track_rows = 0
    for result, (*_, det), (*_, trk), (*_, emb) in zip(
        results, by_topic[TOPIC_DETECTIONS], by_topic[TOPIC_TRACKS], by_topic[TOPIC_EMBEDDINGS], strict=True
    ):
        detections, tracks, embeddings = (
            codec.detections_from_pb(det),
            codec.tracks_from_pb(trk),
            codec.embeddings_from_pb(emb),
        )
        assert detections.frame_index == tracks.frame_index == embeddings.frame_index == result.frame.index
        assert np.array_equal(detections.boxes, result.detections.boxes)
        assert np.array_equal(detections.scores, result.detections.scores)
        assert np.array_equal(tracks.ids, result.tracks.ids) and np.array_equal(tracks.boxes, result.tracks.boxes)
        assert np.array_equal(tracks.scores, result.tracks.scores)
        # every track's embedding (record.embed_every_track); those the live decisions used, bit for bit
        assert np.array_equal(embeddings.ids, tracks.ids)
        rows = np.isin(embeddings.ids, result.embeddings.ids)
        assert embeddings.vectors[rows].tobytes() == result.embeddings.vectors.tobytes()
        assert emb.dim == 512 and emb.weights_sha256 == result.embeddings.weights_hash
        track_rows += len(tracks)
    assert track_rows == live["summary"].track_count > FRAMES


def test_recorded_decisions_equal_the_decisions_file_field_by_field(live):
    session = Session(live["session"])
    recorded = session.decision_records()
    written = read_decisions(live["decisions"])
    assert len(recorded) == len(written) == FRAMES
    for mine, theirs in zip(recorded, written, strict=True):
        assert mine == theirs
    assert session.decision_records(TOPIC_BASELINE) == read_decisions(live["decisions"].with_name("baseline.jsonl"))
    # beyond the file: the candidates and the event of every frame, exactly as decided
    for (decision, event), result in zip(session.decisions(), live["results"], strict=True):
        assert decision == result.decision and event == result.event
    assert any(decision.source == "reid" for decision, _ in session.decisions())


def test_state_snapshots_restore_the_reidentifier_exactly(live):
    by_frame = {r.frame.index: r for r in live["results"]}
    snapshots = [message for *_, message in _messages_by_topic(live["session"])[TOPIC_STATE]]
    reasons = [s.reason for s in snapshots]
    assert reasons[0] == "start" and reasons[-1] == "final" and "event" in reasons and "periodic" in reasons
    for snapshot in snapshots:
        state, selected = codec.state_from_pb(snapshot)
        result = by_frame[snapshot.frame]
        assert state == result.state and selected == result.selected
    reid_frames = [r.frame.index for r in live["results"] if r.event in ("reid", "drop", "init")]
    assert set(reid_frames) <= {s.frame for s in snapshots}


def test_metadata_says_how_it_was_made(live):
    session = Session(live["session"])
    assert session.session["schema_version"] == "1" and session.session["source"] == "video:vtest.avi"
    assert session.session["target"] == PETS_TARGET and float(session.session["fps"]) == 10.0
    assert session.config == load_config()
    assert session.recording["ended"] == "max frames" and session.recording["frames"] == str(FRAMES)
    assert session.recording["dropped_frames"] == "0"
    assert set(session.models) == {"yolox_nano_416x416", "osnet_x0_25_msmt17"}
    attachments = {}
    with open(live["session"], "rb") as stream:
        for attachment in make_reader(stream).iter_attachments():
            attachments[attachment.name] = attachment.data
    for name, sha in session.models.items():
        assert sha == models.sha256_of(models.resolve(name))
        (data,) = [data for key, data in attachments.items() if key.startswith(f"models/{name}/")]
        assert data == models.resolve(name).read_bytes()  # --attach-models: the weights themselves


def test_image_and_annotations_overlay_on_the_same_frame(live):
    by_topic = _messages_by_topic(live["session"])
    images = ImageReader(Session(live["session"]))
    for result, (*_, image), (*_, notes) in zip(
        live["results"][:20], by_topic[TOPIC_VIDEO], by_topic[TOPIC_ANNOTATIONS], strict=False
    ):
        assert image.format == "h264" and image.frame_id == "camera"
        assert image.timestamp.ToNanoseconds() == result.frame.stamp_ns
        decoded = images.image(result.frame.index, result.frame.stamp_ns, image)
        assert np.abs(decoded.astype(int) - result.frame.image.astype(int)).mean() < 4.0  # the video's loss
        assert len(notes.points) == len(result.tracks)
        assert all(p.timestamp.ToNanoseconds() == result.frame.stamp_ns for p in notes.points)
        thick = [p for p in notes.points if p.thickness > 2]
        if result.decision.target_id is not None:
            (outline,) = thick
            x1, y1, x2, y2 = result.decision.box
            assert [(pt.x, pt.y) for pt in outline.points] == [(x1, y1), (x2, y1), (x2, y2), (x1, y2)]
        else:
            assert not thick
        assert notes.texts[-1].text.startswith(f"frame {result.frame.index}  target")


def test_info_prints_counts_target_summary_and_models(live):
    result = CliRunner().invoke(main, ["info", str(live["session"])])
    assert result.exit_code == 0, result.output
    assert f"{FRAMES} frames (frames 0-{FRAMES - 1})" in result.output and "0 dropped" in result.output
    assert "yolox_nano_416x416" in result.output and "attached" in result.output
    data = json.loads(CliRunner().invoke(main, ["info", str(live["session"]), "--json"]).output)
    decisions = read_decisions(live["decisions"])
    assert data["target"]["frames_with_target"] == sum(d["target_id"] is not None for d in decisions)
    assert data["target"]["reidentifications"] == sum(r.event == "reid" for r in live["results"]) > 0
    assert {c["topic"]: c["messages"] for c in data["channels"]}[TOPIC_TRACKS] == FRAMES


# -- writer options, on the live run's stage outputs ---------------------------------------------


def _info(record: RecordConfig) -> SessionInfo:
    config = replace(load_config(), record=record)
    return SessionInfo("video:vtest.avi", 10.0, 768, 576, FRAMES, PETS_TARGET, config, models={})


def _write(path: Path, results, record: RecordConfig) -> SessionWriter:
    writer = SessionWriter(path, _info(record))
    for result in results:
        writer.write_frame(result)
    writer.close("end of source")
    return writer


@pytest.mark.parametrize("compression", ["lz4", "none"])
def test_compression_and_chunk_size_are_honoured(live, tmp_path, compression):
    path = tmp_path / "s.mcap"
    _write(
        path, live["results"][:40], RecordConfig(compression=compression, chunk_size=256 * 1024, image_format="jpeg")
    )
    with open(path, "rb") as stream:
        summary = make_reader(stream).get_summary()
    chunks = summary.chunk_indexes
    assert {c.compression for c in chunks} == {"" if compression == "none" else compression}
    assert len(chunks) >= 10 and all(c.uncompressed_size < 256 * 1024 + 200_000 for c in chunks)
    assert Session(path).decisions() == [(r.decision, r.event) for r in live["results"][:40]]


def test_raw_images_are_the_frames_byte_for_byte(live, tmp_path):
    path = tmp_path / "raw.mcap"
    _write(path, live["results"][:10], RecordConfig(image_format="raw"))
    images = _messages_by_topic(path)[TOPIC_RAW_IMAGE]
    assert len(images) == 10
    for result, (*_, image) in zip(live["results"], images, strict=False):
        assert (image.encoding, image.width, image.height, image.step) == ("bgr8", 768, 576, 768 * 3)
        assert image.data == result.frame.image.tobytes()


def test_split_by_size_gives_numbered_self_contained_parts(live, tmp_path):
    writer = _write(tmp_path / "long.mcap", live["results"], RecordConfig(split_size_mb=3.0, image_format="jpeg"))
    parts = writer.summary.paths
    assert [p.name for p in parts] == [f"long_{i:03d}.mcap" for i in range(len(parts))] and len(parts) >= 3
    frames = []
    for number, part in enumerate(parts):
        session = Session(part)  # each part opens on its own: metadata, schemas, summary
        assert session.session["part"] == str(number) and session.config.record.split_size_mb == 3.0
        states = [m for *_, m in _messages_by_topic(part)[TOPIC_STATE]]
        assert states[0].reason == "start" and states[-1].reason == ("final" if number == len(parts) - 1 else "split")
        frames += [decision.frame for decision, _ in session.decisions()]
        assert part.stat().st_size < 3e6 + 1.5e6  # split once past the limit, at a chunk boundary
    assert frames == list(range(FRAMES))


def test_drop_policy_records_every_dropped_frame(live, tmp_path):
    """A writer that cannot keep up (held on its first frame) makes the loop drop frames, each one on record."""
    info = _info(RecordConfig(backpressure="drop", queue_frames=2))
    recorder = Recorder(tmp_path / "drop.mcap", info)
    release = threading.Event()
    write_frame = recorder.writer.write_frame

    def slow_write(result):
        release.wait(timeout=30)
        write_frame(result)

    recorder.writer.write_frame = slow_write
    for result in live["results"][:30]:
        recorder.record(result)  # never blocks
    release.set()
    summary = recorder.close()
    assert summary.dropped > 0 and summary.frames + summary.dropped == 30
    session = Session(tmp_path / "drop.mcap")
    written = [decision.frame for decision, _ in session.decisions()]
    dropped = [m.frame for *_, m in _messages_by_topic(tmp_path / "drop.mcap")[TOPIC_DROPPED]]
    assert sorted(written + dropped) == list(range(30)) and not set(written) & set(dropped)
    assert session.recording["dropped_frames"] == str(len(dropped)) == str(summary.dropped)


SLOW_WRITE_S = 0.05  # what each frame costs the slow writer below; the frame loop hands one over in microseconds


def _record_with_a_slow_writer(results, path: Path, backpressure: str):
    """`results` recorded through a one-frame queue to a writer thread that takes SLOW_WRITE_S per frame:
    the summary, and the seconds the frame loop spent in record()."""
    recorder = Recorder(path, _info(RecordConfig(backpressure=backpressure, queue_frames=1)))
    write_frame = recorder.writer.write_frame

    def slow_write(result):
        time.sleep(SLOW_WRITE_S)
        write_frame(result)

    recorder.writer.write_frame = slow_write
    start = time.perf_counter()
    for result in results:
        recorder.record(result)
    handing = time.perf_counter() - start
    return recorder.close(), handing


def test_block_policy_loses_nothing_with_a_slow_writer(live, tmp_path):
    """The loop waits for the writer: frame 19 is queued only once the writer took frame 18, after 18 slow writes."""
    summary, handing = _record_with_a_slow_writer(live["results"][:20], tmp_path / "block.mcap", "block")
    assert handing >= 18 * SLOW_WRITE_S  # the writer was slow, and the loop waited for it
    assert summary.dropped == 0 and summary.frames == 20
    session = Session(tmp_path / "block.mcap")
    assert [d.frame for d, _ in session.decisions()] == list(range(20))
    assert TOPIC_DROPPED not in _messages_by_topic(tmp_path / "block.mcap")
    assert session.recording["dropped_frames"] == "0"


def test_drop_policy_drops_frames_with_the_same_slow_writer(live, tmp_path):
    """The counterpart: the same writer under "drop" loses frames (the loop never waits), each one counted."""
    summary, _ = _record_with_a_slow_writer(live["results"][:20], tmp_path / "drop.mcap", "drop")
    assert summary.dropped > 0 and summary.frames + summary.dropped == 20
    written = [d.frame for d, _ in Session(tmp_path / "drop.mcap").decisions()]
    dropped = [m.frame for *_, m in _messages_by_topic(tmp_path / "drop.mcap")[TOPIC_DROPPED]]
    assert len(dropped) == summary.dropped and sorted(written + dropped) == list(range(20))
    assert Session(tmp_path / "drop.mcap").recording["dropped_frames"] == str(summary.dropped)


def test_existing_file_is_not_overwritten_and_bad_folder_is_a_clear_error(live, tmp_path):
    path = tmp_path / "kept.mcap"
    path.write_bytes(b"field session")
    with pytest.raises(RecorderError, match="exists: pass --overwrite"):
        SessionWriter(path, _info(RecordConfig()))
    assert path.read_bytes() == b"field session"
    with pytest.raises(RecorderError, match="does not exist"):
        SessionWriter(tmp_path / "missing" / "s.mcap", _info(RecordConfig()))
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--record", str(path), "--max-frames", "2"])
    assert result.exit_code == 1 and f"--record {path}: exists (pass --overwrite to replace it)" in result.output
    assert path.read_bytes() == b"field session"


def test_a_session_of_another_schema_version_is_refused(live, tmp_path):
    from mcap.writer import Writer

    path = tmp_path / "v9.mcap"
    with open(path, "wb") as stream:
        writer = Writer(stream)
        writer.start("carpe", "carpe 9")
        writer.add_metadata("carpe.session", {"schema_version": "9", "carpe_version": "9.0"})
        writer.finish()
    with pytest.raises(SessionError, match="schema version 9"):
        Session(path)
    result = CliRunner().invoke(main, ["info", str(path)])
    assert result.exit_code == 1 and "schema version 9" in result.output


def test_split_by_source_duration(live, tmp_path):
    writer = _write(tmp_path / "timed.mcap", live["results"], RecordConfig(split_duration_s=5.0))
    parts = writer.summary.paths
    assert len(parts) == 3  # 12 s of PETS at 10 fps: 0-4.9 s, 5-9.9 s, 10-11.9 s
    firsts = [Session(part).decisions()[0][0].frame for part in parts]
    assert firsts == [0, 50, 100]


def test_pose_channel_when_the_camera_is_configured(tmp_path):
    path = tmp_path / "pose.mcap"
    camera = [
        "camera.fx=700",
        "camera.fy=700",
        "camera.cx=384",
        "camera.cy=288",
        "camera.height_m=8",
        "camera.pitch_rad=0.6",
    ]
    run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        overrides=camera,
        max_frames=10,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET, overwrite=False, attach_models=False),
    )
    session = Session(path)
    poses = [message for *_, message in _messages_by_topic(path)["/carpe/target_pose"]]
    decisions = [decision for decision, _ in session.decisions() if decision.pose is not None]
    assert len(poses) == len(decisions) > 0
    for pose, decision in zip(poses, decisions, strict=True):
        assert (pose.frame, pose.target_id, pose.bearing_rad) == (
            decision.frame,
            decision.target_id,
            decision.pose.bearing_rad,
        )
        assert pose.HasField("distance_m") == (decision.pose.distance_m is not None)


@needs_faces
def test_faces_and_the_gallery_are_recorded(tmp_path):

    gallery = tmp_path / "gallery.json"
    for name in ("lin-manuel-miranda", "alex-lacamoire"):
        result = CliRunner().invoke(
            main, ["faces", "enroll", name, str(FACES / f"{name}.png"), "--gallery", str(gallery)]
        )
        assert result.exit_code == 0, result.output
    path, results = tmp_path / "faces.mcap", []
    run_pipeline(
        str(FACES / "short_hamilton_clip.mp4"),
        target_text="face:alex-lacamoire",
        overrides=[f"faces.gallery={gallery}", "faces.every_n_frames=2"],
        max_frames=8,
        progress=False,
        on_frame=results.append,
        recorder_factory=recorder_factory(path, "face:alex-lacamoire", overwrite=False, attach_models=False),
    )
    recorded = [codec.faces_from_pb(m) for *_, m in _messages_by_topic(path)["/carpe/faces"]]
    ran = [r for r in results if r.faces_ran]
    assert [f.frame_index for f in recorded] == [r.frame.index for r in ran] == [0, 2, 4, 6]
    for mine, result in zip(recorded, ran, strict=True):
        assert mine.names == result.faces.names and np.array_equal(mine.boxes, result.faces.boxes)
        assert np.array_equal(mine.distances, result.faces.distances)
        assert mine.vectors.tobytes() == result.faces.vectors.tobytes()
    assert "alex-lacamoire" in {name for f in recorded for name in f.names}
    with open(path, "rb") as stream:
        (attachment,) = make_reader(stream).iter_attachments()
    assert attachment.name == "gallery/gallery.json" and attachment.data == gallery.read_bytes()
    assert "dlib_face_recognition_resnet_v1" in Session(path).models
