"""Damaged sessions (flipped bytes, zeroed ranges, garbage, truncations): `carpe recover` loses only the damage,
and `carpe recover`, `carpe info` and `carpe replay` end with a result or a one-line error, never a traceback.

One short TUD recording (40 frames, chunks of 256 KiB: a dozen chunks) is shared by the module.
"""

from __future__ import annotations

import struct
import time
import zlib
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner
from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

from carpe.cli import BUG_LINE, main
from recorder.format import IMAGE_TOPICS, PER_FRAME_TOPICS, TOPIC_DECISION, TOPIC_EMBEDDINGS, TOPIC_TRACKS
from recorder.recover import _Exact, frames_text, recover
from recorder.session import Session, SessionError
from tests.conftest import TUD_TARGET, TUD_VIDEO, needs_tud, record_session

pytestmark = needs_tud

FRAMES = 40
CHUNK_SIZE = 256 * 1024
MAGIC = b"\x89MCAP0\r\n"


# a frame's messages, its image in whatever format it was recorded (what recover counts a frame by)
FRAME_TOPICS = (*PER_FRAME_TOPICS, *IMAGE_TOPICS)


class Intact:
    """The recorded session and, per chunk (in file order), its offsets and its per-frame messages."""

    def __init__(self, path: Path) -> None:
        self.path = path
        self.data = path.read_bytes()
        with path.open("rb") as stream:
            reader = make_reader(stream)
            summary = reader.get_summary()
            topics = {channel.id: channel.topic for channel in summary.channels.values()}
            self.indexes = sorted(summary.chunk_indexes, key=lambda index: index.chunk_start_offset)
            self.chunk_messages: list[set[tuple[str, int]]] = []
            for index in self.indexes:
                stream.seek(index.chunk_start_offset + 9)
                records = breakup_chunk(Chunk.read(ReadDataStream(stream)), validate_crc=True)
                self.chunk_messages.append(
                    {
                        (topics[m.channel_id], m.sequence)
                        for m in records
                        if isinstance(m, Message) and topics[m.channel_id] in FRAME_TOPICS
                    }
                )
        self.summary_start = struct.unpack_from("<Q", self.data, len(self.data) - 8 - 29 + 9)[0]
        self.all = set().union(*self.chunk_messages)

    def data_start(self, k: int) -> int:
        """Where chunk k's compressed data starts: record prefix, times, size, CRC, compression, length."""
        index = self.indexes[k]
        return index.chunk_start_offset + 9 + 28 + 4 + len(index.compression) + 8


@pytest.fixture(scope="module")
def intact(tmp_path_factory) -> Intact:
    path = tmp_path_factory.mktemp("damage") / "tud.mcap"
    # JPEG images: a frame's image in one message, and chunks enough to damage one of them
    overrides = [f"record.chunk_size={CHUNK_SIZE}", "record.image_format=jpeg"]
    record_session(TUD_VIDEO, TUD_TARGET, path, FRAMES, overrides=overrides)
    session = Intact(path)
    assert len(session.indexes) >= 8 and {s for _, s in session.all} == set(range(FRAMES))
    return session


def per_frame_messages(path: Path) -> set[tuple[str, int]]:
    with path.open("rb") as stream:
        return {
            (channel.topic, message.sequence)
            for _, channel, message in make_reader(stream, validate_crcs=True).iter_messages(log_time_order=False)
            if channel.topic in FRAME_TOPICS
        }


def assert_no_traceback(result, what: str) -> None:
    # 3: it ran, but no frame could be replayed (the damage took them all)
    assert result.exit_code in (0, 1, 3), f"{what}: exit {result.exit_code}\n{result.output}"
    assert result.exception is None or isinstance(result.exception, SystemExit), f"{what}: {result.exception!r}"
    assert "Traceback" not in result.output and BUG_LINE not in result.output, f"{what}:\n{result.output}"
    if result.exit_code == 1:
        assert result.output.rstrip().splitlines()[-1].startswith("Error: "), f"{what}:\n{result.output}"


# -- one chunk in the middle damaged: every other chunk is kept ------------------------------------------


