"""Probation on real sessions: the two PETS09 sessions recorded on an AVX2 machine without VNNI, replayed for
another target (PETS 3+11, the pick the robust-follow issue names) with today's rules."""

from __future__ import annotations

import pytest

from replay.engine import Replay
from replay.groundtruth import load_mot_gt, load_mot_others
from replay.metrics import evaluate
from tests.conftest import DATA, PETS_GT

ELSEWHERE = DATA / "recorded-elsewhere"
PICK = "box:715,283,37,112@16"  # gt person 11 at frame 16; 3 is the same man after he comes back
SESSIONS = ("pets09-s2l1-int8-avx2.mcap", "pets09-s2l1-torch-avx2.mcap")


@pytest.mark.parametrize("name", SESSIONS)
def test_a_session_recorded_elsewhere_follows_nobody_else_and_its_rejections_report_no_target(name) -> None:
    from recorder.session import Session

    path = ELSEWHERE / name
    if not path.exists():
        pytest.skip(f"{path} not found (set CARPE_DATA)")
    session = Session(path)
    with_probation = Replay(session, [], target=PICK)
    summary = with_probation.run()
    plan = with_probation.plan
    # the session predates probation; a replay for another target has nothing to reproduce, so it takes today's
    assert plan.changes["reid.probation_frames"] == (0, 10)
    if "int8" in name:  # the rule acts on real embeddings (in the float session its one poor frame on probation
        # comes after the first probation_head_frames, a frame of doubt, not a rejection)
        assert summary.events.get("reject", 0) >= 1
    assert summary.events.get("doubt", 0) >= 1
    gt, others = load_mot_gt(PETS_GT, [3, 11]), load_mot_others(PETS_GT, [3, 11])
    decisions = [d for d in summary.decisions if d["frame"] >= 16]  # scored from the pick on
    result = evaluate(decisions, {f: b for f, b in gt.items() if f >= 16}, session.fps, others=others)
    assert result.wrong_on_other_person == 0
    assert result.visible_correct_pct > 75.0
