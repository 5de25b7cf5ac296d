"""Reading a recorded session: checked on opening, then typed messages per topic.

A session is refused with a message that says what to do when it is not MCAP, is cut short (no
summary: `carpe recover` it), was not written by carpe, or was written with another schema version.
Messages are decoded with the project's and Foxglove's generated classes, chosen by schema name.
"""

from __future__ import annotations

import importlib
import json
import struct
import zlib
from collections.abc import Iterable, Iterator
from dataclasses import dataclass
from pathlib import Path

import cv2
import lz4.frame
import numpy as np
import zstandard
from mcap.exceptions import McapError
from mcap.reader import make_reader
from mcap.records import Attachment
from mcap.stream_reader import StreamReader

from carpe.config import PipelineConfig, recorded_config_from_dict
from carpe.errors import InputError
from carpe.swap import WeightSwap
from carpe.types import Decision
from recorder import codec
from recorder.format import SCHEMA_PACKAGE, SCHEMA_VERSION, TOPIC_DECISION, TOPIC_IMAGE, TOPIC_RAW_IMAGE, TOPIC_SWAP
from recorder.mcap_file import file_problem
from recorder.schemas import carpe_v1_pb2


class SessionError(InputError):
    """The file is not a session this version of carpe can read."""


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
        try:
            with open(self.path, "rb") as stream:
                reader = make_reader(stream)
                summary = reader.get_summary()
                self.header = reader.get_header()
                self.metadata = {record.name: dict(record.metadata) for record in reader.iter_metadata()}
                # from the summary's index: opening a session does not read attached weights
                indexes = summary.attachment_indexes if summary is not None else []
                ordered = sorted(indexes, key=lambda a: a.offset)
                self.attachments = tuple(AttachmentInfo(a.name, a.media_type, a.data_size) for a in ordered)
                self._attachment_offsets = {a.name: a.offset for a in ordered}
        except (McapError, ValueError, OSError, EOFError) as error:
            raise SessionError(f"{self.path} is not a readable MCAP file ({type(error).__name__}: {error})") from None
        if summary is None or summary.statistics is None:
            raise SessionError(f"{self.path} has no summary section; `carpe recover` rebuilds one")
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
    def fps(self) -> float:
        return float(self.session["fps"])

    def count(self, topic: str) -> int:
        return sum(c.messages for c in self.channels if c.topic == topic)

    # -- messages -------------------------------------------------------------------------------

    def messages(self, topics: Iterable[str] | None = None) -> Iterator[tuple[str, int, object]]:
        """(topic, log time, decoded protobuf message) in log-time order."""
        wanted = None if topics is None else list(topics)
        classes: dict[int, type] = {}
        with open(self.path, "rb") as stream:
            reader = make_reader(stream)
            try:
                for schema, channel, message in reader.iter_messages(topics=wanted, log_time_order=True):
                    cls = classes.get(channel.id)
                    if cls is None:
                        cls = classes[channel.id] = message_class(schema.name)
                    yield channel.topic, message.log_time, cls.FromString(message.data)
            except McapError as error:
                raise SessionError(f"{self.path}: cannot read messages ({error})") from None

    def raw_messages(self, topics: Iterable[str]) -> Iterator[tuple[str, int, int, object]]:
        """(topic, sequence = frame index, log time, decoded message) in file order: the order the recorder
        wrote them, frame by frame. Chunks are read by the summary's index, checked against their CRC, and
        only the wanted messages are decoded (see `_chunk_messages`)."""
        topics = set(topics)
        if self.statistics.message_count and not self._chunk_indexes:
            # not written by carpe's recorder (no chunks): mcap's reader, in file order
            for topic, log_time, sequence, message in self._unchunked_messages(topics):
                yield topic, sequence, log_time, message
            return
        wanted = {c.id: (c.topic, message_class(self._schema_names[c.id])) for c in self._channels if c.topic in topics}
        with open(self.path, "rb") as stream:
            for chunk in self._chunk_indexes:
                stream.seek(chunk.chunk_start_offset)
                records = _chunk_records(stream.read(chunk.chunk_length), self.path)
                for channel_id, sequence, log_time, data in _chunk_messages(records, wanted):
                    topic, cls = wanted[channel_id]
                    yield topic, sequence, log_time, cls.FromString(data)

    def _unchunked_messages(self, topics: set[str]) -> Iterator[tuple[str, int, int, object]]:
        with open(self.path, "rb") as stream:
            reader = make_reader(stream)
            for schema, channel, message in reader.iter_messages(topics=list(topics), log_time_order=False):
                yield (
                    channel.topic,
                    message.log_time,
                    message.sequence,
                    message_class(schema.name).FromString(message.data),
                )

    def image_topic(self) -> str | None:
        """The topic the session's images are on (JPEG or raw), or None when it was recorded without them."""
        for topic in (TOPIC_IMAGE, TOPIC_RAW_IMAGE):
            if self.count(topic):
                return topic
        return None

    def frames(self, topics: Iterable[str]) -> Iterator[tuple[int, int, dict[str, object]]]:
        """(frame index, stamp, {topic: decoded message}) per recorded frame, in file order: the recorder
        writes a frame's messages together, all with the frame index as their sequence number."""
        current, stamp, bundle = None, 0, {}
        for topic, sequence, log_time, message in self.raw_messages(topics):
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
                record = next(StreamReader(stream, skip_magic=True).records)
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

    def decisions(self, topic: str = TOPIC_DECISION) -> list[tuple[Decision, str]]:
        """Every recorded Decision with the re-identifier's event of its frame."""
        return [codec.decision_from_pb(message) for _, _, _, message in self.raw_messages([topic])]

    def decision_records(self, topic: str = TOPIC_DECISION) -> list[dict]:
        """The decisions as the decisions file has them (`Decision.to_json_dict`)."""
        return [decision.to_json_dict() for decision, _ in self.decisions(topic)]


