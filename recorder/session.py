"""Reading a recorded session: checked on opening, then typed messages per topic.

A session is refused with a message that says what to do when it is not MCAP, is cut short (no
summary: `carpe recover` it), was not written by carpe, or was written with another schema version.
Messages are decoded with the project's and Foxglove's generated classes, chosen by schema name.
"""

from __future__ import annotations

import importlib
import json
import struct
import sys
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import lz4.frame
import numpy as np
import zstandard
from mcap.reader import make_reader
from mcap.records import Attachment, ChunkIndex, Header
from mcap.stream_reader import StreamReader
from mcap.summary import Summary

from carpe.config import PipelineConfig, recorded_config_from_dict
from carpe.cpu import CpuFeatures
from carpe.errors import InputError
from carpe.swap import WeightSwap
from carpe.targets import TargetError, TargetSwitch
from carpe.types import Decision
from recorder import codec
from recorder.format import (
    IMAGE_TOPICS,
    SCHEMA_PACKAGE,
    SCHEMA_VERSION,
    TOPIC_DECISION,
    TOPIC_DETECTIONS,
    TOPIC_SWAP,
    TOPIC_SWITCH,
    TOPIC_TRACKS,
    cpu_from_record,
    part_path,
)
from recorder.index import INDEX_RECORD, SessionIndex
from recorder.mcap_file import DAMAGED_FILE_ERRORS, damaged_file, file_problem
from recorder.schemas import carpe_v1_pb2
from recorder.summary_check import summary_from_data, summary_problem


class SessionError(InputError):
    """The file is not a session this version of carpe can read."""


class DamagedChunk(SessionError):
    """A chunk that is not intact: a reader skips it (its messages are lost) and says so."""


def _warn(text: str) -> None:
    """One line on stderr: stdout holds the results (a --json reader parses it whole)."""
    print(text, file=sys.stderr)


def _read_indexed(stream) -> tuple[Summary | None, Header, dict[str, dict[str, str]]]:
    """The summary, header and metadata of a file whose summary passed `summary_problem`, by mcap's reader."""
    stream.seek(0)
    reader = make_reader(stream)
    summary = reader.get_summary()
    header = reader.get_header()
    metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
    return summary, header, metadata


def _error_text(error: Exception) -> str:
    detail = str(error).strip().splitlines()[0] if str(error).strip() else ""
    return f"{type(error).__name__}: {detail}" if detail else type(error).__name__


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    schema: str
    encoding: str
    messages: int


@dataclass(frozen=True)
class AttachmentInfo:
    name: str
    media_type: str
    size: int


def message_class(schema_name: str):
    """The generated protobuf class of a schema name (carpe.v1.* or foxglove.*)."""
    package, _, name = schema_name.rpartition(".")
    if package == SCHEMA_PACKAGE:
        cls = getattr(carpe_v1_pb2, name, None)
    elif package == "foxglove":
        try:
            cls = getattr(importlib.import_module(f"foxglove_schemas_protobuf.{name}_pb2"), name, None)
        except ImportError:
            cls = None
    else:
        cls = None
    if cls is None:
        raise SessionError(f"no message class for schema {schema_name!r}")
    return cls


