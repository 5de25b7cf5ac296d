"""What `carpe run --record` costs the live pipeline: end-to-end frames/s on PETS09 with and without recording.

    python benchmarks/record_overhead.py [--frames 300] [--runs 3] [--set record.compression=lz4] [--image-format raw]
                                         [--foxglove-sdk] [--blur bystanders] [--paced]

One process runs the pipeline (`run_pipeline`, default config) over the first --frames frames of PETS09-S2L1,
once as a warm-up (recording, not counted), then --runs pairs alternating "without" and "with" recording, so
that both see the same machine noise. A recording run uses the recorder factory of `carpe run --record`
(`recorder.writer.recorder_factory`) with a fresh file in a temporary folder, deleted afterwards; its wall time
includes closing the recorder (draining the queue, writing the summary). fps = frames / RunSummary.wall_s.

Prints each run's fps, its CPU time per frame (all the process's threads: what a shared machine's noise moves
less than frames/s), the recorded size per frame and the dropped frames (0 with the default "block"
back-pressure), the median fps of each side and the ratio median(with) / median(without).
Target: ratio >= 0.95 (PASS, else SHORT).

--foxglove-sdk adds a third side to every round, "sdk": the same Recorder design (bounded queue, "block", one
writer thread) and the same messages (`writer_throughput.frame_messages`) written by foxglove-sdk's MCAP writer
(`writer_throughput.SdkWriter`), and prints its ratio median(sdk) / median(without) beside ours. The sdk side writes
the messages and metadata records only: it has no split files or dropped-frame messages. The three sides' order
rotates from round to round. (Each writer's CPU per frame, which other work on a shared machine moves less than
frames/s, is measured without the pipeline by `writer_throughput.py --foxglove-sdk`.)

--blur MODE adds a side "blur": recording with `record.blur_faces=MODE` (recorder/privacy.py, its YuNet on the
writer's thread), in the same rotation, and prints its ratio median(blur) / median(without) beside that of recording
alone: what privacy costs, measured side by side. Target for it: >= 0.9 (PASS, else SHORT).

--paced: the video is played at its own rate (10 frames/s), as a camera delivers it, instead of as fast as the
pipeline takes it: frames/s is then the camera's unless a side cannot keep up, and each side also prints the
latency from a frame's due time to its decision (median, 95th percentile), which is what recording adds there.
The pacing is the benchmark's (a wall-clock wait in its frame source); no decision reads it.
"""

from __future__ import annotations

import argparse
import os
import queue
import statistics
import sys
import tempfile
import threading
import time
from pathlib import Path

from tqdm import tqdm

from carpe.runner import run_pipeline
from carpe.sources import VideoSource
from recorder.writer import RecordingSummary, SessionInfo, recorder_factory

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
TARGET_RATIO = 0.95
TARGET_BLUR_RATIO = 0.9


class SdkRecorder:
    """What `Recorder` does (queue, "block", one writer thread), writing through foxglove-sdk's MCAP writer."""

    def __init__(self, path: Path, info: SessionInfo) -> None:
        sys.path.insert(0, str(Path(__file__).resolve().parent))
        import writer_throughput  # noqa: E402  (a sibling script: its message building and sdk writer, not copies)

        self.messages_of = writer_throughput.frame_messages
        self.config = info.config.record
        self.writer = writer_throughput.SdkWriter(path, self.config, info.metadata(0, "benchmark"))
        self.summary = RecordingSummary(paths=[path])
        self._queue: queue.Queue = queue.Queue(maxsize=self.config.queue_frames)
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    def record(self, result) -> None:
        self._queue.put(result)

    def _work(self) -> None:
        while (result := self._queue.get()) is not None:
            for topic, message, stamp, sequence in self.messages_of(result, self.config, self.summary.frames == 0):
                self.writer.add(topic, message, stamp, sequence)
                self.summary.messages += 1
            self.summary.frames += 1

    def close(self, ended: str = "") -> RecordingSummary:
        if self._thread.is_alive():
            self._queue.put(None)
            self._thread.join()
            self.writer.close({"frames": str(self.summary.frames), "ended": ended})
            self.summary.bytes = self.summary.paths[0].stat().st_size
        return self.summary

    def __enter__(self) -> SdkRecorder:
        return self

    def __exit__(self, *failure) -> None:
        self.close()


def sdk_recorder_factory(path: Path):
    def build(pipeline, info, config) -> SdkRecorder:
        return SdkRecorder(path, SessionInfo.of(info, TARGET, config, pipeline.model_files()))

    return build


