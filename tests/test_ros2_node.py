"""carpe as a ROS 2 node, over real DDS between real processes (no mocks): `carpe ros2 play` plays a PETS clip as
sensor_msgs/Image with ROS 2 naming, `carpe run ros2:...` decides on it, and tests/ros2_listener.py (a third
process) keeps every message carpe publishes as the bytes that came off the wire, decoded here with rosbags.

Each test has its own ROS_DOMAIN_ID, so that tests (and runs beside them) never see each other's topics."""

from __future__ import annotations

import itertools
import json
import math
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, needs_pets

from carpe.boxes import box_iou
from carpe.config import CameraConfig
from carpe.runner import run_pipeline
from carpe.types import TargetPose
from recorder import codec
from recorder.format import TOPIC_DROPPED, TOPIC_TRACKS
from recorder.session import open_session
from replay.engine import Replay
from replay.groundtruth import load_mot_gt
from ros2node.messages import typestore
from ros2node.outputs import facing, target_point

ROOT = Path(__file__).resolve().parents[1]
LISTENER = Path(__file__).with_name("ros2_listener.py")
FRAMES = 60
# PETS seen by a camera 6 m up, tilted down 0.5 rad: the decisions carry a ground-plane pose (only the pose uses it)
CAMERA = [
    "camera.fx=700",
    "camera.fy=700",
    "camera.cx=384",
    "camera.cy=288",
    "camera.height_m=6",
    "camera.pitch_rad=0.5",
]
OUTPUT_TYPES = {
    "tracks": "vision_msgs/msg/Detection2DArray",
    "target_pose": "geometry_msgs/msg/PoseStamped",
    "target_present": "std_msgs/msg/Bool",
}
_domains = itertools.count(110 + os.getpid() % 60)


