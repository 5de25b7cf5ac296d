"""Rebuild a valid, fully indexed MCAP file from a broken one: `recover(broken, fixed) -> RecoveryReport`.

The recorder writes with `mcap.writer.Writer` to an unbuffered file. The writer builds each chunk in memory
and writes it whole, followed by its message indexes; the summary (schemas and channels again, statistics,
chunk, attachment and metadata indexes) and the footer come only from `finish()`. A recorder killed with
SIGKILL, a full disk or a copy cut short therefore leaves magic, header, then complete records, possibly one
partial record (the chunk being written) or garbage at the end, and no summary, so indexed readers refuse it.
A disk or a copy can also damage bytes anywhere: flipped bits, zeroed or overwritten ranges.

What survives is everything but the damage. Records are read in file order; a chunk counts only when it
decompresses to its recorded size and matches its CRC, an attachment only when it matches its CRC. A record
that fails (a corrupt chunk or attachment, a record that does not parse, bytes that are not a record at all)
is skipped, and reading carries on at the next valid record:

- through the summary, when the file still ends with an intact one (footer, closing magic, summary CRC): its
  chunk, attachment and metadata indexes say where every record of the data section starts;
- otherwise at the end the damaged record claims for itself, if a valid record starts there (a corrupt
  chunk whose length is intact);
- otherwise by scanning forward for the next chunk, attachment or metadata record: its opcode, a length that
  fits in the file, and a successful parse (a chunk: decompression and CRC; an attachment: its CRC).

What is lost: the damaged records, the bytes up to the next valid record, a tail where no valid record
follows (the record being written when the recorder died, garbage), and the messages the writer still held
in memory (they never reached the disk). Message and chunk indexes, statistics and the summary are not
copied: the writer rebuilds them, with offsets that are right for the new file.

Schemas and channels: mcap's writer (carpe's recorder) writes each schema and channel once, inside the chunk
being filled when it was registered, and repeats them only in the summary. An intact summary's schemas and
channels are therefore copied first, so that the messages of later chunks keep their channel even when the
chunk that defined it is lost (and channels that never got a message survive). Without a summary, the
messages whose channel was defined only in a lost chunk cannot be written: they are counted as left out.

Frames: in a carpe session (one with a decision channel) each recorded frame writes one message per
per-frame topic (`recorder.format.PER_FRAME_TOPICS`), all with the frame index as their sequence number.
The report names the frames that lost any of them (`lost frames 40-59 (20) in 1 damaged chunk`): frames
are numbered from 0 in a recording's first part, and the closing `carpe.recording` metadata, when it
survives, gives the last one.

The new file keeps the header's profile and library, the chunks' compression and roughly their size. The
writer assigns schema and channel ids itself, so the old ids are mapped to the new ones.
"""

from __future__ import annotations

import bisect
import os
import struct
import zlib
from collections import Counter
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from io import BytesIO
from pathlib import Path
from typing import Any, BinaryIO

import lz4.frame
import numpy as np
import zstandard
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
from mcap.writer import CompressionType, Writer

from carpe.errors import InputError, OutputError
from carpe.files import OutputExistsError, atomic_output, check_output
from carpe.progress import progress as progress_bar
from recorder.format import IMAGE_TOPICS, PER_FRAME_TOPICS, TOPIC_DECISION, TOPIC_DROPPED, TOPIC_VIDEO
from recorder.mcap_file import DAMAGED_CHUNK_ERRORS, MAGIC

DEFAULT_CHUNK_SIZE = 1024 * 1024

