"""`carpe run`: a source through the pipeline into decision files, an annotated video and a summary."""

from __future__ import annotations

import itertools
import time
from contextlib import ExitStack
from dataclasses import dataclass, field

from tqdm import tqdm

from carpe.config import load_config
from carpe.decisions_io import DecisionsWriter
from carpe.pipeline import FrameResult, Pipeline
from carpe.sources import open_source
from carpe.targets import parse_target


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
    interrupted: bool = False  # stopped by Ctrl-C; every output holds the frames done so far
    track_count: int = 0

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
        return "\n".join(lines)


def run_pipeline(
    source_spec: str,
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
) -> RunSummary:
    config = load_config(config_path, overrides or [])
    target = parse_target(target_text)
    source = open_source(source_spec, fps)
    info = source.info
    pipeline = Pipeline(config, target, frame_rate=info.fps, with_baseline=with_baseline or bool(baseline_path))
    summary = RunSummary(source=info.description, fps=info.fps, baseline=[] if pipeline.baseline else None)
    total = info.num_frames if max_frames is None else min(max_frames, info.num_frames or max_frames)
    with ExitStack() as stack:
        decisions_out = stack.enter_context(DecisionsWriter(decisions_path)) if decisions_path else None
        baseline_out = stack.enter_context(DecisionsWriter(baseline_path)) if baseline_path else None
        video_out = None
        if video_path:
            from carpe.annotate import AnnotatedVideoWriter

            video_out = stack.enter_context(AnnotatedVideoWriter(video_path, info.fps, info.width, info.height))
        bar = stack.enter_context(tqdm(total=total, unit="frame", disable=not progress, desc="carpe run"))
        frames = source if max_frames is None else itertools.islice(source, max_frames)
        started = time.perf_counter()  # throughput report only
        try:
            for frame, detections in pipeline.frames_with_detections(frames):
                result: FrameResult = pipeline.process(frame, detections)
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
                if on_frame is not None:
                    on_frame(result)
                bar.update(1)
        except KeyboardInterrupt:
            # Ctrl-C ends the run cleanly: the with-block closes every writer, so nothing is lost.
            summary.interrupted = True
    summary.wall_s = time.perf_counter() - started
    summary.latency_ms = pipeline.latency_summary()
    return summary
