"""`carpe run --live`: a real WebSocket client speaking Foxglove's protocol against a real `carpe run` process.

The client knows nothing of carpe's code: it decodes what it receives with the schemas the server advertised
(protobuf FileDescriptorSets, built into message classes here), as Foxglove does.
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import re
import socket
import subprocess
import sys
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from click.testing import CliRunner
from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

from carpe.cli import main
from carpe.decisions_io import read_decisions
from tests.conftest import FACES, PETS_TARGET, PETS_VIDEO, needs_faces, needs_pets

websockets = pytest.importorskip("websockets")

SUBPROTOCOL = "foxglove.sdk.v1"
IMAGE = "/camera/image/compressed"
DECISION = "/carpe/decision"
ANNOTATIONS = "/camera/annotations"
MESSAGE_DATA = 0x01  # the binary opcode of a server's messageData: u8 op, u32 subscription, u64 log time, payload


def _start_run(tmp_path: Path, frames: int, *extra: str) -> tuple[subprocess.Popen, int]:
    """`carpe run PETS --live 127.0.0.1:0` (a free port): the process and the port it printed it serves on."""
    process = subprocess.Popen(
        [sys.executable, "-m", "carpe.cli", "run", str(PETS_VIDEO), "--target", PETS_TARGET, "--quiet"]
        + ["--max-frames", str(frames), "--decisions", str(tmp_path / "d.jsonl"), "--live", "127.0.0.1:0", *extra],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert process.stderr is not None
    line = process.stderr.readline()  # printed as soon as the server listens, before the models load
    found = re.search(r"live view: ws://127\.0\.0\.1:(\d+)", line)
    if found is None:
        process.kill()
        pytest.fail(f"no live view line: {line!r} {process.communicate()}")
    return process, int(found.group(1))


def _finish(process: subprocess.Popen, timeout: float = 120) -> str:
    stdout, stderr = process.communicate(timeout=timeout)
    assert process.returncode == 0, stdout + stderr
    return stdout


def _message_class(channel: dict) -> type:
    """The message class of an advertised channel, from its FileDescriptorSet alone."""
    assert channel["encoding"] == "protobuf" and channel["schemaEncoding"] == "protobuf"
    files = list(descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"])).file)
    pool, added = descriptor_pool.DescriptorPool(), set()
    while files:  # dependencies first, whatever order the set lists them in
        ready = [f for f in files if set(f.dependency) <= added]
        assert ready, f"unresolvable imports in the schema of {channel['topic']}"
        for f in ready:
            pool.Add(f)
            added.add(f.name)
            files.remove(f)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


async def _handshake(port: int, **connect):
    """Connect (the server is up before the process prints its port), read serverInfo and the advertise."""
    ws = await websockets.connect(f"ws://127.0.0.1:{port}", subprotocols=[SUBPROTOCOL], max_size=None, **connect)
    assert ws.subprotocol == SUBPROTOCOL
    info = json.loads(await ws.recv())
    assert info["op"] == "serverInfo" and info["name"] == "carpe"
    advertise = json.loads(await ws.recv())
    assert advertise["op"] == "advertise"
    return ws, {channel["topic"]: channel for channel in advertise["channels"]}


def _split(data: bytes) -> tuple[int, int, bytes]:
    assert data[0] == MESSAGE_DATA
    return int.from_bytes(data[1:5], "little"), int.from_bytes(data[5:13], "little"), data[13:]


async def _read_until_closed(ws, timeout: float) -> list[tuple[int, int, bytes]]:
    received = []
    try:
        async with asyncio.timeout(timeout):
            async for message in ws:
                if isinstance(message, bytes):
                    received.append(_split(message))
    except websockets.ConnectionClosed:
        pass
    return received


def _video_size() -> tuple[int, int]:
    capture = cv2.VideoCapture(str(PETS_VIDEO))
    size = int(capture.get(cv2.CAP_PROP_FRAME_WIDTH)), int(capture.get(cv2.CAP_PROP_FRAME_HEIGHT))
    capture.release()
    return size


@needs_pets
def test_a_foxglove_client_decodes_the_live_image_and_decisions(tmp_path):
    """Recorded and live at once: the client subscribes to the image, its annotations and the decision, receives
    every decision and the images the live view sent (at most 10 a second, each with its annotations), and what it
    decodes with the advertised schemas is a JPEG of the video's size and the run's own decisions."""
    frames = 40
    process, port = _start_run(tmp_path, frames, "--record", str(tmp_path / "s.mcap"))

    async def watch():
        ws, channels = await _handshake(port)
        assert {IMAGE, DECISION, ANNOTATIONS, "/carpe/target_pose", "/carpe/reid_state"} <= set(channels)
        subscriptions = {1: channels[IMAGE], 2: channels[DECISION], 3: channels[ANNOTATIONS]}
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": i, "channelId": c["id"]} for i, c in subscriptions.items()],
                }
            )
        )
        received = await _read_until_closed(ws, timeout=120)
        return subscriptions, received

    subscriptions, received = asyncio.run(watch())
    output = _finish(process)

    image_class, decision_class, annotations_class = (_message_class(subscriptions[i]) for i in (1, 2, 3))
    images = [(stamp, image_class.FromString(data)) for sub, stamp, data in received if sub == 1]
    decisions = [(stamp, decision_class.FromString(data)) for sub, stamp, data in received if sub == 2]
    annotations = [(stamp, annotations_class.FromString(data)) for sub, stamp, data in received if sub == 3]
    assert {sub for sub, _, _ in received} == {1, 2, 3}

    # The client subscribed while the models loaded, and it reads: it receives the decisions and images the live view
    # published. On a busy machine the publisher may fall behind the frame loop: those frames are dropped for the live
    # view (never waited for) and counted, and each costs the client that frame alone.
    recorded = read_decisions(tmp_path / "d.jsonl")
    assert len(recorded) == frames
    sent = re.search(
        rf"live: ws://127\.0\.0\.1:{port}, (\d+) frames published \((\d+) with an image\), (\d+) dropped", output
    )
    assert sent is not None, output
    published, with_image, dropped = (int(sent.group(i)) for i in (1, 2, 3))
    assert published + dropped == frames and dropped <= frames // 4, output
    assert frames // 2 <= len(decisions) <= published  # the sdk may drop from a slow client's outbox too
    assert 0 < len(images) <= with_image <= published
    image_stamps = [stamp for stamp, _ in images]
    assert image_stamps == sorted(set(image_stamps)) and set(image_stamps) <= {r["stamp_ns"] for r in recorded}
    assert [stamp for stamp, _ in annotations] == image_stamps  # each image with its own frame's annotations
    frame_at = {r["stamp_ns"]: r["frame"] for r in recorded}
    assert all(a.texts[-1].text.startswith(f"frame {frame_at[stamp]} ") for stamp, a in annotations)
    width, height = _video_size()
    for stamp, image in images:
        assert image.format == "jpeg" and image.frame_id == "camera"
        assert stamp == image.timestamp.seconds * 10**9 + image.timestamp.nanos  # the source's time, not the clock's
        pixels = cv2.imdecode(np.frombuffer(image.data, np.uint8), cv2.IMREAD_COLOR)
        assert pixels is not None and pixels.shape == (height, width, 3)
    numbers = [decision.frame for _, decision in decisions]
    assert numbers == sorted(set(numbers)) and set(numbers) <= set(range(frames))
    for stamp, decision in decisions:
        record = recorded[decision.frame]
        assert decision.frame == record["frame"] and stamp == decision.stamp_ns == record["stamp_ns"]
        assert decision.source == record["source"]
        assert (decision.target_id if decision.HasField("target_id") else None) == record["target_id"]
        if record["box"] is None:
            assert len(decision.box) == 0
        else:
            assert np.allclose(list(decision.box), record["box"], atol=0.01)
    assert sum(1 for r in recorded if r["target_id"] is not None) > frames // 2  # decisions worth comparing

    assert "clients seen 1" in output
    assert f"recorded {frames} frames (0 dropped)" in output  # the recorder, beside the live view, loses nothing


@needs_pets
def test_a_client_that_never_reads_does_not_hold_up_the_run(tmp_path):
    """A client subscribes to everything and never reads again: the run still processes and publishes every frame
    and ends; the server dropped what did not fit that client's outbox (it receives fewer than were published)."""
    frames = (
        150  # every frame's image (~10 MB of JPEG): more than the kernel's socket buffers and the sdk's outbox hold
    )
    process, port = _start_run(tmp_path, frames, "--live-image-hz", "0")

    async def stall():
        sock = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 16 * 1024)  # a slow link: a small window
        sock.connect(("127.0.0.1", port))
        # no keep-alive pings: a dead link does not close itself, the server has to give up on it
        ws, channels = await _handshake(port, sock=sock, max_queue=4, ping_interval=None)
        await ws.send(
            json.dumps(
                {
                    "op": "subscribe",
                    "subscriptions": [{"id": c["id"], "channelId": c["id"]} for c in channels.values()],
                }
            )
        )
        deadline = time.monotonic() + 60
        while process.poll() is None and time.monotonic() < deadline:  # never read while the run lasts
            await asyncio.sleep(0.2)
        ended = process.poll() is not None  # by itself, though this client never read nor closed its connection
        return ended, channels, await _read_until_closed(ws, timeout=20)  # then take what reached this client

    ended, channels, received = asyncio.run(stall())
    output = _finish(process)
    assert ended, "the run did not end while a client kept its connection open without reading"

    assert len(read_decisions(tmp_path / "d.jsonl")) == frames
    # every frame published, but for those the publisher itself fell behind on (a busy machine), counted
    sent = re.search(
        rf"live: ws://127\.0\.0\.1:{port}, (\d+) frames published \((\d+) with an image\), (\d+) dropped", output
    )
    assert sent is not None, output
    published, with_image, dropped = (int(sent.group(i)) for i in (1, 2, 3))
    assert published == with_image and published + dropped == frames and dropped <= frames // 4, output
    assert "clients seen 1" in output
    images = sum(1 for sub, _, _ in received if sub == channels[IMAGE]["id"])
    decisions = sum(1 for sub, _, _ in received if sub == channels[DECISION]["id"])
    assert 0 < images < frames and decisions < frames, (images, decisions)


