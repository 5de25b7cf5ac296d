"""recorder.recover: broken MCAP files (killed recorder, full disk, cut copies) rebuilt into valid, indexed ones.

Sessions are written the way the recorder writes them: mcap's Writer on an unbuffered file, so the file on
disk at any moment is a prefix of the finished file. Every expectation comes from the writer's side: the
finished file's own summary says where each chunk, metadata and attachment record lies, so a copy cut at
offset N must give back exactly the records that end at or before N, byte for byte.
"""

from __future__ import annotations

import os
import struct
from collections import Counter
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pytest
from mcap.data_stream import ReadDataStream, RecordBuilder
from mcap.reader import make_reader
from mcap.records import Channel, Chunk, ChunkIndex, Header, Message, Schema
from mcap.stream_reader import StreamReader, breakup_chunk
from mcap.summary import Summary
from mcap.writer import CompressionType, Writer

from recorder.recover import RecoverError, RecoveryReport, recover

MAGIC = b"\x89MCAP0\r\n"
PROFILE = "carpe"
LIBRARY = "carpe test-recorder"
CHUNK_SIZE = 256 * 1024
MESSAGES = 200
HALFWAY = 100  # a second metadata record goes in after this message, between chunks
FOOTER_RECORD = 9 + 20
COMPRESSION_NAMES = {CompressionType.NONE: "", CompressionType.LZ4: "lz4", CompressionType.ZSTD: "zstd"}

MessageTuple = tuple[str, int, int, int, bytes]  # topic, log_time, publish_time, sequence, data


class UnbufferedFile:
    """Like the recorder's file: whatever the writer hands over is on disk at once.

    Deliberately not an io.RawIOBase: mcap's Writer would wrap one in a BufferedWriter.
    """

    def __init__(self, path: Path) -> None:
        self.fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self.position = 0

    def write(self, data) -> int:
        view = memoryview(data)
        while view:
            written = os.write(self.fd, view)
            self.position += written
            view = view[written:]
        return len(data)

    def tell(self) -> int:
        return self.position

    def flush(self) -> None:
        pass

    def close(self) -> None:
        os.close(self.fd)


def write_session(
    path: Path, compression: CompressionType, *, messages: int = MESSAGES, finish: bool = True, chunked: bool = True
) -> list[int]:
    """100 KB camera frames, small poses and a schemaless log, with metadata and an attachment first.

    Returns the file size after each message, as the writer saw it.
    """
    rng = np.random.default_rng(7)
    out = UnbufferedFile(path)
    writer = Writer(out, chunk_size=CHUNK_SIZE, compression=compression, use_chunking=chunked)
    writer.start(PROFILE, LIBRARY)
    image = writer.register_schema("carpe.test.Image", "protobuf", b"\x0a\x05image")
    pose = writer.register_schema("carpe.test.Pose", "jsonschema", b'{"type": "object"}')
    camera = writer.register_channel("/camera/image", "protobuf", image, {"frame_id": "camera"})
    poses = writer.register_channel("/target/pose", "json", pose)
    log = writer.register_channel("/log", "json", 0)
    writer.add_metadata("carpe.session", {"started_at": "2025-01-01T00:00:00Z", "part": "0"})
    writer.add_attachment(
        create_time=11,
        log_time=12,
        name="gallery/target.npz",
        media_type="application/octet-stream",
        data=rng.bytes(3000),
    )
    sizes = []
    for i in range(messages):
        stamp = 1_700_000_000_000_000_000 + i * 33_333_333
        if i % 4 == 0:
            channel, data = camera, rng.bytes(100_000)
        elif i % 25 == 1:
            channel, data = log, f'{{"i": {i}}}'.encode()
        else:
            channel, data = poses, rng.bytes(48)
        writer.add_message(channel, log_time=stamp, data=data, publish_time=stamp - 1000 - i, sequence=i)
        if i == HALFWAY:
            writer.add_metadata("carpe.halfway", {"frame": str(i)})
        sizes.append(out.tell())
    if finish:
        writer.finish()
    out.close()
    return sizes


