"""Peak memory of the recorder over a long stream: does the process RSS stay flat while a session is recorded?

    python benchmarks/record_memory.py [--minutes 10] [--cache-frames 200] [--pipeline] [--set record.KEY=VALUE]
                                       [--keep SESSION.mcap]

A real threaded `recorder.writer.Recorder` (built by the factory of `carpe run --record`) is fed --minutes of
source time at PETS09-S2L1's 10 fps (10 minutes = 6000 frames), PETS frames looped, then closed.
  default:    the pipeline runs once over the first --cache-frames frames, whose FrameResults are then fed
              round and round, each with its frame index and stamp advanced (Frame, Detections, Tracks,
              Embeddings, Faces, Decision); the feeder outruns the writer, so the queue stays full.
  --pipeline: the real pipeline on PETS looped (about 6000 frames at the pipeline's ~18 fps: minutes).

The process RSS (VmRSS of /proc/self/status) is read every 20 frames; a row is printed every
--sample-every frames (500) with the file size on disk. Then the peak RSS of the first and of the last
minute of source time, their ratio, and getrusage's ru_maxrss. Target: flat, i.e. the last minute's
peak within max(10 %, 50 MB) of the first minute's (FLAT, else GROWING), and (the speed issue's bar, for
--pipeline with the current defaults) under 5 % above it. MB = 10^6 bytes.
"""

from __future__ import annotations

import argparse
import os
import resource
import sys
import tempfile
from collections.abc import Iterator
from dataclasses import replace
from pathlib import Path

from tqdm import tqdm

from carpe.pipeline import FrameResult
from carpe.runner import run_pipeline
from carpe.sources import SourceInfo, VideoSource, stamp_ns
from carpe.types import Frame
from recorder.writer import recorder_factory

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
PEAK_EVERY = 20  # frames between RSS reads for the per-minute peaks
FLAT_FRACTION, FLAT_MB = 0.10, 50.0


def rss_mb() -> float:
    """Resident set size of this process now, from /proc/self/status (kB there), in MB."""
    with open("/proc/self/status") as status:
        for line in status:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) * 1024 / 1e6
    raise RuntimeError("no VmRSS in /proc/self/status (Linux only)")


class Sampler:
    """Called once per recorded frame: RSS every PEAK_EVERY frames, a table row every `every` frames."""

    def __init__(self, fps: float, every: int, recorders: list) -> None:
        self.fps = fps
        self.every = every
        self.recorders = recorders  # the one Recorder, once it exists
        self.frames = 0
        self.peaks: list[tuple[int, float]] = []  # (frames recorded, RSS MB)
        self.rows: list[tuple[str, float, float, float]] = []  # (frames, source minutes, RSS MB, file MB)

    def file_mb(self) -> float:
        if not self.recorders:
            return 0.0
        paths = self.recorders[0].writer.summary.paths
        return sum(p.stat().st_size for p in paths if p.exists()) / 1e6

    def sample(self, label: str | None = None) -> None:
        rss = rss_mb()
        if label is None:  # while recording (not the "start" / "closed" rows)
            self.peaks.append((self.frames, rss))
        if label is not None or self.frames % self.every == 0:
            minutes = self.frames / self.fps / 60.0
            self.rows.append((label or str(self.frames), minutes, rss, self.file_mb()))

    def __call__(self, result: FrameResult | None = None) -> None:
        self.frames += 1
        if self.frames % PEAK_EVERY == 0 or self.frames % self.every == 0:
            self.sample()


def advanced(result: FrameResult, index: int, stamp: int) -> FrameResult:
    """`result` as if it were frame `index` at `stamp`: every frame index and stamp the writer reads, moved.

    The image array is shared, not copied (Frame keeps a contiguous read-only uint8 array as it is)."""
    frame = Frame(index, stamp, result.frame.image, result.frame.depth)
    baseline = None if result.baseline is None else replace(result.baseline, frame=index, stamp_ns=stamp)
    return replace(
        result,
        frame=frame,
        detections=replace(result.detections, frame_index=index),
        tracks=replace(result.tracks, frame_index=index),
        embeddings=replace(result.embeddings, frame_index=index),
        faces=replace(result.faces, frame_index=index),
        decision=replace(result.decision, frame=index, stamp_ns=stamp),
        baseline=baseline,
    )


class LoopedSource:
    """A video source played round and round, frames re-indexed and re-stamped as one long stream."""

    def __init__(self, path: Path, total: int) -> None:
        self.video = VideoSource(path)
        base = self.video.info
        self.fps = base.fps
        self.total = total
        self.info = SourceInfo(f"{base.description} (looped)", base.fps, base.width, base.height, total)

    def __iter__(self) -> Iterator[Frame]:
        index = 0
        while index < self.total:
            for frame in self.video:
                if index >= self.total:
                    return
                yield Frame(index, stamp_ns(index, self.fps), frame.image)
                index += 1


