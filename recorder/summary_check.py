"""A session's summary checked before it is trusted, and a stand-in read from the data section when it fails.

mcap's reader trusts the summary: a chunk index naming a channel that does not exist, an offset past the end
of the file or a statistics record counting an unknown channel end in errors of its own deep inside it (a
KeyError, a struct.error), or in reads of the wrong bytes. So before a session is opened from its summary,
`summary_problem` checks the footer's summary CRC and every index against the summary itself (channel and
schema ids) and against the file (offsets and lengths inside the data section, each pointing at a record of
its kind). A summary that fails is replaced by `summary_from_data`: the records of the data section read in
order with `carpe recover`'s walk (`recorder.recover.data_section`), every intact chunk indexed anew, the
damaged ones skipped, so that what is lost is the damage and no more.
"""

from __future__ import annotations

import io
import struct
import zlib
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import (
    Attachment,
    AttachmentIndex,
    Channel,
    Chunk,
    ChunkIndex,
    DataEnd,
    Footer,
    Header,
    McapRecord,
    Message,
    Metadata,
    Schema,
    Statistics,
)
from mcap.summary import Summary

from recorder.format import TOPIC_DROPPED
from recorder.mcap_file import DAMAGED_FILE_ERRORS, MAGIC
from recorder.recover import _FRAME_TOPICS, data_section, frames_lost, frames_text, skipped_text

_PREFIX = struct.Struct("<BQ")  # opcode, body length: how every record starts
_FOOTER_RECORD = _PREFIX.size + 20
_DATA_END_RECORD = _PREFIX.size + 4
_CHUNK_HEAD = struct.Struct("<QQQII")  # message start and end time, uncompressed size and CRC, name length
_COMPRESSIONS = ("", "lz4", "zstd")


class _Bad(Exception):
    """What is wrong with the summary, in words for the warning."""


def summary_problem(stream: BinaryIO) -> str | None:
    """Why the summary of the MCAP file `stream` (which ends with the closing magic) cannot be trusted, or None
    when it can, or when there is none (the footer says so: the caller's own message covers that)."""
    try:
        _check(stream)
    except _Bad as bad:
        return str(bad)
    return None


def _check(stream: BinaryIO) -> None:
    size = stream.seek(0, io.SEEK_END)
    footer_start = size - len(MAGIC) - _FOOTER_RECORD
    stream.seek(footer_start)
    record = stream.read(_FOOTER_RECORD)
    if footer_start < len(MAGIC) or _PREFIX.unpack_from(record) != (Opcode.FOOTER, 20):
        raise _Bad("no footer before the closing magic")
    footer = Footer.read(ReadDataStream(io.BytesIO(record[_PREFIX.size :])))
    if footer.summary_start == 0:
        return
    if not len(MAGIC) + _DATA_END_RECORD <= footer.summary_start <= footer_start:
        raise _Bad("the footer points outside the file")
    if footer.summary_offset_start and not footer.summary_start <= footer.summary_offset_start <= footer_start:
        raise _Bad("the footer's summary offsets lie outside the summary")
    stream.seek(footer.summary_start)
    section = stream.read(footer_start - footer.summary_start)
    if footer.summary_crc and zlib.crc32(record[:-4], zlib.crc32(section)) != footer.summary_crc:
        raise _Bad("its CRC does not match")
    stream.seek(0)
    try:
        summary = make_reader(stream).get_summary()
    except (*DAMAGED_FILE_ERRORS, ValueError) as error:
        raise _Bad(f"it does not parse: {type(error).__name__}") from None
    if summary is None:
        return
    _check_ids(summary)
    _check_offsets(stream, summary, data_end=footer.summary_start - _DATA_END_RECORD)


def _check_ids(summary: Summary) -> None:
    """Every id the summary names is one it defines; its statistics add up."""
    for schema_id, schema in summary.schemas.items():
        if schema.id != schema_id:
            raise _Bad(f"schema {schema_id} is filed as {schema.id}")
    for channel_id, channel in summary.channels.items():
        if channel.id != channel_id:
            raise _Bad(f"channel {channel_id} is filed as {channel.id}")
        if channel.schema_id and channel.schema_id not in summary.schemas:
            raise _Bad(f"channel {channel_id} names schema {channel.schema_id}, which it does not define")
    for number, index in enumerate(summary.chunk_indexes):
        unknown = set(index.message_index_offsets) - set(summary.channels)
        if unknown:
            raise _Bad(f"chunk index {number} names channel {min(unknown)}, which it does not define")
    stats = summary.statistics
    if stats is None:
        raise _Bad("it has no statistics")
    unknown = set(stats.channel_message_counts) - set(summary.channels)
    if unknown:
        raise _Bad(f"its statistics name channel {min(unknown)}, which it does not define")
    counted = {
        "messages": (stats.message_count, sum(stats.channel_message_counts.values())),
        "channels": (stats.channel_count, len(summary.channels)),
        "schemas": (stats.schema_count, len(summary.schemas)),
        "chunks": (stats.chunk_count, len(summary.chunk_indexes)),
        "attachments": (stats.attachment_count, len(summary.attachment_indexes)),
        "metadata records": (stats.metadata_count, len(summary.metadata_indexes)),
    }
    for what, (said, found) in counted.items():
        if said != found:
            raise _Bad(f"its statistics count {said} {what}, its indexes {found}")
    if stats.message_count and stats.message_start_time > stats.message_end_time:
        raise _Bad("its statistics end before they start")


