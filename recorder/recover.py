"""Rebuild a valid, fully indexed MCAP file from a broken one: `recover(broken, fixed) -> RecoveryReport`.

The recorder writes with `mcap.writer.Writer` to an unbuffered file. The writer builds each chunk in memory
and writes it whole, followed by its message indexes; the summary (schemas and channels again, statistics,
chunk, attachment and metadata indexes) and the footer come only from `finish()`. A recorder killed with
SIGKILL, a full disk or a copy cut short therefore leaves magic, header, then complete records, possibly one
partial record (the chunk being written) or garbage at the end, and no summary, so indexed readers refuse it.

What survives, byte for byte and in file order: every schema, channel, message (inside chunks and outside),
metadata and attachment before the first record that is incomplete or corrupt. A chunk counts only when it
decompresses to its recorded size and matches its CRC; a chunk that does not is dropped and reading stops
there, because a damaged record means the bytes after it cannot be trusted either. What is lost: that last
record, anything after it, and the messages the writer still held in memory when the process died (they
never reached the disk). Message and chunk indexes, statistics and the summary are not copied: the writer
rebuilds them, with offsets that are right for the new file. (A complete input's summary is still read, for
the schemas and channels of channels that never got a message: only the summary holds those.)

The new file keeps the header's profile and library, the chunks' compression and roughly their size. The
writer assigns schema and channel ids itself, so the old ids are mapped to the new ones.
"""

from __future__ import annotations

import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import BinaryIO

from mcap.data_stream import ReadDataStream
from mcap.exceptions import EndOfFile, McapError
from mcap.opcode import Opcode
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
    MessageIndex,
    Metadata,
    MetadataIndex,
    Schema,
    Statistics,
    SummaryOffset,
)
from mcap.stream_reader import get_chunk_data_stream
from mcap.writer import CompressionType, Writer
from tqdm import tqdm

from carpe.errors import InputError
from carpe.files import OutputExistsError, atomic_output
from recorder.mcap_file import DAMAGED_CHUNK_ERRORS, MAGIC

DEFAULT_CHUNK_SIZE = 1024 * 1024

_PREFIX = struct.Struct("<BQ")  # every record starts with its opcode and the length of its body
_CHUNK_HEAD = struct.Struct("<16xQ4xI")  # uncompressed size and compression name length, after the two times
_COMPRESSIONS = {"": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_FIRST_PRIVATE_OPCODE = 0x80  # 0x80-0xFF are application records: readers must skip them, not reject them
_CHUNK_CONTENT = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)  # all a chunk may hold; the rest is skipped
# Damaged input raises these from mcap's parsers: short reads, bad struct sizes, invalid UTF-8.
_PARSE_ERRORS = (McapError, struct.error, ValueError)


