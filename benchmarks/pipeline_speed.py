"""Per-stage latency and end-to-end frames per second of the live pipeline on PETS09 and TUD-Stadtmitte.

    python benchmarks/pipeline_speed.py [--runs 3] [--frames 300]
    python benchmarks/pipeline_speed.py --versus [--runs 3]            # the defaults against the previous ones
    python benchmarks/pipeline_speed.py --versus extractor.threads=2   # ... or against any other settings

Each run is a fresh pipeline over the first --frames frames of a sequence (prints the median over runs of each
stage's median ms/frame, and the median end-to-end frames/s).

--versus runs the defaults and the other settings alternately, run by run on each sequence (both see the same
machine noise), and prints their frames/s ratio per sequence. Without a value the other settings are the
previous release's defaults (PREVIOUS: the torch extractor, every track embedded every frame); then it also
prints, for both, the follow figures over every target of both sequences (benchmarks/follow_suite.py: mean
visible-correct %, wrong-person %) and the embeddings' ROC-AUC on ground-truth crops (each person against all
the others, averaged), with the bars of the speed issue: >= 2.0x on both sequences, visible-correct within
1 point, wrong-person not higher, ROC-AUC within 0.005.
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

import numpy as np

from carpe.boxes import box_iou
from carpe.config import load_config
from carpe.perception.extractor import build_extractor, crop_box
from carpe.runner import run_pipeline
from carpe.sources import open_source
from carpe.types import Tracks

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
SEQUENCES = {
    "PETS09-S2L1": (DATA / "pets09-s2l1" / "vtest.avi", "box:633,242,42,81@0"),
    "TUD-Stadtmitte": (DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4", "auto"),
}
# The defaults before the speed work: OSNet on torch, and every track embedded in every frame.
PREVIOUS = ("extractor.backend=torch", "reid.embed_others_every=0")
PERCEPTION_SECTIONS = ("detector.", "tracker.", "extractor.")


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=3)
    parser.add_argument("--frames", type=int, default=300)
    parser.add_argument("--set", dest="overrides", action="append", default=[], help="config override key=value")
    parser.add_argument(
        "--versus",
        nargs="?",
        const="previous",
        default="",
        help="comma-separated overrides of a second variant, run alternately with the first; "
        "without a value, the previous defaults (and the follow figures and ROC-AUC of both)",
    )
    parser.add_argument("--workers", type=int, default=2, help="follow-suite replay processes (--versus)")
    args = parser.parse_args()
    missing = [str(video) for video, _ in SEQUENCES.values() if not video.exists()]
    if missing:
        print(f"no data at {', '.join(missing)} (set CARPE_DATA)", file=sys.stderr)
        return 2
    if args.versus:
        return versus(args)
    for name, (video, target) in SEQUENCES.items():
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
    """Alternate the two variants run by run on each sequence, so that both see the same machine noise."""
    previous = args.versus == "previous"
    other_settings = list(PREVIOUS) if previous else [kv for kv in args.versus.split(",") if kv]
    label = "previous defaults" if previous else args.versus
    variants = {"defaults": list(args.overrides), label: [*args.overrides, *other_settings]}
    verdicts: list[tuple[bool, str]] = []
    print(f"{label}: {' '.join(other_settings)}")
    for name, (video, target) in SEQUENCES.items():
        fps: dict[str, list[float]] = {variant: [] for variant in variants}
        stages: dict[str, dict[str, list[float]]] = {variant: {} for variant in variants}
        frames = 0
        for _ in range(args.runs):
            for variant, overrides in variants.items():
                summary = run_pipeline(str(video), target, overrides=overrides, max_frames=args.frames, progress=False)
                fps[variant].append(summary.frames / summary.wall_s)
                for stage, ms in summary.latency_ms.items():
                    stages[variant].setdefault(stage, []).append(ms)
                frames = summary.frames
        a, b = statistics.median(fps["defaults"]), statistics.median(fps[label])
        print(f"\n{name}, {frames} frames, {args.runs} alternating runs each (median frames/s; ms/frame by stage)")
        for variant in variants:
            by_stage = ", ".join(f"{s} {statistics.median(v):.1f}" for s, v in stages[variant].items())
            print(f"  {variant:18s} {statistics.median(fps[variant]):6.1f} frames/s   {by_stage}")
        print(f"  ratio defaults / {label}: {a / b:.2f}")
        verdicts.append((a / b >= 2.0, f"{name}: defaults >= 2.0x the frames/s of the {label}: {a / b:.2f}x"))
    if previous:
        verdicts += quality(args, other_settings, label)
    print("\nchecks:")
    for passed, text in verdicts:
        print(f"  {'PASS' if passed else 'FAIL'}  {text}")
    return 0


def quality(args, other_settings: list[str], label: str) -> list[tuple[bool, str]]:
    """The follow figures and the embeddings' ROC-AUC of the defaults and of the other settings."""
    sys.path.insert(0, str(Path(__file__).resolve().parent))
    import follow_suite  # noqa: E402  (a sibling script: its recording and scoring, not a copy of them)

    perception = [kv for kv in other_settings if kv.startswith(PERCEPTION_SECTIONS)]
    decision = [kv for kv in other_settings if not kv.startswith(PERCEPTION_SECTIONS)]
    print("\nfollow suite (every target of both sequences):")
    new, new_scored = follow_suite.follow_figures(args.overrides, (), args.workers)
    old, old_scored = follow_suite.follow_figures([*args.overrides, *perception], decision, args.workers)
    wrong = {}
    for variant, s, scored in (("defaults", new, new_scored), (label, old, old_scored)):
        wrong[variant] = sum(r.wrong_on_other_person or 0 for _, r in scored)
        reported = sum(r.reported_frames for _, r in scored)
        print(
            f"  {variant:18s} visible-correct mean {s.overall:.1f} %   wrong-person {wrong[variant]} of {reported}"
            f" reported frames ({s.pooled_wrong_person:.2f} %)   max {s.max_wrong_person:.2f} %   errors {len(s.errors)}"
        )
    print("\nROC-AUC of the embeddings on ground-truth crops (each person against the others, mean):")
    aucs = {}
    for variant, overrides in (("defaults", args.overrides), (label, [*args.overrides, *perception])):
        extractor = build_extractor(load_config(None, overrides).extractor)
        aucs[variant] = {name: gt_auc(extractor, sequence) for name, sequence in GT_SETS.items()}
        print(f"  {variant:18s} " + "   ".join(f"{name} {value:.4f}" for name, value in aucs[variant].items()))
    checks = [
        (
            new.overall >= old.overall - 1.0,
            f"visible-correct mean within 1 point: {new.overall:.1f} vs {old.overall:.1f}",
        ),
        (
            wrong["defaults"] <= wrong[label] and not new.errors,
            f"wrong-person frames not higher: {wrong['defaults']} vs {wrong[label]}",
        ),
    ]
    for name in GT_SETS:
        a, b = aucs["defaults"][name], aucs[label][name]
        checks.append((abs(a - b) <= 0.005, f"{name} ROC-AUC within 0.005: {a:.4f} vs {b:.4f} ({a - b:+.4f})"))
    return checks