_PREFIX = struct.Struct("<BQ")  # every record starts with its opcode and the length of its body
_CHUNK_HEAD = struct.Struct("<16xQ4xI")  # uncompressed size and compression name length, after the two times
_COMPRESSIONS = {"": CompressionType.NONE, "lz4": CompressionType.LZ4, "zstd": CompressionType.ZSTD}
_FIRST_PRIVATE_OPCODE = 0x80  # 0x80-0xFF are application records: readers must skip them, not reject them
_CHUNK_CONTENT = (Opcode.SCHEMA, Opcode.CHANNEL, Opcode.MESSAGE)  # all a chunk may hold; the rest is skipped
# Damaged input raises these from mcap's parsers: short reads, bad struct sizes, invalid UTF-8.
_PARSE_ERRORS = (McapError, struct.error, ValueError)
_FOOTER_RECORD = _PREFIX.size + 20
_DATA_END_RECORD = _PREFIX.size + 4
# What a forward scan looks for: records that check themselves (CRCs) or whose fields must fit exactly.
_SCAN_OPCODES = np.array([Opcode.CHUNK, Opcode.ATTACHMENT, Opcode.METADATA], np.uint8)
_SCAN_WINDOW = 1 << 20
_MAX_CHUNK_SIZE = 1 << 32  # a chunk header claiming more (a damaged size field) is not decompressed
# Every recorded frame writes one message on each of these that the file has (the image on one of IMAGE_TOPICS).
_FRAME_TOPICS = tuple(dict.fromkeys((*PER_FRAME_TOPICS, *IMAGE_TOPICS)))
_NOUNS = {"metadata": "metadata record", "unreadable": "unreadable bytes"}


class RecoverError(InputError):
    """The input cannot be recovered (not MCAP, unreadable) or the output cannot be written."""


FrameRange = tuple[int, int | None]  # first and last lost frame; None: up to the end of the recording


@dataclass(frozen=True)
class RecoveryReport:
    """What `recover` kept, and how much of the input it had to leave behind."""

    messages: int
    chunks: int  # recovered, i.e. complete and intact
    chunks_dropped: int  # complete, but failed decompression or their CRC: skipped
    schemas: int
    channels: int
    metadata: int
    attachments: int
    bytes_read: int  # offset where the usable data ended (the start of an unusable tail)
    bytes_total: int
    complete_input: bool  # the input already ended with a footer and the closing magic
    messages_by_topic: dict[str, int]  # sorted by topic
    messages_skipped: int = 0  # messages whose channel (or its schema) was never found: they cannot be written
    damage: str = ""  # what made the tail unusable, e.g. "one incomplete chunk"
    # Damaged regions skipped before the tail: (start, end, what was there: "chunk", "attachment", ...,
    # "unreadable" for bytes that are not a record), in file order.
    skipped: tuple[tuple[int, int, str], ...] = ()
    frames_lost: tuple[FrameRange, ...] = ()  # in a carpe session: frames missing a per-frame message
    # kept, but their video does not decode: the frames after lost ones, up to the next keyframe (recorder/video.py)
    frames_undecodable: tuple[FrameRange, ...] = ()

    @property
    def bytes_skipped(self) -> int:
        return sum(end - start for start, end, _ in self.skipped)

    def describe(self) -> str:
        text = (
            f"recovered {_count(self.messages, 'message')} on {_count(self.channels, 'channel')} "
            f"from {_count(self.chunks, 'chunk')}"
        )
        if self.messages_skipped:
            text += f" ({_count(self.messages_skipped, 'message')} left out: their channel was lost)"
        skipped = skipped_text(self.skipped)
        if self.frames_lost:
            text += f"; lost frames {frames_text(self.frames_lost)}"
            if skipped:
                text += f" in {skipped}"
        elif skipped:
            text += f"; skipped {skipped} ({_size(self.bytes_skipped)})"
        if self.frames_undecodable:
            text += (
                f"; video frames {frames_text(self.frames_undecodable)} kept but undecodable (they follow lost "
                "frames; the video decodes again from the next keyframe)"
            )
        lost = self.bytes_total - self.bytes_read
        if lost:
            return f"{text}; the last {_size(lost)} ({self.damage}) could not be used"
        if self.skipped:
            return text + ("" if self.complete_input else "; the missing summary has been rebuilt")
        if self.complete_input:
            return f"{text}; the input was already complete"
        return f"{text}; nothing was lost, the missing summary has been rebuilt"


