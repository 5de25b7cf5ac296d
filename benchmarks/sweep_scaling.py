"""How a sweep scales with workers: the same grid in-process, on 2 spawned processes, and on Ray.

Records a PETS09 session (or takes one with --session), then runs the same sweep (reid.threshold_k in
--variants values) with 1 and 2 worker processes, alternating, --runs times each, and prints the median
wall times, jobs/s and the 2-worker speed-up; then (unless --no-ray) the same on a local Ray with 2 CPUs,
and whether its table equals the pool's. Wall times include starting the workers: that is what a user
waits for.

    python benchmarks/sweep_scaling.py                         # 300 frames, 20 variants, 2 runs
    python benchmarks/sweep_scaling.py --frames 200 --runs 1
    python benchmarks/sweep_scaling.py --session out/pets.mcap --no-ray
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
import tempfile
import time
from pathlib import Path

from replay.sweep import Grid, run_sweep

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS_VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
PETS_TARGET = "box:633,242,42,81@0"  # gt persons 1 + 19, as in tests/conftest.py


def record(path: Path, frames: int) -> Path:
    """`carpe run vtest.avi --record PATH --max-frames FRAMES` through the Python API."""
    from carpe.runner import run_pipeline
    from recorder.writer import recorder_factory

    run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        max_frames=frames,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET),
    )
    return path


def threshold_grid(count: int) -> Grid:
    """`count` values of reid.threshold_k from 1.0 in steps of 0.25 (no ground truth: timing only)."""
    values = [1.0 + 0.25 * i for i in range(count)]
    return Grid("(benchmark)", tuple((f"reid.threshold_k={v!r}",) for v in values), {})


def timed(session: Path, grid: Grid, workers: int, ray_address: str | None = None) -> tuple[float, list[dict]]:
    started = time.perf_counter()
    rows = run_sweep([session], grid, workers=workers, ray_address=ray_address, progress=False)
    return time.perf_counter() - started, rows


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--session", type=Path, help="a recorded session (default: record PETS09 now)")
    parser.add_argument("--frames", type=int, default=300, help="frames to record [300]")
    parser.add_argument("--variants", type=int, default=20, help="values of reid.threshold_k [20]")
    parser.add_argument("--runs", type=int, default=2, help="timed runs per backend [2]")
    parser.add_argument("--no-ray", action="store_true", help="skip the Ray part")
    args = parser.parse_args()

    with tempfile.TemporaryDirectory(prefix="carpe-sweep-bench-") as folder:
        session = args.session
        if session is None:
            if not PETS_VIDEO.exists():
                print(f"PETS09 not found at {PETS_VIDEO} (set CARPE_DATA or give --session)", file=sys.stderr)
                return 1
            started = time.perf_counter()
            session = record(Path(folder) / "pets.mcap", args.frames)
            print(f"recorded {args.frames} PETS09 frames in {time.perf_counter() - started:.1f} s")
        grid = threshold_grid(args.variants)
        jobs = len(grid.variants)
        print(f"session {session.name}, {jobs} jobs (reid.threshold_k), {os.cpu_count()} CPUs, {args.runs} run(s)")

        times: dict[int, list[float]] = {1: [], 2: []}
        tables: dict[int, list[dict]] = {}
        for _ in range(args.runs):
            for workers in (1, 2):  # alternating, so that a change in machine load hits both alike
                seconds, tables[workers] = timed(session, grid, workers)
                times[workers].append(seconds)
        medians = {w: statistics.median(t) for w, t in times.items()}
        for workers, label in ((1, "in-process (1 worker)"), (2, "process pool, 2 workers")):
            print(f"  {label:<26} median {medians[workers]:6.2f} s  {jobs / medians[workers]:6.1f} jobs/s")
        print(f"  speed-up 2 workers / 1: {medians[1] / medians[2]:.2f}x")
        print(f"  pool table equals in-process table: {tables[2] == tables[1]}")

        if not args.no_ray:
            ray_times = []
            for _ in range(args.runs):
                seconds, ray_rows = timed(session, grid, 2, ray_address="local")
                ray_times.append(seconds)
            median = statistics.median(ray_times)
            print(f"  {'Ray local, 2 CPUs':<26} median {median:6.2f} s  {jobs / median:6.1f} jobs/s (with ray.init)")
            print(f"  Ray table equals pool table: {ray_rows == tables[2]}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
