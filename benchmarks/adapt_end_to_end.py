"""End to end: do the recorded sessions follow the target better with the adapted extractor?

    python benchmarks/adapt_end_to_end.py [--steps 100] [--every 100 --round-steps 20 --online-train-blocks last --no-recalibrate]

Takes out/pets.mcap and out/tud.mcap (recorded by `carpe run --record`; recorded here when missing),
harvests each (`carpe harvest`), fine-tunes one extractor per session on the crops of its first half
(`carpe adapt`, defaults), then replays each session from its tracks twice: with the original extractor
(`carpe replay --from-stage extractor`) and with the adapted one (`--set extractor.weights=...`), so that
both see the same recorded JPEG frames. Prints the target figures of both against the ground truth
(F1, visible frames correct, wrong %, re-ID delay). Then a third replay adapts online, in the loop
(`carpe replay --adapt`: a round of `--round-steps` steps after every `--every` frames, each swap re-calibrating
the re-identifier). Each of the three runs with the learned head on (the default) and off, and is also scored on
the second half alone, which the offline extractor never trained on. Target (adapt issue): better F1 or re-ID delay on at least one sequence, worse on none.
"""

from __future__ import annotations

import argparse
import dataclasses
import sys
import tempfile
from pathlib import Path

from adapt.config import TrainConfig
from adapt.evaluate import split_harvest
from adapt.harvest import harvest_session, read_harvest, write_harvest
from adapt.offline import adapt_offline
from adapt.online import OnlineConfig, SyncAdapter
from carpe.config import PipelineConfig, section_overrides
from recorder.session import Session
from replay.engine import Replay
from replay.groundtruth import load_mot_gt, load_mot_others
from replay.metrics import evaluate, format_table

sys.path.insert(0, str(Path(__file__).resolve().parent))
from adapt_plasticity import DATA, session  # noqa: E402  (the same sessions and data folder)

# The decision stage from this code's defaults, whatever the session was recorded with.
CURRENT_REID = section_overrides(PipelineConfig(), "reid")
GT = {
    "pets": (DATA / "pets09-s2l1" / "gt" / "gt.txt", [1, 19]),
    "tud": (DATA / "tud-stadtmitte" / "gt" / "gt.txt", [2]),
}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument("--every", type=int, default=100)
    parser.add_argument("--round-steps", type=int, default=20)
    parser.add_argument("--online-train-blocks", choices=("all", "last"), default="last")
    parser.add_argument("--no-recalibrate", action="store_true", help="Online swaps leave the re-identifier as is.")
    args = parser.parse_args()
    train = dataclasses.replace(OnlineConfig().train, train_blocks=args.online_train_blocks)
    online = OnlineConfig(
        every_frames=args.every, steps=args.round_steps, train=train, recalibrate=not args.no_recalibrate
    )
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        for name, (gt_path, ids) in GT.items():
            path = session(name)
            frames = Session(path).count("/carpe/decision")
            harvest_session(path, folder / f"{name}-all")
            train, _, _ = split_harvest(read_harvest(folder / f"{name}-all"), frames // 2)
            write_harvest(train, folder / f"{name}-train")
            weights = folder / f"{name}.pt"
            adapt_offline([folder / f"{name}-train"], weights, TrainConfig(steps=args.steps), progress=False)
            gt, others = load_mot_gt(gt_path, ids), load_mot_others(gt_path, ids)
            fps = Session(path).fps
            results, second_half = {}, {}
            half = frames // 2
            later_gt = {frame: box for frame, box in gt.items() if frame >= half}
            for head in ("on", "off"):
                # the learned head (reid.head, on by default) adapts online too: side by side with the backbone
                base = [*CURRENT_REID, f"reid.head={head == 'on'}"]
                for label, overrides in (("original", []), ("adapted", [f"extractor.weights={weights}"])):
                    summary = Replay(path, [*base, *overrides], from_stage="extractor").run(progress=True)
                    key = f"{label}, head {head}"
                    results[key] = evaluate(summary.decisions, gt, fps, summary.frames, others=others)
                    later = [d for d in summary.decisions if d["frame"] >= half]
                    second_half[key] = evaluate(later, later_gt, fps, summary.frames, others=others)
                summary = Replay(path, base, adapter_factory=lambda pipeline: SyncAdapter(online, pipeline)).run(
                    progress=True
                )
                key = f"online, head {head}"
                results[key] = evaluate(summary.decisions, gt, fps, summary.frames, others=others)
                later = [d for d in summary.decisions if d["frame"] >= half]
                second_half[key] = evaluate(later, later_gt, fps, summary.frames, others=others)
                print(f"{name}: online swaps at frames {[frame for frame, _ in summary.swaps]}")
            print(f"{name}: {frames} frames, adapted on the crops of frames < {half}, replayed from tracks")
            print(format_table(results))
            print(f"{name}: frames {half}-{frames - 1} only (not trained on by the offline extractor)")
            print(format_table(second_half))
    return 0


if __name__ == "__main__":
    sys.exit(main())