class Session:
    """One recorded session file (one part of a split session)."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        problem = file_problem(self.path)
        if problem is not None:
            raise SessionError(problem)
        # True: the summary was damaged, and what it says was read from the data section instead
        self.rebuilt = False
        self._chunks_skipped: set[int] = set()  # damaged chunks found while reading: each is warned about once
        try:
            with open(self.path, "rb") as stream:
                damage = summary_problem(stream)
                if damage is None:
                    try:
                        summary, self.header, self.metadata = _read_indexed(stream)
                    except (*DAMAGED_FILE_ERRORS, ValueError) as error:
                        damage = _error_text(error)
                if damage is not None:
                    section = summary_from_data(stream)
                    summary, self.header, self.metadata = section.summary, section.header, section.metadata
                    self.rebuilt = True
                    lost = f": {section.lost}" if section.lost else ""
                    _warn(
                        f"warning: {self.path}: its summary is damaged ({damage}); read from its data section{lost} "
                        f"(`carpe recover {self.path} FIXED.mcap` rewrites it)",
                    )
        except (*DAMAGED_FILE_ERRORS, ValueError, OSError) as error:
            raise SessionError(damaged_file(self.path, error)) from None
        if summary is None or summary.statistics is None:
            raise SessionError(f"{self.path} has no summary section; `carpe recover` rebuilds one")
        # from the summary's index: opening a session does not read attached weights
        ordered = sorted(summary.attachment_indexes, key=lambda a: a.offset)
        self.attachments = tuple(AttachmentInfo(a.name, a.media_type, a.data_size) for a in ordered)
        self._attachment_offsets = {a.name: a.offset for a in ordered}
        self.statistics = summary.statistics
        self._channels = tuple(summary.channels.values())
        self._schema_names = {c.id: summary.schemas[c.schema_id].name for c in self._channels}
        self._chunk_indexes = sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset)
        counts = summary.statistics.channel_message_counts
        self.channels = tuple(
            ChannelInfo(c.topic, summary.schemas[c.schema_id].name, c.message_encoding, counts.get(c.id, 0))
            for c in sorted(summary.channels.values(), key=lambda c: c.topic)
        )
        self._check_version()

    def _check_version(self) -> None:
        session = self.metadata.get("carpe.session")
        if session is None:
            raise SessionError(
                f"{self.path} is an MCAP file but not a carpe session (no carpe.session metadata); "
                "to run the pipeline on a ROS 2 bag, use `carpe run BAG.mcap --topic TOPIC`"
            )
        version = session.get("schema_version", "?")
        if version != str(SCHEMA_VERSION):
            raise SessionError(
                f"{self.path} was recorded with carpe schema version {version} (carpe "
                f"{session.get('carpe_version', '?')}); this carpe reads version {SCHEMA_VERSION}: "
                "use the carpe release that recorded it"
            )
        if "carpe.config" not in self.metadata:  # a damaged metadata record: nothing says how it was decided
            raise SessionError(
                f"{self.path} has lost its carpe.config metadata record (damaged): the configuration its frames were "
                "decided with is unknown, so it cannot be read as a session"
            )

    # -- what the session says about itself ---------------------------------------------------------

    @property
    def session(self) -> dict[str, str]:
        return self.metadata["carpe.session"]

    @property
    def recording(self) -> dict[str, str]:
        """How the recording ended (absent from a file rebuilt by `carpe recover`)."""
        return self.metadata.get("carpe.recording", {})

    @property
    def config(self) -> PipelineConfig:
        return recorded_config_from_dict(json.loads(self.metadata["carpe.config"]["json"]))

    @property
    def models(self) -> dict[str, str]:
        """Model name -> sha256 of the weights the session was recorded with."""
        return {k: v for k, v in self.metadata.get("carpe.models", {}).items() if not k.endswith(".file")}

    @property
    def cpu(self) -> CpuFeatures | None:
        """The CPU features of the machine that recorded it (None: recorded before carpe kept them)."""
        return cpu_from_record(self.metadata.get("carpe.cpu"))

    @property
    def fps(self) -> float:
        return float(self.session["fps"])

    @property
    def index(self) -> SessionIndex | None:
        """The writer's counts and snapshot list (`recorder.index`), or None: then read the messages instead."""
        return SessionIndex.from_metadata(self.metadata.get(INDEX_RECORD))

    def message_at(self, topic: str, log_time: int, sequence: int):
        """The decoded message of `topic` logged at `log_time` with sequence number `sequence` (a frame index), read
        from the chunks whose time range holds it and only those: a range replay's snapshot of an hour-long session
        without reading the hour. None when no such message is found."""
        channels = {c.id for c in self._channels if c.topic == topic}
        for chunk in self._chunk_indexes:
            if not chunk.message_start_time <= log_time <= chunk.message_end_time:
                continue
            offsets = chunk.message_index_offsets
            if offsets and not channels & set(offsets):  # the chunk index says which channels it holds
                continue
            for _topic, found_sequence, found_time, message in self.raw_messages(
                [topic], since_ns=log_time, chunks=[chunk]
            ):
                if found_sequence == sequence and found_time == log_time:
                    return message
        return None

    @property
    def embeds_every_track(self) -> bool:
        """Whether every track of every frame has its recorded embedding (`record.embed_every_track`, or a run that
        embedded everybody): then a decision-stage replay of any reid variant is exact."""
        return self.session.get("embedded") == "every track" or self.config.reid.embed_others_every == 0

    def count(self, topic: str) -> int:
        return sum(c.messages for c in self.channels if c.topic == topic)

    # -- messages -------------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
        """(topic, log time, decoded protobuf message) in log-time order."""
        wanted = None if topics is None else list(topics)
        if self.rebuilt:  # mcap's reader would follow the damaged summary: the chunks found in the data section
            everything = {c.topic for c in self._channels} if wanted is None else wanted
            found = [(time, topic, message) for topic, _, time, message in self.raw_messages(everything)]
            found.sort(key=lambda item: item[0])  # stable: file order among equal times, as mcap's reader
            for time, topic, message in found:
                yield topic, time, message
            return
        classes: dict[int, type] = {}
        with open(self.path, "rb") as stream:
            reader = make_reader(stream)
            try:
                for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                    cls = classes.get(channel.id)
                    if cls is None:
                        cls = classes[channel.id] = message_class(schema.name)
                    yield channel.topic, message.log_time, cls.FromString(message.data)
            except DAMAGED_FILE_ERRORS as error:
                raise SessionError(damaged_file(self.path, error)) from None

    def raw_messages(
        self,
        topics: Iterable[str],
        since_ns: int | None = None,
        undecoded: Iterable[str] = (),
        chunks: list | None = None,
    ) -> Iterator[tuple[str, int, int, object]]:
        """(topic, sequence = frame index, log time, decoded message) in file order: the order the recorder
        wrote them, frame by frame. Chunks are read by the summary's index, checked against their CRC, and
        only the wanted messages are decoded (see `_chunk_messages`). `since_ns`: skip the chunks whose
        messages all precede this log time (a replay that starts mid-way reads from there). The messages of the
        `undecoded` topics come as their serialised bytes (a bytes-like object: `message_class(...).FromString`
        of it is the message), for a reader that decodes them only when it needs them."""
        topics = set(topics)
        raw = set(undecoded)
        if self.statistics.message_count and not self._chunk_indexes:
            # not written by carpe's recorder (no chunks): mcap's reader, in file order
            for topic, log_time, sequence, message in self._unchunked_messages(topics, raw):
                yield topic, sequence, log_time, message
            return
        wanted = {
            c.id: (c.topic, None if c.topic in raw else message_class(self._schema_names[c.id]).FromString)
            for c in self._channels
            if c.topic in topics
        }
        with open(self.path, "rb") as stream:
            try:
                for chunk in self._chunk_indexes if chunks is None else chunks:
                    if since_ns is not None and chunk.message_end_time < since_ns:
                        continue
                    stream.seek(chunk.chunk_start_offset)
                    try:
                        records = _chunk_records(stream.read(chunk.chunk_length), self.path)
                    except (DamagedChunk, *DAMAGED_FILE_ERRORS) as error:
                        self._skip_chunk(chunk, error)  # its messages are lost, not the session
                        continue
                    for channel_id, sequence, log_time, data in _chunk_messages(records, wanted):
                        topic, decode = wanted[channel_id]
                        yield topic, sequence, log_time, data if decode is None else decode(data)
            except DAMAGED_FILE_ERRORS as error:  # raised here, in this generator: not the caller's errors
                raise SessionError(damaged_file(self.path, error)) from None

    def _skip_chunk(self, chunk: ChunkIndex, error: Exception) -> None:
        number = self._chunk_indexes.index(chunk)
        why = str(error) if isinstance(error, DamagedChunk) else f"it does not decompress: {type(error).__name__}"
        end = chunk.chunk_start_offset + chunk.chunk_length
        if chunk.chunk_start_offset in self._chunks_skipped:
            return
        self._chunks_skipped.add(chunk.chunk_start_offset)
        _warn(
            f"warning: {self.path}: chunk {number + 1} of {len(self._chunk_indexes)} (bytes "
            f"{chunk.chunk_start_offset}-{end}, log times {chunk.message_start_time / 1e9:.3f}-"
            f"{chunk.message_end_time / 1e9:.3f} s) is damaged ({why}): its messages are skipped "
            f"(`carpe recover {self.path} FIXED.mcap` rewrites the file without it)",
        )

    def _unchunked_messages(self, topics: set[str], raw: set[str]) -> Iterator[tuple[str, int, int, object]]:
        with open(self.path, "rb") as stream:
            reader = make_reader(stream)
            try:
                for schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False):
                    yield (
                        channel.topic,
                        message.log_time,
                        message.sequence,
                        message.data if channel.topic in raw else message_class(schema.name).FromString(message.data),
                    )
            except DAMAGED_FILE_ERRORS as error:
                raise SessionError(damaged_file(self.path, error)) from None

    def image_topic(self) -> str | None:
        """The topic the session's images are on (H.264 video, JPEG or raw), or None when it was recorded without them.
        Read them with `recorder.video.ImageReader`: video frames depend on the frames before them."""
        for topic in IMAGE_TOPICS:
            if self.count(topic):
                return topic
        return None

    def frames(
        self,
        topics: Iterable[str],
        since_ns: int | None = None,
        first_frame: int | None = None,
        undecoded: Iterable[str] = (),
    ) -> Iterator[tuple[int, int, dict[str, object]]]:
        """(frame index, stamp, {topic: decoded message}) per recorded frame, in file order: the recorder
        writes a frame's messages together, all with the frame index as their sequence number.
        `first_frame`: only the frames from this index on; `since_ns` (a log time no later than that frame's
        stamp): where to start reading; `undecoded`: topics whose messages come serialised (see `raw_messages`)."""
        current, stamp, bundle = None, 0, {}
        for topic, sequence, log_time, message in self.raw_messages(topics, since_ns, undecoded):
            if first_frame is not None and sequence < first_frame:
                continue
            if sequence != current:
                if bundle:
                    yield current, stamp, bundle
                current, stamp, bundle = sequence, log_time, {}
            bundle[topic] = message
        if bundle:
            yield current, stamp, bundle

    def attachment_data(self, names: Iterable[str] | None = None) -> dict[str, bytes]:
        """Attachments by name, all or those in `names` (weights under models/NAME/FILE, the face gallery under
        gallery/, weight swaps under adapt/): each read from where the summary's index says, and no other."""
        wanted = (
            list(self._attachment_offsets) if names is None else [n for n in names if n in self._attachment_offsets]
        )
        data = {}
        with open(self.path, "rb") as stream:
            for name in sorted(set(wanted), key=self._attachment_offsets.__getitem__):
                stream.seek(self._attachment_offsets[name])
                try:
                    record = next(StreamReader(stream, skip_magic=True, validate_crcs=True).records)
                except (*DAMAGED_FILE_ERRORS, StopIteration) as error:
                    raise SessionError(damaged_file(self.path, error)) from None
                if not isinstance(record, Attachment):
                    raise SessionError(
                        f"{self.path}: the index of attachment {name} points at a {type(record).__name__}"
                    )
                data[name] = record.data
        return data

    def swaps(self) -> dict[int, WeightSwap]:
        """The online adaptation's weight swaps by the frame they apply to, with their weights (attachments)."""
        if not self.count(TOPIC_SWAP):
            return {}
        messages = [message for _, _, message in self.messages([TOPIC_SWAP])]
        attachments = self.attachment_data(message.attachment for message in messages)
        swaps = {}
        for message in messages:
            data = attachments.get(message.attachment)
            if data is None:
                raise SessionError(
                    f"{self.path}: the weight swap at frame {message.frame} names attachment {message.attachment}, "
                    "which the file does not hold"
                )
            try:
                swaps[message.frame] = codec.swap_from_pb(message, data)
            except ValueError as error:
                raise SessionError(f"{self.path}: {error}") from None
        return swaps

    def switches(self) -> dict[int, TargetSwitch]:
        """The live target switches by the frame they apply to (what a replay makes at the same frames)."""
        if not self.count(TOPIC_SWITCH):
            return {}
        try:
            return {int(m.frame): codec.switch_from_pb(m) for _, _, m in self.messages([TOPIC_SWITCH])}
        except TargetError as error:
            raise SessionError(f"{self.path}: a recorded target switch does not parse: {error}") from None

    def decisions(self, topic: str = TOPIC_DECISION) -> list[tuple[Decision, str]]:
        """Every recorded Decision with the re-identifier's event of its frame."""
        return [codec.decision_from_pb(message) for _, _, _, message in self.raw_messages([topic])]

    def decision_records(self, topic: str = TOPIC_DECISION) -> list[dict]:
        """The decisions as the decisions file has them (`Decision.to_json_dict`)."""
        return [decision.to_json_dict() for decision, _ in self.decisions(topic)]

    def bound_boxes(self) -> tuple[dict[int, list[tuple[float, ...]]], dict[int, list[tuple[float, ...]]] | None]:
        """({frame: x1y1x2y2 of every track}, {frame: x1y1x2y2 of every detection}), as recorded, in one pass over
        the file: the tracks the re-identifier chose among and the detections the tracker was given, what the two
        bounds of `replay.metrics.evaluate` read. The detections are None when the session holds none."""
        decoders = {TOPIC_TRACKS: codec.tracks_from_pb, TOPIC_DETECTIONS: codec.detections_from_pb}
        found: dict[str, dict[int, list[tuple[float, ...]]]] = {topic: {} for topic in decoders}
        for topic, _, message in self.messages(list(decoders)):
            stage = decoders[topic](message)
            found[topic][stage.frame_index] = [tuple(float(v) for v in box) for box in stage.boxes]
        return found[TOPIC_TRACKS], found[TOPIC_DETECTIONS] if self.count(TOPIC_DETECTIONS) else None