class _Keep:
    """A recorder_factory for `run_pipeline` that records nothing and keeps the pipeline, source info and config."""

    def __call__(self, pipeline, info, config):
        self.pipeline, self.info, self.config = pipeline, info, config
        return self

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        pass

    def record(self, result: FrameResult) -> None:
        pass

    def close(self, ended: str = "") -> None:
        return None


def record_cached(args, path: Path, total: int, sampler: Sampler) -> tuple[object, str]:
    cache: list[FrameResult] = []
    keep = _Keep()
    run_pipeline(
        str(PETS),
        target_text=TARGET,
        overrides=args.overrides,
        max_frames=args.cache_frames,
        progress=True,
        on_frame=cache.append,
        recorder_factory=keep,
    )
    # The recorder `carpe run --record` builds, from the same pipeline, source info and config.
    recorder = recorder_factory(path, TARGET, overwrite=False, attach_models=False)(
        keep.pipeline, keep.info, keep.config
    )
    del keep
    sampler.recorders.append(recorder)
    sampler.sample("start")
    with recorder:
        for index in tqdm(range(total), desc="recording", unit="frame", leave=False):
            recorder.record(advanced(cache[index % len(cache)], index, stamp_ns(index, sampler.fps)))
            sampler()
        summary = recorder.close("end of source")
    return summary, f"{len(cache)} cached FrameResults looped"


def record_pipeline(args, path: Path, total: int, sampler: Sampler) -> tuple[object, str]:
    build = recorder_factory(path, TARGET, overwrite=False, attach_models=False)

    def factory(pipeline, info, config):
        recorder = build(pipeline, info, config)
        sampler.recorders.append(recorder)
        sampler.sample("start")
        return recorder

    run = run_pipeline(
        LoopedSource(PETS, total),
        target_text=TARGET,
        overrides=args.overrides,
        max_frames=total,
        progress=True,
        on_frame=sampler,
        recorder_factory=factory,
    )
    return run.recording, f"live pipeline on PETS looped, {run.frames / run.wall_s:.1f} frames/s"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--minutes", type=float, default=10.0, help="source time to record (default 10)")
    parser.add_argument("--cache-frames", type=int, default=200, help="PETS frames run once and looped (default 200)")
    parser.add_argument("--pipeline", action="store_true", help="run the real pipeline on PETS looped instead")
    parser.add_argument("--sample-every", type=int, default=500, help="frames between table rows (default 500)")
    parser.add_argument(
        "--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE", help="config override, repeatable"
    )
    parser.add_argument(
        "--keep",
        type=Path,
        default=None,
        help="write the session here and keep it (benchmarks/long_session.py reads it)",
    )
    args = parser.parse_args()
    if args.keep is not None and args.keep.exists():
        parser.error(f"--keep {args.keep}: exists")
    if not PETS.exists():
        print(f"PETS09-S2L1: no data at {PETS} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.minutes <= 0 or args.cache_frames < 1 or args.sample_every < 1:
        parser.error("--minutes, --cache-frames and --sample-every must be > 0")
    fps = VideoSource(PETS).info.fps
    total = int(round(args.minutes * 60 * fps))
    per_minute = int(round(60 * fps))
    sampler = Sampler(fps, args.sample_every, [])

    with tempfile.TemporaryDirectory(prefix="carpe-record-memory-") as tmp:
        path = args.keep if args.keep is not None else Path(tmp) / "session.mcap"
        side = record_pipeline if args.pipeline else record_cached
        summary, how = side(args, path, total, sampler)
        sampler.sample("closed")
        file_mb = summary.bytes / 1e6

    print(f"PETS09-S2L1 at {fps:g} fps: {total} frames = {total / fps / 60:g} min of source time; {how}")
    print(f"  {summary.describe().replace(str(Path(tmp)), '$TMP')}")
    print(f"  {'frames':>7} {'source min':>10} {'RSS MB':>8} {'file MB':>8}")
    for label, minutes, rss, size in sampler.rows:
        print(f"  {label:>7} {minutes:10.2f} {rss:8.1f} {size:8.1f}")
    first = max(rss for n, rss in sampler.peaks if n <= per_minute)
    last = max(rss for n, rss in sampler.peaks if n > total - per_minute)
    max_rss = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss * 1024 / 1e6  # kB on Linux
    allowed = max(FLAT_FRACTION * first, FLAT_MB)
    verdict = "FLAT" if last - first <= allowed else "GROWING"
    print(f"  file: {file_mb:.1f} MB, {summary.bytes / max(1, summary.frames) / 1e3:.1f} KB/frame")
    print(f"  peak RSS, first minute: {first:.1f} MB; last minute: {last:.1f} MB; ratio last/first {last / first:.3f}")
    print(f"  ru_maxrss (whole process, pipeline included): {max_rss:.1f} MB")
    print(f"  growth {last - first:+.1f} MB (allowed {allowed:.1f} MB = max(10 %, 50 MB)): {verdict}")
    growth = (last - first) / first
    print(f"  {'PASS' if growth < 0.05 else 'FAIL'}  growth under 5 % (speed issue): {100 * growth:+.1f} %")
    return 0


if __name__ == "__main__":
    sys.exit(main())