# -- the chunk reader behind raw_messages -------------------------------------------------------------
# mcap's own reader parses every record of a chunk field by field in Python, images included; a replay
# wants a few small messages per frame out of chunks that are mostly JPEG. Reading the record headers
# with struct and slicing out only the wanted messages is about 3x faster (benchmarks/replay_speed.py).

_RECORD = struct.Struct("<BQ")  # opcode, body length
_CHUNK_HEAD = struct.Struct("<QQQI")  # message start, message end, uncompressed size, uncompressed crc
_MESSAGE_HEAD = struct.Struct("<HIQQ")  # channel id, sequence, log time, publish time
_OPCODE_CHUNK, _OPCODE_MESSAGE = 0x06, 0x05


def _chunk_records(record: bytes, path: Path) -> memoryview:
    """The decompressed, CRC-checked records of one chunk record."""
    opcode, _ = _RECORD.unpack_from(record, 0)
    if opcode != _OPCODE_CHUNK:
        raise SessionError(f"{path}: the summary points at a record that is not a chunk (a damaged file?)")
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
        raise SessionError(f"{path}: a chunk fails its CRC check (a damaged file: `carpe recover` keeps the rest)")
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
    """A recorded foxglove.CompressedImage (JPEG) or RawImage (bgr8) as a BGR uint8 image."""
    if hasattr(message, "format"):  # foxglove.CompressedImage
        image = cv2.imdecode(np.frombuffer(message.data, np.uint8), cv2.IMREAD_COLOR)
        if image is None:
            raise SessionError(f"a recorded image does not decode ({message.format})")
        return image
    if message.encoding != "bgr8":
        raise SessionError(f"recorded RawImage encoding {message.encoding!r}: carpe writes bgr8")
    rows = np.frombuffer(message.data, np.uint8).reshape(message.height, message.step)
    return rows[:, : message.width * 3].reshape(message.height, message.width, 3)