class PacedVideo:
    """PETS played at its own frame rate, as a camera gives it; `due` holds each frame's due time (perf_counter)."""

    def __init__(self, frames: int) -> None:
        self.video = VideoSource(PETS)
        self.info = self.video.info
        self.frames = frames
        self.due: dict[int, float] = {}

    def __iter__(self):
        start = time.perf_counter()
        for frame in self.video:
            if frame.index >= self.frames:
                return
            due = start + frame.index / self.info.fps
            time.sleep(max(0.0, due - time.perf_counter()))
            self.due[frame.index] = due
            yield frame


def _one_run(overrides: list[str], frames: int, record_to: Path | None, sdk: bool = False, paced: bool = False) -> dict:
    if record_to is None:
        factory = None
    elif sdk:
        factory = sdk_recorder_factory(record_to)
    else:
        factory = recorder_factory(record_to, TARGET, overwrite=False, attach_models=False)
    source = PacedVideo(frames) if paced else str(PETS)
    latency: list[float] = []

    def decided(result) -> None:
        if paced:
            latency.append(time.perf_counter() - source.due[result.frame.index])

    cpu = time.process_time()
    summary = run_pipeline(
        source,
        target_text=TARGET,
        overrides=overrides,
        max_frames=frames,
        progress=False,
        recorder_factory=factory,
        on_frame=decided,
    )
    cpu = time.process_time() - cpu  # every thread of the process, models loading included
    row = {"frames": summary.frames, "wall_s": summary.wall_s, "fps": summary.frames / summary.wall_s}
    row["cpu_ms"] = cpu / summary.frames * 1000
    if latency:
        ordered = sorted(latency)
        row["latency_ms"] = (1000 * statistics.median(ordered), 1000 * ordered[int(0.95 * (len(ordered) - 1))])
    if record_to is not None:
        recording = summary.recording
        row.update(
            recorded=recording.frames,
            dropped=recording.dropped,
            messages=recording.messages,
            bytes=recording.bytes,
            on_disk=sum(p.stat().st_size for p in recording.paths),
            faces_blurred=recording.faces_blurred,
        )
        for path in recording.paths:
            path.unlink()
    return row


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--frames", type=int, default=300, help="frames per run (default 300)")
    parser.add_argument("--runs", type=int, default=3, help="pairs of runs without / with recording (default 3)")
    parser.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="config override for both sides, repeatable, e.g. record.compression=lz4",
    )
    parser.add_argument(
        "--image-format", choices=("h264", "jpeg", "raw"), default="h264", help="record.image_format (default h264)"
    )
    parser.add_argument("--paced", action="store_true", help="play the video at its own rate, as a camera does")
    parser.add_argument(
        "--foxglove-sdk", action="store_true", help="add a side recording through foxglove-sdk's MCAP writer"
    )
    parser.add_argument(
        "--blur", choices=("bystanders", "all"), help="add a side recording with record.blur_faces=BLUR"
    )
    args = parser.parse_args()
    if not PETS.exists():
        print(f"PETS09-S2L1: no data at {PETS} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.frames < 1 or args.runs < 1:
        parser.error("--frames and --runs must be >= 1")
    overrides = [*args.overrides, f"record.image_format={args.image_format}"]

    round_ = [("without", False), ("with", True)] + ([("sdk", True)] if args.foxglove_sdk else [])
    round_ += [("blur", True)] if args.blur else []
    plan = [("warm-up", True)] + ([("warm-up", True)] if args.blur else [])  # the blur's YuNets made too
    for number in range(args.runs):
        shift = number % len(round_) if len(round_) > 2 else 0  # three sides or more: rotate which goes first
        plan += round_[shift:] + round_[:shift]
    rows: list[tuple[str, dict]] = []
    blurring = [f"record.blur_faces={args.blur}"] if args.blur else []
    with tempfile.TemporaryDirectory(prefix="carpe-record-overhead-") as tmp:
        for number, (mode, recording) in enumerate(tqdm(plan, desc="runs", unit="run", leave=False)):
            path = Path(tmp) / f"run{number:02d}.mcap" if recording else None
            blurred = mode == "blur" or (mode == "warm-up" and number == 1)
            these = overrides + (blurring if blurred else [])
            rows.append((mode, _one_run(these, args.frames, path, sdk=mode == "sdk", paced=args.paced)))

    print(
        f"PETS09-S2L1, {args.frames} frames per run, {args.runs} alternating pairs after a warm-up; "
        f"overrides: {' '.join(overrides)}"
    )
    print(
        f"  {'run':>7} {'recording':9} {'frames':>6} {'wall s':>7} {'fps':>6} {'cpu ms':>6} {'KB/frame':>9} "
        f"{'messages':>8} dropped"
    )
    for number, (mode, row) in enumerate(rows):
        recorded = "recorded" in row
        size = f"{row['bytes'] / row['recorded'] / 1e3:9.1f}" if recorded else f"{'-':>9}"
        messages = f"{row['messages']:8d}" if recorded else f"{'-':>8}"
        dropped = f"{row['dropped']:7d}" if recorded else f"{'-':>7}"
        label, shown = ("warm-up", "with") if mode == "warm-up" else (str(number), mode)
        print(
            f"  {label:>7} {shown:9} {row['frames']:6d} {row['wall_s']:7.2f} {row['fps']:6.2f} {row['cpu_ms']:6.1f} "
            f"{size} {messages} {dropped}"
        )
    without = [row["fps"] for mode, row in rows if mode == "without"]
    with_ = [row["fps"] for mode, row in rows if mode == "with"]
    recorded = [row for mode, row in rows if mode in ("warm-up", "with", "blur")]
    pairs = [w / wo for wo, w in zip(without, with_, strict=True)]
    median_without, median_with = statistics.median(without), statistics.median(with_)
    ratio = median_with / median_without
    kb_per_frame = statistics.median(row["bytes"] / row["recorded"] / 1e3 for row in recorded)
    dropped = sum(row["dropped"] for row in recorded)
    mismatched = [row for row in recorded if row["bytes"] != row["on_disk"] or row["recorded"] != row["frames"]]
    print(f"  median fps: without {median_without:.2f}, with {median_with:.2f}")
    cpu = {side: statistics.median(row["cpu_ms"] for mode, row in rows if mode == side) for side, _ in round_}
    print(f"  median CPU ms/frame (all threads): {', '.join(f'{side} {ms:.1f}' for side, ms in cpu.items())}")
    print(f"  per-pair ratios with/without: {', '.join(f'{r:.3f}' for r in pairs)}")
    if args.paced:
        for side, _ in round_:
            late = [row["latency_ms"] for mode, row in rows if mode == side]
            median = statistics.median(m for m, _ in late)
            p95 = statistics.median(p for _, p in late)
            print(
                f"  paced, {side}: latency from a frame's due time to its decision median {median:.1f} ms, p95 {p95:.1f} ms"
            )
    print(f"  recorded: {kb_per_frame:.1f} KB/frame (median), {dropped} dropped frames in {len(recorded)} recordings")
    if mismatched:
        print(f"  WARNING: {len(mismatched)} recording(s) whose frame count or byte count disagrees with the file")
    verdict = "PASS" if ratio >= TARGET_RATIO else "SHORT"
    print(f"  ratio median(with)/median(without) = {ratio:.3f} (target >= {TARGET_RATIO}): {verdict}")
    if args.foxglove_sdk:
        sdk = [row["fps"] for mode, row in rows if mode == "sdk"]
        sdk_pairs = [s / wo for wo, s in zip(without, sdk, strict=True)]
        sdk_kb = statistics.median(row["bytes"] / row["recorded"] / 1e3 for mode, row in rows if mode == "sdk")
        print(f"  foxglove-sdk's writer: median fps {statistics.median(sdk):.2f}, {sdk_kb:.1f} KB/frame")
        print(f"  per-round ratios sdk/without: {', '.join(f'{r:.3f}' for r in sdk_pairs)}")
        print(f"  ratio median(sdk)/median(without) = {statistics.median(sdk) / median_without:.3f}")
    if args.blur:
        blur = [row["fps"] for mode, row in rows if mode == "blur"]
        blur_pairs = [b / wo for wo, b in zip(without, blur, strict=True)]
        blur_ratio = statistics.median(blur) / median_without
        faces = [row["faces_blurred"] for mode, row in rows if mode == "blur"]
        print(f"  record.blur_faces={args.blur}: median fps {statistics.median(blur):.2f}, faces blurred {faces}")
        print(f"  per-round ratios blur/without: {', '.join(f'{r:.3f}' for r in blur_pairs)}")
        verdict = "PASS" if blur_ratio >= TARGET_BLUR_RATIO else "SHORT"
        print(
            f"  ratio median(blur)/median(without) = {blur_ratio:.3f} (target >= {TARGET_BLUR_RATIO}): {verdict}; "
            f"recording alone {ratio:.3f}"
        )
    return 0


if __name__ == "__main__":
    sys.exit(main())
