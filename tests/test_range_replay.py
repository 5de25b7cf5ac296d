"""Replaying any part of a session (`--start`/`--end`) and split sessions as one: a range decides exactly as the
full replay does over it, from the state snapshot before it (or from the first frame where no snapshot is this
replay's state)."""

from __future__ import annotations

import shutil
from contextlib import ExitStack
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from carpe.cli import main
from carpe.runner import run_pipeline
from carpe.swap import Recalibration, WeightSwap
from recorder.session import Session, SessionError, SplitSession, open_session
from recorder.writer import recorder_factory
from replay.engine import Replay, ReplayError
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets, record_session

pytestmark = needs_pets

LATE = "box:724,269,25.136,99.601@21"  # PETS person 4, picked at frame 21 (after the first snapshot)
BASELINE = "/carpe/baseline_decision"


def _in_range(records: list[dict], start: int, end: int | None) -> list[dict]:
    return [r for r in records if r["frame"] >= start and (end is None or r["frame"] < end)]


def _events(session, start: int, end: int | None) -> dict[str, int]:
    counts: dict[str, int] = {}
    for decision, event in Session(session).decisions():
        if decision.frame >= start and (end is None or decision.frame < end):
            counts[event] = counts.get(event, 0) + 1
    return counts


@pytest.fixture(scope="module")
def full(pets_session):
    summary = Replay(pets_session).run(verify=True)
    assert summary.verified  # so the recorded decisions and events are the full replay's
    return summary


@pytest.fixture(scope="module")
def late_session(pets_session, tmp_path_factory) -> Path:
    """A session that follows person 4 (picked at frame 21) with a snapshot every 25 frames: a decision replay."""
    out = tmp_path_factory.mktemp("late") / "late.mcap"
    Replay(pets_session, ["record.snapshot_every=25"], target=LATE).run(out)
    return out


class _OneSwap:
    """An adapter that swaps in (fake) weights at frame 50 with a re-calibration; a decision-stage replay applies
    only the re-calibration, so the weights are never loaded."""

    def __init__(self, pipeline) -> None:
        self.pipeline = pipeline

    def poll(self, frame: int) -> WeightSwap | None:
        if frame != 50:
            return None
        state = self.pipeline.follower.state
        assert state.mu is not None and state.lambda_d is not None
        recalibration = Recalibration(
            mu=state.mu, var=np.asarray(state.var) * 1.5, mu_d=state.mu_d, var_d=state.var_d, lambda_d=state.lambda_d
        )
        return WeightSwap(50, b"fake weights", recalibration, 1, 10, 0.5, 8, 8, 49)

    def observe(self, result) -> None:
        pass


@pytest.fixture(scope="module")
def swapped_session(pets_session, tmp_path_factory) -> Path:
    """The PETS session rewritten with one recorded weight swap at frame 50 (message, attachment, snapshot)."""
    out = tmp_path_factory.mktemp("swapped") / "swapped.mcap"
    job = Replay(pets_session)
    with ExitStack() as stack:
        pipeline = job.build_pipeline(stack)
        writer = job._writer(out, stack, pipeline)
        for result, image in job.results(pipeline, with_output=True, adapter=_OneSwap(pipeline)):
            writer.write_frame(result, image=image)
        writer.close("end of session")
    return out


@pytest.fixture(scope="module")
def split_session(tmp_path_factory) -> Path:
    """40 PETS frames recorded in 1.5 s parts (split_000.mcap, split_001.mcap, split_002.mcap), with the MOT-only
    baseline: the stem `split.mcap` names the session."""
    path = tmp_path_factory.mktemp("split") / "split.mcap"
    run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        overrides=["record.split_duration_s=1.5"],
        max_frames=40,
        progress=False,
        with_baseline=True,
        recorder_factory=recorder_factory(path, PETS_TARGET),
    )
    return path


def _start_of(kind: str, job: Replay, recorded: list) -> int:
    frames = sorted({s.frame for s in job.snapshots()})
    periodic = next(s.frame for s in job.snapshots() if s.reason == "periodic")
    reid = next(d.frame for d, event in recorded if event == "reid")
    if kind == "on a snapshot":
        return periodic  # restores the snapshot before it, replays the frames between unreported
    if kind == "right after a snapshot":
        return periodic + 1  # restores it, nothing to replay unreported
    if kind == "between snapshots":
        a, b = next((a, b) for a, b in zip(frames, frames[1:], strict=False) if b - a > 10)
        return (a + b) // 2
    if kind == "after a re-identification":
        return reid + 1
    assert kind == "on a re-identification"
    return reid