@dataclass
class ReadBack:
    header: Header
    summary: Summary
    messages: list[MessageTuple]
    metadata: list[tuple[str, dict[str, str]]]
    attachments: list[tuple[str, str, int, int, bytes]]


def read_back(path: Path) -> ReadBack:
    """Everything an indexed reader sees in a finished file; fails if the file is not valid."""
    with path.open("rb") as f:
        assert all(StreamReader(f, validate_crcs=True).records)  # the whole file parses, CRCs included
        f.seek(0)
        reader = make_reader(f, validate_crcs=True)
        summary = reader.get_summary()
        assert summary is not None and summary.statistics is not None
        messages = [
            (channel.topic, m.log_time, m.publish_time, m.sequence, m.data)
            for _, channel, m in reader.iter_messages(log_time_order=False)
        ]
        return ReadBack(
            header=reader.get_header(),
            summary=summary,
            messages=messages,
            metadata=[(m.name, m.metadata) for m in reader.iter_metadata()],
            attachments=[(a.name, a.media_type, a.create_time, a.log_time, a.data) for a in reader.iter_attachments()],
        )


@dataclass
class Session:
    """A finished session file and where its records lie, from its own summary."""

    path: Path
    data: bytes
    compression: CompressionType
    full: ReadBack
    chunks: list[tuple[ChunkIndex, list]]  # each chunk's index and its schemas, channels and messages
    header_end: int

    @property
    def footer_start(self) -> int:
        return len(self.data) - len(MAGIC) - FOOTER_RECORD

    def chunk_end(self, index: ChunkIndex) -> int:
        return index.chunk_start_offset + index.chunk_length


def load_session(path: Path, compression: CompressionType) -> Session:
    full = read_back(path)
    chunks = []
    with path.open("rb") as f:
        for index in full.summary.chunk_indexes:
            f.seek(index.chunk_start_offset + 9)
            chunks.append((index, breakup_chunk(Chunk.read(ReadDataStream(f)), validate_crc=True)))
    data = path.read_bytes()
    (header_length,) = struct.unpack_from("<Q", data, len(MAGIC) + 1)
    return Session(path, data, compression, full, chunks, len(MAGIC) + 9 + header_length)


@dataclass
class Expected:
    messages: list[MessageTuple]
    chunks: int
    schemas: int
    channels: int
    metadata: list[tuple[str, dict[str, str]]]
    attachments: list[tuple[str, str, int, int, bytes]]
    last_record_end: int  # end of the last record that must survive: bytes_read cannot be less


def expected(session: Session, cut: int) -> Expected:
    """What a copy of the session cut at `cut` holds: the records that end at or before it."""
    topics = {channel.id: channel.topic for channel in session.full.summary.channels.values()}
    complete = [(index, records) for index, records in session.chunks if session.chunk_end(index) <= cut]
    records = [record for _, chunk_records in complete for record in chunk_records]
    summary = session.full.summary
    metadata = [
        (index.offset + index.length, record)
        for index, record in zip(summary.metadata_indexes, session.full.metadata, strict=True)
        if index.offset + index.length <= cut
    ]
    attachments = [
        (index.offset + index.length, record)
        for index, record in zip(summary.attachment_indexes, session.full.attachments, strict=True)
        if index.offset + index.length <= cut
    ]
    ends = [session.header_end if cut >= session.header_end else len(MAGIC)]
    ends += [session.chunk_end(index) for index, _ in complete] + [end for end, _ in metadata + attachments]
    return Expected(
        messages=[
            (topics[m.channel_id], m.log_time, m.publish_time, m.sequence, m.data)
            for m in records
            if isinstance(m, Message)
        ],
        chunks=len(complete),
        schemas=sum(isinstance(r, Schema) for r in records),
        channels=sum(isinstance(r, Channel) for r in records),
        metadata=[record for _, record in metadata],
        attachments=[record for _, record in attachments],
        last_record_end=max(ends),
    )


