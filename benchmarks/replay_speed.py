"""How fast a recorded PETS09 session replays, against how fast the bare mcap reader can read it.

    python benchmarks/replay_speed.py [--session PETS.mcap] [--runs 5] [--extractor-frames 100] [--only-cli]

Without --session, records the whole PETS09-S2L1 video first (`carpe run --record`, about 45 s). Then,
in one process and on one core (single-threaded BLAS), the median over --runs of:
  - the bare python mcap reader pulling the embeddings (no decoding), and with protobuf decoding;
  - the engine's chunk reader pulling tracks + embeddings + decisions, decoded;
  - a decision-only replay (the recorded variant, re-deciding every frame; no output file), plain and
    with --verify, and with a changed threshold writing a full output session;
  - a replay from tracks (the extractor recomputed; bounded by OSNet), over --extractor-frames frames.
Targets (replay issue): decision-only >= 5,000 frames/s (stretch 10,000), i.e. >= 500 x real time.

Then the two checks of the "replay at the cost of reading" issue, each with PASS / FAIL:
  - `carpe replay SESSION --from-stage decision --quiet` run through the CLI in this process (`carpe.cli.main`, so
    the start-up is taken out), side by side with the bare reader on the embeddings channel, run for run: the
    ratio of their median frame rates, against >= 0.8;
  - the imports of that command: `python -X importtime -m carpe.cli replay SESSION --from-stage decision --quiet` in
    a subprocess (the median of --import-runs), the sum of the top-level cumulative times, against <= 0.4 s, with
    the top offenders, and which of the stages' heavy libraries were imported (none should be).
--only-cli runs these two checks alone.
"""

from __future__ import annotations

import argparse
import os

for _name in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_name, "1")  # one core; set before numpy loads

import contextlib  # noqa: E402
import io  # noqa: E402
import re  # noqa: E402
import statistics  # noqa: E402
import subprocess  # noqa: E402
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


RATIO_TARGET = 0.8  # decision-only replay through the CLI / bare reader on the embeddings channel
IMPORT_TARGET_S = 0.4  # the imports of a decision-only replay through the CLI
# What a decision-only replay does not run, so must not import (the tracker's Hungarian solver, the image codecs, the
# extractor and face models, the report's plots, the sweep's cluster, LeRobot datasets, ROS bags)
UNUSED = ("cv2", "scipy", "torch", "onnxruntime", "matplotlib", "ray", "datasets", "rosbags", "dlib")
_IMPORT_LINE = re.compile(r"^import time:\s+(\d+) \|\s+(\d+) \| (\s*)(\S+)\s*$")


def cli_command(path: Path) -> list[str]:
    return ["replay", str(path), "--from-stage", "decision", "--quiet"]


def cli_replay(path: Path) -> int:
    """`carpe replay PATH --from-stage decision --quiet` through `carpe.cli.main` in this process; its frame count."""
    from carpe.cli import main as carpe_main

    out = io.StringIO()
    with contextlib.redirect_stdout(out):
        carpe_main(cli_command(path), prog_name="carpe", standalone_mode=False)
    found = re.search(r"^(\d+) frames, target in", out.getvalue(), re.MULTILINE)
    assert found, out.getvalue()
    return int(found.group(1))


def side_by_side(path: Path, runs: int) -> tuple[float, float]:
    """Median frames/s of the bare reader (embeddings, not decoded) and of the CLI replay, run for run in turn."""
    bare_read(path, False), cli_replay(path)  # warm-up: the page cache, the plugins, numpy's first calls
    bare, replayed = [], []
    for _ in range(runs):
        start = time.perf_counter()
        count = bare_read(path, False)
        bare.append(count / (time.perf_counter() - start))
        start = time.perf_counter()
        count = cli_replay(path)
        replayed.append(count / (time.perf_counter() - start))
    return statistics.median(bare), statistics.median(replayed)


