"""What the camera channel costs: a session's size per hour, the video's quality, and the writer's CPU per frame.

    python benchmarks/video_size.py [--formats h264,jpeg] [--cost-frames 200]

1. Size: PETS09-S2L1 (768 x 576, 10 fps) and TUD-Stadtmitte (640 x 480, 25 fps) recorded whole with each
   `record.image_format` (the rest of the config default), as `carpe run --record` does: the file's bytes, the
   camera channel's message bytes per frame, and both per hour of source time (bytes / frames * fps * 3600).
2. Quality: every frame of the camera channel read back (`recorder.video.ImageReader`, in order) against the
   source video's frame: PSNR, mean and minimum.
3. Writer cost: the first --cost-frames PETS frames' results are collected once, then written by a fresh
   `SessionWriter` per variant (image encoding, message building, zstd, the unbuffered file), CPU time per frame
   (the encoder runs in the calling thread with threads=1); h264 with 2 encoder threads and preset veryfast too.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from mcap.reader import make_reader

from carpe.runner import run_pipeline
from recorder import video
from recorder.session import Session
from recorder.video import ImageReader
from recorder.writer import SessionInfo, SessionWriter, recorder_factory

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
SETS = {
    "PETS09-S2L1": (DATA / "pets09-s2l1" / "vtest.avi", "box:633,242,42,81@0"),
    "TUD-Stadtmitte": (DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4", "box:181,95,76,227@0"),
}


def channel_bytes(path: Path) -> dict[str, int]:
    """Serialised message bytes per topic."""
    sizes: dict[str, int] = {}
    with open(path, "rb") as stream:
        for _, channel, message in make_reader(stream).iter_messages(log_time_order=False):
            sizes[channel.topic] = sizes.get(channel.topic, 0) + len(message.data)
    return sizes


def psnr(path: Path, source: Path) -> tuple[float, float]:
    session = Session(path)
    topic = session.image_topic()
    images, capture, values, position = ImageReader(session, topic), cv2.VideoCapture(str(source)), [], 0
    for index, stamp, bundle in session.frames([topic]):
        while position <= index:  # the source's frame of that index
            _, frame = capture.read()
            position += 1
        values.append(cv2.PSNR(images.image(index, stamp, bundle[topic]), frame))
    return float(np.mean(values)), float(np.min(values))


class _Collector:
    """A recorder that keeps the results (for the writer cost)."""

    def __init__(self) -> None:
        self.results: list = []

    def record(self, result) -> None:
        self.results.append(result)

    def close(self, ended: str = ""):
        return None

    def __enter__(self):
        return self

    def __exit__(self, *_):
        self.close()


def writer_cost(frames: int, folder: Path) -> None:
    video_path, target = SETS["PETS09-S2L1"]
    collector = _Collector()
    infos = {}

    def factory(pipeline, info, config):
        infos["info"] = info
        return collector

    run_pipeline(str(video_path), target_text=target, max_frames=frames, progress=False, recorder_factory=factory)
    from carpe.config import apply_overrides, load_config

    variants = [
        ("jpeg q90", "jpeg", 1, video.PRESET),
        ("h264, threads 1, superfast", "h264", 1, video.PRESET),
        ("h264, threads 2, superfast", "h264", 2, video.PRESET),
        ("h264, threads 1, veryfast", "h264", 1, "veryfast"),
        ("none (no image)", "none", 1, video.PRESET),
    ]
    print(f"\nwriter cost, {frames} PETS frames, CPU per frame (all threads of this process):")
    for label, image_format, threads, preset in variants:
        video.THREADS, video.PRESET = threads, preset
        config = apply_overrides(load_config(None), [f"record.image_format={image_format}"])
        info = SessionInfo.of(infos["info"], target, config, {})
        path = folder / f"cost-{image_format}-{threads}-{preset}.mcap"
        writer = SessionWriter(path, info, overwrite=True)
        cpu, wall = time.process_time(), time.perf_counter()
        for result in collector.results:
            writer.write_frame(result)
        writer.close("end of source")
        cpu, wall = time.process_time() - cpu, time.perf_counter() - wall
        n = len(collector.results)
        print(
            f"  {label:<28} {cpu / n * 1e3:5.2f} ms CPU, {wall / n * 1e3:5.2f} ms wall, {path.stat().st_size / n / 1e3:6.1f} KB/frame"
        )
    video.THREADS, video.PRESET = 1, "superfast"


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--formats", default="h264,jpeg", help="record.image_format values (default h264,jpeg)")
    parser.add_argument("--cost-frames", type=int, default=200, help="PETS frames for the writer cost (0: skip)")
    args = parser.parse_args()
    missing = [str(path) for path, _ in SETS.values() if not path.exists()]
    if missing:
        print(f"no data at {', '.join(missing)} (set CARPE_DATA)", file=sys.stderr)
        return 2
    with tempfile.TemporaryDirectory(prefix="carpe-video-size-") as tmp:
        folder = Path(tmp)
        print("data set        format  frames   file MB  GB/hour  camera KB/frame  camera GB/hour  PSNR mean/min dB")
        for name, (source, target) in SETS.items():
            for image_format in args.formats.split(","):
                path = folder / f"{name}-{image_format}.mcap"
                run_pipeline(
                    str(source),
                    target_text=target,
                    overrides=[f"record.image_format={image_format}"],
                    progress=False,
                    recorder_factory=recorder_factory(path, target),
                )
                session = Session(path)
                topic = session.image_topic()
                frames, fps = session.count(topic), session.fps
                camera = channel_bytes(path)[topic]
                per_hour = fps * 3600 / frames
                mean, low = psnr(path, source)
                print(
                    f"{name:<15} {image_format:<7} {frames:>6}  {path.stat().st_size / 1e6:8.1f}  "
                    f"{path.stat().st_size * per_hour / 1e9:7.3f}  {camera / frames / 1e3:15.1f}  "
                    f"{camera * per_hour / 1e9:14.3f}  {mean:.2f} / {low:.2f}"
                )
        if args.cost_frames:
            writer_cost(args.cost_frames, folder)
    return 0


if __name__ == "__main__":
    sys.exit(main())