def skipped_text(skipped: tuple[tuple[int, int, str], ...]) -> str:
    kinds = Counter(kind for _, _, kind in skipped if kind != "unreadable")
    parts = [_count(number, f"damaged {_NOUNS.get(kind, kind)}") for kind, number in kinds.items()]
    unreadable = sum(end - start for start, end, kind in skipped if kind == "unreadable")
    if unreadable:
        parts.append(f"{_size(unreadable)} of unreadable bytes")
    return " and ".join(parts) if len(parts) <= 2 else ", ".join(parts[:-1]) + f" and {parts[-1]}"


def frames_text(ranges: tuple[FrameRange, ...]) -> str:
    parts = []
    for first, last in ranges:
        if last is None:
            parts.append(f"{first} onwards")
        elif first == last:
            parts.append(f"{first} (1)")
        else:
            parts.append(f"{first}-{last} ({last - first + 1})")
    return ", ".join(parts)


def recover(
    broken: str | Path, fixed: str | Path, *, progress: bool = False, overwrite: bool = False
) -> RecoveryReport:
    """Write to `fixed` a valid, fully indexed MCAP file holding everything intact in `broken`.

    `fixed` must not exist unless `overwrite`; it appears (or is replaced) only once recovery has succeeded
    (written beside it, then renamed). Raises RecoverError if `broken` is not an MCAP file or `fixed` cannot be
    written.
    """
    broken, fixed = Path(broken), Path(fixed)
    if fixed.resolve() == broken.resolve():
        raise RecoverError(f"cannot recover {broken} onto itself: choose another output file")
    try:
        check_output(fixed, "FIXED", overwrite)
    except OutputError as error:
        raise RecoverError(str(error)) from None
    try:
        source = broken.open("rb")
    except OSError as error:
        raise RecoverError(f"cannot read {broken}: {error.strerror}") from None
    with source:
        size = os.fstat(source.fileno()).st_size
        _check_magic(source.read(len(MAGIC)), broken)
        try:
            summary = _read_summary(source, size)
        except OSError:
            summary = None
        compression, chunk_size = _survey(source, size, summary)
        source.seek(len(MAGIC))
        bar = progress_bar(total=size, desc=f"recovering {broken.name}", unit="B", enabled=progress, initial=len(MAGIC))
        with bar:
            return _rewrite(_Reading(source, size, bar, summary), fixed, compression, chunk_size, overwrite)


def data_section(
    source: BinaryIO, size: int, on_record: Callable[[int, int, McapRecord], None] | None = None
) -> _Reading:
    """`recover`'s walk through `source` (an MCAP file of `size` bytes, past its magic), for a reader that indexes
    what survives itself: iterate its `records()`; `on_record` learns where each intact record lies, and once
    they are read `skipped`, `damage` and `good_end` say what was lost."""
    try:
        summary = _read_summary(source, size)
    except OSError:
        summary = None
    source.seek(len(MAGIC))
    bar = progress_bar(total=size, enabled=False, initial=len(MAGIC))
    return _Reading(source, size, bar, summary, on_record=on_record)


def _check_magic(head: bytes, path: Path) -> None:
    if not head:
        raise RecoverError(f"{path} is empty: there is nothing to recover")
    if head != MAGIC:
        raise RecoverError(f"{path} is not an MCAP file: it does not start with the MCAP magic")


def _survey(source: BinaryIO, size: int, summary: _Summary | None) -> tuple[CompressionType, int]:
    """The most common compression and the largest uncompressed size of the file's chunks.

    From an intact summary's chunk indexes, else from the chunk headers alone, seeking past their data (so
    that the file is decompressed only once) until the first record whose length does not fit. A damaged
    chunk header may vote: harmless, as a recorder uses one compression for the whole file.
    """
    compressions: Counter[str] = Counter()
    largest = 0
    if summary is not None and summary.chunk_indexes:
        for index in summary.chunk_indexes:
            if index.compression in _COMPRESSIONS:
                compressions[index.compression] += 1
                largest = max(largest, index.uncompressed_size)
    position = len(MAGIC)
    while not compressions and position + _PREFIX.size <= size:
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
    chunk_size = min(largest, 4 * DEFAULT_CHUNK_SIZE * 16) or DEFAULT_CHUNK_SIZE  # a damaged size stays bounded
    return _COMPRESSIONS[common[0][0]] if common else CompressionType.NONE, chunk_size