# -- split sessions: the parts read as one -------------------------------------------------------------

# carpe.session values every part of one recording shares (only "part" differs)
_SAME_IN_EVERY_PART = ("schema_version", "carpe_version", "source", "fps", "width", "height", "target", "started_at")


class SplitSession(Session):
    """A session split into parts (SESSION_000.mcap, SESSION_001.mcap, ... as `recorder.format.part_path`
    names them) read as one: counts summed, messages and frames part after part (the writer splits between
    frames, so no frame spans two parts), weight swaps and attachments of every part. `path` is part 0's,
    `paths` every part's; `metadata` is part 0's, with the last part's `carpe.recording` (how it ended)."""

    @property
    def index(self) -> None:  # each part has its own: read the messages, part after part
        return None

    def __init__(self, parts: list[Session]) -> None:  # no Session.__init__: each part was opened and checked
        self.parts = tuple(parts)
        first = self.parts[0]
        self.path = first.path
        self.paths = tuple(part.path for part in self.parts)
        self.header = first.header
        self.metadata = dict(first.metadata)
        if "carpe.recording" in self.parts[-1].metadata:
            self.metadata["carpe.recording"] = self.parts[-1].metadata["carpe.recording"]
        self.statistics = first.statistics
        seen: dict[str, AttachmentInfo] = {}
        for part in self.parts:
            for attachment in part.attachments:
                seen.setdefault(attachment.name, attachment)
        self.attachments = tuple(seen.values())
        counts: dict[tuple[str, str, str], int] = {}
        for part in self.parts:
            for channel in part.channels:
                key = (channel.topic, channel.schema, channel.encoding)
                counts[key] = counts.get(key, 0) + channel.messages
        self.channels = tuple(ChannelInfo(*key, count) for key, count in sorted(counts.items()))

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
        wanted = None if topics is None else list(topics)
        for part in self.parts:
            yield from part.messages(wanted)

    def raw_messages(
        self, topics: Iterable[str], since_ns: int | None = None, undecoded: Iterable[str] = ()
    ) -> Iterator[tuple[str, int, int, object]]:
        topics, undecoded = list(topics), list(undecoded)
        for part in self.parts:
            if since_ns is not None and part.statistics.message_end_time < since_ns:
                continue  # the whole part precedes where the replay starts
            yield from part.raw_messages(topics, since_ns, undecoded)

    def attachment_data(self, names: Iterable[str] | None = None) -> dict[str, bytes]:
        wanted = [a.name for a in self.attachments] if names is None else list(names)
        data: dict[str, bytes] = {}
        for part in self.parts:
            missing = [name for name in wanted if name not in data]
            if not missing:
                break
            data.update(part.attachment_data(missing))
        return data

    def swaps(self) -> dict[int, WeightSwap]:
        swaps: dict[int, WeightSwap] = {}
        for part in self.parts:
            swaps.update(part.swaps())
        return swaps

    def switches(self) -> dict[int, TargetSwitch]:
        switches: dict[int, TargetSwitch] = {}
        for part in self.parts:
            switches.update(part.switches())
        return switches


