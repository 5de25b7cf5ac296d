"""Real `carpe run --record` processes killed, stopped and starved of disk; `carpe recover` brings them back."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from click.testing import CliRunner
from mcap.reader import make_reader

from carpe.cli import main
from carpe.decisions_io import read_decisions
from recorder.format import PER_FRAME_TOPICS, TOPIC_DECISION, TOPIC_IMAGE
from recorder.recover import recover
from recorder.session import Session
from replay.engine import Replay
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets

pytestmark = needs_pets

CHUNK = 512 * 1024  # small chunks: several per second of video, so a kill lands between many of them
CARPE = [sys.executable, "-m", "carpe.cli"]


def _start(record: Path, *extra: str, preexec=None) -> subprocess.Popen:
    command = [*CARPE, "run", str(PETS_VIDEO), "--target", PETS_TARGET, "--quiet"]
    command += ["--record", str(record), "--set", f"record.chunk_size={CHUNK}", *extra]
    # JPEG images: the sizes waited for below count its chunks (the default H.264 writes a tenth of the bytes)
    command += ["--set", "record.image_format=jpeg"]
    return subprocess.Popen(
        command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, preexec_fn=preexec, cwd=Path.cwd()
    )


def _wait_for_size(path: Path, size: int, process: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if path.exists() and path.stat().st_size >= size:
            return
        if process.poll() is not None:
            pytest.fail(f"carpe run ended early: {process.communicate()}")
        time.sleep(0.05)
    process.kill()
    pytest.fail(f"{path} did not reach {size} bytes")


def _frames_by_topic(path: Path) -> dict[str, list[int]]:
    frames: dict[str, list[int]] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=True):
            frames.setdefault(channel.topic, []).append(message.sequence)
    return frames


def test_sigkill_then_recover_keeps_every_complete_chunk(tmp_path):
    broken, fixed = tmp_path / "killed.mcap", tmp_path / "fixed.mcap"
    process = _start(broken)
    _wait_for_size(broken, 8 * CHUNK, process)
    process.send_signal(signal.SIGKILL)
    process.wait(timeout=30)
    assert process.returncode == -signal.SIGKILL
    with pytest.raises(Exception, match="truncated"):
        Session(broken)
    size_at_kill = broken.stat().st_size

    result = CliRunner().invoke(main, ["recover", str(broken), str(fixed), "--quiet"])
    assert result.exit_code == 0, result.output
    report = recover(broken, tmp_path / "again.mcap")  # the same, through the API, for the numbers
    assert report.bytes_total == size_at_kill and not report.complete_input
    # at most the last, unfinished chunk is lost (a JPEG chunk hardly compresses: compressed ~ chunk size)
    assert report.bytes_total - report.bytes_read <= CHUNK + 256 * 1024

    session = Session(fixed)  # valid, indexed, with summary and the session's metadata
    frames = _frames_by_topic(fixed)
    count = len(frames[TOPIC_IMAGE])
    assert count >= 8 and frames[TOPIC_IMAGE] == list(range(count))  # every frame from the first, in order
    for topic in (TOPIC_IMAGE, *PER_FRAME_TOPICS[1:]):  # a frame's messages may straddle the last good chunk
        assert frames[topic] == list(range(len(frames[topic]))) and count - 1 <= len(frames[topic]) <= count + 1
    decisions = session.decisions()
    assert [d.frame for d, _ in decisions] == frames[TOPIC_DECISION]
    assert session.config.record.chunk_size == CHUNK and session.recording == {}  # the closing record never came
    # and the rebuilt file replays: every complete frame decided exactly as recorded
    summary = Replay(fixed).run(verify=True)
    assert summary.verified and summary.frames == len(decisions) and len(summary.incomplete_frames) <= 1


@pytest.mark.parametrize(("stop", "code"), [(signal.SIGTERM, 143), (signal.SIGINT, 130)], ids=["SIGTERM", "SIGINT"])
def test_sigterm_and_ctrl_c_finish_the_file_cleanly(tmp_path, stop, code):
    path, decisions = tmp_path / "stopped.mcap", tmp_path / "stopped.jsonl"
    process = _start(path, "--decisions", str(decisions))
    _wait_for_size(path, 4 * CHUNK, process)
    process.send_signal(stop)
    out, err = process.communicate(timeout=60)
    assert process.returncode == code, err
    assert "interrupted" in out
    session = Session(path)  # complete: footer, summary, closing metadata
    assert session.recording["ended"] == f"stopped by {stop.name}"
    assert session.decision_records() == read_decisions(decisions)
    assert int(session.recording["frames"]) == len(session.decisions()) > 0


def _limit_file_size(limit: int):
    def apply() -> None:
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, limit))

    return apply


def test_a_full_disk_is_a_clear_error_and_the_file_recovers(tmp_path):
    """RLIMIT_FSIZE makes a write fail like a full disk (EFBIG; Python ignores SIGXFSZ)."""
    broken, fixed = tmp_path / "full.mcap", tmp_path / "fixed.mcap"
    limit = 6 * CHUNK
    process = _start(broken, preexec=_limit_file_size(limit))
    out, err = process.communicate(timeout=300)
    assert process.returncode == 1, (out, err)
    assert "recording to" in err and "File too large" in err and "carpe recover" in err
    assert "Traceback" not in err
    assert broken.stat().st_size <= limit
    report = recover(broken, fixed)
    assert report.messages > 0
    frames = _frames_by_topic(fixed)[TOPIC_IMAGE]
    assert len(frames) >= 3 and frames == list(range(len(frames)))


@pytest.mark.parametrize("command", ["info", "run"])
@pytest.mark.parametrize("content", ["garbage", "truncated", "empty"])
def test_truncated_or_garbage_sessions_are_clear_errors(tmp_path, command, content):
    path = tmp_path / f"{content}.mcap"
    if content == "garbage":
        path.write_bytes(os.urandom(4096))
    elif content == "empty":
        path.write_bytes(b"")
    else:
        whole = tmp_path / "whole.mcap"
        result = CliRunner().invoke(
            main, ["run", str(PETS_VIDEO), "--max-frames", "12", "--quiet", "--record", str(whole)]
        )
        assert result.exit_code == 0, result.output
        data = whole.read_bytes()
        path.write_bytes(data[: len(data) // 2])
    result = CliRunner().invoke(main, [command, str(path)])
    assert result.exit_code == 1, result.output
    assert result.output.startswith("Error: ") and "Traceback" not in result.output
    expected = "not an MCAP file" if content != "truncated" else "truncated"
    assert expected in result.output


def test_an_unwritable_record_path_is_a_clear_error(tmp_path):
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--record", str(tmp_path / "no" / "s.mcap")])
    assert result.exit_code == 1 and "folder" in result.output and "does not exist" in result.output
    locked = tmp_path / "locked"
    locked.mkdir(mode=0o500)
    if os.access(locked, os.W_OK):
        return  # running as root: permissions do not stop us
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--record", str(locked / "s.mcap")])
    assert result.exit_code == 1 and "is not writable" in result.output  # checked before the models load


def _children(pid: int) -> list[int]:
    with open(f"/proc/{pid}/task/{pid}/children") as file:
        return [int(child) for child in file.read().split()]


def _alive(pid: int) -> bool:
    try:
        with open(f"/proc/{pid}/stat") as file:
            return file.read().split(") ")[-1][0] != "Z"  # a zombie has exited
    except FileNotFoundError:
        return False


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="needs /proc to list child processes")
def test_sigterm_stops_an_adapting_run_and_its_trainer(tmp_path):
    path = tmp_path / "adapting.mcap"
    process = _start(path, "--adapt", "--adapt-every", "40", "--adapt-steps", "3")
    _wait_for_size(path, 30 * CHUNK, process)
    children = _children(process.pid)
    assert children  # the trainer process (and multiprocessing's resource tracker)
    process.send_signal(signal.SIGTERM)
    out, err = process.communicate(timeout=60)
    assert process.returncode == 143, err
    session = Session(path)
    assert session.recording["ended"] == "stopped by SIGTERM"
    summary = Replay(path).run(verify=True)  # with whatever swaps happened before the stop
    assert summary.verified, summary.first_difference
    assert len(summary.swaps) == len(session.swaps())
    deadline = time.monotonic() + 15
    while any(_alive(pid) for pid in children) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not any(_alive(pid) for pid in children), "the trainer outlived the run"