def import_times(path: Path) -> tuple[float, list[tuple[float, str]], set[str], float]:
    """One `python -X importtime -m carpe.cli replay ...`: (seconds of imports, top-level modules by cumulative
    seconds, every module imported, wall seconds of the whole command)."""
    start = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-X", "importtime", "-m", "carpe.cli", *cli_command(path)],
        capture_output=True,
        text=True,
        check=True,
        env={**os.environ, "PYTHONWARNINGS": "ignore"},
    )
    wall = time.perf_counter() - start
    top: list[tuple[float, str]] = []
    modules: set[str] = set()
    for line in done.stderr.splitlines():
        found = _IMPORT_LINE.match(line)
        if found is None:
            continue
        cumulative, indent, name = int(found.group(2)) / 1e6, found.group(3), found.group(4)
        modules.add(name)
        if not indent:  # a top-level import: its cumulative time holds its children's
            top.append((cumulative, name))
    return sum(seconds for seconds, _ in top), sorted(top, reverse=True), modules, wall


def check_cli(path: Path, runs: int, import_runs: int) -> bool:
    bare, replayed = side_by_side(path, runs)
    ratio = replayed / bare
    print(f"`carpe {' '.join(cli_command(path))}` through the CLI (in-process, start-up taken out), {runs} runs:")
    print(f"  bare mcap reader, embeddings channel  {bare:>9.0f} frames/s")
    print(f"  decision-only replay through the CLI  {replayed:>9.0f} frames/s")
    ratio_ok = ratio >= RATIO_TARGET
    print(f"  replay / bare reader = {ratio:.2f}; target >= {RATIO_TARGET}: {'PASS' if ratio_ok else 'FAIL'}")
    measured = sorted((import_times(path) for _ in range(import_runs)), key=lambda m: m[0])
    total, top, modules, wall = measured[len(measured) // 2]  # the median run
    imports_ok = total <= IMPORT_TARGET_S
    print(f"`python -X importtime -m carpe.cli {' '.join(cli_command(path))}`, median of {import_runs}:")
    print(f"  imports {total:.3f} s of the command's {wall:.2f} s (wall); target <= {IMPORT_TARGET_S} s: ", end="")
    print("PASS" if imports_ok else "FAIL")
    print("  top-level imports by cumulative time: " + ", ".join(f"{name} {s * 1e3:.0f} ms" for s, name in top[:8]))
    unused = sorted(name for name in UNUSED if name in modules)
    print(f"  imported of {', '.join(UNUSED)}: {', '.join(unused) or 'none'}")
    return ratio_ok and imports_ok and not unused


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--session", type=Path, help="a recorded PETS session (default: record one now)")
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--extractor-frames", type=int, default=100)
    parser.add_argument("--import-runs", type=int, default=3)
    parser.add_argument("--only-cli", action="store_true", help="only the CLI ratio and the import checks")
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as folder:
        if args.session is None:
            if not PETS.exists():
                print(f"no data at {PETS}", file=sys.stderr)
                return 2
            args.session = record(Path(folder) / "pets.mcap")
        if args.only_cli:
            return 0 if check_cli(args.session, args.runs, args.import_runs) else 1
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
        seconds, summary = timed(lambda: Replay(session, ["reid.head=false"]).run(), args.runs)
        add("decision-only replay, reid.head=false (no ridge refits)", seconds, summary.frames)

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
        fits = head_fit_seconds(session)
        print(
            f"  of a decision-only replay, the learned head's ridge refits: {fits[1]} in {fits[0] * 1e3:.0f} ms", end=""
        )
        print(f" (at most {frames / fits[0]:.0f} frames/s with nothing else)")
        print()
        ok = check_cli(args.session, args.runs, args.import_runs)
    return 0 if ok else 1


def head_fit_seconds(session: Session) -> tuple[float, int]:
    """Seconds and calls of the learned head's refits (`carpe.reid.head._fit`) in one decision-only replay."""
    from carpe.reid import head

    fit, spent = head._fit, []

    def timed_fit(*args, **kwargs):
        start = time.perf_counter()
        try:
            return fit(*args, **kwargs)
        finally:
            spent.append(time.perf_counter() - start)

    head._fit = timed_fit
    try:
        Replay(session).run()
    finally:
        head._fit = fit
    return sum(spent), len(spent)


if __name__ == "__main__":
    sys.exit(main())