@needs_pets
@pytest.mark.parametrize("address", ["127.0.0.1:notaport", "70000", "127.0.0.1:", "nohost.invalid:8765"])
def test_a_bad_live_address_is_one_line_before_the_models_load(address):
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--max-frames", "1", "--live", address])
    assert result.exit_code == 1, result.output
    assert result.output.startswith("Error: --live") and result.output.count("\n") == 1, result.output
    assert "frames at" not in result.output  # no frame was run


@needs_pets
def test_live_image_hz_needs_live():
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--live-image-hz", "5"])
    assert result.exit_code == 1 and result.output == "Error: --live-image-hz: only with --live\n", result.output


@needs_pets
def test_a_live_port_in_use_is_one_line_before_the_models_load():
    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        started = time.monotonic()
        result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--live", f"127.0.0.1:{port}"])
    assert result.exit_code == 1, result.output
    assert result.output.startswith(f"Error: --live 127.0.0.1:{port}: cannot serve the live view: ")
    assert "in use" in result.output and result.output.count("\n") == 1
    assert time.monotonic() - started < 5  # before the models load


@needs_faces
def test_the_live_stream_is_blurred_as_the_recording_is(tmp_path):
    """`record.blur_faces=all` with --record and --live: the recorder and the live view share one blur, and no face
    the privacy detector can find is left in any image the client receives, while the same frames of the camera
    show faces to it."""
    from recorder.privacy import privacy_detector

    frames = 12
    process = subprocess.Popen(
        [sys.executable, "-m", "carpe.cli", "run", str(FACES / "short_hamilton_clip.mp4"), "--quiet"]
        + ["--max-frames", str(frames), "--live", "127.0.0.1:0", "--live-image-hz", "0"]
        + ["--record", str(tmp_path / "s.mcap"), "--set", "record.blur_faces=all"],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    found = re.search(r"live view: ws://127\.0\.0\.1:(\d+)", process.stderr.readline())
    if found is None:
        process.kill()
        pytest.fail(f"no live view line: {process.communicate()}")

    async def watch():
        ws, channels = await _handshake(int(found.group(1)))
        await ws.send(json.dumps({"op": "subscribe", "subscriptions": [{"id": 1, "channelId": channels[IMAGE]["id"]}]}))
        return channels[IMAGE], await _read_until_closed(ws, timeout=120)

    channel, received = asyncio.run(watch())
    output = _finish(process)
    assert "faces blurred" in output
    image_class = _message_class(channel)
    live = [
        cv2.imdecode(np.frombuffer(image_class.FromString(data).data, np.uint8), cv2.IMREAD_COLOR)
        for *_, data in received
    ]
    assert frames // 2 <= len(live) <= frames  # every frame's image (--live-image-hz 0) from when it subscribed

    detector = privacy_detector()
    capture = cv2.VideoCapture(str(FACES / "short_hamilton_clip.mp4"))
    camera = [capture.read()[1] for _ in range(frames)]
    capture.release()
    assert sum(len(detector.detect(image)[0]) > 0 for image in camera) >= frames // 2  # faces there to blur
    assert all(len(detector.detect(image)[0]) == 0 for image in live)
