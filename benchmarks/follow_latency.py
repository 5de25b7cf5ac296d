"""Cost of the learned head in the frame loop: frame latency p95 of the default against `reid.head=false`.

    python benchmarks/follow_latency.py [--frames 300] [--repeats 2] [--versus reid.head=false]

Runs the PETS09 video through the live pipeline `--repeats` times each way, alternating (versus, default,
versus, default, ...) so that both see the same machine state, and prints the median and p95 of the main
thread's time per frame (`RunSummary.frame_seconds`; the detector prefetches in a thread) and the ratio.
`reid.head=false` is the previous default (CARPE-ID with its documented additions). Target (follow issue):
p95 default / previous <= 1.1.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from carpe.runner import run_pipeline

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"


def one_run(frames: int, overrides: list[str]) -> tuple[np.ndarray, float]:
    started = time.perf_counter()
    summary = run_pipeline(str(VIDEO), target_text=TARGET, overrides=overrides, max_frames=frames, progress=False)
    return np.asarray(summary.frame_seconds), time.perf_counter() - started


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    parser.add_argument("--versus", default="reid.head=false", help="comma-separated overrides of the baseline")
    args = parser.parse_args()
    if not VIDEO.exists():
        print(f"no data at {VIDEO}", file=sys.stderr)
        return 2
    runs = {"versus": [kv for kv in args.versus.split(",") if kv], "default": []}
    samples: dict[str, list[np.ndarray]] = {name: [] for name in runs}
    for _ in range(args.repeats):
        for name, overrides in runs.items():
            seconds, wall = one_run(args.frames, overrides)
            samples[name].append(seconds[10:])  # the first frames pay for lazy initialisation
            print(
                f"  {name:7s} ({','.join(overrides) or 'defaults'}): {args.frames} frames in {wall:.1f} s", flush=True
            )
    p95 = {name: float(np.percentile(np.concatenate(v), 95)) * 1000 for name, v in samples.items()}
    median = {name: float(np.median(np.concatenate(v))) * 1000 for name, v in samples.items()}
    print(
        f"frame latency (main thread, ms): median {args.versus} {median['versus']:.1f}, default {median['default']:.1f}"
    )
    print(
        f"frame latency p95 (ms): {args.versus} {p95['versus']:.1f}, default {p95['default']:.1f}; "
        f"default / {args.versus} = {p95['default'] / p95['versus']:.3f}"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
