"""carpe as a ROS 2 node against carpe on a file, side by side: throughput and end-to-end latency over real DDS.

    python benchmarks/ros2_node.py [--frames 150] [--runs 3] [--video PATH] [--json]

Each run, alternated with the others so that a noisy machine slows both alike:
- file:       `carpe run VIDEO --max-frames N` (recording off), its frame loop's frames/s;
- ros2:       `carpe run ros2:/bench/image --ros2-every-frame` fed by `carpe ros2 play --reliable --window 2 --fps 0`
              (a publisher that keeps one frame waiting, so the pipeline never starves nor skips), the same measure;
- ros2 paced: `carpe ros2 play` at the video's own rate (sensor QoS, newest-frame mode, as a camera is), with a
              subscriber here: latency = arrival of each frame's PoseStamped (and Detection2DArray) - its
              header.stamp, which the player sets to the publication time (one machine, one clock). Beside it, the
              pipeline's own latency (carpe's summary: the frame loop's median ms per frame, the detector's).
Bars: frames/s ratio ros2 / file >= 0.95 (the median of the runs' ratios). The latency has no bar; it is reported.
Each process gets ROS_DOMAIN_ID 201 (--domain), so nothing else on the network is heard.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import statistics
import subprocess
import sys
import threading
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

DATA = Path(os.environ.get("CARPE_DATA", ROOT.parent / "shared" / "data"))
VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
TARGET = "box:633,242,42,81@0"
# the PETS view seen by a camera 6 m up tilted 0.5 rad down: the decisions carry a ground-plane pose to publish
CAMERA = [
    "camera.fx=700",
    "camera.fy=700",
    "camera.cx=384",
    "camera.cy=288",
    "camera.height_m=6",
    "camera.pitch_rad=0.5",
]
THROUGHPUT = re.compile(r"end-to-end: ([\d.]+) frames/s")
LATENCY = re.compile(r"median latency \(ms/frame\): (.*)")


def _env(domain: int) -> dict[str, str]:
    return {**os.environ, "ROS_DOMAIN_ID": str(domain), "PYTHONPATH": str(ROOT)}


def _carpe(domain: int, *args: str) -> subprocess.Popen:
    return subprocess.Popen(
        [sys.executable, "-m", "carpe", *args],
        env=_env(domain),
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _done(process: subprocess.Popen) -> str:
    out, err = process.communicate(timeout=900)
    if process.returncode != 0:
        raise SystemExit(f"{' '.join(process.args[2:5])}... failed ({process.returncode}): {err[-1500:]}")
    return out


def _run_args(source: str, frames: int, target: str = TARGET) -> list[str]:
    settings = [a for key in CAMERA for a in ("--set", key)]
    return ["run", source, "--target", target, "--max-frames", str(frames), "--quiet", *settings]


def _stage_ms(out: str) -> dict[str, float]:
    found = LATENCY.search(out)
    return {k: float(v) for k, v in (part.split() for part in found.group(1).split(", "))} if found else {}


def file_run(video: Path, frames: int, domain: int) -> float:
    return float(THROUGHPUT.search(_done(_carpe(domain, *_run_args(str(video), frames)))).group(1))


def topic_run(video: Path, frames: int, domain: int) -> float:
    run = _carpe(domain, *_run_args("ros2:/bench/image", frames), "--ros2-every-frame", "--fps", "10")
    play = ["ros2", "play", str(video), "--topic", "/bench/image", "--reliable", "--window", "2", "--fps", "0"]
    player = _carpe(domain, *play, "--max-frames", str(frames), "--preload")
    out = _done(run)
    _done(player)
    return float(THROUGHPUT.search(out).group(1))


class _Arrivals:
    """carpe's outputs heard here: (arrival - header.stamp) in ms per message, by topic."""

    def __init__(self, domain: int) -> None:
        from cyclonedds.domain import DomainParticipant
        from cyclonedds.sub import DataReader
        from cyclonedds.topic import Topic

        from ros2node import wire
        from ros2node.messages import Detection2DArray, PoseStamped

        participant = DomainParticipant(domain)
        self.readers = {
            name: DataReader(
                participant, Topic(participant, wire.dds_topic(f"/carpe/{name}"), cls), qos=wire.reliable_qos(1000)
            )
            for name, cls in (("target_pose", PoseStamped), ("tracks", Detection2DArray))
        }
        self.ms: dict[str, list[float]] = {name: [] for name in self.readers}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._work, daemon=True)
        self._thread.start()

    def _work(self) -> None:
        while not self._stop.is_set():
            heard = False
            for name, reader in self.readers.items():
                for sample in reader.take(N=100):
                    if not getattr(getattr(sample, "sample_info", None), "valid_data", True):
                        continue  # carpe's writer going away, not a message
                    now = time.time_ns()
                    stamp = sample.header.stamp
                    self.ms[name].append((now - (stamp.sec * 10**9 + stamp.nanosec)) / 1e6)
                    heard = True
            if not heard:
                time.sleep(0.0005)

    def close(self) -> None:
        self._stop.set()
        self._thread.join()