class _Damage(Exception):
    """The record at the current offset is incomplete or corrupt; the text says which, for the report.

    `kind`: what the record was ("chunk", "attachment", "metadata", ...), "unreadable" when the bytes are not
    a record at all."""

    def __init__(self, text: str, kind: str = "unreadable") -> None:
        super().__init__(text)
        self.kind = kind


class _BadChunk(_Damage):
    """A chunk that is complete but fails decompression, its size or its CRC: it is skipped."""


def _name(opcode: int) -> str:
    if opcode >= _FIRST_PRIVATE_OPCODE:
        return "private record"
    return Opcode(opcode).name.lower().replace("_", " ")


def _stream(body: bytes) -> ReadDataStream:
    return ReadDataStream(_Exact(body))


class _Exact(BytesIO):
    """A buffer whose reads never come up short: mcap's parsers would take a short read as the data itself."""

    def read(self, size: int | None = -1) -> bytes:
        if size is not None and size > len(self.getbuffer()) - self.tell():  # a damaged length, maybe past 2**63
            raise EndOfFile()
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


def _whole(parse: Callable[[ReadDataStream], McapRecord], body: bytes) -> McapRecord:
    """A record parsed from exactly its body (for the records a scan may find: no CRC to check them)."""
    buffer = _Exact(body)
    record = parse(ReadDataStream(buffer))
    if buffer.tell() != len(body):
        raise ValueError("the record is shorter than its length")
    return record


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
        damage = _BadChunk if opcode == Opcode.CHUNK else _Damage  # a chunk that does not parse is skipped too
        raise damage(f"one corrupt {_name(opcode)}", _name(opcode)) from error


def _read_record(source: BinaryIO, position: int, size: int) -> tuple[int, bytes]:
    """The opcode and body of the record at `position`; _Damage if the file ends inside it or it is not a
    record at all."""
    prefix = source.read(_PREFIX.size)
    if len(prefix) < _PREFIX.size:
        raise _Damage("a cut-off record")
    opcode, length = _PREFIX.unpack(prefix)
    if opcode not in _PARSERS and opcode < _FIRST_PRIVATE_OPCODE:
        raise _Damage("bytes that are not MCAP records")
    if length > size - position - _PREFIX.size:
        raise _Damage(f"one incomplete {_name(opcode)}", _name(opcode))
    body = source.read(length)
    if len(body) < length:  # the file shrank while being read
        raise _Damage(f"one incomplete {_name(opcode)}", _name(opcode))
    return opcode, body


def _decompress(chunk: Chunk) -> bytes:
    if chunk.uncompressed_size > _MAX_CHUNK_SIZE:
        raise _BadChunk("one corrupt chunk", "chunk")
    if chunk.compression == "zstd":
        # streamed: a damaged frame header's content size must not decide how much memory is allocated
        return zstandard.ZstdDecompressor().decompressobj().decompress(chunk.data)
    if chunk.compression == "lz4":
        return lz4.frame.decompress(chunk.data)
    return chunk.data


