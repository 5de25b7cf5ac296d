"""The camera channel as H.264 video (recorder/video.py): what Foxglove's reader and PyAV read, random access, and
the readers of images on a video session (range replay, recover, LeRobot and ROS 2 export, `carpe info`)."""

from __future__ import annotations

import json
import shutil
import subprocess
from itertools import islice
from pathlib import Path

import av
import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from conftest import PETS_TARGET, PETS_VIDEO, needs_pets, record_session
from mcap.reader import make_reader

from carpe.cli import main
from recorder.format import TOPIC_DECISION, TOPIC_VIDEO
from recorder.recover import recover
from recorder.session import Session
from recorder.video import ImageReader, is_keyframe, video_link
from replay.engine import Replay

pytestmark = needs_pets
ROOT = Path(__file__).resolve().parents[1]
PSNR_FLOOR = 33.0  # dB, every frame against the source (measured 34.3 min, 36.9 mean on PETS at crf 28)


def _source_frames(count: int) -> list[np.ndarray]:
    capture = cv2.VideoCapture(str(PETS_VIDEO))
    return [capture.read()[1] for _ in range(count)]


def _video(path: Path) -> list[tuple[int, int, bytes]]:
    """(frame, log time, H.264 bytes) of the session's video channel, in file order."""
    session = Session(path)
    return [(i, stamp, bundle[TOPIC_VIDEO].data) for i, stamp, bundle in session.frames([TOPIC_VIDEO])]


def test_the_default_records_h264_that_pyav_decodes(pets_session):
    session = Session(pets_session)
    assert session.image_topic() == TOPIC_VIDEO and session.config.record.image_format == "h264"
    messages = _video(pets_session)
    assert [i for i, _, _ in messages] == list(range(200))
    decoder = av.CodecContext.create("h264", "r")  # a plain decoder, in order: no carpe code
    source = _source_frames(200)
    psnr = []
    for index, _, data in messages:
        (picture,) = decoder.decode(av.Packet(data))  # one picture per message: no B-frames, no delay
        psnr.append(cv2.PSNR(picture.to_ndarray(format="bgr24"), source[index]))
    assert min(psnr) >= PSNR_FLOOR, (min(psnr), float(np.mean(psnr)))
    keyframes = [i for i, _, data in messages if is_keyframe(data)]
    assert keyframes == list(range(0, 200, session.config.record.keyframe_every))
    assert all(video_link(data) == (i - i % 20, -1 if i % 20 == 0 else i - 1) for i, _, data in messages)


def test_a_frame_out_of_order_decodes_as_in_order(pets_session):
    session = Session(pets_session)
    messages = {i: (stamp, bundle[TOPIC_VIDEO]) for i, stamp, bundle in session.frames([TOPIC_VIDEO])}
    in_order = ImageReader(session)
    expected = {i: in_order.image(i, *messages[i]) for i in range(60)}
    seeking = ImageReader(session)
    for index in (37, 5, 59, 20, 21, 40, 39, 0):
        assert np.array_equal(seeking.image(index, *messages[index]), expected[index]), index


def _node_prefix(tmp_path_factory) -> Path:
    if shutil.which("node") is None or shutil.which("npm") is None:
        pytest.skip("needs node and npm (Foxglove's TypeScript MCAP reader)")
    prefix = tmp_path_factory.mktemp("node")
    install = ["npm", "install", "--prefix", str(prefix), "--no-audit", "--no-fund", "@mcap/core@2.2.2", "fzstd@0.1.1"]
    if subprocess.run(install, capture_output=True, timeout=300).returncode != 0:
        pytest.skip("needs node and npm: npm could not install @mcap/core and fzstd (offline?)")
    return prefix


def test_foxglove_typescript_reader_reads_the_video_channel(pets_session, tmp_path_factory):
    prefix = _node_prefix(tmp_path_factory)
    script = ROOT / "benchmarks" / "foxglove_read_video.mjs"
    run = subprocess.run(["node", str(script), str(pets_session), str(prefix)], capture_output=True, text=True)
    assert run.returncode == 0, run.stdout + run.stderr
    found = json.loads(run.stdout)
    assert found["topic"] == TOPIC_VIDEO and found["schema"] == "foxglove.CompressedVideo"
    assert (found["messages"], found["keyframes"], found["formats"]) == (200, 10, ["h264"])


