"""The recorder's writer (`recorder.writer.SessionWriter`) against the bare mcap writer, on the same messages.

    python benchmarks/writer_throughput.py [--frames 200] [--runs 5] [--compression zstd|lz4|none] [--foxglove-sdk]

The pipeline runs once over the first --frames frames of PETS09-S2L1 (default config), collecting each
frame's FrameResult. Each frame's messages are then built once, as `SessionWriter.write_frame` builds them
(the same `recorder.foxglove` / `recorder.codec` functions and topics, the same periodic / event state
snapshots, the image JPEG-encoded once up front so that neither side pays for it).

Table 1, message layer: --runs times after an uncounted warm-up round, alternating which side goes first,
  ours: a fresh SessionWriter (SessionInfo as `carpe run --record` builds it, with no model files), every
        message through `write_message`, then `close()` (unbuffered file, metadata, closing summary);
  bare: `mcap.writer.Writer` on a normal buffered file, same chunk size, compression and index types,
        schemas from `mcap_protobuf.schema.register_schema`, one channel per topic, `add_message`.
Both serialise every message (`SerializeToString`) inside the timed part. MB/s counts serialised payload.
Target: median messages/s ours / bare >= 0.8 (PASS, else SHORT).

Table 2, end to end (for information): `SessionWriter.write_frame(result)` per frame (JPEG encoding and
message building included) against the same building done inline followed by the bare writer.

--foxglove-sdk adds a third side to both tables, foxglove-sdk's MCAP writer (`foxglove.open_mcap`, Rust), set up
as SessionWriter sets up its own (profile, chunk size, compression, the same schemas as FileDescriptorSets, the
same metadata records; its own defaults otherwise, e.g. multi-threaded zstd), one `foxglove.Channel` per topic,
`Channel.log(serialised, log_time=stamp)`; and then reads one file of each writer back and prints which of the
recorded properties the sdk's file keeps (sequence = frame index, the header's library, carpe's reader).
"""

from __future__ import annotations

import argparse
import gc
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from mcap.well_known import MessageEncoding
from mcap.writer import CompressionType, IndexType
from mcap.writer import Writer as McapWriter
from mcap_protobuf.schema import build_file_descriptor_set, register_schema
from tqdm import tqdm

from carpe.config import RecordConfig, load_config
from carpe.pipeline import FrameResult
from carpe.runner import run_pipeline
from carpe.sources import VideoSource
from recorder import codec, foxglove
from recorder.format import (
    TOPIC_ANNOTATIONS,
    TOPIC_BASELINE,
    TOPIC_DECISION,
    TOPIC_DETECTIONS,
    TOPIC_EMBEDDINGS,
    TOPIC_FACES,
    TOPIC_IMAGE,
    TOPIC_POSE,
    TOPIC_STATE,
    TOPIC_TRACKS,
)
from recorder.writer import SessionInfo, SessionWriter, snapshot_reason

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
TARGET_RATIO = 0.8
COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4, "none": CompressionType.NONE}

Message = tuple[str, object, int, int]  # topic, protobuf message, stamp_ns, sequence


def frame_messages(result: FrameResult, config: RecordConfig, first: bool, image=None) -> list[Message]:
    """What `SessionWriter.write_frame` writes for one frame, in its order; `image`: the pre-encoded JPEG."""
    frame = result.frame
    stamp, index = frame.stamp_ns, frame.index
    if image is None:
        image = foxglove.compressed_image(frame, config.jpeg_quality)
    faces = result.faces if result.faces_ran else None
    out: list[Message] = [
        (TOPIC_IMAGE, image, stamp, index),
        (TOPIC_ANNOTATIONS, foxglove.annotations(frame, result.tracks, result.decision, faces), stamp, index),
        (TOPIC_DETECTIONS, codec.detections_to_pb(result.detections, stamp), stamp, index),
        (TOPIC_TRACKS, codec.tracks_to_pb(result.tracks, stamp), stamp, index),
        (TOPIC_EMBEDDINGS, codec.embeddings_to_pb(result.embeddings, stamp), stamp, index),
    ]
    if faces is not None:
        out.append((TOPIC_FACES, codec.faces_to_pb(faces, stamp), stamp, index))
    out.append((TOPIC_DECISION, codec.decision_to_pb(result.decision, result.event), stamp, index))
    if result.baseline is not None:
        out.append((TOPIC_BASELINE, codec.decision_to_pb(result.baseline, ""), stamp, index))
    if result.decision.pose is not None:
        out.append((TOPIC_POSE, codec.pose_to_pb(result.decision), stamp, index))
    reason = snapshot_reason(result, first, config.snapshot_every)
    if reason:
        out.append((TOPIC_STATE, state_message(result, reason), stamp, index))
    return out