@pytest.fixture(scope="module", params=list(CompressionType), ids=lambda c: c.name.lower())
def session(request, tmp_path_factory) -> Session:
    path = tmp_path_factory.mktemp(request.param.name.lower()) / "session.mcap"
    write_session(path, request.param)
    return load_session(path, request.param)


def recover_bytes(data: bytes, folder: Path, name: str) -> tuple[RecoveryReport, ReadBack]:
    broken, fixed = folder / f"{name}.broken.mcap", folder / f"{name}.fixed.mcap"
    broken.write_bytes(data)
    report = recover(broken, fixed)
    return report, read_back(fixed)


def assert_recovered(report: RecoveryReport, got: ReadBack, want: Expected, session: Session, why: str) -> None:
    assert got.messages == want.messages, why
    assert got.metadata == want.metadata, why
    assert got.attachments == want.attachments, why
    assert (report.messages, report.chunks, report.schemas, report.channels) == (
        len(want.messages),
        want.chunks,
        want.schemas,
        want.channels,
    ), why
    assert (report.metadata, report.attachments) == (len(want.metadata), len(want.attachments)), why
    topics = Counter(m[0] for m in want.messages)
    assert report.messages_by_topic == topics and list(report.messages_by_topic) == sorted(topics), why
    assert want.last_record_end <= report.bytes_read <= report.bytes_total, why
    # Fully indexed: statistics, one chunk index per chunk with its message indexes, every record indexed.
    summary = got.summary
    assert summary.statistics.message_count == len(want.messages), why
    assert len(summary.metadata_indexes) == len(want.metadata), why
    assert len(summary.attachment_indexes) == len(want.attachments), why
    assert sorted(c.topic for c in summary.channels.values()) == sorted(
        c.topic for _, records in session.chunks[: want.chunks] for c in records if isinstance(c, Channel)
    ), why
    assert bool(summary.chunk_indexes) == bool(want.messages), why
    for index in summary.chunk_indexes:
        assert index.message_index_offsets, why
        assert index.compression == COMPRESSION_NAMES[session.compression], why