def _unpack_chunk(chunk: Chunk) -> list[McapRecord]:
    """The schemas, channels and messages of an intact chunk; _BadChunk if it is not intact."""
    if chunk.compression not in _COMPRESSIONS:
        raise _BadChunk(f"one chunk with unsupported compression {chunk.compression!r}", "chunk")
    try:
        data = _decompress(chunk)
    except DAMAGED_CHUNK_ERRORS as error:
        raise _BadChunk("one corrupt chunk", "chunk") from error
    size = len(data)
    if size != chunk.uncompressed_size or (chunk.uncompressed_crc and zlib.crc32(data) != chunk.uncompressed_crc):
        raise _BadChunk("one corrupt chunk", "chunk")
    records: list[McapRecord] = []
    offset = 0
    while offset < size:
        if size - offset < _PREFIX.size:
            raise _BadChunk("one corrupt chunk", "chunk")
        opcode, length = _PREFIX.unpack_from(data, offset)
        body = data[offset + _PREFIX.size : offset + _PREFIX.size + length]
        offset += _PREFIX.size + length
        if len(body) < length:
            raise _BadChunk("one corrupt chunk", "chunk")
        if opcode in _CHUNK_CONTENT:
            try:
                records.append(_PARSERS[opcode](body))
            except _PARSE_ERRORS as error:
                raise _BadChunk("one corrupt chunk", "chunk") from error
    return records


@dataclass
class _Summary:
    """An intact summary section: its schemas and channels, and where the data section's records start."""

    schemas: list[Schema]
    channels: list[Channel]
    chunk_indexes: list[ChunkIndex]
    starts: list[int]  # sorted offsets of records of the data section (and of the summary, the footer)
    kinds: dict[int, str]  # offset -> "chunk", "attachment" or "metadata", for the report


def _read_summary(source: BinaryIO, size: int) -> _Summary | None:
    """The summary, if the file ends with the closing magic, a footer and a summary matching its CRC."""
    footer_start = size - len(MAGIC) - _FOOTER_RECORD
    if footer_start < 2 * len(MAGIC):
        return None
    source.seek(size - len(MAGIC))
    if source.read(len(MAGIC)) != MAGIC:
        return None
    source.seek(footer_start)
    record = source.read(_FOOTER_RECORD)
    if _PREFIX.unpack_from(record) != (Opcode.FOOTER, 20):
        return None
    footer = Footer.read(_stream(record[_PREFIX.size :]))
    start = footer.summary_start
    if not len(MAGIC) < start < footer_start:
        return None
    source.seek(start)
    section = source.read(footer_start - start)
    if footer.summary_crc and zlib.crc32(record[:-4], zlib.crc32(section)) != footer.summary_crc:
        return None
    summary = _Summary([], [], [], [start - _DATA_END_RECORD, start, footer_start], {})
    offset = 0
    while offset < len(section):
        if len(section) - offset < _PREFIX.size:
            return None
        opcode, length = _PREFIX.unpack_from(section, offset)
        body = section[offset + _PREFIX.size : offset + _PREFIX.size + length]
        offset += _PREFIX.size + length
        if len(body) < length or (opcode not in _PARSERS and opcode < _FIRST_PRIVATE_OPCODE):
            return None
        try:
            parsed = _parse(opcode, body)
        except _Damage:
            return None
        _note(summary, parsed)
    summary.starts = sorted({s for s in summary.starts if len(MAGIC) < s <= footer_start})
    return summary


def _note(summary: _Summary, record: McapRecord | None) -> None:
    if isinstance(record, Schema):
        summary.schemas.append(record)
    elif isinstance(record, Channel):
        summary.channels.append(record)
    elif isinstance(record, ChunkIndex):
        summary.chunk_indexes.append(record)
        end = record.chunk_start_offset + record.chunk_length
        summary.starts += [record.chunk_start_offset, end, end + record.message_index_length]
        summary.kinds[record.chunk_start_offset] = "chunk"
    elif isinstance(record, AttachmentIndex | MetadataIndex):
        summary.starts += [record.offset, record.offset + record.length]
        summary.kinds[record.offset] = "attachment" if isinstance(record, AttachmentIndex) else "metadata"


