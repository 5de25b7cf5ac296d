"""Damage anywhere costs only what is damaged: seeded damaged copies of a PETS session through the CLI.

    python benchmarks/damage_fuzz.py [--session S.mcap] [--copies 300] [--seed 2026] [--jobs N] [--keep DIR]

Without --session, records the first 120 PETS09-S2L1 frames with lz4 chunks of 256 KiB (`carpe run VIDEO
--target box:633,242,42,81@0 --max-frames 120 --record S --set record.compression=lz4 --set
record.chunk_size=262144`, a few seconds). Then makes --copies damaged copies of it (seeded: the same copies
for the same session and seed): single bytes flipped anywhere, in the tail (summary and footer) and in the
chunks' record headers; zeroed ranges anywhere and in the tail; truncations; ranges duplicated and removed. Each
copy goes through `carpe info --json` and `carpe replay --verify --json --quiet` in subprocesses, as a user runs
them, and each run counts as:
  - result: exit 0, 3 (nothing to replay) or 4 (--verify found a difference), "warned" when stderr says
    `warning:` (a damaged summary read from the data section, a damaged chunk skipped);
  - error: exit 1 with an `Error:` line last;
  - traceback: anything else (a traceback, carpe's bug line, another exit status, a hang): must be 0.
For the results it compares the frames lost (recorded frames minus frames shown or replayed) with the frames
of the damaged chunks (those the damage overlaps, from the intact file's index): "lost beyond the damage"
counts the runs that lost a frame no damaged chunk held, and should be 0.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import subprocess
import sys
import tempfile
import time
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from mcap.data_stream import ReadDataStream
from mcap.reader import make_reader
from mcap.records import Chunk, Message
from mcap.stream_reader import breakup_chunk

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from carpe.cli import BUG_LINE  # noqa: E402
from recorder.format import TOPIC_DECISION, TOPIC_EMBEDDINGS, TOPIC_TRACKS  # noqa: E402

DATA = Path(os.environ.get("CARPE_DATA", ROOT.parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
FRAMES = 120
SETTINGS = ("record.compression=lz4", "record.chunk_size=262144")
CARPE = [sys.executable, "-m", "carpe"]
RUN_SECONDS = 120  # a run far beyond this hangs
# what a decision-stage replay (the recorded variant's) reads of each frame; `carpe info` counts decisions
REPLAY_TOPICS = (TOPIC_TRACKS, TOPIC_EMBEDDINGS, TOPIC_DECISION)


@dataclass(frozen=True)
class Layout:
    """The intact session: its bytes, each chunk's byte range and the frames of the topics it holds."""

    data: bytes
    chunks: list[tuple[int, int, dict[str, set[int]]]]  # start, end, topic -> frame numbers
    summary_start: int
    frames: int

    @classmethod
    def read(cls, path: Path) -> Layout:
        data = path.read_bytes()
        with path.open("rb") as stream:
            summary = make_reader(stream).get_summary()
            topics = {channel.id: channel.topic for channel in summary.channels.values()}
            chunks = []
            for index in sorted(summary.chunk_indexes, key=lambda c: c.chunk_start_offset):
                stream.seek(index.chunk_start_offset + 9)
                frames: dict[str, set[int]] = {}
                for record in breakup_chunk(Chunk.read(ReadDataStream(stream)), validate_crc=True):
                    if isinstance(record, Message):
                        frames.setdefault(topics[record.channel_id], set()).add(record.sequence)
                chunks.append((index.chunk_start_offset, index.chunk_start_offset + index.chunk_length, frames))
            frames_recorded = summary.statistics.channel_message_counts.get(
                next(i for i, t in topics.items() if t == TOPIC_DECISION), 0
            )
        summary_start = int.from_bytes(data[-8 - 20 : -8 - 12], "little")
        return cls(data, chunks, summary_start, frames_recorded)

    def at_risk(self, start: int, end: int, topics: tuple[str, ...]) -> tuple[int, set[int]]:
        """The chunks that bytes [start, end) overlap, and the frames of `topics` they hold."""
        hit = [frames for a, b, frames in self.chunks if a < end and start < b]
        return len(hit), set().union(*(frames.get(topic, set()) for frames in hit for topic in topics))