@pytest.mark.parametrize(
    "kind",
    [
        "on a snapshot",
        "right after a snapshot",
        "between snapshots",
        "after a re-identification",
        "on a re-identification",
    ],
)
def test_a_range_decides_exactly_as_the_full_replay(pets_session, full, kind):
    recorded = Session(pets_session).decisions()
    start = _start_of(kind, Replay(pets_session, start=1), recorded)
    end = start + 40
    job = Replay(pets_session, start=start, end=end)
    assert job.origin is not None and job.origin.frame == max(s.frame for s in job.snapshots() if s.frame < start)
    assert f"from the state snapshot of frame {job.origin.frame}" in job.describe()
    summary = job.run(verify=True)  # every frame's decision and event compared with the recorded (= full replay's)
    assert summary.verified and summary.frames == 40, summary.first_difference
    assert summary.decisions == _in_range(full.decisions, start, end)
    assert summary.events == _events(pets_session, start, end)


def test_a_range_that_starts_before_the_pick_and_one_after_it(late_session):
    full = Replay(late_session).run(verify=True)
    assert full.verified
    before = Replay(late_session, start=10, end=60)
    assert (
        before.origin.frame == 0 and not before.snapshot_message(before.origin).selected
    )  # the pick not yet made at the snapshot
    summary = before.run(verify=True)
    assert summary.verified and summary.decisions == _in_range(full.decisions, 10, 60)
    assert summary.decisions[0]["target_id"] is None and any(r["target_id"] is not None for r in summary.decisions)
    after = Replay(late_session, start=30, end=60)
    assert after.origin.frame == 25 and after.snapshot_message(after.origin).selected
    assert after.run(verify=True).decisions == _in_range(full.decisions, 30, 60)


def test_the_end_is_exclusive_like_max_frames(pets_session, full):
    assert Replay(pets_session, end=30).run().decisions == full.decisions[:30]
    assert Replay(pets_session).run(max_frames=30).decisions == full.decisions[:30]
    assert Replay(pets_session, start=150, end=190).run(max_frames=5).decisions == _in_range(full.decisions, 150, 155)
    assert Replay(pets_session, start=150).run().decisions == _in_range(full.decisions, 150, None)


def test_a_variant_and_the_tracker_stage_replay_the_frames_before_the_range(pets_session):
    """Their state is not the recorded snapshots': they start at frame 0 and report only the range, still exact."""
    variant = ["reid.threshold_k=2.5"]
    job = Replay(pets_session, variant, start=120, end=160)
    assert job.origin is None and "the frames before 120 are replayed first" in job.describe()
    assert job.run().decisions == _in_range(Replay(pets_session, variant).run().decisions, 120, 160)
    tracker = ["tracker.match_iou=0.7"]  # recomputes tracks and embeddings: a few frames only
    job = Replay(pets_session, tracker, start=8, end=14)
    assert "stage tracker cannot start mid-way" in job.describe()
    assert job.run().decisions == Replay(pets_session, tracker).run(max_frames=14).decisions[8:]


def test_a_range_output_holds_only_the_range_and_replays_on_its_own(pets_session, full, tmp_path):
    out = tmp_path / "range.mcap"
    result = CliRunner().invoke(
        main, ["replay", str(pets_session), "--start", "120", "--end", "180", "--verify", "--out", str(out), "--quiet"]
    )
    assert result.exit_code == 0, result.output
    assert "frames 120 to 179, from the state snapshot of frame" in result.output
    assert "verify: OK (60 frames" in result.output
    written = Session(out)
    assert written.decision_records() == _in_range(full.decisions, 120, 180)
    assert written.metadata["carpe.lineage"]["start"] == "120" and written.metadata["carpe.lineage"]["end"] == "180"
    snapshots = Replay(out, start=121).snapshots()
    assert (snapshots[0].frame, snapshots[0].reason) == (119, "resume")  # the state before its first frame
    alone = CliRunner().invoke(main, ["replay", str(out), "--verify", "--quiet"])
    assert alone.exit_code == 0 and "verify: OK (60 frames" in alone.output, alone.output
    assert Replay(out, start=150).run(verify=True).verified  # and a range of it