# People of each sequence for the ROC-AUC: gt ids that are one person (PETS: see adapt.evaluate.PETS_PEOPLE).
def _pets_people() -> dict[int, str]:
    from adapt.evaluate import PETS_PEOPLE

    return {gt_id: person for person, ids in PETS_PEOPLE.items() for gt_id in ids}


GT_SETS = {
    "PETS09-S2L1": (DATA / "pets09-s2l1" / "vtest.avi", DATA / "pets09-s2l1" / "gt" / "gt.txt", _pets_people),
    "TUD-Stadtmitte": (DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4", DATA / "tud-stadtmitte" / "gt" / "gt.txt", None),
}


def gt_auc(extractor, sequence, spacing: int = 5, min_height: int = 64, max_overlap: float = 0.3) -> float:
    """Mean per-person ROC-AUC of the extractor's embeddings (its own `extract`: crop, resize, normalise) of
    the gt boxes of every `spacing`-th frame that are tall enough and overlap nobody by more than max_overlap."""
    from adapt.evaluate import people_auc

    video, gt_file, people_of = sequence
    person_of = people_of() if people_of else {}
    rows = np.loadtxt(gt_file, delimiter=",", ndmin=2)
    vectors: dict[str, list[np.ndarray]] = {}
    for frame in open_source(str(video)):
        if frame.index % spacing:
            continue
        here = rows[rows[:, 0] == frame.index + 1]  # MOT frames are 1-based
        boxes = np.column_stack([here[:, 2], here[:, 3], here[:, 2] + here[:, 4], here[:, 3] + here[:, 5]])
        keep = []
        for row, box in enumerate(boxes):
            x1, y1, x2, y2 = crop_box(box, frame.width, frame.height)
            others = np.delete(boxes, row, axis=0)
            if y2 - y1 >= min_height and (not len(others) or float(box_iou(box, others).max()) <= max_overlap):
                keep.append(row)
        if not keep:
            continue
        ids = here[keep, 1].astype(np.int64)
        order = np.argsort(ids)
        tracks = Tracks(frame.index, ids[order], boxes[keep][order], np.ones(len(keep)))
        embeddings = extractor.extract(frame, tracks)
        for track_id, vector in zip(embeddings.ids, embeddings.vectors, strict=True):
            vectors.setdefault(person_of.get(int(track_id), str(int(track_id))), []).append(vector)
    return float(np.mean(list(people_auc({person: np.stack(v) for person, v in sorted(vectors.items())}).values())))


if __name__ == "__main__":
    sys.exit(main())