def test_a_range_replay_output_starts_with_a_decodable_frame(pets_session, tmp_path):
    out = tmp_path / "range.mcap"
    job = Replay(pets_session, from_stage="extractor", start=33, end=60)
    assert "frames decoded from the recorded H.264 video (lossy" in job.describe().splitlines()[0]
    assert job.origin is not None  # it starts from a snapshot, decoding from the keyframe before it
    summary = job.run(out=out)
    assert summary.frames == 27
    replayed, recorded = _video(out), {i: data for i, _, data in _video(pets_session)}
    assert [i for i, _, _ in replayed] == list(range(33, 60))
    assert is_keyframe(replayed[0][2])  # re-encoded from frame 33 until the recorded keyframe at 40
    decoder = av.CodecContext.create("h264", "r")
    assert all(len(decoder.decode(av.Packet(data))) == 1 for _, _, data in replayed)
    assert all(data == recorded[i] for i, _, data in replayed if i >= 40)  # copied from the keyframe on
    assert all(data != recorded[i] for i, _, data in replayed if i < 40)


def test_recover_keeps_the_video_and_says_which_frames_do_not_decode(tmp_path):
    path = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "s.mcap", 50, ["record.chunk_size=100000"])
    with open(path, "rb") as stream:
        chunks = sorted(make_reader(stream).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    damaged = chunks[3]
    data = bytearray(path.read_bytes())
    middle = damaged.chunk_start_offset + damaged.chunk_length // 2
    data[middle : middle + 64] = bytes(64)  # the chunk fails its CRC
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(data)
    report = recover(broken, tmp_path / "fixed.mcap")
    lost = {frame for first, last in report.frames_lost for frame in range(first, (last or 49) + 1)}
    undecodable = {frame for first, last in report.frames_undecodable for frame in range(first, last + 1)}
    assert lost and undecodable and "kept but undecodable" in report.describe()
    session = Session(tmp_path / "fixed.mcap")
    kept = {i: (stamp, bundle[TOPIC_VIDEO]) for i, stamp, bundle in session.frames([TOPIC_VIDEO])}
    reader = ImageReader(session)
    decoded = {i for i in kept if reader.image(i, *kept[i]) is not None}
    assert decoded == set(kept) - undecodable
    assert min(undecodable) > min(lost)
    after = sorted(decoded - set(range(min(lost))))
    assert after and after[0] % 20 == 0  # decoding resumes at a keyframe
    # a replay from frames reports the undecodable frames as incomplete instead of decoding garbage
    summary = Replay(tmp_path / "fixed.mcap", from_stage="extractor").run()
    assert undecodable <= set(summary.incomplete_frames)


def test_lerobot_and_ros2_exports_of_a_video_session(pets_session, tmp_path):
    from recorder.lerobot import export_session as export_lerobot
    from recorder.ros2_export import export_session as export_ros2

    done = export_lerobot(pets_session, tmp_path / "dataset", max_frames=40, vcodec="h264")
    assert (done["frames"], done["skipped_frames"]) == (40, 0)
    counts = export_ros2(pets_session, tmp_path / "bag.mcap")
    assert counts["/camera/image_raw/compressed"] == 200
    session = Session(pets_session)
    reader = ImageReader(session)
    recorded = [reader.image(i, s, b[TOPIC_VIDEO]) for i, s, b in islice(session.frames([TOPIC_VIDEO]), 5)]
    with open(tmp_path / "bag.mcap", "rb") as stream:
        from mcap_ros2.decoder import DecoderFactory

        bag = make_reader(stream, decoder_factories=[DecoderFactory()])
        images = [m for _, c, _, m in bag.iter_decoded_messages() if c.topic == "/camera/image_raw/compressed"]
    for image, expected in zip(images, recorded, strict=False):
        assert image.format == "jpeg"
        jpeg = cv2.imdecode(np.frombuffer(bytes(image.data), np.uint8), cv2.IMREAD_COLOR)
        assert cv2.PSNR(jpeg, expected) > 35.0  # the video's frame, JPEG q90 on top


def test_info_shows_the_video_channel(pets_session):
    shown = CliRunner().invoke(main, ["info", str(pets_session)])
    assert shown.exit_code == 0, shown.output
    assert f"images      h264 on {TOPIC_VIDEO}, 200 frames (foxglove.CompressedVideo" in shown.output
    as_json = json.loads(CliRunner().invoke(main, ["info", str(pets_session), "--json"]).output)
    assert as_json["images"]["format"] == "h264" and as_json["images"]["keyframe_every"] == 20
    assert Session(pets_session).count(TOPIC_DECISION) == 200
