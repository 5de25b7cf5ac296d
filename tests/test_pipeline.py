"""The live pipeline end to end on real video with real models, scored against ground truth."""

from __future__ import annotations

import numpy as np
import pytest

from carpe.config import PipelineConfig
from carpe.decisions_io import read_decisions
from carpe.pipeline import Follower
from carpe.runner import run_pipeline
from carpe.targets import parse_target
from carpe.types import Embeddings, Frame, Tracks
from replay.groundtruth import load_mot_gt
from replay.metrics import evaluate
from tests.conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, needs_pets


@pytest.fixture(scope="module")
def pets_run(tmp_path_factory):
    """One full PETS09 run following gt person 1+19 (picked at first appearance), with the MOT-only baseline."""
    out = tmp_path_factory.mktemp("pets")
    summary = run_pipeline(
        str(PETS_VIDEO),
        PETS_TARGET,
        decisions_path=str(out / "decisions.jsonl"),
        baseline_path=str(out / "mot_only.jsonl"),
        progress=False,
    )
    return summary, out


@needs_pets
@pytest.mark.slow
def test_carpe_id_follows_the_person_through_exits_and_reentries(pets_run):
    summary, out = pets_run
    gt = load_mot_gt(PETS_GT, [1, 19])
    carpe = evaluate(read_decisions(out / "decisions.jsonl"), gt, summary.fps, summary.frames)
    mot = evaluate(read_decisions(out / "mot_only.jsonl"), gt, summary.fps, summary.frames)
    # Measured with benchmarks/pets_targets.sh: 79.6 % of visible frames correct, MOT only 4.9 %.
    assert carpe.visible_correct_pct >= 70.0
    assert carpe.wrong_pct_of_reported < 8.0
    assert carpe.reidentifications >= 3  # the person leaves and comes back: re-identified each time
    assert mot.visible_correct_pct < 10.0  # the tracker alone loses them at the first exit
    assert carpe.visible_correct_pct > mot.visible_correct_pct + 50.0


@needs_pets
@pytest.mark.slow
def test_decisions_file_matches_the_summary(pets_run):
    summary, out = pets_run
    records = read_decisions(out / "decisions.jsonl")
    assert len(records) == summary.frames == 795
    assert [r["frame"] for r in records] == list(range(795))
    assert records == summary.decisions
    for r in records:
        assert (r["target_id"] is None) == (r["box"] is None) == (r["source"] == "none")
        if r["source"] == "reid":
            assert r["distance"] is not None and r["threshold"] is not None
    assert records[0]["source"] == "mot" and records[0]["stamp_ns"] == 0
    assert records[10]["stamp_ns"] == 1_000_000_000  # 10 fps from the container, never the wall clock


@needs_pets
@pytest.mark.slow
def test_two_runs_give_byte_identical_decision_files(tmp_path):
    for name in ("a", "b"):
        run_pipeline(
            str(PETS_VIDEO),
            "box:499,158,31,75@0",
            decisions_path=str(tmp_path / f"{name}.jsonl"),
            max_frames=150,
            progress=False,
        )
    assert (tmp_path / "a.jsonl").read_bytes() == (tmp_path / "b.jsonl").read_bytes()


@needs_pets
@pytest.mark.slow
def test_prefetching_the_detector_changes_nothing(tmp_path):
    for name, prefetch in (("on", "true"), ("off", "false")):
        run_pipeline(
            str(PETS_VIDEO),
            "auto",
            overrides=[f"detector.prefetch={prefetch}"],
            decisions_path=str(tmp_path / f"{name}.jsonl"),
            max_frames=60,
            progress=False,
        )
    assert (tmp_path / "on.jsonl").read_bytes() == (tmp_path / "off.jsonl").read_bytes()


def test_a_frame_with_no_people_gives_a_defined_decision():
    follower = Follower(PipelineConfig(), parse_target("auto"), frame_rate=10.0)
    frame = Frame(0, 0, np.zeros((48, 64, 3), np.uint8))
    empty = Tracks(0, np.zeros(0), np.zeros((0, 4)), np.zeros(0))
    decision, _ = follower.step(frame, empty, Embeddings(0, np.zeros(0), np.zeros((0, 512))), _no_faces())
    assert decision.target_id is None and decision.source == "none" and decision.box is None


def _no_faces():
    from carpe.reid.carpe_id import NO_FACES

    return NO_FACES
