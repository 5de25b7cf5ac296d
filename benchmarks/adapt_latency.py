"""Cost of online adaptation in the frame loop: frame latency p95 with `carpe run --adapt` on vs off.

    python benchmarks/adapt_latency.py [--frames 300] [--repeats 2]

Runs the PETS09 video through the live pipeline `--repeats` times each way, alternating (off, on, off, on, ...)
so that both see the same machine state, and prints the median and p95 of the main thread's time per frame
(`RunSummary.frame_seconds`: the stages, the adapter's poll and harvest; the detector prefetches in a thread) and the ratio on/off. Online rounds:
every 40 frames, 10 steps (more often than the default, to load the machine). Target (adapt issue): p95 on/off
<= 1.15."""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

from adapt.online import BackgroundAdapter, OnlineConfig
from carpe.runner import run_pipeline

DATA = Path(__file__).resolve().parents[1].parent / "shared" / "data"
VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"


def one_run(frames: int, adapt: bool) -> tuple[np.ndarray, int, float]:
    config = OnlineConfig(every_frames=40, steps=10, min_targets=4, min_distractors=4)
    started = time.perf_counter()
    summary = run_pipeline(
        str(VIDEO),
        target_text=TARGET,
        max_frames=frames,
        progress=False,
        adapter_factory=(lambda pipeline: BackgroundAdapter(config, pipeline)) if adapt else None,
    )
    wall = time.perf_counter() - started
    return np.asarray(summary.frame_seconds), len(summary.swaps), wall


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    samples: dict[bool, list[np.ndarray]] = {False: [], True: []}
    swaps = []
    for _ in range(args.repeats):
        for adapt in (False, True):
            seconds, count, wall = one_run(args.frames, adapt)
            samples[adapt].append(seconds[10:])  # the first frames pay for lazy initialisation
            if adapt:
                swaps.append(count)
            print(f"  {'on ' if adapt else 'off'}: {args.frames} frames in {wall:.1f} s, {count} swaps", flush=True)
    p95 = {adapt: float(np.percentile(np.concatenate(v), 95)) * 1000 for adapt, v in samples.items()}
    median = {adapt: float(np.median(np.concatenate(v))) * 1000 for adapt, v in samples.items()}
    print(f"frame latency (main thread, ms): median off {median[False]:.1f}, on {median[True]:.1f}")
    print(f"frame latency p95 (ms): off {p95[False]:.1f}, on {p95[True]:.1f}; on/off = {p95[True] / p95[False]:.3f}")
    print(f"weight swaps per run with --adapt: {swaps}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