def state_message(result: FrameResult, reason: str):
    frame = result.frame
    return codec.state_to_pb(result.state, result.selected, frame.index, frame.stamp_ns, reason)


class BareWriter:
    """The bare mcap writer, set up as SessionWriter sets up its own, on a buffered file."""

    def __init__(self, path: Path, config: RecordConfig) -> None:
        self.file = open(path, "wb")  # buffered (io.BufferedWriter); closed by close()
        self.mcap = McapWriter(
            self.file,
            chunk_size=config.chunk_size,
            compression=COMPRESSION[config.compression],
            index_types=IndexType.ALL,
        )
        self.mcap.start(profile="carpe", library="bare mcap")
        self.channels: dict[str, int] = {}

    def add(self, topic: str, message, stamp: int, sequence: int) -> None:
        channel = self.channels.get(topic)
        if channel is None:
            schema = register_schema(self.mcap, type(message))
            channel = self.mcap.register_channel(topic, MessageEncoding.Protobuf, schema)
            self.channels[topic] = channel
        self.mcap.add_message(channel, stamp, message.SerializeToString(), stamp, sequence)

    def close(self) -> None:
        self.mcap.finish()
        self.file.close()


# -- the four timed sides: each writes one file and returns its wall time -------------------------------


def ours_messages(path: Path, info: SessionInfo, messages: list[Message]) -> float:
    start = time.perf_counter()
    writer = SessionWriter(path, info)
    for topic, message, stamp, sequence in messages:
        writer.write_message(topic, message, stamp, sequence)
    writer.close("benchmark")
    return time.perf_counter() - start


def bare_messages(path: Path, config: RecordConfig, messages: list[Message]) -> float:
    start = time.perf_counter()
    writer = BareWriter(path, config)
    for topic, message, stamp, sequence in messages:
        writer.add(topic, message, stamp, sequence)
    writer.close()
    return time.perf_counter() - start


def ours_frames(path: Path, info: SessionInfo, results: list[FrameResult]) -> float:
    start = time.perf_counter()
    writer = SessionWriter(path, info)
    for result in results:
        writer.write_frame(result)
    writer.close("benchmark")
    return time.perf_counter() - start


def bare_frames(path: Path, config: RecordConfig, results: list[FrameResult]) -> float:
    start = time.perf_counter()
    writer = BareWriter(path, config)
    for number, result in enumerate(results):
        for topic, message, stamp, sequence in frame_messages(result, config, first=number == 0):
            writer.add(topic, message, stamp, sequence)
    last = results[-1]
    writer.add(TOPIC_STATE, state_message(last, "final"), last.frame.stamp_ns, last.frame.index)  # as close() does
    writer.close()
    return time.perf_counter() - start


class SdkWriter:
    """foxglove-sdk's MCAP writer, set up as SessionWriter sets up its own, on its own Context (its own channels).

    It numbers each channel's messages itself (1, 2, ...): the frame index cannot be given as the sequence."""

    def __init__(self, path: Path, config: RecordConfig, metadata: dict[str, dict[str, str]]) -> None:
        import foxglove
        from foxglove.mcap import MCAPCompression, MCAPWriteOptions

        compression = {"zstd": MCAPCompression.Zstd, "lz4": MCAPCompression.Lz4, "none": None}[config.compression]
        self.context = foxglove.Context()
        self.mcap = foxglove.open_mcap(
            path,
            context=self.context,
            writer_options=MCAPWriteOptions(compression=compression, profile="carpe", chunk_size=config.chunk_size),
        )
        for name, values in metadata.items():
            self.mcap.write_metadata(name, values)
        self.channels: dict[str, object] = {}

    def add(self, topic: str, message, stamp: int, sequence: int) -> None:  # sequence: see the class
        import foxglove

        channel = self.channels.get(topic)
        if channel is None:
            schema = foxglove.Schema(
                name=message.DESCRIPTOR.full_name,
                encoding="protobuf",
                data=build_file_descriptor_set(type(message)).SerializeToString(),
            )
            channel = foxglove.Channel(topic, schema=schema, message_encoding="protobuf", context=self.context)
            self.channels[topic] = channel
        channel.log(message.SerializeToString(), log_time=stamp)

    def close(self, recording: dict[str, str] | None = None) -> None:
        if recording:
            self.mcap.write_metadata("carpe.recording", recording)  # what SessionWriter.close writes last
        self.mcap.close()