class RecoverError(InputError):
    """The input cannot be recovered (not MCAP, unreadable) or the output cannot be written."""


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` kept, and how much of the input it had to leave behind."""

    messages: int
    chunks: int  # recovered, i.e. complete and intact
    chunks_dropped: int  # failed decompression or their CRC: reading stopped there
    schemas: int
    channels: int
    metadata: int
    attachments: int
    bytes_read: int  # offset where the usable data ended
    bytes_total: int
    complete_input: bool  # the input already ended with a footer and the closing magic
    messages_by_topic: dict[str, int]  # sorted by topic
    messages_skipped: int = 0  # messages whose channel (or its schema) was never found: they cannot be written
    damage: str = ""  # what made reading stop before the end of the file, e.g. "one incomplete chunk"

    def describe(self) -> str:
        text = (
            f"recovered {_count(self.messages, 'message')} on {_count(self.channels, 'channel')} "
            f"from {_count(self.chunks, 'chunk')}"
        )
        if self.messages_skipped:
            text += f" ({_count(self.messages_skipped, 'message')} left out: their channel was lost)"
        lost = self.bytes_total - self.bytes_read
        if lost:
            return f"{text}; the last {_size(lost)} ({self.damage}) could not be used"
        if self.complete_input:
            return f"{text}; the input was already complete"
        return f"{text}; nothing was lost, the missing summary has been rebuilt"


def recover(broken: str | Path, fixed: str | Path, *, progress: bool = False) -> RecoveryReport:
    """Write to `fixed` a valid, fully indexed MCAP file holding everything complete in `broken`.

    `fixed` must not exist; it appears only once recovery has succeeded (written beside it, then renamed).
    Raises RecoverError if `broken` is not an MCAP file or `fixed` cannot be written.
    """
    broken, fixed = Path(broken), Path(fixed)
    if fixed.resolve() == broken.resolve():
        raise RecoverError(f"cannot recover {broken} onto itself: choose another output file")
    _refuse_existing(fixed)
    try:
        source = broken.open("rb")
    except OSError as error:
        raise RecoverError(f"cannot read {broken}: {error.strerror}") from None
    with source:
        size = os.fstat(source.fileno()).st_size
        _check_magic(source.read(len(MAGIC)), broken)
        compression, chunk_size = _survey(source, size)
        source.seek(len(MAGIC))
        bar = tqdm(
            desc=f"recovering {broken.name}",
            total=size,
            initial=len(MAGIC),
            unit="B",
            unit_scale=True,
            unit_divisor=1024,
            disable=not progress,
        )
        with bar:
            return _rewrite(_Reading(source, size, bar), fixed, compression, chunk_size)


def _refuse_existing(fixed: Path) -> None:
    if fixed.exists():
        raise RecoverError(f"{fixed} exists: recover never overwrites a file, choose another output name")


def _check_magic(head: bytes, path: Path) -> None:
    if not head:
        raise RecoverError(f"{path} is empty: there is nothing to recover")
    if head != MAGIC:
        raise RecoverError(f"{path} is not an MCAP file: it does not start with the MCAP magic")


def _survey(source: BinaryIO, size: int) -> tuple[CompressionType, int]:
    """The most common compression and the largest uncompressed size of the file's chunks.

    Read from the chunk headers alone, seeking past their data, so that the file is decompressed only once.
    It looks at every structurally complete chunk, so a dropped chunk's successors still vote: harmless, as
    a recorder uses one compression for the whole file.
    """
    compressions: Counter[str] = Counter()
    largest = 0
    position = len(MAGIC)
    while position + _PREFIX.size <= size:
        source.seek(position)
        opcode, length = _PREFIX.unpack(source.read(_PREFIX.size))
        position += _PREFIX.size + length
        if position > size or opcode == Opcode.DATA_END:
            break
        if opcode == Opcode.CHUNK and length >= _CHUNK_HEAD.size:
            uncompressed_size, name_length = _CHUNK_HEAD.unpack(source.read(_CHUNK_HEAD.size))
            compression = source.read(min(name_length, 16)).decode("ascii", "replace")
            if compression in _COMPRESSIONS:
                compressions[compression] += 1
                largest = max(largest, uncompressed_size)
    common = compressions.most_common(1)
    return _COMPRESSIONS[common[0][0]] if common else CompressionType.NONE, largest or DEFAULT_CHUNK_SIZE


class _Damage(Exception):
    """The record at the current offset is incomplete or corrupt; the text says which, for the report."""


class _BadChunk(_Damage):
    """A chunk that is complete but fails decompression, its size or its CRC: it is dropped."""


def _name(opcode: int) -> str:
    if opcode >= _FIRST_PRIVATE_OPCODE:
        return "private record"
    return Opcode(opcode).name.lower().replace("_", " ")


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(_Exact(body))


class _Exact(BytesIO):
    """A buffer whose reads never come up short: mcap's parsers would take a short read as the data itself."""

    def read(self, size: int | None = -1) -> bytes:
        data = super().read(size)
        if size is not None and 0 <= size != len(data):
            raise EndOfFile()
        return data


def _attachment(body: bytes) -> Attachment:
    attachment = Attachment.read(_stream(body))
    crc = int.from_bytes(body[-4:], "little")  # over the whole body but the CRC itself; 0 means not computed
    if crc and crc != zlib.crc32(body[:-4]):
        raise ValueError("attachment CRC mismatch")
    return attachment


# Parsed even when not kept (indexes, statistics), as a check that the bytes really are the record they claim.
_PARSERS: dict[int, Callable[[bytes], McapRecord]] = {
    Opcode.HEADER: lambda body: Header.read(_stream(body)),
    Opcode.FOOTER: lambda body: Footer.read(_stream(body)),
    Opcode.SCHEMA: lambda body: Schema.read(_stream(body)),
    Opcode.CHANNEL: lambda body: Channel.read(_stream(body)),
    Opcode.MESSAGE: lambda body: Message.read(_stream(body), len(body)),
    Opcode.CHUNK: lambda body: Chunk.read(_stream(body)),
    Opcode.MESSAGE_INDEX: lambda body: MessageIndex.read(_stream(body)),
    Opcode.CHUNK_INDEX: lambda body: ChunkIndex.read(_stream(body)),
    Opcode.ATTACHMENT: _attachment,
    Opcode.ATTACHMENT_INDEX: lambda body: AttachmentIndex.read(_stream(body)),
    Opcode.STATISTICS: lambda body: Statistics.read(_stream(body)),
    Opcode.METADATA: lambda body: Metadata.read(_stream(body)),
    Opcode.METADATA_INDEX: lambda body: MetadataIndex.read(_stream(body)),
    Opcode.SUMMARY_OFFSET: lambda body: SummaryOffset.read(_stream(body)),
    Opcode.DATA_END: lambda body: DataEnd.read(_stream(body)),
}


def _parse(opcode: int, body: bytes) -> McapRecord | None:
    """The record, None for a private record (nothing to check or keep), _Damage if it does not parse."""
    if opcode >= _FIRST_PRIVATE_OPCODE:
        return None
    try:
        return _PARSERS[opcode](body)
    except _PARSE_ERRORS as error:
        damage = _BadChunk if opcode == Opcode.CHUNK else _Damage  # a chunk that does not parse is dropped too
        raise damage(f"one corrupt {_name(opcode)}") from error


def _read_record(source: BinaryIO, remaining: int) -> tuple[int, bytes]:
    """The next record's opcode and body; _Damage if the file ends inside it or it is not a record at all."""
    prefix = source.read(_PREFIX.size)
    if len(prefix) < _PREFIX.size:
        raise _Damage("a cut-off record")
    opcode, length = _PREFIX.unpack(prefix)
    if opcode not in _PARSERS and opcode < _FIRST_PRIVATE_OPCODE:
        raise _Damage("bytes that are not MCAP records")
    if length > remaining - _PREFIX.size:
        raise _Damage(f"one incomplete {_name(opcode)}")
    return opcode, source.read(length)


def _unpack_chunk(chunk: Chunk) -> list[McapRecord]:
    """The schemas, channels and messages of an intact chunk; _BadChunk if it is not intact."""
    if chunk.compression not in _COMPRESSIONS:
        raise _BadChunk(f"one chunk with unsupported compression {chunk.compression!r}")
    try:
        stream, size = get_chunk_data_stream(chunk, validate_crc=True)
        data = stream.read(size)
    except DAMAGED_CHUNK_ERRORS as error:
        raise _BadChunk("one corrupt chunk") from error
    if size != chunk.uncompressed_size:
        raise _BadChunk("one corrupt chunk")
    records: list[McapRecord] = []
    offset = 0
    while offset < size:
        if size - offset < _PREFIX.size:
            raise _BadChunk("one corrupt chunk")
        opcode, length = _PREFIX.unpack_from(data, offset)
        body = data[offset + _PREFIX.size : offset + _PREFIX.size + length]
        offset += _PREFIX.size + length
        if len(body) < length:
            raise _BadChunk("one corrupt chunk")
        if opcode in _CHUNK_CONTENT:
            try:
                records.append(_PARSERS[opcode](body))
            except _PARSE_ERRORS as error:
                raise _BadChunk("one corrupt chunk") from error
    return records


@dataclass
class _Reading:
    """Walks the input record by record, yielding what is worth keeping, and notes where and why it stopped.

    Not mcap's StreamReader: its ReadDataStream fails only on an empty read, so a record cut short parses as
    a shorter one, and its errors do not say where the good data ended. Here each record is complete (its
    length fits in the file) before it is parsed, from an exact buffer, and a chunk is checked before any of
    its records is yielded, so that what is yielded never has to be taken back.
    """

    source: BinaryIO
    size: int
    bar: tqdm
    good_end: int = len(MAGIC)
    chunks: int = 0
    chunks_dropped: int = 0
    complete: bool = False
    damage: str = ""

    def records(self) -> Iterator[McapRecord]:
        """Header first (if it survived), then schemas, channels, messages, metadata, attachments in file order.

        The summary is read too: its schemas and channels repeat those of the data section (the copier keeps
        the first of each id), except those of channels that never got a message, which only it holds.
        """
        position = len(MAGIC)
        while position < self.size:
            try:
                opcode, body = _read_record(self.source, self.size - position)
            except OSError as error:  # a bad sector, say: keep what came before it
                self.damage = f"unreadable bytes ({error.strerror or error})"
                return
            except _Damage as damage:
                self.damage = str(damage)
                return
            end = position + _PREFIX.size + len(body)
            try:
                record = _parse(opcode, body)
                self._check_order(record, first=position == len(MAGIC))
                kept = self._keep(record)
            except _Damage as damage:
                self.chunks_dropped += isinstance(damage, _BadChunk)
                self.damage = f"{damage} and everything after it" if end < self.size else str(damage)
                return
            yield from kept
            self.bar.update(end - position)
            position = self.good_end = end
            if isinstance(record, Footer):
                self._close(position)
                return

    @staticmethod
    def _check_order(record: McapRecord | None, first: bool) -> None:
        if first and not isinstance(record, Header):
            raise _Damage("a missing header")
        if not first and isinstance(record, Header):
            raise _Damage("a second header")

    def _keep(self, record: McapRecord | None) -> list[McapRecord]:
        if isinstance(record, Chunk):
            records = _unpack_chunk(record)
            self.chunks += 1
            return records
        if isinstance(record, Header | Schema | Channel | Message | Metadata | Attachment):
            return [record]
        return []  # indexes, statistics, private records: rebuilt or meaningless in the new file

    def _close(self, position: int) -> None:
        """After the footer: the file is complete if the closing magic follows."""
        magic = self.source.read(len(MAGIC))
        if magic != MAGIC:
            self.damage = "an incomplete closing magic" if MAGIC.startswith(magic) else "a damaged closing magic"
            return
        self.complete = True
        self.good_end = position + len(MAGIC)
        self.bar.update(len(MAGIC))
        if self.good_end < self.size:
            self.damage = "bytes after the end of the MCAP file"


@dataclass
class _Copier:
    """Feeds recovered records to a Writer, which assigns fresh ids and rebuilds every index."""

    writer: Writer
    started: bool = False
    schema_ids: dict[int, int] = field(default_factory=lambda: {0: 0})  # 0: a channel with no schema
    channel_ids: dict[int, int] = field(default_factory=dict)
    topics: dict[int, str] = field(default_factory=dict)
    by_topic: Counter[str] = field(default_factory=Counter)
    skipped: int = 0
    metadata: int = 0
    attachments: int = 0

    def add(self, record: McapRecord) -> None:
        if isinstance(record, Header):
            self.writer.start(record.profile, record.library)
            self.started = True
        elif isinstance(record, Schema):
            # Writers may repeat a schema or channel (in every chunk, say): the first one defines the id.
            if record.id not in self.schema_ids:
                self.schema_ids[record.id] = self.writer.register_schema(record.name, record.encoding, record.data)
        elif isinstance(record, Channel):
            if record.id not in self.channel_ids and record.schema_id in self.schema_ids:
                self.channel_ids[record.id] = self.writer.register_channel(
                    record.topic, record.message_encoding, self.schema_ids[record.schema_id], record.metadata
                )
                self.topics[record.id] = record.topic
        elif isinstance(record, Message):
            self._add_message(record)
        elif isinstance(record, Metadata):
            self.writer.add_metadata(record.name, record.metadata)
            self.metadata += 1
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            self.attachments += 1

    def _add_message(self, message: Message) -> None:
        channel_id = self.channel_ids.get(message.channel_id)
        if channel_id is None:
            self.skipped += 1  # its channel record was lost (or never written): no valid file can hold it
            return
        self.writer.add_message(channel_id, message.log_time, message.data, message.publish_time, message.sequence)
        self.by_topic[self.topics[message.channel_id]] += 1

    def finish(self) -> None:
        if not self.started:  # even the header was lost: an empty file with the writer's own header
            self.writer.start()
        self.writer.finish()


def _rewrite(reading: _Reading, fixed: Path, compression: CompressionType, chunk_size: int) -> RecoveryReport:
    """Copy what `reading` yields into a temporary file beside `fixed`, renamed to `fixed` once complete."""
    try:
        with atomic_output(fixed, overwrite=False) as temporary, open(temporary, "wb") as output:
            copier = _Copier(Writer(output, chunk_size=chunk_size, compression=compression))
            for record in reading.records():
                copier.add(record)
            copier.finish()
    except OutputExistsError:  # recovery can take minutes: something may have appeared there since
        raise RecoverError(f"{fixed} exists: recover never overwrites a file, choose another output name") from None
    except OSError as error:
        raise RecoverError(f"cannot write {fixed}: {error.strerror or error}") from error
    return RecoveryReport(
        messages=sum(copier.by_topic.values()),
        chunks=reading.chunks,
        chunks_dropped=reading.chunks_dropped,
        schemas=len(copier.schema_ids) - 1,
        channels=len(copier.channel_ids),
        metadata=copier.metadata,
        attachments=copier.attachments,
        bytes_read=reading.good_end,
        bytes_total=reading.size,
        complete_input=reading.complete,
        messages_by_topic=dict(sorted(copier.by_topic.items())),
        messages_skipped=copier.skipped,
        damage=reading.damage,
    )


def _count(number: int, noun: str) -> str:
    return f"{number} {noun}" if number == 1 else f"{number} {noun}s"


def _size(size: int) -> str:
    if size < 1024:
        return _count(size, "byte")
    value, unit = size / 1024, "KiB"
    for bigger in ("MiB", "GiB"):
        if value < 1024:
            break
        value, unit = value / 1024, bigger
    return f"{value:.0f} {unit}" if value >= 10 else f"{value:.1f} {unit}"