def damaged_copies(layout: Layout, count: int, seed: int) -> list[tuple[str, bytes, tuple[int, int]]]:
    """`count` damaged copies: (name, bytes, the byte range of the intact file the damage reaches)."""
    data, size = layout.data, len(layout.data)
    rng = np.random.default_rng(seed)
    tail = layout.summary_start
    kinds = ["flip", "flip-tail", "flip-record-head", "zero", "zero-tail", "cut", "duplicate", "remove"]
    copies = []
    for number in range(count):
        kind = kinds[number % len(kinds)]
        damaged = bytearray(data)
        if kind.startswith("flip"):
            if kind == "flip":
                offset = int(rng.integers(8, size - 8))
            elif kind == "flip-tail":
                offset = int(rng.integers(tail, size - 8))
            else:  # the prefix or header of a chunk record (opcode, length, times, sizes, compression)
                offset = layout.chunks[int(rng.integers(len(layout.chunks)))][0] + int(rng.integers(0, 45))
            damaged[offset] ^= int(rng.integers(1, 256))
            reach = (offset, offset + 1)
        elif kind.startswith("zero"):
            length = int(rng.integers(16, 65536)) if kind == "zero" else int(rng.integers(1, 256))
            start = int(rng.integers(8, size - 8)) if kind == "zero" else int(rng.integers(tail, size - 8))
            end = min(start + length, size - 8)
            damaged[start:end] = bytes(end - start)
            reach = (start, end)
        elif kind == "cut":
            cut = int(rng.integers(8, size))
            damaged = damaged[:cut]
            reach = (cut, size)
        else:
            start = int(rng.integers(8, size - 8))
            end = min(start + int(rng.integers(1, 600_000)), size - 8)
            if kind == "duplicate":  # bytes [start, end) repeated right after themselves
                damaged[end:end] = data[start:end]
                reach = (end - 1, end + 1)  # the record the copy lands in
            else:
                del damaged[start:end]
                reach = (start, end)
        copies.append((f"{number:04d} {kind} {reach[0]}-{reach[1]}", bytes(damaged), reach))
    return copies


@dataclass(frozen=True)
class Run:
    outcome: str  # "result", "error", "traceback"
    warned: bool
    frames: int | None  # shown (info) or replayed (replay), for a result
    exit_code: int
    last_line: str


def carpe(arguments: list[str]) -> Run:
    try:
        done = subprocess.run(
            [*CARPE, *arguments], capture_output=True, text=True, timeout=RUN_SECONDS, cwd=ROOT, check=False
        )
    except subprocess.TimeoutExpired:
        return Run("traceback", False, None, -1, f"hung for {RUN_SECONDS} s")
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    last = lines[-1] if lines else ""
    crashed = "Traceback" in done.stderr or BUG_LINE in done.stderr
    warned = any(line.startswith("warning:") for line in lines)
    if not crashed and done.returncode in (0, 3, 4):
        try:
            frames = int(json.loads(done.stdout)["frames"])
        except (ValueError, KeyError, TypeError):
            return Run("traceback", warned, None, done.returncode, "stdout is not the JSON result")
        return Run("result", warned, frames, done.returncode, last)
    if not crashed and done.returncode == 1 and last.startswith("Error: "):
        return Run("error", warned, None, 1, last)
    return Run("traceback", warned, None, done.returncode, last)