def _check_offsets(stream: BinaryIO, summary: Summary, data_end: int) -> None:
    """Every index points inside the data section, at a record of its kind that agrees with it."""
    stats = summary.statistics
    assert stats is not None
    previous_end = len(MAGIC)
    for number, index in enumerate(sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)):
        what = f"chunk index {number}"
        start, end = index.chunk_start_offset, index.chunk_start_offset + index.chunk_length
        if not previous_end <= start < end <= end + index.message_index_length <= data_end:
            raise _Bad(f"{what} points outside the data section")
        previous_end = end + index.message_index_length
        if index.compression not in _COMPRESSIONS:
            raise _Bad(f"{what} names compression {index.compression[:16]!r}")
        if not stats.message_start_time <= index.message_start_time <= index.message_end_time <= stats.message_end_time:
            raise _Bad(f"{what} has times outside the statistics' range")
        body = _record_at(stream, start, end - start, Opcode.CHUNK, what)
        if len(body) < _CHUNK_HEAD.size:
            raise _Bad(f"{what} points at a chunk too short for its header")
        begins, ends, uncompressed, _, name_length = _CHUNK_HEAD.unpack_from(body)
        name = bytes(body[_CHUNK_HEAD.size : _CHUNK_HEAD.size + name_length])
        if (begins, ends, uncompressed, name) != (
            index.message_start_time,
            index.message_end_time,
            index.uncompressed_size,
            index.compression.encode(),
        ):
            raise _Bad(f"{what} disagrees with the chunk it points at")
        for channel_id, offset in index.message_index_offsets.items():
            if not end <= offset < end + index.message_index_length:
                raise _Bad(f"{what}: its message index of channel {channel_id} lies outside its indexes")
            stream.seek(offset)
            prefix = stream.read(_PREFIX.size + 2)
            if (
                len(prefix) < _PREFIX.size + 2
                or prefix[0] != Opcode.MESSAGE_INDEX
                or (int.from_bytes(prefix[_PREFIX.size :], "little") != channel_id)
            ):
                raise _Bad(f"{what}: its message index of channel {channel_id} is not one")
    for kind, indexes, opcode in (
        ("attachment", summary.attachment_indexes, Opcode.ATTACHMENT),
        ("metadata", summary.metadata_indexes, Opcode.METADATA),
    ):
        for number, index in enumerate(indexes):
            if not len(MAGIC) <= index.offset < index.offset + index.length <= data_end:
                raise _Bad(f"{kind} index {number} points outside the data section")
            _record_at(stream, index.offset, index.length, opcode, f"{kind} index {number}", head_only=True)


def _record_at(
    stream: BinaryIO, offset: int, length: int, opcode: int, what: str, head_only: bool = False
) -> memoryview:
    """The start of the body of the record an index points at (its opcode and length checked)."""
    stream.seek(offset)
    prefix = stream.read(_PREFIX.size)
    if len(prefix) < _PREFIX.size or _PREFIX.unpack(prefix) != (opcode, length - _PREFIX.size):
        raise _Bad(f"{what} points at something else than a {Opcode(opcode).name.lower().replace('_', ' ')}")
    return memoryview(b"" if head_only else stream.read(min(length - _PREFIX.size, 64)))


# -- the stand-in: the data section read record by record -------------------------------------------------


@dataclass
class DataSection:
    """What a session's summary would have said, read from its data section; `lost` says what was skipped."""

    header: Header | None
    summary: Summary
    metadata: dict[str, dict[str, str]]
    lost: str  # e.g. "lost frames 40-43 (4) in 1 damaged chunk", "" when nothing was


