"""int8 vs float: how close each int8 recipe's embeddings are to the float extractor's, and how fast each runs.

Every (frame, track) of PETS09-S2L1 and TUD-Stadtmitte (the default detector and tracker over the whole video)
is cropped once (kept in out/int8/); each crop is embedded by the float OSNet module (torch) and by the int8
model of every recipe in `carpe.perception.quantize.RECIPES`. Reported per sequence and recipe: the mean,
1st percentile and lowest cosine to the float embedding, and the median time of one batch of 8 crops,
the recipes and the float module timed side by side in the same run (one thread each).

    python benchmarks/int8_agreement.py                   # both sequences, every recipe
    python benchmarks/int8_agreement.py --frames 300 --json out/int8/agreement.json

The bars (issue "portable"): the default recipe's mean cosine >= 0.993 and 1st percentile >= 0.98 on each
sequence, on whatever CPU this runs on (the result depends on it: the CPU's features are printed).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import os
import statistics
import sys
import time
from pathlib import Path

import numpy as np
from tqdm import tqdm

from carpe import models
from carpe.config import PipelineConfig
from carpe.cpu import cpu_features
from carpe.perception import quantize
from carpe.perception.extractor import TorchReidExtractor, crops_of, osnet_input
from carpe.perception.onnx import cpu_session
from carpe.sources import open_source

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("CARPE_DATA", ROOT.parent / "shared" / "data"))
OUT = ROOT / "out" / "int8"
SEQUENCES = {
    "pets": DATA / "pets09-s2l1" / "vtest.avi",
    "tud": DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4",
}
MEAN_BAR, P1_BAR = 0.993, 0.98
TIMED_BATCH = 8


def track_crops(video: Path, frames: int | None) -> np.ndarray:
    """Every track's crop of every frame (N x 256 x 128 x 3 BGR uint8), the default detector and tracker."""
    from carpe.perception.detector import YoloxDetector
    from carpe.perception.tracker import ByteTracker

    cache = OUT / f"crops-{video.stem}-{frames or 'all'}.npy"
    if cache.is_file():
        return np.load(cache)
    config = PipelineConfig()
    source = open_source(str(video))
    detector = YoloxDetector(config.detector)
    tracker = ByteTracker(config.tracker, frame_rate=source.info.fps or 10.0)
    out = []
    total = frames or source.info.num_frames
    for frame in tqdm(source, total=total, desc=f"crops {video.name}", unit="frame"):
        if frames is not None and frame.index >= frames:
            break
        tracks = tracker.update(detector.detect(frame))
        out.extend(crops_of(frame, tracks))
    crops = np.stack(out)
    OUT.mkdir(parents=True, exist_ok=True)
    np.save(cache, crops)
    return crops


def cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    a = a / np.linalg.norm(a, axis=1, keepdims=True)
    b = b / np.linalg.norm(b, axis=1, keepdims=True)
    return (a * b).sum(axis=1)


def embed_all(run, crops: np.ndarray, desc: str) -> np.ndarray:
    out = []
    for start in tqdm(range(0, len(crops), 16), desc=desc, unit="batch", leave=False):
        out.append(run(list(crops[start : start + 16])))
    return np.concatenate(out)


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=None, help="only the first N frames of each sequence")
    parser.add_argument("--repeats", type=int, default=15, help="timed batches per model (median reported)")
    parser.add_argument("--json", type=Path, default=None)
    args = parser.parse_args(argv)

    features = cpu_features()
    print(f"CPU: {features.describe()}")
    config = PipelineConfig().extractor
    float_model = TorchReidExtractor(dataclasses.replace(config, backend="torch"))
    weights = models.resolve(config.model)
    calibration = quantize.calibration_crops(config.calibration)
    sessions = {
        name: cpu_session(quantize.cached_int8(weights, models.sha256_of(weights), calibration, how), 1)
        for name, how in quantize.RECIPES.items()
    }

    # the float graph itself on onnxruntime: what the int8 models' float parts run on, for speed (not a backend)
    sessions_float = cpu_session(quantize.export_onnx(float_model.model), 1)

    def int8_run(session):
        return lambda crops: session.run(None, {"input": osnet_input(crops)})[0]

    runners = {"float": float_model._embed, "float ort": int8_run(sessions_float)}
    runners |= {f"int8 {name}": int8_run(s) for name, s in sessions.items()}
    results: dict[str, dict] = {}
    for sequence, video in SEQUENCES.items():
        crops = track_crops(video, args.frames)
        reference = embed_all(float_model._embed, crops, f"{sequence} float")
        for name, session in sessions.items() | {"ort": sessions_float}.items():
            quantize.keep_denormals()
            values = cosines(embed_all(int8_run(session), crops, f"{sequence} int8 {name}"), reference)
            results.setdefault(f"int8 {name}" if name != "ort" else "float ort", {})[sequence] = {
                "crops": len(crops),
                "mean": float(values.mean()),
                "p1": float(np.percentile(values, 1)),
                "lowest": float(values.min()),
            }
    # speed: one batch of TIMED_BATCH crops, the models interleaved so that machine noise hits them alike
    batch = list(track_crops(SEQUENCES["pets"], args.frames)[:TIMED_BATCH])
    times: dict[str, list[float]] = {name: [] for name in runners}
    for _ in range(args.repeats):
        for name, run in runners.items():
            start = time.perf_counter()
            run(batch)
            times[name].append(time.perf_counter() - start)
    print(
        f"\n{'model':<10} {'sequence':<8} {'crops':>6} {'mean':>7} {'p1':>7} {'lowest':>7}  bars (mean>={MEAN_BAR}, p1>={P1_BAR})"
    )
    for name, per in results.items():
        for sequence, row in per.items():
            if not isinstance(row, dict):
                continue
            ok = row["mean"] >= MEAN_BAR and row["p1"] >= P1_BAR
            print(
                f"{name:<10} {sequence:<8} {row['crops']:>6} {row['mean']:>7.4f} {row['p1']:>7.4f} {row['lowest']:>7.4f}"
                f"  {'PASS' if ok else 'FAIL'}"
            )
    print(f"\nmedian ms per batch of {TIMED_BATCH} crops (one thread, interleaved, {args.repeats} runs):")
    base = statistics.median(times["float"])
    for name, values in times.items():
        median = statistics.median(values)
        print(f"  {name:<10} {1000 * median:7.1f} ms   {base / median:4.2f}x float")
        results.setdefault(name, {})["ms_per_batch"] = 1000 * median
    default = results[f"int8 {quantize.DEFAULT_RECIPE}"]
    passed = all(default[s]["mean"] >= MEAN_BAR and default[s]["p1"] >= P1_BAR for s in SEQUENCES)
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps({"cpu": features.describe(), "results": results}, indent=2))
    print(f"\ndefault recipe ({quantize.DEFAULT_RECIPE}): {'PASS' if passed else 'FAIL'}")
    return 0 if passed else 1


if __name__ == "__main__":
    sys.exit(main())