def test_the_weights_in_force_are_restored_and_written(swapped_session, tmp_path):
    full = Replay(swapped_session).run(verify=True)
    assert full.verified and [frame for frame, _ in full.swaps] == [50]
    inside = Replay(swapped_session, start=45, end=80).run(verify=True)
    assert inside.verified and [frame for frame, _ in inside.swaps] == [50]  # applied at its frame
    later = Replay(swapped_session, start=60, end=120)
    assert later.origin.frame >= 50  # the snapshot holds the re-calibration
    summary = later.run(verify=True, out=tmp_path / "later.mcap")
    assert summary.verified and summary.swaps == [] and summary.decisions == _in_range(full.decisions, 60, 120)
    written = Session(tmp_path / "later.mcap")
    assert list(written.swaps()) == [50]  # the weights in force, with their attachment
    assert Replay(written).run(verify=True).verified


def test_a_split_session_replays_as_one(split_session, pets_session, tmp_path):
    parts = sorted(p.name for p in split_session.parent.iterdir())
    assert parts == ["split_000.mcap", "split_001.mcap", "split_002.mcap"]
    session = open_session(split_session)
    assert isinstance(session, SplitSession) and session.count("/carpe/decision") == 40
    unsplit = Replay(pets_session, end=40).run().decisions  # the same 40 live frames, recorded as one file
    for name in ("split.mcap", "split_000.mcap"):
        result = CliRunner().invoke(main, ["replay", str(split_session.with_name(name)), "--verify", "--quiet"])
        assert result.exit_code == 0 and "verify: OK (40 frames" in result.output, result.output
    whole = tmp_path / "whole.mcap"
    summary = Replay(split_session).run(verify=True, out=whole)
    assert summary.verified and summary.decisions == unsplit
    assert (
        Session(whole).metadata["carpe.lineage"]["input_parts"]
        == '["split_000.mcap", "split_001.mcap", "split_002.mcap"]'
    )
    # a range across a part boundary, with the MOT-only baseline rebuilt up to its start
    part = tmp_path / "part.mcap"
    ranged = Replay(split_session, start=12, end=33).run(verify=True, out=part)
    assert ranged.verified and ranged.decisions == _in_range(unsplit, 12, 33)
    assert Session(part).decision_records(BASELINE) == _in_range(Session(whole).decision_records(BASELINE), 12, 33)


def test_missing_mixed_or_later_parts_are_clear_errors(split_session, tmp_path):
    with pytest.raises(SessionError, match="part 1 of a split session: replay its first part"):
        open_session(split_session.with_name("split_001.mcap"))
    shutil.copy(split_session.with_name("split_000.mcap"), tmp_path / "s_000.mcap")
    with pytest.raises(SessionError, match="s_001.mcap is missing"):
        Replay(tmp_path / "s.mcap")
    shutil.copy(split_session.with_name("split_001.mcap"), tmp_path / "s_001.mcap")
    shutil.copy(split_session.with_name("split_001.mcap"), tmp_path / "s_002.mcap")  # part 1 again
    result = CliRunner().invoke(main, ["replay", str(tmp_path / "s_000.mcap"), "--verify"])
    assert result.exit_code == 1 and "mixed parts" in result.output and len(result.output.strip().splitlines()) == 1


@pytest.mark.parametrize(
    ("start", "end", "message"),
    [
        (50, 40, "an empty range"),
        (50, 50, "an empty range"),
        (-1, None, "a frame index is >= 0"),
        (250, None, "--start 250: beyond the session, whose frames are 0..199"),
        (150, 300, "--end 300: beyond the session, whose frames are 0..199"),
    ],
)
def test_bad_ranges_are_clear_errors(pets_session, start, end, message):
    with pytest.raises(ReplayError, match=message):
        Replay(pets_session, start=start, end=end)
    args = ["replay", str(pets_session), "--start", str(start)] + ([] if end is None else ["--end", str(end)])
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 1 and result.output.startswith("Error:") and message in result.output


def test_the_extractor_stage_starts_mid_way_too(tmp_path):
    """Raw images: re-embedding reproduces the recorded embeddings, so the recorded snapshot is its state."""
    session = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "raw.mcap", 12, ["record.image_format=raw"])
    full = Replay(session, from_stage="extractor").run(verify=True)
    job = Replay(session, from_stage="extractor", start=7)
    assert job.origin is not None and "from the state snapshot" in job.describe()
    summary = job.run(verify=True)
    assert summary.verified and summary.decisions == _in_range(full.decisions, 7, None)