def record(path: Path) -> None:
    command = [*CARPE, "run", str(PETS), "--target", TARGET, "--max-frames", str(FRAMES), "--record", str(path)]
    for setting in SETTINGS:
        command += ["--set", setting]
    subprocess.run(command, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--session", type=Path, help="a recorded session (default: record PETS, 120 frames)")
    parser.add_argument("--copies", type=int, default=300)
    parser.add_argument("--seed", type=int, default=2026)
    parser.add_argument("--jobs", type=int, default=os.cpu_count() or 1)
    parser.add_argument("--keep", type=Path, help="write the copies that gave a traceback here")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory(prefix="damage-fuzz-") as folder:
        work = Path(folder)
        session = args.session
        if session is None:
            if not PETS.exists():
                print(f"PETS09-S2L1: no data at {PETS} (set CARPE_DATA)", file=sys.stderr)
                return 2
            session = work / "S.mcap"
            print(f"recording {FRAMES} PETS frames ({', '.join(SETTINGS)}) ...", flush=True)
            record(session)
        layout = Layout.read(session)
        print(
            f"{session.name}: {len(layout.data) / 1e6:.1f} MB, {len(layout.chunks)} chunks, {layout.frames} frames; "
            f"{args.copies} damaged copies, seed {args.seed}, {args.jobs} jobs",
            flush=True,
        )
        copies = damaged_copies(layout, args.copies, args.seed)
        started = time.monotonic()
        tally: dict[str, Counter[str]] = {"info": Counter(), "replay": Counter()}
        lost = {"info": [0, 0, 0], "replay": [0, 0, 0]}  # frames lost, frames of damaged chunks, runs lost beyond
        chunks_damaged = 0
        crashes: list[str] = []
        errors: Counter[str] = Counter()

        def one(item: tuple[int, tuple[str, bytes, tuple[int, int]]]) -> tuple[str, Run, Run]:
            number, (name, data, _) = item
            path = work / f"copy{number:04d}.mcap"
            path.write_bytes(data)
            info = carpe(["info", str(path), "--json"])
            replay = carpe(["replay", str(path), "--verify", "--json", "--quiet"])
            if args.keep and "traceback" in (info.outcome, replay.outcome):
                args.keep.mkdir(parents=True, exist_ok=True)
                (args.keep / f"copy{number:04d}.mcap").write_bytes(data)
            path.unlink()
            return name, info, replay

        with ThreadPoolExecutor(args.jobs) as pool:
            for done, (name, info, replay) in enumerate(pool.map(one, enumerate(copies)), 1):
                reach = copies[done - 1][2]
                for command, run, topics in (("info", info, (TOPIC_DECISION,)), ("replay", replay, REPLAY_TOPICS)):
                    tally[command][run.outcome] += 1
                    tally[command]["warned"] += run.warned
                    if run.outcome == "error":
                        errors[re.sub(r"\S*copy\d+\.mcap", "COPY", run.last_line)[:150]] += 1
                    if run.outcome == "traceback":
                        crashes.append(f"{command} on {name}: exit {run.exit_code}: {run.last_line}")
                    if run.outcome == "result" and run.frames is not None:
                        hit, at_risk = layout.at_risk(*reach, topics)
                        lost[command][0] += layout.frames - run.frames
                        lost[command][1] += len(at_risk)
                        lost[command][2] += layout.frames - run.frames > len(at_risk)
                chunks_damaged += layout.at_risk(*reach, ())[0]
                if done % 25 == 0 or done == len(copies):
                    rate = done / (time.monotonic() - started)
                    print(
                        f"  {done}/{len(copies)} copies ({rate:.1f}/s): "
                        + "; ".join(f"{c} {dict(sorted(t.items()))}" for c, t in tally.items()),
                        flush=True,
                    )
    print(f"damaged chunks over all copies: {chunks_damaged}")
    for command, (frames, at_risk, beyond) in lost.items():
        t = tally[command]
        print(
            f"{command:6}: {t['result']} results ({t['warned']} with a warning), {t['error']} one-line errors, "
            f"{t['traceback']} tracebacks; in the results {frames} frames lost, {at_risk} frames in damaged chunks, "
            f"{beyond} runs lost beyond the damage"
        )
    for line, number in errors.most_common(8):
        print(f"  {number:4} x {line}")
    for line in crashes[:20]:
        print("  TRACEBACK", line)
    return 1 if crashes else 0


if __name__ == "__main__":
    sys.exit(main())