def test_a_copy_cut_anywhere_gives_back_exactly_the_complete_chunks(session: Session, tmp_path: Path) -> None:
    chunks = [index for index, _ in session.chunks]
    first, second, middle, last = chunks[0], chunks[1], chunks[len(chunks) // 2], chunks[-1]
    summary = session.full.summary
    attachment, halfway = summary.attachment_indexes[0], summary.metadata_indexes[1]
    summary_start = struct.unpack_from("<Q", session.data, session.footer_start + 9)[0]
    size = len(session.data)
    cuts = {
        "magic only": len(MAGIC),
        "inside the header": len(MAGIC) + 5,
        "after the header": session.header_end,
        "inside the attachment": attachment.offset + 100,
        "inside the first chunk": first.chunk_start_offset + 100,
        "one byte short of the first chunk": session.chunk_end(first) - 1,
        "at the first chunk's end": session.chunk_end(first),
        "inside the first message index": session.chunk_end(first) + 5,
        "at the second chunk": second.chunk_start_offset,
        "inside a middle chunk": middle.chunk_start_offset + middle.chunk_length // 2,
        "inside the half-way metadata": halfway.offset + 3,
        "after the last message index": session.chunk_end(last) + last.message_index_length,
        "inside the summary": summary_start + 10,
        "just before the footer": session.footer_start,
        "inside the closing magic": size - 3,
        "complete": size,
    }
    assert len(set(cuts.values())) == len(cuts)
    at_record_boundary = {"magic only", "after the header", "at the first chunk's end", "at the second chunk"}
    at_record_boundary |= {"after the last message index", "just before the footer", "complete"}
    for name, cut in cuts.items():
        why = f"cut {name} ({cut} of {size} bytes)"
        report, got = recover_bytes(session.data[:cut], tmp_path, name.replace(" ", "-").replace("'", ""))
        assert_recovered(report, got, expected(session, cut), session, why)
        assert report.bytes_total == cut and report.chunks_dropped == 0, why
        assert report.complete_input == (cut == size), why
        if name in at_record_boundary:
            assert report.bytes_read == cut and report.damage == "", why
        else:
            assert report.bytes_read < cut and report.damage, why
        header = (PROFILE, LIBRARY) if cut >= session.header_end else ("", got.header.library)
        assert (got.header.profile, got.header.library) == header, why


def test_a_complete_file_round_trips(session: Session, tmp_path: Path) -> None:
    report = recover(session.path, tmp_path / "copy.mcap")
    got = read_back(tmp_path / "copy.mcap")
    assert got.messages == session.full.messages and len(got.messages) == MESSAGES
    assert got.metadata == session.full.metadata and got.attachments == session.full.attachments
    assert (got.header.profile, got.header.library) == (PROFILE, LIBRARY)
    assert report.complete_input and report.bytes_read == report.bytes_total == len(session.data)
    assert (report.schemas, report.channels, report.metadata, report.attachments) == (2, 3, 2, 1)
    assert report.chunks == len(session.chunks)
    assert report.describe() == (
        f"recovered {MESSAGES} messages on 3 channels from {len(session.chunks)} chunks; the input was already complete"
    )


def test_describe_names_what_was_lost(session: Session, tmp_path: Path) -> None:
    middle = session.chunks[len(session.chunks) // 2][0]
    cut = middle.chunk_start_offset + 5000
    report, _ = recover_bytes(session.data[:cut], tmp_path, "cut")
    lost = cut - report.bytes_read
    assert report.damage == "one incomplete chunk" and lost == 5000
    assert report.describe().startswith(
        f"recovered {report.messages} messages on 3 channels from {report.chunks} chunks"
    )
    assert report.describe().endswith(f"; the last {lost / 1024:.1f} KiB (one incomplete chunk) could not be used")


def test_a_killed_writer_leaves_a_prefix_that_recovers(session: Session, tmp_path: Path) -> None:
    path = tmp_path / "killed.mcap"
    write_session(path, session.compression, messages=150, finish=False)  # never finished, as after SIGKILL
    data = path.read_bytes()
    assert session.data.startswith(data)  # what was on disk is exactly the start of the finished file
    report = recover(path, tmp_path / "fixed.mcap")
    want = expected(session, len(data))
    assert 0 < len(want.messages) < 150
    assert_recovered(report, read_back(tmp_path / "fixed.mcap"), want, session, "killed writer")
    assert report.bytes_read == len(data) and not report.complete_input


def all_but(session: Session, lost: int) -> list[MessageTuple]:
    """The session's messages in file order, without those of chunk `lost`."""
    topics = {channel.id: channel.topic for channel in session.full.summary.channels.values()}
    return [
        (topics[m.channel_id], m.log_time, m.publish_time, m.sequence, m.data)
        for k, (_, records) in enumerate(session.chunks)
        if k != lost
        for m in records
        if isinstance(m, Message)
    ]


@pytest.mark.parametrize("summary", ["intact", "cut"])
def test_a_corrupt_chunk_is_skipped_and_reading_carries_on(session: Session, tmp_path: Path, summary: str) -> None:
    index = session.chunks[2][0]
    # Inside the compressed data: record prefix (9), times, size, CRC (28), compression name, data length (8).
    data_start = index.chunk_start_offset + 9 + 28 + 4 + len(index.compression) + 8
    damaged = bytearray(session.data)
    damaged[data_start + index.compressed_size // 2] ^= 0xFF
    if summary == "cut":  # no summary to find the next chunk by: its own length says where it ends
        damaged = damaged[: session.footer_start]
    report, got = recover_bytes(bytes(damaged), tmp_path, "corrupt")
    assert got.messages == all_but(session, 2)
    assert got.metadata == session.full.metadata and got.attachments == session.full.attachments
    assert (report.chunks, report.chunks_dropped) == (len(session.chunks) - 1, 1)
    assert (report.schemas, report.channels, report.messages) == (2, 3, len(got.messages))
    assert report.skipped == ((index.chunk_start_offset, session.chunk_end(index), "chunk"),)
    assert report.complete_input == (summary == "intact") and report.bytes_read == len(damaged)
    assert report.damage == "" and report.frames_lost == ()  # not a carpe session: no decision channel
    assert "; skipped 1 damaged chunk (" in report.describe()


def test_a_corrupt_attachment_is_skipped(session: Session, tmp_path: Path) -> None:
    attachment = session.full.summary.attachment_indexes[0]
    damaged = bytearray(session.data)
    damaged[attachment.offset + attachment.length - 100] ^= 0x01  # in its data: only its CRC can tell
    report, got = recover_bytes(bytes(damaged[: session.footer_start]), tmp_path, "attachment")
    assert got.messages == session.full.messages and got.metadata == session.full.metadata
    assert report.attachments == 0 and report.metadata == 2 and report.chunks == len(session.chunks)
    assert report.skipped == ((attachment.offset, attachment.offset + attachment.length, "attachment"),)
    assert "skipped 1 damaged attachment" in report.describe()


def test_a_zeroed_range_without_a_summary_is_skipped_by_scanning(session: Session, tmp_path: Path) -> None:
    index = session.chunks[3][0]
    damaged = bytearray(session.data[: session.footer_start])
    damaged[index.chunk_start_offset : index.chunk_start_offset + 64] = bytes(64)  # the chunk's prefix too
    report, got = recover_bytes(bytes(damaged), tmp_path, "zeroed")
    assert got.messages == all_but(session, 3)
    assert report.skipped == ((index.chunk_start_offset, session.chunks[4][0].chunk_start_offset, "unreadable"),)
    assert report.chunks == len(session.chunks) - 1 and report.damage == ""


@pytest.mark.parametrize("garbage", ["random", "zeros"])
def test_garbage_after_a_cut_is_ignored(session: Session, tmp_path: Path, garbage: str) -> None:
    rng = np.random.default_rng(3)
    tail = rng.bytes(4096) if garbage == "random" else bytes(4096)  # a full disk often leaves zeros
    boundary = session.chunks[3][0].chunk_start_offset
    report, got = recover_bytes(session.data[:boundary] + tail, tmp_path, "boundary")
    assert_recovered(report, got, expected(session, boundary), session, "garbage at a boundary")
    assert report.bytes_read == boundary and report.damage
    inside = boundary + 5000  # the cut chunk's length now reaches into the garbage: it must not be kept
    report, got = recover_bytes(session.data[:inside] + tail, tmp_path, "inside")
    assert got.messages == expected(session, inside).messages and report.bytes_read == boundary


def test_messages_outside_chunks_are_kept_up_to_the_cut(tmp_path: Path) -> None:
    path = tmp_path / "unchunked.mcap"
    sizes = write_session(path, CompressionType.NONE, chunked=False)
    full = read_back(path)
    data = path.read_bytes()
    for kept in (1, 60, 150):
        report, got = recover_bytes(data[: sizes[kept - 1] + 10], tmp_path, f"cut{kept}")
        assert got.messages == full.messages[:kept]
        assert (report.chunks, report.schemas, report.channels) == (0, 2, 3)
        assert got.metadata == full.metadata[: 1 if kept <= HALFWAY else 2] and got.attachments == full.attachments
        assert report.bytes_read == sizes[kept - 1] and report.damage == "one incomplete message"
        assert all(index.compression == "" for index in got.summary.chunk_indexes)


def test_private_records_repeats_and_orphans(tmp_path: Path) -> None:
    builder = RecordBuilder()
    Header("p", "hand-made").write(builder)
    Schema(id=4, name="S", encoding="jsonschema", data=b"{}").write(builder)
    Channel(id=7, topic="/known", message_encoding="json", metadata={"k": "v"}, schema_id=4).write(builder)
    Channel(id=8, topic="/no-schema-record", message_encoding="json", metadata={}, schema_id=5).write(builder)
    records = builder.end() + struct.pack("<BQ", 0x80, 3) + b"app"  # a private record: skipped, not damage
    for channel_id in (7, 8, 9):
        Message(channel_id=channel_id, log_time=5, data=b"{}", publish_time=4, sequence=1).write(builder)
    Schema(id=4, name="S", encoding="jsonschema", data=b"{}").write(builder)  # repeated, as some writers do
    Channel(id=7, topic="/known", message_encoding="json", metadata={"k": "v"}, schema_id=4).write(builder)
    Message(channel_id=7, log_time=6, data=b"[]", publish_time=5, sequence=2).write(builder)
    report, got = recover_bytes(MAGIC + records + builder.end(), tmp_path, "hand-made")
    assert got.messages == [("/known", 5, 4, 1, b"{}"), ("/known", 6, 5, 2, b"[]")]
    assert (got.header.profile, got.header.library) == ("p", "hand-made")
    assert [(c.topic, c.metadata) for c in got.summary.channels.values()] == [("/known", {"k": "v"})]
    assert [s.name for s in got.summary.schemas.values()] == ["S"]
    assert (report.schemas, report.channels, report.messages, report.messages_skipped) == (1, 1, 2, 2)
    assert "2 messages left out" in report.describe()


def test_a_channel_that_never_got_a_message_survives_from_the_summary(tmp_path: Path) -> None:
    path = tmp_path / "idle.mcap"
    out = UnbufferedFile(path)
    writer = Writer(out, compression=CompressionType.ZSTD)
    writer.start(PROFILE, LIBRARY)
    writer.register_channel("/idle", "json", writer.register_schema("Idle", "jsonschema", b"{}"))
    writer.finish()  # a chunk with no message is never written: only the summary holds the two records
    out.close()
    report = recover(path, tmp_path / "fixed.mcap")
    got = read_back(tmp_path / "fixed.mcap")
    assert [(c.topic, got.summary.schemas[c.schema_id].name) for c in got.summary.channels.values()] == [
        ("/idle", "Idle")
    ]
    assert (report.schemas, report.channels, report.messages, report.complete_input) == (1, 1, 0, True)


@pytest.mark.parametrize(
    ("content", "message"),
    [
        (b"", "is empty"),
        (b"PK\x03\x04 a zip file, not an mcap", "is not an MCAP file"),
        (MAGIC[:5], "is not an MCAP file"),
    ],
    ids=["empty", "bad-magic", "short-magic"],
)
def test_what_is_not_mcap_is_refused(tmp_path: Path, content: bytes, message: str) -> None:
    broken, out = tmp_path / "broken.mcap", tmp_path / "out"
    broken.write_bytes(content)
    out.mkdir()
    with pytest.raises(RecoverError, match=message):
        recover(broken, out / "fixed.mcap")
    assert list(out.iterdir()) == []  # no temporary file left behind


def test_an_unreadable_input_is_refused(tmp_path: Path) -> None:
    with pytest.raises(RecoverError, match="cannot read"):
        recover(tmp_path / "missing.mcap", tmp_path / "fixed.mcap")
    with pytest.raises(RecoverError, match="cannot read"):
        recover(tmp_path, tmp_path / "fixed.mcap")
    assert list(tmp_path.iterdir()) == []


def test_never_overwrites(session: Session, tmp_path: Path) -> None:
    existing = tmp_path / "existing.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(RecoverError, match="exists"):
        recover(session.path, existing)
    assert existing.read_bytes() == b"keep me"
    with pytest.raises(RecoverError, match="onto itself"):
        recover(session.path, session.path.parent / "." / session.path.name)
    assert list(tmp_path.iterdir()) == [existing]


def test_a_failed_write_leaves_no_output(session: Session, tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    def disk_full(self) -> None:
        raise OSError(28, "No space left on device")

    monkeypatch.setattr("recorder.recover.Writer.finish", disk_full)
    with pytest.raises(RecoverError, match="No space left on device"):
        recover(session.path, tmp_path / "fixed.mcap")
    assert list(tmp_path.iterdir()) == []


def test_progress_bar(session: Session, tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    recover(session.path, tmp_path / "fixed.mcap", progress=True)
    assert "recovering session.mcap" in capsys.readouterr().err