def open_session(path: str | Path) -> Session:
    """A session file, or a split session as one (`SplitSession`) when `path` is its first part
    (SESSION_000.mcap) or its stem (SESSION.mcap, which the writer does not create when it splits).
    Naming a later part alone, a missing part or a part of another recording is a SessionError."""
    path = Path(path)
    if not path.exists() and part_path(path, 0, True).exists():
        path = part_path(path, 0, True)
    first = Session(path)
    part = first.session.get("part", "0")
    if part != "0":
        raise SessionError(
            f"{path} is part {part} of a split session: replay its first part (NAME_000.mcap, every part is "
            "read as one session) with --start FRAME to begin at this part's frames"
        )
    if first.recording.get("ended") != "split":
        return first  # a whole session (or the only part of one)
    stem = path.stem
    if not stem.endswith("_000"):
        raise SessionError(
            f"{path} is part 0 of a split session but is not named NAME_000{path.suffix}: its parts cannot be found"
        )
    base = path.with_name(f"{stem[: -len('_000')]}{path.suffix}")
    parts = [first]
    while parts[-1].recording.get("ended") == "split":
        number = len(parts)
        next_path = part_path(base, number, True)
        if not next_path.exists():
            raise SessionError(
                f"{next_path} is missing: {parts[-1].path.name} ended with a split, so the session has a part "
                f"{number} (a split session replays with all its parts side by side)"
            )
        candidate = Session(next_path)
        _check_part(first, candidate, number, parts[-1])
        parts.append(candidate)
    return SplitSession(parts)


