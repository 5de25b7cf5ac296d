"""`carpe run`: a source through the pipeline into decision files, an annotated video and a summary."""

from __future__ import annotations

import dataclasses
import itertools
import math
import signal
import threading
import time
from collections.abc import Callable
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field
from typing import Any

from carpe.config import load_config
from carpe.decisions_io import DecisionsWriter
from carpe.pipeline import FrameResult, Pipeline
from carpe.progress import progress as progress_bar
from carpe.sources import Source, SourceInfo, open_source
from carpe.swap import describe_swaps
from carpe.targets import TargetError, TargetSpec, parse_target


@dataclass
class RunSummary:
    source: str
    fps: float
    frames: int = 0
    decisions: list[dict] = field(default_factory=list)
    baseline: list[dict] | None = None
    events: dict[str, int] = field(default_factory=dict)
    latency_ms: dict[str, float] = field(default_factory=dict)
    wall_s: float = 0.0  # wall time of the frame loop, for the throughput line only
    interrupted: bool = False  # stopped by Ctrl-C or SIGTERM; every output holds the frames done so far
    stopped_by: str = ""  # "SIGINT" or "SIGTERM" when interrupted
    track_count: int = 0
    recording: Any = None  # what the recorder reports on closing, when recording (has describe())
    swaps: list[tuple[int, str]] = field(default_factory=list)  # online adaptation: (frame, weights sha256)
    # the frame loop's time per frame (adaptation's poll and harvest included; the prefetching detector's hidden)
    frame_seconds: list[float] = field(default_factory=list)
    unpicked: str = ""  # why the target was never picked (the run then reported no target in any frame)
    switches: list[tuple[int, str, str]] = field(default_factory=list)  # live target switches: (frame, target, origin)
    ended: str = ""  # why a live source ended, when it says (e.g. its publisher stopped)

    @property
    def tracks_per_frame(self) -> float:
        return self.track_count / max(1, self.frames)

    def describe(self) -> str:
        with_target = sum(1 for d in self.decisions if d["target_id"] is not None)
        by_source = {s: sum(1 for d in self.decisions if d["source"] == s) for s in ("mot", "face", "reid", "none")}
        lines = [
            f"{self.source}: {self.frames} frames at {self.fps:g} fps"
            + (" (interrupted: the outputs hold every frame up to here)" if self.interrupted else ""),
            f"  target reported in {with_target} frames ({100.0 * with_target / max(1, self.frames):.1f} %); "
            + ", ".join(f"{s} {n}" for s, n in by_source.items()),
            "  events: " + (", ".join(f"{k} {v}" for k, v in sorted(self.events.items()) if k) or "none"),
            "  median latency (ms/frame): " + ", ".join(f"{k} {v:.1f}" for k, v in self.latency_ms.items()),
        ]
        if self.wall_s > 0:
            lines.append(f"  end-to-end: {self.frames / self.wall_s:.1f} frames/s over {self.wall_s:.1f} s")
        if self.ended:
            lines.append(f"  the source ended: {self.ended}")
        if self.switches:
            named = ", ".join(f"{target} at frame {frame}" for frame, target, _ in self.switches)
            lines.append(f"  target switched {len(self.switches)} time(s): {named}")
        if self.swaps:
            lines.append(f"  adaptation: {describe_swaps(self.swaps)}")
        if self.recording is not None:
            lines.append(f"  {self.recording.describe()}")
        return "\n".join(lines)

    def warning(self) -> str:
        """The line that says the run has no target to trust (for stderr), or "" when it has one."""
        if self.unpicked:
            since = " since the last switch" if self.switches else ""
            return f"WARNING: the target was never picked, so no frame{since} has one: {self.unpicked}"
        if self.frames == 0 and not self.interrupted:
            return "WARNING: no frame was processed"
        return ""

    @property
    def nothing_to_trust(self) -> bool:
        """The run ended, but without a result: the target was never picked, or no frame was done (exit 3)."""
        return bool(self.unpicked) or self.frames == 0

    def to_json_dict(self) -> dict[str, Any]:
        """What describe() says, as plain JSON values (`carpe run --json`)."""
        by_source = {s: sum(1 for d in self.decisions if d["source"] == s) for s in ("mot", "face", "reid", "none")}
        reports = _reports(self.recording)
        return _finite(
            {
                "source": self.source,
                "frames": self.frames,
                "fps": self.fps,
                "target_frames": sum(1 for d in self.decisions if d["target_id"] is not None),
                "target_by_source": by_source,
                "events": {k: v for k, v in sorted(self.events.items()) if k},
                "latency_ms": dict(self.latency_ms),
                "wall_s": self.wall_s,
                "tracks_per_frame": self.tracks_per_frame,
                "interrupted": self.interrupted,
                "stopped_by": self.stopped_by or None,
                "ended": self.ended or None,
                "unpicked": self.unpicked or None,
                "switches": [{"frame": f, "target": t, "origin": o} for f, t, o in self.switches],
                "swaps": [{"frame": f, "weights_sha256": sha} for f, sha in self.swaps],
                "recording": next((r for r in reports if "paths" in r), None),
                "outputs": reports,
            }
        )


