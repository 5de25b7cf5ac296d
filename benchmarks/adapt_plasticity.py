"""Plasticity and forgetting of offline adaptation on PETS09: train on frames 0-399, measure on 400-794 and elsewhere.

    python benchmarks/adapt_plasticity.py [--steps 100] [--variants regulariser=distill regulariser=none ...]

Records the whole PETS09 and TUD-Stadtmitte videos first when `out/pets.mcap` / `out/tud.mcap` are missing
(`carpe run --record`), harvests PETS (`carpe harvest`), keeps the crops of frames 0-399 for training, and
for the original extractor and each variant (`adapt_offline` with TrainConfig(steps, **variant)) prints:
  - plasticity: ROC-AUC of target-vs-others embedding distances on frames 400-794, with the gt target
    (persons 1+19) against the other gt people, and with the harvest's own labels;
  - forgetting: the same AUC averaged over every other PETS person in turn (6 and 7 never appear in
    frames 0-399), over the TUD-Stadtmitte people (never seen) and over Market-1501 crop views;
  - the mean cosine between the adapted and the original embeddings of the TUD crops, and the median
    training step time.
Then the same on TUD-Stadtmitte: trained on its first half (frames < 89, the target is gt person 2), plasticity
as gt person 2 against the other TUD people on frames >= 89 (clear crops every 5 frames, and every frame with
occluded crops too), forgetting over the PETS people and Market-1501.
Targets (adapt issue): plasticity higher than the original; forgetting drops by at most 0.02 AUC.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
from pathlib import Path

import numpy as np

from adapt.checkpoint import load_adapted
from adapt.config import TrainConfig
from adapt.evaluate import (
    PETS_PEOPLE,
    embed,
    embedding_auc,
    embedding_drift,
    forgetting_auc,
    gt_person_crops,
    market_person_crops,
    per_person_auc,
    split_harvest,
)
from adapt.harvest import harvest_session, read_harvest, write_harvest
from adapt.offline import adapt_offline
from carpe import models
from carpe.perception.osnet import load_osnet_x0_25

ROOT = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("CARPE_DATA", ROOT.parent / "shared" / "data"))
SESSIONS = {
    "pets": (DATA / "pets09-s2l1" / "vtest.avi", "box:633,242,42,81@0", ROOT / "out" / "pets.mcap"),
    "tud": (DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4", "box:181,95,76,227@0", ROOT / "out" / "tud.mcap"),
}
SPLIT = 400
TUD_SPLIT = 89  # half of TUD-Stadtmitte's 179 frames
TUD_TARGET = "2"


def session(name: str) -> Path:
    video, target, path = SESSIONS[name]
    if not path.exists():
        from carpe.runner import run_pipeline
        from recorder.writer import recorder_factory

        path.parent.mkdir(parents=True, exist_ok=True)
        run_pipeline(str(video), target, progress=True, recorder_factory=recorder_factory(path, target))
    return path


def parse_variant(text: str) -> dict:
    values = dict(item.split("=", 1) for item in text.split(",") if item)
    casts = {"reg_weight": float, "lr": float, "steps": int, "seed": int}
    return {key: casts.get(key, str)(value) for key, value in values.items()}


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=int, default=100)
    parser.add_argument(
        "--variants",
        nargs="*",
        default=["regulariser=distill", "regulariser=l2sp", "regulariser=none"],
        help="TrainConfig changes, e.g. regulariser=l2sp,reg_weight=100",
    )
    args = parser.parse_args()
    if not all(video.exists() for video, _, _ in SESSIONS.values()):
        print(f"no data under {DATA}", file=sys.stderr)
        return 2
    pets, tud = session("pets"), session("tud")
    with tempfile.TemporaryDirectory() as folder:
        folder = Path(folder)
        harvest_session(pets, folder / "all", progress=True)
        train, eval_targets, eval_distractors = split_harvest(read_harvest(folder / "all"), SPLIT)
        write_harvest(train, folder / "train")
        people = gt_person_crops(pets, DATA / "pets09-s2l1" / "gt" / "gt.txt", PETS_PEOPLE, frames=range(SPLIT, 795))
        tud_people = gt_person_crops(
            tud, DATA / "tud-stadtmitte" / "gt" / "gt.txt", {str(i): (i,) for i in range(1, 11)}
        )
        market = market_person_crops(DATA / "market1501-crops")
        target, others = people["1"], {k: v for k, v in people.items() if k != "1"}
        base = load_osnet_x0_25(models.resolve("osnet_x0_25_msmt17"))

        def figures(model) -> dict[str, float]:
            per = per_person_auc(model, others)
            return {
                "plasticity gt": embedding_auc(
                    embed(model, target), embed(model, [c for v in others.values() for c in v])
                ),
                "plasticity harvest": embedding_auc(embed(model, eval_targets), embed(model, eval_distractors)),
                "forget PETS others": float(np.mean(list(per.values()))),
                "forget PETS 6,7": float(np.mean([per["6"], per["7"]])),
                "forget TUD": forgetting_auc(model, tud_people),
                "forget Market": forgetting_auc(model, market),
                "cos to original (TUD)": embedding_drift(model, base, [c for v in tud_people.values() for c in v]),
            }

        rows = {"original": (figures(base), None)}
        for text in args.variants:
            out = folder / f"{len(rows)}.pt"
            report = adapt_offline([folder / "train"], out, TrainConfig(**{"steps": args.steps, **parse_variant(text)}))
            rows[text] = (figures(load_adapted(out)), 1000 * float(np.median(report.step_seconds)))
        print_rows(f"PETS09 harvest: {len(train)} training crops (frames < {SPLIT}), {args.steps} steps", rows)

        # TUD-Stadtmitte: adapted on its own first half; forgetting measured on PETS and Market people
        harvest_session(tud, folder / "tud-all", progress=True)
        tud_train, _, _ = split_harvest(read_harvest(folder / "tud-all"), TUD_SPLIT)
        write_harvest(tud_train, folder / "tud-train")
        tud_later = gt_person_crops(
            tud,
            DATA / "tud-stadtmitte" / "gt" / "gt.txt",
            {str(i): (i,) for i in range(1, 11)},
            frames=range(TUD_SPLIT, 179),
        )
        tud_target = tud_later.pop(TUD_TARGET)
        # the clear crops above are few (the target soon leaves) and already perfectly apart: also every frame,
        # occluded crops included
        tud_every = gt_person_crops(
            tud,
            DATA / "tud-stadtmitte" / "gt" / "gt.txt",
            {str(i): (i,) for i in range(1, 11)},
            frames=range(TUD_SPLIT, 179),
            spacing=1,
            max_overlap=1.0,
        )
        tud_every_target = tud_every.pop(TUD_TARGET)
        pets_all = {**others, "1": target}

        def tud_figures(model) -> dict[str, float]:
            return {
                "plasticity gt": embedding_auc(
                    embed(model, tud_target), embed(model, [c for v in tud_later.values() for c in v])
                ),
                "plasticity all frames": embedding_auc(
                    embed(model, tud_every_target), embed(model, [c for v in tud_every.values() for c in v])
                ),
                "forget PETS people": forgetting_auc(model, pets_all),
                "forget Market": forgetting_auc(model, market),
            }

        tud_rows = {"original": (tud_figures(base), None)}
        for text in args.variants:
            out = folder / f"tud-{len(tud_rows)}.pt"
            config = TrainConfig(**{"steps": args.steps, **parse_variant(text)})
            report = adapt_offline([folder / "tud-train"], out, config)
            tud_rows[text] = (tud_figures(load_adapted(out)), 1000 * float(np.median(report.step_seconds)))
        print_rows(f"TUD harvest: {len(tud_train)} training crops (frames < {TUD_SPLIT}), {args.steps} steps", tud_rows)
    return 0


def print_rows(title: str, rows: dict) -> None:
    names = list(rows["original"][0])
    print(title)
    print(f"  {'variant':<34}" + "".join(f"{n:>22}" for n in names) + f"{'ms/step':>10}")
    for text, (values, step_ms) in rows.items():
        cells = "".join(f"{values[n]:>22.4f}" for n in names)
        print(f"  {text:<34}{cells}{'' if step_ms is None else f'{step_ms:>10.0f}'}")


if __name__ == "__main__":
    sys.exit(main())