@dataclass
class _Builder:
    """Collects, from `data_section`'s walk, what a summary holds: the records and where the intact ones lie."""

    summary: Summary = field(default_factory=Summary)
    header: Header | None = None
    metadata: dict[str, dict[str, str]] = field(default_factory=dict)
    chunk: ChunkIndex | None = None  # the chunk whose messages are being read, None outside chunks
    frames: dict[str, set[int]] = field(default_factory=dict)  # per-frame topic -> frame numbers read
    data_end: int | None = None  # where the summary section starts, once the data end record is read
    seen: set[tuple[int, int, int, int]] = field(default_factory=set)  # the chunks indexed, by their CRC and times

    def located(self, start: int, end: int, record: McapRecord) -> None:
        self.chunk = None
        if isinstance(record, DataEnd):
            self.data_end = self.data_end or end
        elif isinstance(record, Chunk):
            key = (
                record.uncompressed_crc,
                record.uncompressed_size,
                record.message_start_time,
                record.message_end_time,
            )
            if key in self.seen:
                return  # a copy of a chunk read already (a duplicated range): its frames once
            self.seen.add(key)
            # times from its messages (below): the chunk's header is outside its CRC
            self.chunk = ChunkIndex(
                message_start_time=0,
                message_end_time=0,
                chunk_start_offset=start,
                chunk_length=end - start,
                message_index_offsets={},
                message_index_length=0,
                compression=record.compression,
                compressed_size=len(record.data),
                uncompressed_size=record.uncompressed_size,
            )
            self.summary.chunk_indexes.append(self.chunk)
        elif isinstance(record, Attachment):
            self.summary.attachment_indexes.append(
                AttachmentIndex(
                    offset=start,
                    length=end - start,
                    create_time=record.create_time,
                    log_time=record.log_time,
                    data_size=len(record.data),
                    name=record.name,
                    media_type=record.media_type,
                )
            )

    def add(self, record: McapRecord) -> None:
        summary = self.summary
        if isinstance(record, Header):
            self.header = self.header or record
        elif isinstance(record, Schema):
            summary.schemas.setdefault(record.id, record)  # the first of an id defines it, as recover's copier
        elif isinstance(record, Channel):
            if not record.schema_id or record.schema_id in summary.schemas:
                summary.channels.setdefault(record.id, record)
        elif isinstance(record, Metadata):
            self.metadata[record.name] = dict(record.metadata)
        elif isinstance(record, Message) and self.chunk is not None and record.channel_id in summary.channels:
            self._count(record, self.chunk)

    def _count(self, message: Message, chunk: ChunkIndex) -> None:
        stats = self.summary.statistics
        assert stats is not None
        first = not chunk.message_index_offsets
        chunk.message_index_offsets.setdefault(message.channel_id, 0)  # the channels it holds; no index records
        time = message.log_time
        chunk.message_start_time = time if first else min(chunk.message_start_time, time)
        chunk.message_end_time = time if first else max(chunk.message_end_time, time)
        stats.message_start_time = time if not stats.message_count else min(stats.message_start_time, time)
        stats.message_end_time = time if not stats.message_count else max(stats.message_end_time, time)
        stats.message_count += 1
        counts = stats.channel_message_counts
        counts[message.channel_id] = counts.get(message.channel_id, 0) + 1
        topic = self.summary.channels[message.channel_id].topic
        if topic in _FRAME_TOPICS or topic == TOPIC_DROPPED:
            self.frames.setdefault(topic, set()).add(message.sequence)

    def finish(self) -> Summary:
        summary = self.summary
        stats = summary.statistics
        assert stats is not None
        stats.schema_count, stats.channel_count = len(summary.schemas), len(summary.channels)
        stats.chunk_count, stats.attachment_count = len(summary.chunk_indexes), len(summary.attachment_indexes)
        stats.metadata_count = len(self.metadata)
        return summary


def summary_from_data(stream: BinaryIO) -> DataSection:
    """The stand-in for a damaged summary: the data section of the MCAP file `stream`, read as `carpe recover`
    reads it (every intact chunk, metadata and attachment record kept, the damaged ones skipped)."""
    size = stream.seek(0, io.SEEK_END)
    builder = _Builder()
    builder.summary.statistics = Statistics(
        attachment_count=0,
        channel_count=0,
        channel_message_counts={},
        chunk_count=0,
        message_count=0,
        message_end_time=0,
        message_start_time=0,
        metadata_count=0,
        schema_count=0,
    )
    reading = data_section(stream, size, builder.located)
    for record in reading.records():
        builder.add(record)
    summary = builder.finish()
    known = {channel.topic for channel in summary.channels.values()}
    # damage to the summary section is the warning's subject already: what was lost is the data section's
    skipped = [region for region in reading.skipped if builder.data_end is None or region[0] < builder.data_end]
    damaged = bool(skipped) or builder.data_end is None
    lost = frames_lost(known, builder.frames, _session_metadata(builder.metadata), damaged)
    return DataSection(builder.header, summary, builder.metadata, _lost_text(lost, skipped))


def _session_metadata(metadata: Mapping[str, dict[str, str]]) -> dict[str, dict[str, str]]:
    return {name: dict(metadata[name]) for name in ("carpe.session", "carpe.recording") if name in metadata}


def _lost_text(lost: tuple, skipped: list[tuple[int, int, str]]) -> str:
    where = skipped_text(tuple(skipped))
    if lost:
        return f"lost frames {frames_text(lost)}" + (f" in {where}" if where else "")
    return f"skipped {where}" if where else ""