@dataclass
class _Reading:
    """Walks the input record by record, yielding what is worth keeping, skipping what is damaged, and notes
    where and why the usable data ended.

    Not mcap's StreamReader: its ReadDataStream fails only on an empty read, so a record cut short parses as
    a shorter one, and its errors do not say where the good data ended. Here each record is complete (its
    length fits in the file) before it is parsed, from an exact buffer, and a chunk is checked before any of
    its records is yielded, so that what is yielded never has to be taken back.
    """

    source: BinaryIO
    size: int
    bar: Any  # carpe.progress.progress
    summary: _Summary | None = None
    good_end: int = len(MAGIC)
    chunks: int = 0
    chunks_dropped: int = 0
    complete: bool = False
    damage: str = ""
    skipped: list[tuple[int, int, str]] = field(default_factory=list)
    # called with (start, end, record) for each intact record of the file, before what it holds is yielded:
    # where the records lie, for a reader that indexes them itself (recorder.summary_check)
    on_record: Callable[[int, int, McapRecord], None] | None = None

    def records(self) -> Iterator[McapRecord]:
        """Header first (if it survived), then the intact summary's schemas and channels (if any), then
        schemas, channels, messages, metadata, attachments in file order.

        The summary is read in file order too: its schemas and channels repeat those of the data section (the
        copier keeps the first of each id).
        """
        position = len(MAGIC)
        early = [*self.summary.schemas, *self.summary.channels] if self.summary is not None else []
        while position < self.size:
            end = None  # where the record claims to end, once its length is known to fit in the file
            try:
                self.source.seek(position)
                opcode, body = _read_record(self.source, position, self.size)
                end = position + _PREFIX.size + len(body)
                record = _parse(opcode, body)
                self._check_order(record, first=position == len(MAGIC))
                kept = self._keep(record)
            except OSError as error:  # a bad sector, say: keep what came before it
                self.damage = f"unreadable bytes ({error.strerror or error})"
                return
            except _Damage as damage:
                self.chunks_dropped += isinstance(damage, _BadChunk)
                resume = self._resume(position, end)
                if resume is None:
                    after = end is not None and end < self.size
                    self.damage = f"{damage} and everything after it" if after else str(damage)
                    yield from self._flush(early)
                    return
                self.skipped.append((position, resume, self._what(position, resume, damage.kind)))
                self.bar.update(resume - position)
                position = resume
                continue
            if self.on_record is not None and record is not None:
                self.on_record(position, end, record)
            if not isinstance(record, Header):
                yield from self._flush(early)
            yield from kept
            self.bar.update(end - position)
            position = self.good_end = end
            if isinstance(record, Footer):
                self._close(position)
                return
        yield from self._flush(early)

    @staticmethod
    def _flush(early: list[McapRecord]) -> list[McapRecord]:
        records = early[:]
        early.clear()
        return records

    @staticmethod
    def _check_order(record: McapRecord | None, first: bool) -> None:
        if first and not isinstance(record, Header):
            raise _Damage("a missing header")
        if not first and isinstance(record, Header):
            raise _Damage("a second header", "header")

    def _keep(self, record: McapRecord | None) -> list[McapRecord]:
        if isinstance(record, Chunk):
            records = _unpack_chunk(record)
            self.chunks += 1
            return records
        if isinstance(record, Header | Schema | Channel | Message | Metadata | Attachment):
            return [record]
        return []  # indexes, statistics, private records: rebuilt or meaningless in the new file

    def _what(self, start: int, end: int, kind: str) -> str:
        """What a skipped region held: the summary's word when it indexes a record there, else the damage's."""
        if self.summary is not None:
            kinds = [k for offset, k in self.summary.kinds.items() if start <= offset < end]
            if kinds:
                return Counter(kinds).most_common(1)[0][0]
        return kind

    # -- where to carry on after damage --------------------------------------------------------------

    def _resume(self, position: int, claimed_end: int | None) -> int | None:
        """The offset of the next valid record after the damaged one at `position`, or None."""
        if self.summary is not None:
            starts = self.summary.starts
            for start in starts[bisect.bisect_right(starts, position) :]:
                if self._valid_at(start):
                    return start
        if claimed_end is not None and position < claimed_end < self.size and self._valid_at(claimed_end):
            return claimed_end
        return self._scan(position + 1)

    def _valid_at(self, position: int) -> bool:
        """Whether a complete, intact record (not a header) starts at `position`."""
        try:
            self.source.seek(position)
            opcode, body = _read_record(self.source, position, self.size)
            if opcode == Opcode.METADATA:
                record = _whole(Metadata.read, body)
            else:
                record = _parse(opcode, body)
            if isinstance(record, Chunk):
                _unpack_chunk(record)
        except (_Damage, *_PARSE_ERRORS):
            return False
        return not isinstance(record, Header)

    def _scan(self, start: int) -> int | None:
        """The first offset from `start` where a valid chunk, attachment or metadata record starts.

        Candidates are found with numpy, a window at a time: one of the three opcodes followed by a length
        whose two top bytes are zero (no record is 2^48 bytes long); each is then read and checked in full.
        """
        position = start
        while position + _PREFIX.size <= self.size:
            self.source.seek(position)
            window = np.frombuffer(self.source.read(_SCAN_WINDOW + _PREFIX.size - 1), np.uint8)
            count = len(window) - _PREFIX.size + 1  # offsets in this window where a whole prefix fits
            if count <= 0:
                return None
            candidates = np.isin(window[:count], _SCAN_OPCODES)
            candidates &= (window[7 : 7 + count] == 0) & (window[8 : 8 + count] == 0)
            for offset in np.flatnonzero(candidates):
                if self._valid_at(position + int(offset)):
                    return position + int(offset)
            position += count
        return None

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
    frames: dict[str, set[int]] = field(default_factory=dict)  # per-frame topic -> the frame numbers kept
    session_metadata: dict[str, dict[str, str]] = field(default_factory=dict)  # carpe.session, carpe.recording
    video_last: int | None = None  # the last video frame kept that decodes (None: none yet, or the chain broke)
    undecodable: list[int] = field(default_factory=list)  # video frames kept whose references were lost

    def add(self, record: McapRecord) -> None:
        if isinstance(record, Header):
            if not self.started:
                self.writer.start(record.profile, record.library)
                self.started = True
            return
        self._start()  # the header was lost: the writer's own
        if isinstance(record, Schema):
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
            if record.name in ("carpe.session", "carpe.recording"):
                self.session_metadata.setdefault(record.name, dict(record.metadata))
        elif isinstance(record, Attachment):
            self.writer.add_attachment(record.create_time, record.log_time, record.name, record.media_type, record.data)
            self.attachments += 1

    def _start(self) -> None:
        if not self.started:
            self.writer.start()
            self.started = True

    def _add_message(self, message: Message) -> None:
        channel_id = self.channel_ids.get(message.channel_id)
        if channel_id is None:
            self.skipped += 1  # its channel record was lost (or never written): no valid file can hold it
            return
        self.writer.add_message(channel_id, message.log_time, message.data, message.publish_time, message.sequence)
        topic = self.topics[message.channel_id]
        self.by_topic[topic] += 1
        if topic in _FRAME_TOPICS or topic == TOPIC_DROPPED:
            self.frames.setdefault(topic, set()).add(message.sequence)
        if topic == TOPIC_VIDEO:
            self._follow_video(message)

    def _follow_video(self, message: Message) -> None:
        """Whether the kept video frame decodes: a keyframe, or the frame after the last one that does (the link
        each carpe video message carries; the serialised message holds its H.264 bytes as they are)."""
        from recorder.video import video_link

        link = video_link(message.data)
        if link is None:
            return  # not carpe's video: nothing says what it depends on
        keyframe, previous = link
        if keyframe == message.sequence or (self.video_last is not None and previous == self.video_last):
            self.video_last = message.sequence
        else:
            self.video_last = None
            self.undecodable.append(message.sequence)

    def finish(self) -> None:
        self._start()  # even the header was lost: an empty file with the writer's own header
        self.writer.finish()

    def lost_frames(self, damaged: bool) -> tuple[FrameRange, ...]:
        return frames_lost(set(self.topics.values()), self.frames, self.session_metadata, damaged)