def _check_part(first: Session, part: Session, number: int, previous: Session) -> None:
    """`part` is part `number` of `first`'s recording, and follows `previous`."""
    problem = None
    if part.session.get("part") != str(number):
        problem = f"it says it is part {part.session.get('part')!r}, not {number}"
    else:
        for key in _SAME_IN_EVERY_PART:
            if part.session.get(key) != first.session.get(key):
                problem = f"its {key} is {part.session.get(key)!r}, part 0's {first.session.get(key)!r}"
                break
        else:
            if part.metadata.get("carpe.config", {}).get("json") != first.metadata.get("carpe.config", {}).get("json"):
                problem = "its config differs from part 0's"
            elif previous.statistics.message_count and part.statistics.message_start_time < (
                previous.statistics.message_end_time
            ):
                problem = f"its messages do not follow {previous.path.name}'s in time"
    if problem is not None:
        raise SessionError(f"{part.path} is not part {number} of the session of {first.path} ({problem}): mixed parts")


# -- the chunk reader behind raw_messages -------------------------------------------------------------
# mcap's own reader parses every record of a chunk field by field in Python, images included; a replay
# wants a few small messages per frame out of chunks that are mostly JPEG. Reading the record headers
# with struct and slicing out only the wanted messages is about 3x faster (benchmarks/replay_speed.py).

