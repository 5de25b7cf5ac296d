"""ByteTracker's time per frame on the PETS09-S2L1 ground-truth boxes, fed to it as detections.

    python benchmarks/tracker_speed.py [--runs 5] [--bound-ms 20]

Each run is a fresh tracker over every frame of the gt (all rows, as tests/test_tracker.py feeds it with
drop_ignored=False), timing `update()` alone. Prints each run's mean ms/frame, the median over runs, and a
PASS/FAIL line against the bound (was a test assertion: measured ~0.8 ms/frame on the dev machine; the bound
leaves room for a slow CI machine). Exits 1 on FAIL, 2 without the data.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np

from carpe.config import TrackerConfig
from carpe.perception.tracker import ByteTracker
from carpe.types import Detections

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
GT = DATA / "pets09-s2l1" / "gt" / "gt.txt"
FPS = 7.0  # seqinfo.ini's frameRate, as in the test


def gt_detections(path: Path) -> list[Detections]:
    """One Detections per gt frame 1..last (x1 y1 x2 y2 boxes, score 0.9; none where the gt has no row)."""
    rows = np.loadtxt(path, delimiter=",", ndmin=2)
    last = int(rows[:, 0].max())
    out = []
    for frame in range(1, last + 1):
        r = rows[rows[:, 0] == frame]
        boxes = np.concatenate([r[:, 2:4], r[:, 2:4] + r[:, 4:6]], axis=1) if len(r) else np.zeros((0, 4))
        out.append(Detections(frame, boxes, np.full(len(boxes), 0.9)))
    return out


def ms_per_frame(detections: list[Detections]) -> float:
    tracker = ByteTracker(TrackerConfig(), frame_rate=FPS)
    elapsed = 0.0
    for frame in detections:
        start = time.perf_counter()
        tracker.update(frame)
        elapsed += time.perf_counter() - start
    return 1000.0 * elapsed / len(detections)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=5)
    parser.add_argument("--bound-ms", type=float, default=20.0, help="the bound on the median ms/frame")
    args = parser.parse_args()
    if not GT.exists():
        print(f"no data at {GT}", file=sys.stderr)
        return 2
    detections = gt_detections(GT)
    runs = [ms_per_frame(detections) for _ in range(args.runs)]
    median = statistics.median(runs)
    print(f"ByteTracker on PETS09-S2L1 gt boxes: {len(detections)} frames, {args.runs} runs")
    print(f"  ms/frame per run: {', '.join(f'{ms:.3f}' for ms in runs)}")
    verdict = "PASS" if median < args.bound_ms else "FAIL"
    print(f"  {verdict}: median {median:.3f} ms/frame (bound < {args.bound_ms:g} ms/frame)")
    return 0 if verdict == "PASS" else 1


if __name__ == "__main__":
    sys.exit(main())