def _flip(intact: Intact, k: int) -> bytes:
    damaged = bytearray(intact.data)
    damaged[intact.data_start(k) + intact.indexes[k].compressed_size // 2] ^= 0x01
    return bytes(damaged)


def _zero_inside(intact: Intact, k: int) -> bytes:
    damaged = bytearray(intact.data)
    start = intact.data_start(k) + 1000
    damaged[start : start + 4096] = bytes(4096)
    return bytes(damaged)


def _zero_across_the_start_no_summary(intact: Intact, k: int) -> bytes:
    # The chunk's own prefix zeroed and the summary cut off: the next chunk is found by scanning.
    damaged = bytearray(intact.data[: intact.summary_start - 13])
    start = intact.indexes[k].chunk_start_offset - 20  # the end of the previous message index too
    damaged[start : start + 2000] = bytes(2000)
    return bytes(damaged)


@pytest.mark.parametrize("damage", [_flip, _zero_inside, _zero_across_the_start_no_summary], ids=lambda d: d.__name__)
def test_a_damaged_middle_chunk_loses_only_its_frames(intact: Intact, tmp_path: Path, damage) -> None:
    k = len(intact.indexes) // 2
    broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    broken.write_bytes(damage(intact, k))
    report = recover(broken, fixed)
    lost = intact.chunk_messages[k]
    assert per_frame_messages(fixed) == intact.all - lost  # every other chunk's per-frame messages, exactly
    assert report.chunks == len(intact.indexes) - 1 and report.damage == "" and report.messages_skipped == 0
    frames = sorted({sequence for _, sequence in lost})
    assert frames == list(range(frames[0], frames[-1] + 1))
    assert report.frames_lost == ((frames[0], frames[-1]),)
    where = "1 damaged chunk" if damage is not _zero_across_the_start_no_summary else "of unreadable bytes"
    assert f"; lost frames {frames[0]}-{frames[-1]} ({len(frames)}) in " in report.describe()
    assert where in report.describe()
    Session(fixed)  # opens: a carpe session, indexed
    result = CliRunner().invoke(main, ["replay", str(fixed), "--from-stage", "decision", "--quiet"])
    assert result.exit_code == 0, result.output
    # a decision-stage replay needs a frame's tracks, embeddings and decision (not its detections or image)
    kept = per_frame_messages(fixed)
    needed = (TOPIC_TRACKS, TOPIC_EMBEDDINGS, TOPIC_DECISION)
    complete = sum(all((topic, f) in kept for topic in needed) for f in range(FRAMES))
    assert complete < FRAMES and f"{complete} frames" in result.output


@pytest.mark.parametrize("k", [1, "middle"])
def test_a_flip_keeps_the_chunks_after_it(intact: Intact, tmp_path: Path, k) -> None:
    k = len(intact.indexes) // 2 if k == "middle" else k
    broken, fixed = tmp_path / "broken.mcap", tmp_path / "fixed.mcap"
    broken.write_bytes(_flip(intact, k))
    report = recover(broken, fixed)
    assert report.messages == sum(1 for _ in make_reader(fixed.open("rb")).iter_messages(log_time_order=False))
    assert per_frame_messages(fixed) == intact.all - intact.chunk_messages[k]
    assert report.complete_input and report.chunks_dropped == 1


# -- fuzz: many damaged copies, no traceback anywhere ------------------------------------------------------


def damaged_copies(intact: Intact) -> dict[str, bytes]:
    """At least 50 deterministic damaged copies of the session."""
    data = intact.data
    size = len(data)
    rng = np.random.default_rng(20250101)
    copies = {"empty": b"", "magic only": MAGIC, "magic and half a header": data[:20]}
    for cut in sorted({*rng.integers(9, size, 12).tolist(), intact.indexes[1].chunk_start_offset + 50, size - 3}):
        copies[f"cut at {cut}"] = data[:cut]
    for offset in sorted(rng.integers(8, size, 14).tolist()):
        damaged = bytearray(data)
        damaged[offset] ^= 1 << int(rng.integers(0, 8))
        copies[f"flip at {offset}"] = bytes(damaged)
    for offset in (9, 20, intact.indexes[0].chunk_start_offset, intact.summary_start + 30, size - 20):
        damaged = bytearray(data)  # the header, the first chunk's prefix, the summary, the footer
        damaged[offset] ^= 0xFF
        copies[f"flip at {offset} (structure)"] = bytes(damaged)
    for _ in range(8):
        start, length = int(rng.integers(8, size)), int(rng.integers(16, 65536))
        damaged = bytearray(data)
        damaged[start : start + length] = bytes(len(damaged[start : start + length]))
        copies[f"zeros at {start}+{length}"] = bytes(damaged)
    for _ in range(6):
        start, length = int(rng.integers(8, size)), int(rng.integers(1, 20000))
        damaged = bytearray(data)
        damaged[start : start + length] = rng.bytes(len(damaged[start : start + length]))
        copies[f"garbage over {start}+{length}"] = bytes(damaged)
    for _ in range(6):
        start, length = int(rng.integers(8, size)), int(rng.integers(1, 20000))
        copies[f"garbage inserted at {start}+{length}"] = data[:start] + rng.bytes(length) + data[start:]
    for _ in range(3):
        cut, flip = sorted(int(x) for x in rng.integers(8, size, 2))
        damaged = bytearray(data[:cut])
        damaged[flip % cut] ^= 0x10
        copies[f"flip at {flip % cut}, cut at {cut}"] = bytes(damaged)
    copies["garbage only"] = MAGIC + rng.bytes(100_000)
    assert len(copies) >= 50
    return copies


CASE_SECONDS = 20.0  # far above what any case takes (well under a second): a hang fails here, not in CI


def test_fuzz_no_traceback_and_every_recovered_file_replays(intact: Intact, tmp_path: Path) -> None:
    runner = CliRunner()
    started = time.monotonic()
    kept = []
    for number, (name, data) in enumerate(damaged_copies(intact).items()):
        case = time.monotonic()
        broken, fixed = tmp_path / f"{number}.mcap", tmp_path / f"{number}.fixed.mcap"
        broken.write_bytes(data)
        for command in (["info", str(broken)], ["replay", str(broken), "--from-stage", "decision", "--quiet"]):
            result = runner.invoke(main, command)
            assert_no_traceback(result, f"{command[0]} on {name}")
            if result.exit_code == 1 and data != intact.data:
                assert (
                    "carpe recover" in result.output
                    or "not an MCAP file" in result.output
                    or "empty" in (result.output)
                ), f"{command[0]} on {name}: {result.output}"
        result = runner.invoke(main, ["recover", "--quiet", str(broken), str(fixed)])
        assert_no_traceback(result, f"recover of {name}")
        if fixed.exists():
            kept.append(result.output.strip())
            try:
                Session(fixed)
            except SessionError:
                pass  # e.g. the carpe.session metadata was in the damage: a clear error, not a crash
            result = runner.invoke(main, ["replay", str(fixed), "--from-stage", "decision", "--quiet"])
            assert_no_traceback(result, f"replay of {name}, recovered")
            result = runner.invoke(main, ["info", str(fixed)])
            assert_no_traceback(result, f"info of {name}, recovered")
        else:
            assert result.exit_code == 1, f"recover of {name} wrote nothing but said: {result.output}"
        assert time.monotonic() - case < CASE_SECONDS, f"{name} took {time.monotonic() - case:.1f} s"
    assert len(kept) >= 45  # all but the copies that are not MCAP at all
    assert time.monotonic() - started < 120


# -- a damaged summary: checked before it is trusted, the data section read instead --------------------------

FOOTER_RECORD = 9 + 20


def _summary_record(data: bytes, opcode: int, summary_start: int) -> int:
    """The offset of the first record with `opcode` in the summary section."""
    offset = summary_start
    while offset < len(data) - len(MAGIC) - FOOTER_RECORD:
        found, length = struct.unpack_from("<BQ", data, offset)
        if found == opcode:
            return offset
        offset += 9 + length
    raise AssertionError(f"no record {opcode:#x} in the summary")


def _with_crc(data: bytearray, summary_start: int) -> bytes:
    """`data` with its footer's summary CRC made right again: only the summary's own checks can find the damage."""
    footer = len(data) - len(MAGIC) - FOOTER_RECORD
    crc = zlib.crc32(bytes(data[footer : footer + FOOTER_RECORD - 4]), zlib.crc32(bytes(data[summary_start:footer])))
    struct.pack_into("<I", data, footer + FOOTER_RECORD - 4, crc)
    return bytes(data)


def _bad_channel_in_chunk_index(intact: Intact) -> bytes:
    # the flip-tail case: a chunk index's first message index names channel 0x100 + id, which does not exist
    damaged = bytearray(intact.data)
    damaged[_summary_record(intact.data, 0x08, intact.summary_start) + 9 + 36 + 1] ^= 0x01
    return _with_crc(damaged, intact.summary_start)


def _bad_channel_in_statistics(intact: Intact) -> bytes:
    damaged = bytearray(intact.data)
    damaged[_summary_record(intact.data, 0x0B, intact.summary_start) + 9 + 46 + 1] ^= 0x01
    return _with_crc(damaged, intact.summary_start)


def _summary_crc_mismatch(intact: Intact) -> bytes:
    damaged = bytearray(intact.data)  # a byte of the summary's first schema record, the CRC left as it was
    damaged[_summary_record(intact.data, 0x03, intact.summary_start) + 12] ^= 0x20
    return bytes(damaged)


@pytest.mark.parametrize(
    "damage, why",
    [
        (_bad_channel_in_chunk_index, "names channel"),
        (_summary_crc_mismatch, "its CRC does not match"),
        (_bad_channel_in_statistics, "its statistics name channel"),
    ],
    ids=["chunk-index-channel", "summary-crc", "statistics-channel"],
)
def test_a_damaged_summary_is_read_from_the_data_section(intact: Intact, tmp_path: Path, damage, why, capsys) -> None:
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(damage(intact))
    assert broken.read_bytes() != intact.data
    session = Session(broken)
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and warning[0].startswith(f"warning: {broken}: its summary is damaged (")
    assert why in warning[0] and f"carpe recover {broken} FIXED.mcap" in warning[0]
    assert session.rebuilt and len(session._chunk_indexes) == len(intact.indexes)
    original = Session(intact.path)
    assert session.channels == original.channels and session.statistics == original.statistics
    assert session.decision_records() == original.decision_records()
    assert session.metadata == original.metadata
    for number, command in enumerate((["replay", "--verify", "--quiet"], ["info"])):
        copy = tmp_path / f"copy{number}.mcap"  # a file not opened yet in this process: its warning is given
        copy.write_bytes(broken.read_bytes())
        result = CliRunner().invoke(main, [*command, str(copy)])
        assert result.exit_code == 0, result.output
        assert result.output.count("warning: ") == 1 and "its summary is damaged" in result.output
        expected = f"verify: OK ({FRAMES} frames" if command[0] == "replay" else f"recorded    {FRAMES} frames"
        assert expected in result.output, result.output


def test_a_damaged_summary_and_a_damaged_chunk_lose_that_chunk_alone(intact: Intact, tmp_path: Path, capsys) -> None:
    k = len(intact.indexes) // 2
    damaged = bytearray(_flip(intact, k))
    damaged[_summary_record(intact.data, 0x08, intact.summary_start) + 9 + 36 + 1] ^= 0x01  # CRC now wrong too
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(damaged)
    session = Session(broken)
    warning = capsys.readouterr().err
    assert session.rebuilt and len(session._chunk_indexes) == len(intact.indexes) - 1
    report = recover(broken, tmp_path / "fixed.mcap")  # the same frames lost as `carpe recover` reports
    assert (
        len(report.frames_lost) == 1 and f"lost frames {frames_text(report.frames_lost)} in 1 damaged chunk" in warning
    )
    lost = {sequence for topic, sequence in intact.chunk_messages[k] if topic == TOPIC_DECISION}
    frames = [record["frame"] for record in session.decision_records()]
    assert frames == [f for f in range(FRAMES) if f not in lost]


def test_a_damaged_chunk_under_an_intact_summary_is_skipped(intact: Intact, tmp_path: Path, capsys) -> None:
    k = len(intact.indexes) // 2
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(_flip(intact, k))
    session = Session(broken)
    assert not session.rebuilt
    lost = {sequence for topic, sequence in intact.chunk_messages[k] if topic == TOPIC_DECISION}
    assert [r["frame"] for r in session.decision_records()] == [f for f in range(FRAMES) if f not in lost]
    warning = capsys.readouterr().err.strip().splitlines()
    assert len(warning) == 1 and f"chunk {k + 1} of {len(intact.indexes)}" in warning[0]
    assert "fails its CRC check" in warning[0]


def test_seeded_tail_flips_give_no_traceback(intact: Intact, tmp_path: Path) -> None:
    rng = np.random.default_rng(2026)
    runner = CliRunner()
    for number in range(8):
        offset = int(rng.integers(intact.summary_start, len(intact.data) - len(MAGIC)))
        damaged = bytearray(intact.data)
        damaged[offset] ^= int(rng.integers(1, 256))
        broken = tmp_path / f"{number}.mcap"
        broken.write_bytes(damaged)
        for command in (["info", str(broken)], ["replay", str(broken), "--verify", "--quiet"]):
            result = runner.invoke(main, command)
            assert_no_traceback(result, f"{command[0]} on a flip at {offset}")
            if result.exit_code == 0 and command[0] == "replay":  # a summary flip loses no frame
                assert f"verify: OK ({FRAMES} frames" in result.output, result.output


def test_a_length_past_any_file_and_a_lost_config_record_are_one_line_errors(intact: Intact, tmp_path: Path) -> None:
    # a damaged length field can claim more than 2**63 bytes: the record reader stops there, it does not overflow
    with pytest.raises(EndOfFile):
        _Exact(b"abc").read(2**70)
    # the carpe.config metadata record renamed by damage (and the summary's CRC no longer matching)
    broken = tmp_path / "no_config.mcap"
    broken.write_bytes(intact.data.replace(b"carpe.config", b"carpe.confiX"))
    result = CliRunner().invoke(main, ["info", str(broken)])
    assert_no_traceback(result, "info without carpe.config")
    assert result.exit_code == 1 and "lost its carpe.config metadata record" in result.output, result.output