def sdk_messages(path: Path, setup: tuple[RecordConfig, dict], messages: list[Message]) -> float:
    start = time.perf_counter()
    writer = SdkWriter(path, *setup)
    for topic, message, stamp, sequence in messages:
        writer.add(topic, message, stamp, sequence)
    writer.close({"frames": str(messages[-1][3] + 1), "ended": "benchmark"})
    return time.perf_counter() - start


def sdk_frames(path: Path, setup: tuple[RecordConfig, dict], results: list[FrameResult]) -> float:
    config = setup[0]
    start = time.perf_counter()
    writer = SdkWriter(path, *setup)
    for number, result in enumerate(results):
        for topic, message, stamp, sequence in frame_messages(result, config, first=number == 0):
            writer.add(topic, message, stamp, sequence)
    last = results[-1]
    writer.add(TOPIC_STATE, state_message(last, "final"), last.frame.stamp_ns, last.frame.index)
    writer.close({"frames": str(len(results)), "ended": "benchmark"})
    return time.perf_counter() - start


def sdk_properties(folder: Path, info: SessionInfo, setup: tuple[RecordConfig, dict], messages: list[Message]) -> None:
    """Write the same messages with each writer, read both back, print what the sdk's file keeps."""
    from mcap.reader import make_reader

    from recorder.session import Session

    ours_path, sdk_path = folder / "props_ours.mcap", folder / "props_sdk.mcap"
    ours_messages(ours_path, info, messages)
    sdk_messages(sdk_path, setup, messages)
    wanted = [sequence for _, _, _, sequence in messages]
    for name, path in (("ours", ours_path), ("sdk", sdk_path)):
        with open(path, "rb") as stream:
            reader = make_reader(stream)
            header = reader.get_header()
            sequences = [message.sequence for _, _, message in reader.iter_messages(log_time_order=False)]
            metadata = sorted({record.name for record in reader.iter_metadata()})
        try:
            frames = sum(1 for _ in Session(path).frames([TOPIC_DECISION, TOPIC_STATE]))
            read = f"carpe's reader groups {frames} frames"
        except Exception as error:  # what carpe's reader makes of the file, whatever it is, is the figure here
            read = f"carpe's reader: {type(error).__name__}: {error}"
        print(
            f"  {name:4} header profile {header.profile!r}, library {header.library!r}; metadata {metadata}; "
            f"sequence = frame index for {sum(a == b for a, b in zip(sequences, wanted, strict=True))} of "
            f"{len(wanted)} messages; {read}"
        )
        path.unlink()