def frames_lost(
    known: set[str], frames: dict[str, set[int]], session_metadata: dict[str, dict[str, str]], damaged: bool
) -> tuple[FrameRange, ...]:
    """The frames of a carpe session that lack a message of a per-frame topic, as ranges.

    `known`: the topics of the channels kept; `frames`: per-frame topic (and the dropped-frame topic) -> the frame
    numbers kept; `session_metadata`: its carpe.session and carpe.recording records, those that survived.
    Frames are numbered from 0 in the first part of a recording (its carpe.session metadata says part 0);
    the last frame is the closing carpe.recording's count, when it survived, else the last one kept, with
    an open range after it when the file ends in damage (`damaged`)."""
    if TOPIC_DECISION not in known:
        return ()  # not a carpe session: no frames to speak of
    topics = [topic for topic in _FRAME_TOPICS if topic in known]
    dropped = frames.get(TOPIC_DROPPED, set())
    seen = set().union(*(frames.get(topic, set()) for topic in topics)) | dropped
    first = 0 if session_metadata.get("carpe.session", {}).get("part") == "0" else min(seen, default=0)
    last = _recorded_last_frame(session_metadata.get("carpe.recording", {}))
    open_end = last is None and damaged
    if last is None:
        last = max(seen, default=first - 1)
    complete = set.intersection(*(frames.get(topic, set()) for topic in topics)) | dropped
    lost = [frame for frame in range(first, last + 1) if frame not in complete]
    ranges: list[list[int | None]] = []
    for frame in lost:
        if ranges and ranges[-1][1] == frame - 1:
            ranges[-1][1] = frame
        else:
            ranges.append([frame, frame])
    if open_end:
        if ranges and ranges[-1][1] == last:
            ranges[-1][1] = None
        else:
            ranges.append([last + 1, None])
    return tuple((int(a), b) for a, b in ranges)  # type: ignore[arg-type]