def _reports(report: Any) -> list[dict[str, Any]]:
    """The recorders' closing reports (a tee's parts one by one) as JSON objects: their fields and their line."""
    if report is None:
        return []
    if hasattr(report, "reports"):  # recorder.tee.TeeReport
        return [item for part in report.reports for item in _reports(part)]
    fields = dataclasses.asdict(report) if dataclasses.is_dataclass(report) else {}
    return [{"kind": type(report).__name__, **fields, "describe": report.describe()}]


def _finite(value: Any) -> Any:
    """`value` with paths as strings and NaN / infinities as None: JSON has neither."""
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, int | float | str | bool) or value is None:
        return value
    return str(value)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, handled as Ctrl-C is: the run stops and every output is closed properly."""


class _Stops:
    """Ctrl-C and SIGTERM stop the run, but never between one frame's outputs.

    While a frame's results are being written (`with stops.held():`) a signal is kept and raised
    when the block ends, so a frame is in every output (summary, decisions, baseline, video,
    recording) or in none. Anywhere else (a blocked camera read, the models) it stops at once."""

    def __init__(self) -> None:
        self._holding = False
        self._pending: int | None = None

    def handle(self, signum, frame) -> None:
        if self._holding:
            self._pending = signum
            return
        self._raise(signum)

    @staticmethod
    def _raise(signum: int) -> None:
        raise _Terminated() if signum == signal.SIGTERM else KeyboardInterrupt()

    @contextmanager
    def held(self):
        self._holding = True
        try:
            yield
        finally:
            self._holding = False
        if self._pending is not None:
            signum, self._pending = self._pending, None
            self._raise(signum)


@contextmanager
def _signals_stop_the_run():
    stops = _Stops()
    if threading.current_thread() is not threading.main_thread():
        yield stops  # signal handlers can only be set from the main thread; Ctrl-C then works as Python's default
        return
    previous = {signum: signal.signal(signum, stops.handle) for signum in (signal.SIGINT, signal.SIGTERM)}
    try:
        yield stops
    finally:
        for signum, handler in previous.items():
            signal.signal(signum, handler)


# A recorder for the run: built from the pipeline, its source and config; has record(FrameResult) and
# close(ended) -> report, and is a context manager (closed with the failure when the run fails).
RecorderFactory = Callable[[Pipeline, SourceInfo, Any], Any]


def _check_pick_frame(target: TargetSpec, max_frames: int | None, num_frames: int | None) -> None:
    """A pick by a place names a frame the run reaches (frames count from 0), or is refused before any work."""
    if not target.placed:
        return
    if num_frames and target.frame >= num_frames:
        raise TargetError(f"--target {target}: frame {target.frame} is past the source's last frame ({num_frames - 1})")
    if max_frames is not None and target.frame >= max_frames:
        raise TargetError(
            f"--target {target}: frame {target.frame} is past --max-frames {max_frames} (the run's last frame is "
            f"{max_frames - 1}; frames count from 0)"
        )


def run_pipeline(
    source_spec: str | Source,
    target_text: str = "auto",
    config_path: str | None = None,
    overrides: list[str] | None = None,
    decisions_path: str | None = None,
    baseline_path: str | None = None,
    video_path: str | None = None,
    max_frames: int | None = None,
    fps: float | None = None,
    progress: bool = True,
    with_baseline: bool = False,
    on_frame=None,
    recorder_factory: RecorderFactory | None = None,
    adapter_factory: Callable[[Pipeline], Any] | None = None,
    switches_factory: Callable[[Pipeline], Any] | None = None,
) -> RunSummary:
    """`source_spec` is a source spec (see `open_source`) or an opened source (e.g. a ROS 2 bag).

    `adapter_factory(pipeline)`: online adaptation (`carpe run --adapt`), a context manager
    with `poll(frame) -> WeightSwap | None` (called before each frame) and `observe(result)` (after it),
    e.g. `adapt.online.BackgroundAdapter`.
    `switches_factory(pipeline)`: live target switches, a context manager with `poll(frame) -> TargetSwitch | None`
    (called before each frame; the switch it returns is for that frame), e.g. a ROS 2 topic's.

    A source with `stop()` (a live one that waits for frames) is told to stop before the run's outputs close, so that
    Ctrl-C never waits on a camera that sends nothing."""
    config = load_config(config_path, overrides or [])
    target = parse_target(target_text)
    _check_pick_frame(target, max_frames, None)
    if target.kind == "face" or config.faces.enabled:
        from carpe.perception.faces import check_gallery

        check_gallery(config.faces.gallery, target.name)  # before the models load
    source = open_source(source_spec, fps) if isinstance(source_spec, str) else source_spec
    info = source.info
    _check_pick_frame(target, max_frames, info.num_frames)
    pipeline = Pipeline(config, target, frame_rate=info.fps, with_baseline=with_baseline or bool(baseline_path))
    summary = RunSummary(source=info.description, fps=info.fps, baseline=[] if pipeline.baseline else None)
    total = info.num_frames if max_frames is None else min(max_frames, info.num_frames or max_frames)
    with ExitStack() as stack:
        stops = stack.enter_context(_signals_stop_the_run())
        recorder = stack.enter_context(recorder_factory(pipeline, info, config)) if recorder_factory else None
        decisions_out = stack.enter_context(DecisionsWriter(decisions_path)) if decisions_path else None
        baseline_out = stack.enter_context(DecisionsWriter(baseline_path)) if baseline_path else None
        video_out = None
        if video_path:
            from carpe.annotate import AnnotatedVideoWriter

            video_out = stack.enter_context(AnnotatedVideoWriter(video_path, info.fps, info.width, info.height))
        adapter = stack.enter_context(adapter_factory(pipeline)) if adapter_factory else None
        switches = stack.enter_context(switches_factory(pipeline)) if switches_factory else None
        bar = stack.enter_context(progress_bar(total=total, desc="carpe run", unit="frame", enabled=progress))
        frames = source if max_frames is None else itertools.islice(source, max_frames)
        started = time.perf_counter()  # throughput report only
        detected = pipeline.frames_with_detections(frames, stop_input=getattr(source, "stop", None))
        try:
            for frame, detections in detected:
                begin = time.perf_counter()  # latency report only
                swap = adapter.poll(frame.index) if adapter is not None else None
                switch = switches.poll(frame.index) if switches is not None else None
                result: FrameResult = pipeline.process(frame, detections, swap=swap, switch=switch)
                with stops.held():  # this frame reaches every output, or none
                    if adapter is not None:
                        adapter.observe(result)
                    summary.frame_seconds.append(time.perf_counter() - begin)
                    if swap is not None:
                        summary.swaps.append((frame.index, swap.weights_sha256))
                    if switch is not None:
                        summary.switches.append((frame.index, str(switch.target), switch.origin))
                    summary.frames += 1
                    summary.track_count += len(result.tracks)
                    record = result.decision.to_json_dict()
                    summary.decisions.append(record)
                    summary.events[result.event] = summary.events.get(result.event, 0) + 1
                    if decisions_out is not None:
                        decisions_out.write_record(record)
                    if result.baseline is not None:
                        assert summary.baseline is not None
                        baseline = result.baseline.to_json_dict()
                        summary.baseline.append(baseline)
                        if baseline_out is not None:
                            baseline_out.write_record(baseline)
                    if video_out is not None:
                        video_out.write(frame.image, result.tracks, result.decision, result.faces)
                    if recorder is not None:
                        recorder.record(result)
                    if on_frame is not None:
                        on_frame(result)
                    bar.update(1)
        except KeyboardInterrupt as stop:
            # Ctrl-C or SIGTERM ends the run cleanly: the with-block closes every writer, so nothing is lost.
            summary.interrupted = True
            summary.stopped_by = "SIGTERM" if isinstance(stop, _Terminated) else "SIGINT"
        finally:
            if hasattr(source, "stop"):
                source.stop()  # a live source waiting for a frame returns at once, so the prefetch thread ends
            detected.close()
        summary.ended = str(getattr(source, "ended", "") or "")
        if recorder is not None:
            ended = f"stopped by {summary.stopped_by}" if summary.interrupted else (summary.ended or "end of source")
            if max_frames is not None and summary.frames >= max_frames:
                ended = "max frames"
            summary.recording = recorder.close(ended)
    summary.wall_s = time.perf_counter() - started
    follower = pipeline.follower
    if summary.switches and not follower.selected:
        why = follower.pick_failure or follower.resolver.unresolved()
        summary.unpicked = f"after the target switch at frame {summary.switches[-1][0]}: {why}"
    elif not follower.selected:
        if target.kind == "box" and summary.frames <= target.frame + 1:
            summary.unpicked = (
                f"--target {target}: the source ended at frame {summary.frames - 1}, before a track could match "
                f"the box of frame {target.frame} (a new track is confirmed on its second frame)"
            )
        else:
            summary.unpicked = follower.resolver.unresolved()
    summary.latency_ms = pipeline.latency_summary()
    return summary
