"""Measure each documented addition to CARPE-ID on the PETS09 targets of the core issue.

Runs the perception (detector, tracker, extractor) once per sequence, caches tracks and embeddings
under out/cache, then replays the decision stage for every variant and prints the metrics table.

    python benchmarks/ablation.py            # all variants, three PETS targets (+ TUD when given)
"""

from __future__ import annotations

import argparse
import hashlib
import json
import os
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from carpe.config import PAPER_REID, PipelineConfig, apply_overrides, load_config
from carpe.pipeline import Follower
from carpe.reid.carpe_id import NO_FACES
from carpe.sources import open_source
from carpe.targets import parse_target
from carpe.types import Embeddings, Frame, Tracks
from replay.metrics import evaluate, load_mot_gt

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS_TARGETS = {
    "pets 1+19": ("box:633,242,42,81@0", [1, 19]),
    "pets 3+11": ("box:715,283,37,112@16", [3, 11]),
    "pets 5+9": ("box:499,158,31,75@0", [5, 9]),
}
# TUD-Stadtmitte: nobody leaves and comes back, but people cross and occlude each other; each person
# picked at first appearance. A check that the defaults chosen on PETS carry over.
TUD_TARGETS = {
    "tud 2": ("box:181,95,76,227@0", [2]),
    "tud 3": ("box:184,96,35,154@0", [3]),
    "tud 6": ("box:513,111,37,122@0", [6]),
    "tud 7": ("box:576,84,62,196@0", [7]),
    "tud 8": ("box:616,108,24,127@5", [8]),
}
SEQUENCES = {
    "PETS09-S2L1": (DATA / "pets09-s2l1" / "vtest.avi", DATA / "pets09-s2l1" / "gt" / "gt.txt", PETS_TARGETS),
    "TUD-Stadtmitte": (
        DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4",
        DATA / "tud-stadtmitte" / "gt" / "gt.txt",
        TUD_TARGETS,
    ),
}


def cache_perception(video: Path, config: PipelineConfig, cache: Path) -> Path:
    """Detector + tracker + extractor once; the arrays of every frame in one .npz."""
    from carpe.perception.detector import YoloxDetector
    from carpe.perception.extractor import build_extractor
    from carpe.perception.tracker import ByteTracker

    stages = {
        "video": str(video),
        "detector": config.to_dict()["detector"],
        "tracker": config.to_dict()["tracker"],
        "extractor": config.to_dict()["extractor"],
    }
    key = hashlib.sha256(json.dumps(stages, sort_keys=True).encode()).hexdigest()[:12]
    path = cache / f"{video.stem}-{key}.npz"
    if path.exists():
        return path
    source = open_source(str(video))
    detector, extractor = YoloxDetector(config.detector), build_extractor(config.extractor)
    tracker = ByteTracker(config.tracker, frame_rate=source.info.fps)
    rows: dict[str, list] = {"frame": [], "stamp": [], "count": [], "ids": [], "boxes": [], "vectors": []}
    for frame in tqdm(source, total=source.info.num_frames, desc=f"perception {video.name}"):
        tracks = tracker.update(detector.detect(frame))
        embeddings = extractor.extract(frame, tracks)
        rows["frame"].append(frame.index)
        rows["stamp"].append(frame.stamp_ns)
        rows["count"].append(len(tracks))
        rows["ids"].append(tracks.ids)
        rows["boxes"].append(tracks.boxes)
        rows["vectors"].append(embeddings.vectors)
    cache.mkdir(parents=True, exist_ok=True)
    np.savez(
        path,
        frame=np.array(rows["frame"]),
        stamp=np.array(rows["stamp"]),
        count=np.array(rows["count"]),
        ids=np.concatenate(rows["ids"]),
        boxes=np.concatenate(rows["boxes"]),
        vectors=np.concatenate(rows["vectors"]),
        fps=source.info.fps,
        size=np.array([source.info.width, source.info.height]),
    )
    return path


def replay_decisions(cached: Path, config: PipelineConfig, target: str, reid_enabled: bool | None = None) -> list[dict]:
    data = np.load(cached)
    width, height = (int(v) for v in data["size"])
    blank = np.zeros((height, width, 3), np.uint8)
    follower = Follower(config, parse_target(target), float(data["fps"]), reid_enabled=reid_enabled)
    decisions, start = [], 0
    for index, stamp, count in zip(data["frame"], data["stamp"], data["count"], strict=True):
        end = start + int(count)
        tracks = Tracks(int(index), data["ids"][start:end], data["boxes"][start:end], np.ones(end - start))
        embeddings = Embeddings(int(index), data["ids"][start:end], data["vectors"][start:end])
        frame = Frame(int(index), int(stamp), blank)
        decision, _ = follower.step(frame, tracks, embeddings, NO_FACES)
        decisions.append(decision.to_json_dict())
        start = end
    return decisions


PAPER = [f"reid.{key}={value}" for key, value in PAPER_REID.items()]
# The paper, then the defaults, then the defaults with one addition (or lever) put back as the paper has it.
VARIANTS: dict[str, list[str]] = {
    "paper (Algorithm 1 as written)": PAPER,
    "default (all additions)": [],
    "  with threshold_k=2.5 (paper: 2)": ["reid.threshold_k=2.5"],
    "  without confirm_frames=3": ["reid.confirm_frames=1"],
    "  without update_gate": ["reid.update_gate=0"],
    "  without drop_gate": ["reid.drop_gate=0"],
    "  without blacklist_gate": ["reid.blacklist_gate=0"],
    "  without blacklist_min_cos": ["reid.blacklist_min_cos=-1"],
    "  without clear_winner_gate": ["reid.clear_winner_gate=0"],
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--config", default=None)
    parser.add_argument("--variant", action="append", default=[], help="NAME:key=value,key=value (repeatable)")
    args = parser.parse_args()
    base = load_config(args.config)
    variants = {"MOT only": None, **VARIANTS}
    for item in args.variant:
        name, _, body = item.partition(":")
        variants[name] = [kv for kv in body.split(",") if kv]
    for sequence, (video, gt_path, targets) in SEQUENCES.items():
        if not video.exists():
            print(f"no data at {video}", file=sys.stderr)
            return 2
        cached = cache_perception(video, base, Path("out/cache"))
        fps = float(np.load(cached)["fps"])
        frames = len(np.load(cached)["frame"])
        width = 15 if len(targets) > 3 else 22
        print(f"\n{sequence}: correct % of visible frames / frames with a box not on the target")
        print(
            f"{'variant':34s} "
            + " ".join(f"{t:>{width}s}" for t in targets)
            + f" {'mean correct':>13s} {'wrong %':>8s}"
        )
        for name, overrides in variants.items():
            config = apply_overrides(base, overrides or [])
            cells, correct, wrong, reported = [], [], 0, 0
            for target, ids in targets.values():
                gt = load_mot_gt(gt_path, ids)
                decisions = replay_decisions(cached, config, target, reid_enabled=False if overrides is None else None)
                result = evaluate(decisions, gt, fps, frames).to_dict()
                cells.append(f"{result['visible_correct_pct']:5.1f} / {result['wrong']:3d}")
                correct.append(result["visible_correct_pct"])
                wrong += result["wrong"]
                reported += result["reported_frames"]
            print(
                f"{name:34s} "
                + " ".join(f"{c:>{width}s}" for c in cells)
                + f" {np.mean(correct):13.1f} {100.0 * wrong / max(1, reported):8.1f}"
            )
    return 0


if __name__ == "__main__":
    sys.exit(main())