def paced_run(video: Path, frames: int, domain: int) -> dict:
    arrivals = _Arrivals(domain)
    run = _carpe(domain, *_run_args("ros2:/bench/image", frames, target="auto"))  # frame 0 is gone by then
    player = _carpe(
        domain, "ros2", "play", str(video), "--topic", "/bench/image", "--max-frames", str(frames + 40), "--preload"
    )
    out = _done(run)
    player.kill()
    player.wait()
    time.sleep(0.3)
    arrivals.close()
    skipped = re.search(r"(\d+) frames at", out)
    return {"latency_ms": arrivals.ms, "stages_ms": _stage_ms(out), "frames": int(skipped.group(1)) if skipped else 0}


def _quantiles(values: list[float]) -> tuple[float, float]:
    ordered = sorted(values)
    return statistics.median(ordered), ordered[min(len(ordered) - 1, int(round(0.95 * (len(ordered) - 1))))]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--frames", type=int, default=150)
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--video", type=Path, default=VIDEO)
    parser.add_argument("--domain", type=int, default=201)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args()
    if not args.video.is_file():
        raise SystemExit(f"video not found: {args.video} (set CARPE_DATA)")
    ratios, file_fps, topic_fps = [], [], []
    for run in range(args.runs):
        pair = (file_run, topic_run) if run % 2 == 0 else (topic_run, file_run)
        measured = {f.__name__: f(args.video, args.frames, args.domain) for f in pair}
        file_fps.append(measured["file_run"])
        topic_fps.append(measured["topic_run"])
        ratios.append(measured["topic_run"] / measured["file_run"])
        print(
            f"run {run + 1}: file {file_fps[-1]:.1f} frames/s, ros2 {topic_fps[-1]:.1f} frames/s, ratio "
            f"{ratios[-1]:.3f}",
            file=sys.stderr,
            flush=True,
        )
    paced = paced_run(args.video, args.frames, args.domain)
    result = {
        "frames": args.frames,
        "runs": args.runs,
        "file_fps": file_fps,
        "ros2_fps": topic_fps,
        "ratio_median": statistics.median(ratios),
        "paced": paced,
    }
    if args.json:
        print(json.dumps(result, indent=2))
        return
    ratio = result["ratio_median"]
    print(f"throughput (window 2, every frame, recording off), {args.frames} PETS frames, {args.runs} runs alternated:")
    print(
        f"  file {statistics.median(file_fps):.1f} frames/s, ros2 {statistics.median(topic_fps):.1f} frames/s; "
        f"ratio median {ratio:.3f} (runs {', '.join(f'{r:.3f}' for r in ratios)}): "
        f"{'PASS' if ratio >= 0.95 else 'FAIL'} vs 0.95"
    )
    print(f"latency, the camera at the video's own rate (sensor QoS, newest frame), {paced['frames']} frames decided:")
    for name, values in paced["latency_ms"].items():
        if values:
            median, p95 = _quantiles(values)
            print(f"  publication -> {name} arrival: median {median:.1f} ms, p95 {p95:.1f} ms ({len(values)} messages)")
    stages = paced["stages_ms"]
    print(
        f"  the pipeline's own (median ms/frame): frame loop {stages.get('total', 0):.1f}, detector "
        f"{stages.get('detector', 0):.1f} (ahead in its thread), extractor {stages.get('extractor', 0):.1f}"
    )


if __name__ == "__main__":
    main()
