"""How fast a recorded PETS09 session replays, against how fast the bare mcap reader can read it.

    python benchmarks/replay_speed.py [--session PETS.mcap] [--runs 5] [--extractor-frames 100]

Without --session, records the whole PETS09-S2L1 video first (`carpe run --record`, about 45 s). Then,
in one process and on one core (single-threaded BLAS), the median over --runs of:
  - the bare python mcap reader pulling the embeddings (no decoding), and with protobuf decoding;
  - the engine's chunk reader pulling tracks + embeddings + decisions, decoded;
  - a decision-only replay (the recorded variant, re-deciding every frame; no output file), plain and
    with --verify, and with a changed threshold writing a full output session;
  - a replay from tracks (the extractor recomputed; bounded by OSNet), over --extractor-frames frames.
Targets (replay issue): decision-only >= 5,000 frames/s (stretch 10,000), i.e. >= 500 x real time.
"""

from __future__ import annotations

import argparse
import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # one core; set before numpy loads

import statistics  # noqa: E402
import sys  # noqa: E402
import tempfile  # noqa: E402
import time  # noqa: E402
from pathlib import Path  # noqa: E402

from mcap.reader import make_reader  # noqa: E402

from recorder.format import TOPIC_DECISION, TOPIC_EMBEDDINGS, TOPIC_TRACKS  # noqa: E402
from recorder.schemas import carpe_v1_pb2 as pb  # noqa: E402
from recorder.session import Session  # noqa: E402
from replay.engine import Replay  # noqa: E402

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"


def record(path: Path) -> Path:
    from carpe.runner import run_pipeline
    from recorder.writer import recorder_factory

    run_pipeline(str(PETS), TARGET, progress=True, recorder_factory=recorder_factory(path, TARGET))
    return path


def timed(function, runs: int) -> tuple[float, object]:
    """Median seconds of `runs` calls (after one warm-up call), and the last result."""
    result = function()
    seconds = []
    for _ in range(runs):
        start = time.perf_counter()
        result = function()
        seconds.append(time.perf_counter() - start)
    return statistics.median(seconds), result


def bare_read(path: Path, decode: bool) -> int:
    count = 0
    with open(path, "rb") as stream:
        for _, _, message in make_reader(stream).iter_messages(topics=[TOPIC_EMBEDDINGS]):
            if decode:
                pb.Embeddings.FromString(message.data)
            count += 1
    return count


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=Path, help="a recorded PETS session (default: record one now)")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--extractor-frames", type=int, default=100)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        if args.session is None:
            if not PETS.exists():
                print(f"no data at {PETS}", file=sys.stderr)
                return 2
            args.session = record(Path(folder) / "pets.mcap")
        session = Session(args.session)
        frames = session.count(TOPIC_DECISION)
        size_mb = args.session.stat().st_size / 1e6
        print(f"{args.session.name}: {frames} frames, {size_mb:.1f} MB, {session.fps:g} fps; {args.runs} runs, medians")
        rows = []

        def add(name: str, seconds: float, count: int) -> None:
            rows.append((name, count / seconds))

        add("bare mcap reader, embeddings (no decoding)", *timed(lambda: bare_read(args.session, False), args.runs))
        add("bare mcap reader, embeddings decoded", *timed(lambda: bare_read(args.session, True), args.runs))
        topics = [TOPIC_DECISION, TOPIC_TRACKS, TOPIC_EMBEDDINGS]
        seconds, count = timed(lambda: sum(1 for _ in session.raw_messages(topics)) // 3, args.runs)
        add("engine reader: decisions + tracks + embeddings decoded", seconds, count)
        seconds, summary = timed(lambda: Replay(session).run(), args.runs)
        add("decision-only replay (recorded variant)", seconds, summary.frames)
        decision_fps = rows[-1][1]
        seconds, summary = timed(lambda: Replay(session).run(verify=True), args.runs)
        assert summary.verified, "the recorded variant must verify"
        add("decision-only replay with --verify", seconds, summary.frames)

        def with_output() -> object:
            out = Path(folder) / "variant.mcap"
            out.unlink(missing_ok=True)
            return Replay(session, ["reid.threshold_k=2.5"]).run(out=out)

        seconds, summary = timed(with_output, max(1, args.runs // 2))
        add("decision-only replay, k=2.5, writing the output session", seconds, summary.frames)
        short = Path(folder) / "short.mcap"
        Replay(session).run(out=short, max_frames=args.extractor_frames)  # the first frames, as recorded
        seconds, summary = timed(lambda: Replay(short, from_stage="extractor").run(), 1)
        add(f"replay from tracks (OSNet recomputed), {args.extractor_frames} frames", seconds, summary.frames)

        width = max(len(name) for name, _ in rows)
        for name, fps in rows:
            print(f"  {name:<{width}}  {fps:>9.0f} frames/s  ({fps / session.fps:>6.0f} x real time)")
        bare = rows[0][1]
        verdict = "PASS" if decision_fps >= 5000 else "SHORT"
        print(f"  decision-only / bare reader = {decision_fps / bare:.2f}; target >= 5,000 frames/s: {verdict}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