_RECORD = struct.Struct("<BQ")  # opcode, body length
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, message end, uncompressed size, uncompressed crc
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OPCODE_CHUNK, _OPCODE_MESSAGE = 0x06, 0x05


def _chunk_records(record: bytes, path: Path) -> memoryview:
    """The decompressed, CRC-checked records of one chunk record (DamagedChunk: it is not intact)."""
    if len(record) < _RECORD.size or _RECORD.unpack_from(record, 0)[0] != _OPCODE_CHUNK:
        raise DamagedChunk("the summary points at a record that is not a chunk")
    _, _, size, crc = _CHUNK_HEAD.unpack_from(record, 9)
    (name_length,) = struct.unpack_from("<I", record, 37)
    compression = bytes(record[41 : 41 + name_length]).decode()
    start = 41 + name_length + 8
    data = memoryview(record)[start:]
    if compression == "zstd":
        data = zstandard.ZstdDecompressor().decompress(data, max_output_size=size)
    elif compression == "lz4":
        data = lz4.frame.decompress(data)
    elif compression:
        raise SessionError(f"{path}: unsupported chunk compression {compression!r}")
    if len(data) != size or (crc and zlib.crc32(data) != crc):
        raise DamagedChunk("it fails its CRC check")
    return memoryview(data)


def _chunk_messages(records: memoryview, wanted: dict) -> Iterator[tuple[int, int, int, memoryview]]:
    offset, end = 0, len(records)
    while offset < end:
        opcode, length = _RECORD.unpack_from(records, offset)
        body = offset + 9
        if opcode == _OPCODE_MESSAGE:
            channel_id, sequence, log_time, _ = _MESSAGE_HEAD.unpack_from(records, body)
            if channel_id in wanted:
                yield channel_id, sequence, log_time, records[body + 22 : body + length]
        offset = body + length


def decode_image(message) -> np.ndarray:
    """A recorded foxglove.CompressedImage (JPEG) or RawImage (bgr8) as a BGR uint8 image (a video frame needs the
    frames before it: `recorder.video.ImageReader` reads every format)."""
    if hasattr(message, "format"):  # foxglove.CompressedImage
        import cv2  # here: a replay from the recorded embeddings decodes no image and needs no OpenCV

        image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise SessionError(f"a recorded image does not decode ({message.format})")
        return image
    if message.encoding != "bgr8":
        raise SessionError(f"recorded RawImage encoding {message.encoding!r}: carpe writes bgr8")
    rows = np.frombuffer(message.data, np.uint8).reshape(message.height, message.step)
    return rows[:, : message.width * 3].reshape(message.height, message.width, 3)