def _recorded_last_frame(recording: dict[str, str]) -> int | None:
    """The last frame number the closing carpe.recording metadata implies (frames written + dropped - 1)."""
    try:
        last = int(recording["frames"]) + int(recording["dropped_frames"]) - 1
    except (KeyError, ValueError):
        return None
    return last if 0 <= last < 1 << 32 else None


def _rewrite(
    reading: _Reading, fixed: Path, compression: CompressionType, chunk_size: int, overwrite: bool
) -> RecoveryReport:
    """Copy what `reading` yields into a temporary file beside `fixed`, renamed to `fixed` once complete."""
    try:
        with atomic_output(fixed, overwrite=overwrite) as temporary, open(temporary, "wb") as output:
            copier = _Copier(Writer(output, chunk_size=chunk_size, compression=compression))
            for record in reading.records():
                copier.add(record)
            copier.finish()
    except OutputExistsError:  # recovery can take minutes: something may have appeared there since
        raise RecoverError(
            f"FIXED {fixed}: exists (created during the recovery; pass --overwrite to replace it)"
        ) from None
    except OSError as error:
        raise RecoverError(f"cannot write {fixed}: {error.strerror or error}") from error
    damaged = bool(reading.skipped) or reading.good_end < reading.size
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
        skipped=tuple(reading.skipped),
        frames_lost=copier.lost_frames(damaged),
        frames_undecodable=_ranges(copier.undecodable),
    )


def _ranges(frames: list[int]) -> tuple[FrameRange, ...]:
    """Sorted frame numbers as (first, last) runs."""
    runs: list[list[int]] = []
    for frame in sorted(frames):
        if runs and runs[-1][1] == frame - 1:
            runs[-1][1] = frame
        else:
            runs.append([frame, frame])
    return tuple((a, b) for a, b in runs)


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