def _timed(side, path: Path, *args) -> tuple[float, float, int]:
    """Wall seconds, CPU seconds of this process (every thread: the sdk compresses on its own) and file size."""
    gc.collect()  # the previous side's garbage is not this side's cost
    cpu = time.process_time()
    seconds = side(path, *args)
    cpu = time.process_time() - cpu
    size = path.stat().st_size
    path.unlink()
    return seconds, cpu, size


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=200, help="PETS frames to record (default 200)")
    parser.add_argument("--runs", type=int, default=5, help="alternating runs of each side (default 5)")
    parser.add_argument("--compression", choices=tuple(COMPRESSION), default="zstd", help="chunk compression")
    parser.add_argument("--foxglove-sdk", action="store_true", help="add foxglove-sdk's MCAP writer as a third side")
    args = parser.parse_args()
    if not PETS.exists():
        print(f"PETS09-S2L1: no data at {PETS} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.frames < 1 or args.runs < 1:
        parser.error("--frames and --runs must be >= 1")

    overrides = [f"record.compression={args.compression}", "record.image_format=jpeg"]
    results: list[FrameResult] = []
    run_pipeline(str(PETS), target_text=TARGET, max_frames=args.frames, progress=True, on_frame=results.append)
    config = load_config(None, overrides)
    source = VideoSource(PETS).info
    info = SessionInfo.of(source, TARGET, config, models={})
    record = config.record
    images = [foxglove.compressed_image(r.frame, record.jpeg_quality) for r in tqdm(results, desc="JPEG", leave=False)]
    messages = [
        message
        for number, (result, image) in enumerate(zip(results, images, strict=True))
        for message in frame_messages(result, record, first=number == 0, image=image)
    ]
    payload = sum(len(message.SerializeToString()) for _, message, _, _ in messages)

    sdk_setup = (record, info.metadata(0, "benchmark"))
    times: dict[str, list[float]] = {"ours": [], "bare": [], "ours_frames": [], "bare_frames": []}
    if args.foxglove_sdk:
        times.update(sdk=[], sdk_frames=[])
    sizes: dict[str, list[int]] = {name: [] for name in times}
    cpu: dict[str, list[float]] = {name: [] for name in times}
    with tempfile.TemporaryDirectory(prefix="carpe-writer-throughput-") as tmp:
        folder = Path(tmp)
        for run in tqdm(range(-1, args.runs), desc="runs", unit="run", leave=False):  # run -1: warm-up
            message_sides = [
                ("ours", ours_messages, info, messages),
                ("bare", bare_messages, record, messages),
            ]
            frame_sides = [
                ("ours_frames", ours_frames, info, results),
                ("bare_frames", bare_frames, record, results),
            ]
            if args.foxglove_sdk:
                message_sides.append(("sdk", sdk_messages, sdk_setup, messages))
                frame_sides.append(("sdk_frames", sdk_frames, sdk_setup, results))
            if run % 2:  # alternate which side goes first
                message_sides.reverse()
                frame_sides.reverse()
            for name, side, setup, data in message_sides + frame_sides:
                seconds, cpu_seconds, size = _timed(side, folder / f"{name}.mcap", setup, data)
                if run < 0:
                    continue  # first writes of a process (imports, allocator, page cache) are not counted
                times[name].append(seconds)
                sizes[name].append(size)
                cpu[name].append(cpu_seconds)

    counts = {name: len(results) if name.endswith("_frames") else len(messages) for name in times}
    rate = {name: statistics.median(counts[name] / t for t in values) for name, values in times.items()}  # per second
    mb_s = {name: statistics.median(payload / t / 1e6 for t in values) for name, values in times.items()}
    print(
        f"PETS09-S2L1, {len(results)} frames, {len(messages)} messages, {payload / 1e6:.1f} MB serialised payload; "
        f"compression {record.compression}, chunk {record.chunk_size} B; {args.runs} alternating runs after a warm-up"
    )
    print("message layer (pre-encoded JPEG): SessionWriter.write_message vs bare mcap Writer.add_message")
    print(f"  {'side':6} {'messages/s':>11} {'MB/s':>7} {'file MB':>8}   runs (messages/s)")
    for name in ("ours", "bare", "sdk") if args.foxglove_sdk else ("ours", "bare"):
        rates = ", ".join(f"{len(messages) / t:.0f}" for t in times[name])
        print(f"  {name:6} {rate[name]:11.0f} {mb_s[name]:7.1f} {statistics.median(sizes[name]) / 1e6:8.2f}   {rates}")
    ratio = rate["ours"] / rate["bare"]
    pairs = [b / o for o, b in zip(times["ours"], times["bare"], strict=True)]
    verdict = "PASS" if ratio >= TARGET_RATIO else "SHORT"
    print(f"  per-run ratios ours/bare: {', '.join(f'{r:.3f}' for r in pairs)}")
    print(f"  ratio ours/bare (median messages/s) = {ratio:.3f} (target >= {TARGET_RATIO}): {verdict}")
    if args.foxglove_sdk:
        print(f"  ratio sdk/ours (median messages/s) = {rate['sdk'] / rate['ours']:.3f}")

    print("end to end (JPEG encoding + message building + writing): SessionWriter.write_frame vs inline + bare")
    print(f"  {'side':6} {'frames/s':>9} {'MB/s':>7} {'file MB':>8}   runs (frames/s)")
    frame_rows = [("ours_frames", "ours"), ("bare_frames", "bare")] + (
        [("sdk_frames", "sdk")] if args.foxglove_sdk else []
    )
    for name, label in frame_rows:
        rates = ", ".join(f"{len(results) / t:.1f}" for t in times[name])
        print(f"  {label:6} {rate[name]:9.1f} {mb_s[name]:7.1f} {statistics.median(sizes[name]) / 1e6:8.2f}   {rates}")
    ratio_frames = rate["ours_frames"] / rate["bare_frames"]
    print(f"  ratio ours/bare (median frames/s) = {ratio_frames:.3f}")
    if args.foxglove_sdk:
        print(f"  ratio sdk/ours (median frames/s) = {rate['sdk_frames'] / rate['ours_frames']:.3f}")
        per_frame = {name: 1e3 * statistics.median(cpu[name]) / len(results) for name in ("ours_frames", "sdk_frames")}
        print(
            f"  CPU per frame (every thread, median): ours {per_frame['ours_frames']:.2f} ms, "
            f"sdk {per_frame['sdk_frames']:.2f} ms"
        )
        print("what each writer's file keeps (the same messages):")
        with tempfile.TemporaryDirectory(prefix="carpe-writer-properties-") as tmp:
            sdk_properties(Path(tmp), info, sdk_setup, messages)
    return 0


if __name__ == "__main__":
    sys.exit(main())