def _env(domain: int) -> dict[str, str]:
    return {**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONPATH": str(ROOT)}


def _carpe(domain: int, *args: str) -> subprocess.Popen:
    command = [sys.executable, "-m", "carpe", *args]
    return subprocess.Popen(
        command, env=_env(domain), cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )


def _play(domain: int, *args: str) -> subprocess.Popen:
    return _carpe(domain, "ros2", "play", str(PETS_VIDEO), "--topic", "/cam/image", *args)


def _play_paced(domain: int, frames: int, *args: str) -> subprocess.Popen:
    """PETS, reliable, with its own stamps, never more than two frames ahead of carpe's decisions."""
    paced = ("--reliable", "--stamps", "source", "--window", "2", "--fps", "0", "--max-frames", str(frames))
    return _play(domain, *paced, *args)


def _run_topic(domain: int, *args: str) -> subprocess.Popen:
    """`carpe run` on /cam/image, every frame in order, at PETS' rate."""
    return _carpe(domain, "run", "ros2:/cam/image", "--ros2-every-frame", "--fps", "10", "--quiet", *args)


def _listen(domain: int, out: Path, *selections: str) -> subprocess.Popen:
    command = [sys.executable, str(LISTENER), "/carpe", str(out), *selections]
    listener = subprocess.Popen(command, env=_env(domain), cwd=ROOT, stdout=subprocess.PIPE, text=True)
    assert listener.stdout.readline().strip() == "listening"
    return listener


def _finish(process: subprocess.Popen, timeout: float = 180) -> tuple[int, str, str]:
    try:
        out, err = process.communicate(timeout=timeout)
    except subprocess.TimeoutExpired:
        process.kill()
        out, err = process.communicate()
        raise AssertionError(f"{process.args} did not end: {err[-2000:]}") from None
    return process.returncode, out or "", err or ""


def _stop(listener: subprocess.Popen, out: Path) -> list[dict]:
    time.sleep(0.5)  # the last samples cross loopback
    listener.send_signal(signal.SIGTERM)
    listener.wait(timeout=30)
    return [json.loads(line) for line in out.read_text().splitlines()]


def _decisions(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


def _frame_of(message) -> int:
    return round((int(message.header.stamp.sec) * 10**9 + int(message.header.stamp.nanosec)) / 1e8)  # 10 fps


def test_the_pose_is_the_feet_in_the_frames_axes():
    camera = CameraConfig(fx=700, fy=700, cx=384, cy=288, height_m=2.0, pitch_rad=0.0)
    ahead = TargetPose(bearing_rad=0.0, distance_m=4.0)
    assert target_point(ahead, camera, optical=False) == pytest.approx((4.0, 0.0, -2.0))  # x forward, z up
    assert target_point(ahead, camera, optical=True) == pytest.approx((0.0, 2.0, 4.0))  # z forward, y down
    right = TargetPose(bearing_rad=math.atan(0.5), distance_m=4.0)  # 2 m to the right at 4 m
    assert target_point(right, camera, optical=False) == pytest.approx((4.0, -2.0, -2.0))
    tilted = CameraConfig(fx=700, fy=700, cx=384, cy=288, height_m=2.0, pitch_rad=math.pi / 6)
    # optical axis 30 degrees down: y = 2 cos 30 - 4 sin 30 = 1.732 - 2, z = 4 cos 30 + 2 sin 30 = 3.464 + 1
    assert target_point(ahead, tilted, optical=True) == pytest.approx((0.0, math.sqrt(3) - 2.0, 2 * math.sqrt(3) + 1.0))
    assert target_point(TargetPose(0.0, None, "none"), camera, optical=True) is None
    quarter = facing((1.0, 1.0, 0.0), optical=False)  # 45 degrees to the left: yaw pi/4 about z
    assert (quarter.z, quarter.w) == pytest.approx((math.sin(math.pi / 8), math.cos(math.pi / 8)))


@pytest.fixture(scope="module")
def file_decisions(tmp_path_factory) -> list[dict]:
    """The same clip and settings from the video file, in this process."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    path = tmp_path_factory.mktemp("file") / "decisions.jsonl"
    run_pipeline(
        str(PETS_VIDEO), PETS_TARGET, overrides=CAMERA, decisions_path=str(path), max_frames=FRAMES, progress=False
    )
    return _decisions(path)


@pytest.fixture(scope="module")
def topic_run(tmp_path_factory):
    """PETS played reliable and paced by carpe's own decisions (window 2), every frame decided, recorded."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    folder = tmp_path_factory.mktemp("ros2")
    domain = next(_domains)
    listener = _listen(domain, folder / "wire.jsonl")
    settings = [a for key in CAMERA for a in ("--set", key)]
    outputs = ["--decisions", str(folder / "decisions.jsonl"), "--record", str(folder / "session.mcap")]
    run = _run_topic(domain, "--target", PETS_TARGET, *settings, "--max-frames", str(FRAMES), *outputs)
    player = _play_paced(domain, FRAMES)
    code, out, err = _finish(run)
    assert code == 0, err[-3000:]
    assert _finish(player)[0] == 0
    return folder, out, _stop(listener, folder / "wire.jsonl")


@needs_pets
def test_a_topic_run_decides_as_the_file_run_frame_for_frame(topic_run, file_decisions):
    folder, out, _ = topic_run
    assert "ros2:/cam/image (sensor_msgs/msg/Image, domain" in out and f"{FRAMES} frames at 10 fps" in out
    assert _decisions(folder / "decisions.jsonl") == file_decisions
    session = open_session(folder / "session.mcap")
    assert str(session.session["source"]).startswith("ros2:/cam/image")
    assert Replay(folder / "session.mcap").run(verify=True).verified


@needs_pets
def test_every_published_message_is_what_rosbags_reads_and_writes(topic_run, file_decisions):
    folder, _, wire = topic_run
    store = typestore()
    by_topic: dict[str, list] = {name: [] for name in OUTPUT_TYPES}
    for record in wire:
        raw = bytes.fromhex(record["cdr"])
        message = store.deserialize_cdr(raw, OUTPUT_TYPES[record["topic"]])
        again = bytes(store.serialize_cdr(message, OUTPUT_TYPES[record["topic"]]))
        assert raw[: len(again)] == again and set(raw[len(again) :]) <= {0}  # DDS pads a sample to 4 bytes
        by_topic[record["topic"]].append(message)
    assert len(by_topic["tracks"]) == len(by_topic["target_present"]) == FRAMES
    session = open_session(folder / "session.mcap")
    recorded = {
        tracks.frame_index: tracks
        for tracks in (codec.tracks_from_pb(m) for _, _, m in session.messages([TOPIC_TRACKS]))
    }
    for message, decision in zip(by_topic["tracks"], file_decisions, strict=True):
        frame = _frame_of(message)
        assert frame == decision["frame"] and message.header.frame_id == "camera_optical_frame"
        assert [int(d.id) for d in message.detections] == recorded[frame].ids.tolist()
        targets = [int(d.id) for d in message.detections if d.results[0].hypothesis.class_id == "target"]
        assert targets == ([] if decision["target_id"] is None else [decision["target_id"]])
        for detection, box in zip(message.detections, recorded[frame].boxes, strict=True):
            x1, y1, x2, y2 = (float(v) for v in box)
            assert (detection.bbox.center.position.x, detection.bbox.size_x) == pytest.approx(((x1 + x2) / 2, x2 - x1))
    assert [m.data for m in by_topic["target_present"]] == [d["target_id"] is not None for d in file_decisions]
    with_position = [d for d in file_decisions if d.get("distance_m") is not None]
    assert len(by_topic["target_pose"]) == len(with_position) > 0
    camera = CameraConfig(fx=700, fy=700, cx=384, cy=288, height_m=6, pitch_rad=0.5)
    for pose, decision in zip(by_topic["target_pose"], with_position, strict=True):
        assert _frame_of(pose) == decision["frame"]
        expected = target_point(TargetPose(decision["bearing_rad"], decision["distance_m"]), camera, optical=True)
        assert (pose.pose.position.x, pose.pose.position.y, pose.pose.position.z) == pytest.approx(expected, abs=1e-3)


@needs_pets
def test_no_publisher_names_the_topics_it_does_see(tmp_path):
    domain = next(_domains)
    player = _play(domain, "--topic", "/other/image", "--max-frames", "100", "--fps", "5")  # a reader is never found
    try:
        time.sleep(1.0)
        code, _, err = _finish(_carpe(domain, "run", "ros2:/cam/nobody", "--ros2-wait", "2", "--quiet"))
    finally:
        player.kill()
        player.wait()
    assert code == 1
    assert "no publisher within 2 s on ROS_DOMAIN_ID" in err and "/other/image (sensor_msgs/msg/Image)" in err
    assert "Traceback" not in err


def test_a_topic_of_another_type_is_refused_with_its_type():
    from cyclonedds.domain import DomainParticipant
    from cyclonedds.pub import DataWriter
    from cyclonedds.topic import Topic

    from ros2node.messages import String

    domain = next(_domains)
    participant = DomainParticipant(domain)
    writer = DataWriter(participant, Topic(participant, "rt/cam/words", String))
    code, _, err = _finish(_carpe(domain, "run", "ros2:/cam/words", "--ros2-wait", "5", "--quiet"))
    assert code == 1 and "ros2:/cam/words is published as std_msgs/msg/String, not as sensor_msgs/msg/Image" in err
    del writer


@needs_pets
def test_a_publisher_that_stops_ends_the_run_cleanly_and_the_session_replays(tmp_path):
    domain = next(_domains)
    run = _run_topic(domain, "--ros2-wait", "3", "--record", str(tmp_path / "s.mcap"))
    assert _finish(_play_paced(domain, 15, "--compressed"))[0] == 0
    code, out, err = _finish(run)
    assert code == 0, err[-2000:]
    assert "ros2:/cam/image (sensor_msgs/msg/CompressedImage" in out and "15 frames at 10 fps" in out
    assert "the source ended: no frame on ros2:/cam/image for 3 s after frame 14 (its publisher stopped?)" in out
    assert open_session(tmp_path / "s.mcap").recording["ended"].startswith("no frame on ros2:")
    assert Replay(tmp_path / "s.mcap").run(verify=True).verified


@needs_pets
def test_a_pipeline_behind_its_camera_takes_the_newest_frame_and_counts_the_skipped(tmp_path):
    domain = next(_domains)
    run = _carpe(domain, "run", "ros2:/cam/image", "--ros2-wait", "3", "--quiet", "--record", str(tmp_path / "s.mcap"))
    player = _play(domain, "--fps", "30", "--max-frames", "90")  # sensor QoS, three times PETS' rate
    assert _finish(player)[0] == 0
    code, out, err = _finish(run)
    assert code == 0, err[-2000:]
    session = open_session(tmp_path / "s.mcap")
    closing = session.recording
    skipped, decided = int(closing["skipped_by_source"]), int(closing["frames"])
    assert skipped > 0 and decided + skipped <= 90 and f"{skipped} of them skipped by the source" in out
    causes = {m.cause for _, _, m in session.messages([TOPIC_DROPPED])}
    assert causes == {"source"} and session.count(TOPIC_DROPPED) == skipped
    assert Replay(tmp_path / "s.mcap").run(verify=True).verified


@needs_pets
def test_the_target_is_switched_live_from_the_select_topics_and_a_replay_makes_the_same_switches(tmp_path):
    domain = next(_domains)
    frames = 95
    # once frame 41 is decided, a spec that does not parse, then gt person 11's box on frame 40 (where the operator
    # saw them; they have moved on since); once frame 71 is, a click on gt person 13 in the image of frame 70
    selections = ("41=box:oops", "41=box:573,235,31,98@40", "71=click:605,260@70")
    listener = _listen(domain, tmp_path / "wire.jsonl", *selections)
    outputs = ["--decisions", str(tmp_path / "d.jsonl"), "--record", str(tmp_path / "s.mcap")]
    run = _run_topic(domain, "--target", PETS_TARGET, "--max-frames", str(frames), *outputs)
    player = _play_paced(domain, frames)
    code, out, err = _finish(run)
    assert code == 0, err[-3000:]
    _finish(player)
    _stop(listener, tmp_path / "wire.jsonl")
    assert "/carpe/select_target: 'box:oops' ignored" in err
    switches = open_session(tmp_path / "s.mcap").switches()
    (box_at, box), (point_at, point) = sorted(switches.items())
    assert 41 < box_at < 50 and str(box.target) == "box:573,235,31,98@40"
    assert 71 < point_at < 80 and str(point.target) == "point:605,260@70"
    assert box.origin == "ros2:/carpe/select_target" and point.origin == "ros2:/carpe/select_point"
    assert f"target switched 2 time(s): box:573,235,31,98@40 at frame {box_at}, point:605,260@70 at frame" in out
    decisions = _decisions(tmp_path / "d.jsonl")
    for gt_ids, frames_on in (([11], range(box_at, point_at)), ([13], range(point_at, frames))):
        gt = load_mot_gt(PETS_GT, gt_ids)
        reported = [f for f in frames_on if decisions[f]["box"] is not None]
        on = [f for f in reported if box_iou(np.asarray(gt[f]), np.asarray([decisions[f]["box"]]))[0] >= 0.5]
        assert len(on) >= 0.95 * len(reported) and len(reported) >= 0.8 * len(frames_on)
    assert Replay(tmp_path / "s.mcap").run(verify=True).verified


@needs_pets
def test_ctrl_c_while_the_camera_is_silent_ends_the_run_at_once_with_every_output_closed(tmp_path):
    domain = next(_domains)
    outputs = ["--record", str(tmp_path / "s.mcap"), "--decisions", str(tmp_path / "d.jsonl")]
    run = _run_topic(domain, "--ros2-wait", "0", *outputs)
    assert _finish(_play_paced(domain, 12))[0] == 0  # every frame decided: carpe now waits for one that never comes
    stopped = time.monotonic()
    run.send_signal(signal.SIGINT)
    code, out, err = _finish(run, timeout=30)
    assert code == 130 and time.monotonic() - stopped < 10, err[-2000:]
    assert "12 frames at 10 fps (interrupted" in out
    assert open_session(tmp_path / "s.mcap").recording["ended"] == "stopped by SIGINT"
    assert len((tmp_path / "d.jsonl").read_text().splitlines()) == 12
    assert Replay(tmp_path / "s.mcap").run(verify=True).verified
