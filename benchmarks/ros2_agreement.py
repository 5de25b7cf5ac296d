"""How far a ROS 2 bag of the PETS09 frames changes the decisions: raw Image vs JPEG CompressedImage bags.

    python benchmarks/ros2_agreement.py [--frames 795] [--qualities 100,95,90]

Writes each bag with the tests' `tests/bags.py:write_image_bag` (raw, then JPEG at each quality), runs `carpe run`'s
pipeline on it, and prints, against the run on the video itself: the frames whose target agrees (the
same person, box IoU >= 0.5, or no target in both; track ids are the tracker's numbering and may
differ), and each run's visible-frames-correct on the ground truth (gt persons 1+19). Target (recorder
issue): the raw bag gives exactly the video's decisions, a JPEG bag agrees on >= 95 % of the frames.
"""

from __future__ import annotations

import argparse
import itertools
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from carpe.boxes import box_iou
from carpe.runner import run_pipeline
from carpe.sources import VideoSource
from recorder.ros2 import RosBagSource
from replay.groundtruth import load_mot_gt
from replay.metrics import evaluate

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # the project root: the tests' bag writer
from tests.bags import write_image_bag  # noqa: E402

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
GT = DATA / "pets09-s2l1" / "gt" / "gt.txt"
TARGET = "box:633,242,42,81@0"


def same_target(a: dict, b: dict) -> bool:
    if a["box"] is None or b["box"] is None:
        return a["box"] is None and b["box"] is None
    return bool(box_iou(np.array(a["box"]), np.array([b["box"]]))[0] >= 0.5)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--frames", type=int, default=795)
    parser.add_argument("--qualities", default="100,95,90", help="JPEG qualities of the CompressedImage bags")
    args = parser.parse_args()
    if not VIDEO.exists():
        print(f"no data at {VIDEO}", file=sys.stderr)
        return 2
    gt = load_mot_gt(GT, [1, 19])

    def run(source) -> list[dict]:
        return run_pipeline(source, target_text=TARGET, max_frames=args.frames, progress=False).decisions

    def correct(decisions: list[dict]) -> float:
        return evaluate(decisions, gt, 10.0, len(decisions)).visible_correct_pct

    video = run(str(VIDEO))
    print(f"PETS09-S2L1, {len(video)} frames, target {TARGET}")
    print(f"  {'source':<26} {'agree with video':>17} {'identical':>10} {'gt correct':>11}")
    print(f"  {'video':<26} {'':>17} {'':>10} {correct(video):>10.1f}%")
    variants = [("raw Image", False, 0)] + [(f"JPEG q{q}", True, int(q)) for q in args.qualities.split(",") if q]
    with tempfile.TemporaryDirectory() as folder:
        for name, compressed, quality in variants:
            bag = Path(folder) / f"{name.replace(' ', '_')}.mcap"
            frames = itertools.islice(VideoSource(VIDEO), args.frames)
            write_image_bag(bag, frames, compressed=compressed, jpeg_quality=quality or 95)
            decisions = run(RosBagSource(bag))
            agree = sum(same_target(a, b) for a, b in zip(decisions, video, strict=True))
            label = f"{name} bag"
            print(
                f"  {label:<26} {agree:>5}/{len(video)} {100 * agree / len(video):>6.1f}% "
                f"{str(decisions == video):>10} {correct(decisions):>10.1f}%"
            )
            bag.unlink()
    return 0


if __name__ == "__main__":
    sys.exit(main())
