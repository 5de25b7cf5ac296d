"""Per-stage latency and end-to-end frames per second of the live pipeline on PETS09 and TUD-Stadtmitte.

    python benchmarks/pipeline_speed.py [--runs 3] [--frames 300]

Each run is a fresh pipeline over the first --frames frames (default config: detector prefetched in a
thread, 1 torch thread for OSNet, 1 onnxruntime thread for YOLOX). Prints the median over runs of each
stage's median ms/frame, and the median end-to-end frames/s. Target (core issue): >= 15 fps on PETS.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

from carpe.runner import run_pipeline

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
SEQUENCES = {
    "PETS09-S2L1": (DATA / "pets09-s2l1" / "vtest.avi", "box:633,242,42,81@0"),
    "TUD-Stadtmitte": (DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4", "auto"),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value")
    parser.add_argument(
        "--versus",
        default="",
        help="comma-separated overrides of a second variant, run alternately "
        "with the first on PETS; prints the fps ratio, e.g. detector.prefetch=false,extractor.threads=2",
    )
    args = parser.parse_args()
    if args.versus:
        return versus(args)
    for name, (video, target) in SEQUENCES.items():
        if not video.exists():
            print(f"{name}: no data at {video}", file=sys.stderr)
            return 2
        fps, stages, people = [], {}, []
        for _ in range(args.runs):
            summary = run_pipeline(str(video), target, overrides=args.overrides, max_frames=args.frames, progress=False)
            fps.append(summary.frames / summary.wall_s)
            for stage, ms in summary.latency_ms.items():
                stages.setdefault(stage, []).append(ms)
            people.append(summary.tracks_per_frame)
        print(f"{name}: {summary.frames} frames, {statistics.mean(people):.1f} tracks/frame, {args.runs} runs")
        print("  median ms/frame: " + ", ".join(f"{s} {statistics.median(v):.1f}" for s, v in stages.items()))
        print(
            f"  end-to-end: {statistics.median(fps):.1f} frames/s (median; runs: {', '.join(f'{v:.1f}' for v in fps)})"
        )
    return 0


def versus(args) -> int:
    """Alternate the two variants run by run on PETS, so that both see the same machine noise."""
    video, target = SEQUENCES["PETS09-S2L1"]
    other = args.overrides + [kv for kv in args.versus.split(",") if kv]
    fps: dict[str, list[float]] = {"default": [], "versus": []}
    for _ in range(args.runs):
        for name, overrides in (("default", args.overrides), ("versus", other)):
            summary = run_pipeline(str(video), target, overrides=overrides, max_frames=args.frames, progress=False)
            fps[name].append(summary.frames / summary.wall_s)
    a, b = statistics.median(fps["default"]), statistics.median(fps["versus"])
    print(f"PETS09-S2L1, {args.frames} frames, {args.runs} alternating runs each")
    print(f"  default: {a:.1f} frames/s   {args.versus}: {b:.1f} frames/s   ratio default/versus {a / b:.2f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
