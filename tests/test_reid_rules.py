"""The decision rules one by one, on hand-made states: each verdict checked against values worked out by hand.

The head here is a hand-set ridge head on 4-d embeddings: score = unit(x) . w + b with w = (1, 0, 0, 0), b = 0, so
a track's score is the first coordinate of its unit vector."""

from __future__ import annotations

import ast
from pathlib import Path

import numpy as np
import pytest

from carpe.config import ReidConfig
from carpe.reid import carpe_id as C
from carpe.reid.carpe_id import CarpeId, HeadView, ReidState, replace
from carpe.reid.head import HeadState

ROOT = Path(__file__).resolve().parents[1]
HEAD = HeadState(weights=np.array([1.0, 0.0, 0.0, 0.0, 0.0]))  # w = e1, bias 0


def scored(score: float) -> np.ndarray:
    """A unit 4-d embedding whose head score is `score` (its first coordinate)."""
    return np.array([score, np.sqrt(1.0 - score**2), 0.0, 0.0])


def warm_state(tracked: int | None, **changes) -> ReidState:
    """A warm model: mu = e2 with unit variance, lambda_d = 2 (distances of e2-like vectors are small)."""
    mu = np.array([0.0, 1.0, 0.0, 0.0])
    base = ReidState(
        tracked_id=tracked, mu=mu, var=np.ones(4), mu_d=1.0, var_d=0.25, lambda_d=2.0, n_f=50, n_d=50, updates=50
    )
    return replace(base, head=HEAD, **changes)


def frame(*people: tuple[int, float, float]) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(track id, head score, x) per person: ids, boxes (10 x 30 at x), embeddings."""
    ids = np.array([p[0] for p in people], dtype=np.int64)
    boxes = np.array([[p[2], 0.0, p[2] + 10.0, 30.0] for p in people], dtype=np.float64)
    vectors = np.array([scored(p[1]) for p in people])
    return ids, boxes, vectors


def test_the_head_with_no_say_neither_vetoes_nor_confirms() -> None:
    silent = HeadView([1, 2], None)
    assert not silent.has_say
    assert not silent.below(1, 0.5) and not silent.sure(1, 0.0, 0.0) and not silent.leads(1, 0.0, [1, 2])
    view = HeadView([1, 2, 3], np.array([0.8, 0.45, 0.3]))
    assert view.below(2, 0.5) and not view.below(1, 0.5)
    assert view.sure(1, 0.6, 0.35) and not view.sure(1, 0.6, 0.36)  # 0.8 - 0.45 = 0.35
    assert view.leads(2, 0.4, [2, 3]) and not view.leads(2, 0.4, [1, 2, 3])
    assert HeadView([7], np.array([0.7])).sure(7, 0.6, 0.7)  # alone: the margin is over 0


def test_a_kept_id_the_head_doubts_is_held_not_reported_and_nobody_else_is_taken() -> None:
    reid = CarpeId(ReidConfig())
    state = warm_state(1)
    # the kept ID scores 0.48: below head_accept (0.5), above head_drop (0.45); 2, at 0.7, would be a candidate,
    # but the head is not sure of it (0.7 - 0.48 < head_margin 0.3), so it is no rival that lets the kept ID go
    ids, boxes, vectors = frame((1, 0.48, 0.0), (2, 0.7, 100.0))
    after, outcome = reid.step(state, ids, boxes, vectors)
    assert outcome.target_id is None and outcome.event == "doubt"
    assert after.tracked_id == 1 and after.doubt == 1 and after.pending_id is None
    # confirmed again (0.7 >= head_accept): reported, doubt cleared
    ids, boxes, vectors = frame((1, 0.7, 0.0))
    after, outcome = reid.step(after, ids, boxes, vectors)
    assert outcome.target_id == 1 and outcome.event == "kept" and after.doubt == 0
    # the paper's behaviour (and sessions recorded before hold_doubted): reported
    old = CarpeId(ReidConfig(hold_doubted=False))
    _, outcome = old.step(state, *frame((1, 0.48, 0.0)))
    assert outcome.target_id == 1


def test_a_kept_id_held_in_doubt_too_long_is_let_go() -> None:
    reid = CarpeId(ReidConfig(head_drop_frames=0))  # only the doubt limit lets it go here
    state = warm_state(1)
    events = []
    for _ in range(C.DOUBT_LIMIT + 1):
        state, outcome = reid.step(state, *frame((1, 0.48, 0.0)))
        events.append(outcome.event)
    assert events == ["doubt"] * C.DOUBT_LIMIT + ["drop"] and state.tracked_id is None and state.doubt == 0


def test_an_agreeing_head_choice_above_lambda_needs_head_strong() -> None:
    cfg = ReidConfig(confirm_frames=1)
    # track 5 alone, far from the model (distance above lambda_d: not the statistics' pick), the head at 0.55
    state = warm_state(None, var=np.full(4, 0.01))  # sigma 0.1: a score of 0.55 lies ~5.7 from mu = e2
    ids, boxes, vectors = frame((5, 0.55, 0.0))
    assert CarpeId(cfg).distances(state, vectors)[0] > state.lambda_d
    _, outcome = CarpeId(cfg).step(state, ids, boxes, vectors)
    assert outcome.target_id is None  # 0.55 < head_strong 0.6
    _, outcome = CarpeId(ReidConfig(confirm_frames=1, head_agree_accept=True)).step(state, ids, boxes, vectors)
    assert outcome.target_id == 5 and outcome.source == "reid"  # before: head_accept 0.5 was enough
    _, outcome = CarpeId(cfg).step(state, *frame((5, 0.65, 0.0)))
    assert outcome.target_id == 5  # 0.65 >= head_strong, alone (margin over 0)


@pytest.mark.parametrize(
    ("away", "instant", "every", "cap", "needed"),
    [
        (0, False, 10, 10, 3),
        (25, False, 10, 10, 5),
        (25, True, 10, 10, 3),
        (500, False, 10, 8, 8),
        (99, False, 0, 10, 3),
    ],
)
def test_the_evidence_a_candidate_needs_grows_with_how_long_the_target_has_been_away(
    away, instant, every, cap, needed
) -> None:
    # confirm_frames 3, sure_confirm_frames 1: + away // every, at most cap
    reid = CarpeId(ReidConfig(evidence_away_frames=every, evidence_max_frames=cap))
    assert reid._frames_needed(replace(warm_state(None), away=away), instant) == needed


def test_the_frames_away_are_counted_until_the_target_is_followed_again() -> None:
    reid = CarpeId(ReidConfig())
    state = warm_state(1, away=0)
    state, _ = reid.step(state, *frame((2, 0.1, 100.0)))  # the target is not in view
    state, _ = reid.step(state, *frame((2, 0.1, 100.0)))
    assert state.away == 2
    state, outcome = reid.step(state, *frame((1, 0.9, 0.0)))
    assert outcome.target_id == 1 and state.away == 0


def test_no_function_of_the_decision_layer_is_longer_than_60_lines() -> None:
    long = []
    for path in sorted((ROOT / "carpe" / "reid").glob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.FunctionDef | ast.AsyncFunctionDef) and node.end_lineno - node.lineno + 1 > 60:
                long.append(f"{path.name}:{node.name} ({node.end_lineno - node.lineno + 1} lines)")
    assert not long, long


def test_a_waiting_candidate_is_compared_with_everyone_in_view() -> None:
    reid = CarpeId(ReidConfig(embed_others_every=5, embed_blacklisted=False))
    # 2 is blacklisted; with no candidate waiting it is embedded 1 frame in 5 ((id + frame) % 5 == 0: frame 3)
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    ids = np.array([2, 5], dtype=np.int64)
    assert reid.needs(state, ids, 0).tolist() == [False, True] and reid.needs(state, ids, 3).tolist() == [True, True]
    waiting = replace(state, pending_id=5, pending_count=1)
    assert reid.needs(waiting, ids, 0).tolist() == [True, True]  # everyone, while 5 waits
    old = ReidConfig(embed_others_every=5, compare_everyone=False, embed_blacklisted=False)
    assert CarpeId(old).needs(waiting, ids, 0).tolist() == [False, True]


def test_while_the_target_is_missing_the_blacklisted_are_embedded_every_frame() -> None:
    reid = CarpeId(ReidConfig(embed_others_every=5))
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    ids = np.array([2, 5], dtype=np.int64)
    assert reid.needs(state, ids, 0).tolist() == [True, True]  # nobody followed: 2 may be the target
    assert reid.needs(replace(state, tracked_id=9), ids, 0).tolist() == [True, True]  # followed, not in view
    kept = replace(state, tracked_id=5)
    assert reid.needs(kept, ids, 1).tolist() == [False, True]  # kept in view: the others 1 frame in 5


def test_a_candidate_the_head_scores_first_by_any_lead_waits_and_one_it_does_not_is_not_taken() -> None:
    # 5 is the statistics' nearest (d 0.5311 < lambda_d 2); 8 lies off the model (unit (s, 0, sqrt(1 - s^2), 0):
    # d = sqrt((s^2 + 1 + 1 - s^2) / 4) = 0.7071 whatever its score s). With 5 at 0.90 on the head and 8 at 0.87, 5
    # leads by 0.03 and starts to wait (not sure: 0.03 is no head_margin). head_lead, which asked a lead of more than
    # 0.05 here, changed nothing in any cell of the matrix and was removed: a lead of any size will do. With 8 at
    # 0.90 too, 5 no longer leads: the head does not tell them apart, and nobody is taken.
    reid = CarpeId(ReidConfig(probation_frames=0))
    ids = np.array([5, 8], dtype=np.int64)
    boxes = np.array([[0.0, 0.0, 10.0, 30.0], [100.0, 0.0, 110.0, 30.0]])
    state = warm_state(None)
    for other, pending in ((0.87, 5), (0.9, None)):
        vectors = np.array([scored(0.9), [other, 0.0, np.sqrt(1.0 - other**2), 0.0]])
        np.testing.assert_allclose(reid.distances(state, vectors), [0.5311, 0.7071], atol=1e-4)
        after, outcome = reid.step(state, ids, boxes, vectors)
        assert outcome.target_id is None and after.pending_id == pending


def test_a_candidate_that_someone_else_in_view_outscores_on_the_head_is_not_adopted() -> None:
    # 5 is the statistics' pick (near mu = e2, not blacklisted); 2 is blacklisted (blocked: it still shows its
    # look) but the head scores it higher: two people look like the target, and "no target" is the answer
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.8),))
    ids, boxes, vectors = frame((2, 0.8, 100.0), (5, 0.6, 0.0))
    _, outcome = CarpeId(ReidConfig(confirm_frames=1)).step(state, ids, boxes, vectors)
    assert outcome.target_id is None
    _, outcome = CarpeId(ReidConfig(confirm_frames=1, compare_everyone=False)).step(state, ids, boxes, vectors)
    assert outcome.target_id == 5  # compared with the free tracks alone, 5 would be taken


def _adopted(reid: CarpeId, score: float = 0.9) -> ReidState:
    """Track 5 re-identified alone at `score` (confirm_frames 1): the state after its adoption frame."""
    state, outcome = reid.step(warm_state(None), *frame((5, score, 0.0)))
    assert outcome.target_id == 5 and outcome.event == "reid"
    return state


@pytest.mark.parametrize(
    ("away", "frames", "held"),
    [(51, 50, True), (50, 50, False), (500, 0, False)],  # away more than 50; exactly 50; the setting off
)
def test_after_a_long_absence_an_at_once_re_identification_is_reported_from_its_second_frame(
    away, frames, held
) -> None:
    # 5 alone at head score 0.9, (0.9, sqrt(0.19), 0, 0): d = sqrt((0.81 + (0.4359 - 1)^2) / 4) = 0.5311 < lambda_d 2,
    # and the head sure of it (alone): confirmed at once
    reid = CarpeId(ReidConfig(long_away_frames=frames))
    state = warm_state(None, away=away)
    np.testing.assert_allclose(reid.distances(state, frame((5, 0.9, 0.0))[2]), [0.5311], atol=1e-4)
    after, outcome = reid.step(state, *frame((5, 0.9, 0.0)))
    assert after.tracked_id == 5 and after.probation == reid.config.probation_frames
    if not held:
        assert (outcome.target_id, outcome.event) == (5, "reid")
        return
    assert (outcome.target_id, outcome.event, after.pending_id) == (None, "pending", None)  # adopted, unreported
    kept, outcome = reid.step(after, *frame((5, 0.9, 0.0)))  # probation's first frame keeps it: followed from here
    assert (outcome.target_id, outcome.event, kept.probation) == (5, "kept", reid.config.probation_frames - 1)
    rejected, outcome = reid.step(after, *frame((5, 0.3, 0.0)))  # or rejects it (0.3 < head_drop): never followed
    assert (outcome.target_id, outcome.event, rejected.tracked_id) == (None, "reject", None)


def test_a_re_identified_id_is_on_probation_and_nothing_is_learnt_from_it() -> None:
    reid = CarpeId(ReidConfig(confirm_frames=1, probation_frames=3))
    state = _adopted(reid)
    assert state.probation == 3
    before = state
    # two frames kept with another person beside it (2 at 0.1, far apart): reported, but neither the target model,
    # nor the head, nor the blacklist learns anything
    for left in (2, 1):
        state, outcome = reid.step(state, *frame((2, 0.1, 100.0), (5, 0.9, 0.0)))
        assert outcome.target_id == 5 and outcome.event == "kept" and state.probation == left
        assert state.updates == before.updates and state.blacklist == () and state.head is before.head
    # the third frame ends it (probation 0): this frame is learnt, and 2 is blacklisted beside it
    state, outcome = reid.step(state, *frame((2, 0.1, 100.0), (5, 0.9, 0.0)))
    assert outcome.target_id == 5 and state.probation == 0
    assert state.updates == before.updates + 1 and state.blacklisted_ids == frozenset({2})
    # sessions recorded before probation (probation_frames 0): trusted, and learnt from, at once
    old = CarpeId(ReidConfig(confirm_frames=1, probation_frames=0))
    state = _adopted(old)
    assert state.probation == 0
    state, _ = old.step(state, *frame((2, 0.1, 100.0), (5, 0.9, 0.0)))
    assert state.blacklisted_ids == frozenset({2})


def test_on_probation_an_id_someone_else_outscores_is_rejected_and_blacklisted() -> None:
    reid = CarpeId(ReidConfig(confirm_frames=1, probation_frames=10))
    state = _adopted(reid, 0.7)
    # 8 walks in at 0.95: the head ranks it 0.25 >= probation_head_band (0.2) above the adopted 5 (0.7), so the
    # evidence for 5 did not hold (with the default confirm_frames 3, 8 is not adopted in the same frame: it only
    # starts to wait, leading the rejected 5 on the head)
    ids, boxes, vectors = frame((5, 0.7, 0.0), (8, 0.95, 100.0))
    after, outcome = CarpeId(ReidConfig(probation_frames=10)).step(state, ids, boxes, vectors)
    assert outcome.target_id is None and outcome.event == "reject"
    assert after.tracked_id is None and after.probation == 0 and after.pending_id == 8
    assert after.blacklisted_ids == frozenset({5}) and after.tenure == state.tenure + 1
    np.testing.assert_allclose(after.blacklist_looks[0], scored(0.7), atol=1e-2)  # the look it showed
    # once trusted, the same frame is no rejection: the kept ID is kept (0.7 >= head_accept)
    trusted = replace(state, probation=0)
    _, outcome = reid.step(trusted, ids, boxes, vectors)
    assert outcome.target_id == 5 and outcome.event == "kept"


@pytest.mark.parametrize(
    ("rival", "band", "event"), [(0.85, 0.2, "kept"), (0.95, 0.2, "reject"), (0.75, 0.0, "reject")]
)
def test_on_probation_the_head_s_rival_must_lead_the_id_by_probation_head_band(rival, band, event) -> None:
    # 5 adopted at 0.7; 8 at 0.85 leads it by 0.15 < 0.2: no evidence against 5 (two people the head scores alike);
    # at 0.95 by 0.25: rejected; with the band 0 (sessions recorded before it) any higher score rejects
    state = _adopted(CarpeId(ReidConfig(confirm_frames=1, probation_frames=10)), 0.7)
    reid = CarpeId(ReidConfig(probation_frames=10, probation_head_band=band))
    _, outcome = reid.step(state, *frame((5, 0.7, 0.0), (8, rival, 100.0)))
    assert outcome.event == event and outcome.target_id == (5 if event == "kept" else None)


@pytest.mark.parametrize(("score", "event"), [(0.44, "reject"), (0.47, "doubt"), (0.55, "kept")])
def test_on_probation_an_id_the_head_scores_below_head_drop_is_rejected(score, event) -> None:
    # head_drop 0.45, head_accept 0.5: below 0.45 rejected; between them held in doubt (hysteresis); above, kept
    reid = CarpeId(ReidConfig(confirm_frames=1, probation_frames=10))
    state = _adopted(reid)
    after, outcome = reid.step(state, *frame((5, score, 0.0)))
    assert outcome.event == event
    assert (after.tracked_id is None) == (event == "reject")
    assert (5 in after.blacklisted_ids) == (event == "reject")


@pytest.mark.parametrize(("held", "events"), [(0, ["reject"]), (2, ["reject"]), (3, ["doubt", "reject"])])
def test_after_its_first_frames_on_probation_the_head_rejects_an_id_as_it_lets_a_kept_one_go(held, events) -> None:
    # probation_head_frames 3: in the first 3 frames of probation one frame below head_drop (0.44 < 0.45) rejects;
    # after `held` good frames (0.9) the 4th frame on is past them, and the head's low score must last
    # head_drop_frames (2) frames in a row, as for a kept ID: the first is a frame of doubt, the second rejects
    reid = CarpeId(ReidConfig(confirm_frames=1, probation_frames=10))
    state = _adopted(reid)
    for _ in range(held):
        state, outcome = reid.step(state, *frame((5, 0.9, 0.0)))
        assert outcome.event == "kept"
    seen = []
    while not seen or seen[-1] != "reject":
        state, outcome = reid.step(state, *frame((5, 0.44, 0.0)))
        seen.append(outcome.event)
        assert len(seen) <= 2
    assert seen == events and state.tracked_id is None and 5 in state.blacklisted_ids
    # 0 (sessions recorded before it): one frame below head_drop rejects for the whole probation
    old = CarpeId(ReidConfig(confirm_frames=1, probation_frames=10, probation_head_frames=0))
    state = _adopted(old)
    for _ in range(5):
        state, _ = old.step(state, *frame((5, 0.9, 0.0)))
    assert old.step(state, *frame((5, 0.44, 0.0)))[1].event == "reject"


@pytest.mark.parametrize(("rival", "event"), [(0.82, "reject"), (0.78, "kept")])
def test_on_probation_an_id_the_statistics_put_someone_else_clearly_nearer_than_is_rejected(rival, event) -> None:
    # mu = e2, unit variance: d(scored(s)) = sqrt((s^2 + (sqrt(1 - s^2) - 1)^2) / 4). The adopted 5 at 0.9:
    # d = 0.5311, so a rival must be below 0.9 * 0.5311 = 0.4780 and score >= 0.9 - 0.1 = 0.8 on the head.
    # 0.82: d = 0.4624 and 0.82 >= 0.8: the statistics prefer it and the head does not clearly disagree: rejected.
    # 0.78: d = 0.4326, nearer still, but the head scores it 0.12 below 5: it clearly disagrees, 5 is kept.
    reid = CarpeId(ReidConfig(confirm_frames=1, probation_frames=10))
    state = _adopted(reid)
    ids, boxes, vectors = frame((5, 0.9, 0.0), (8, rival, 100.0))
    np.testing.assert_allclose(reid.distances(state, vectors), [0.5311, 0.4624 if rival == 0.82 else 0.4326], atol=1e-4)
    after, outcome = CarpeId(ReidConfig(probation_frames=10)).step(state, ids, boxes, vectors)
    assert outcome.event == event and (after.tracked_id is None) == (event == "reject")
    # ratio 0 (sessions recorded before it): the statistics have no say on probation, 5 is kept either way
    off = CarpeId(ReidConfig(probation_frames=10, probation_rival_ratio=0.0))
    assert off.step(state, ids, boxes, vectors)[1].event == "kept"


def test_a_blacklisted_id_the_head_unblocks_waits_confirm_frames() -> None:
    # 2 is blacklisted and still shows its look, but both models call it the target (d 0.53 < lambda_d 2, the head
    # sure at 0.9 with nobody beside it): un-blocked. A known distractor is not confirmed at once: it waits the
    # confirm_frames (3) frames an ordinary candidate waits, where a free track as sure is taken on its first frame.
    reid = CarpeId(ReidConfig(probation_frames=0))
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    events = []
    for _ in range(3):
        state, outcome = reid.step(state, *frame((2, 0.9, 0.0)))
        events.append((outcome.target_id, outcome.event))
    assert events == [(None, "pending"), (None, "pending"), (2, "reid")]
    _, outcome = reid.step(warm_state(None), *frame((5, 0.9, 0.0)))
    assert (outcome.target_id, outcome.event) == (5, "reid")
    # unblocked_waits off (sessions recorded before it): the un-blocked distractor is taken at once
    old = CarpeId(ReidConfig(probation_frames=0, unblocked_waits=False))
    blacklisted = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    _, outcome = old.step(blacklisted, *frame((2, 0.9, 0.0)))
    assert (outcome.target_id, outcome.event) == (2, "reid")


@pytest.mark.parametrize(("hold_blocked", "adopted_at"), [(True, 4), (False, 5)])
def test_a_waiting_candidate_the_blacklist_blocks_again_keeps_its_count_while_the_head_leads(
    hold_blocked, adopted_at
) -> None:
    # 2 is blacklisted with the look scored(0.9). At 0.9 both models call it the target (d 0.53 < lambda_d 2, the
    # head sure): un-blocked, it waits. At 0.55 the head is not sure (< head_strong 0.6) and the look still matches
    # (cosine 0.86 >= 0.6): blocked again, but still the head's first choice above head_accept (0.5): a frame of
    # doubt, and its count is held. So frames 0.9, 0.55, 0.9, 0.9 confirm it on the 4th; without hold_blocked the
    # 0.55 frame starts it again from nothing and it takes a 5th.
    reid = CarpeId(ReidConfig(probation_frames=0, hold_blocked=hold_blocked))
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    counts, adopted = [], None
    for number, score in enumerate([0.9, 0.55, 0.9, 0.9, 0.9], start=1):
        state, outcome = reid.step(state, *frame((2, score, 0.0)))
        counts.append(state.pending_count)
        if outcome.event == "reid":
            adopted = number
            break
    assert adopted == adopted_at and state.tracked_id == 2
    assert counts == ([1, 1, 2, 0] if hold_blocked else [1, 0, 1, 2, 0])


@pytest.mark.parametrize(
    ("updates", "rival", "early", "events"),
    [
        (7, 0.3, 6, ["pending", "pending", "reid"]),  # both cues agree: taken after confirm_frames, never at once
        (5, 0.3, 6, ["", "", ""]),  # fewer than early_reid_updates model updates: the statistics do not speak yet
        (7, 0.45, 6, ["", "", ""]),  # the head leads by 0.10 only (< head_agree_margin 0.15)
        (7, 0.3, 0, ["", "", ""]),  # 0 (sessions recorded before it): nobody before the warm-up but by a sure head
    ],
)
def test_before_the_warm_up_the_statistics_candidate_the_head_also_leads_is_taken(
    updates, rival, early, events
) -> None:
    # 7 of the 10 warm-up updates. 5 at 0.55 on the head (not sure: < head_strong 0.6) is below lambda_d 2
    # (d = sqrt((0.3025 + (0.8352 - 1)^2) / 4) = 0.2871) and the statistics' nearest; 8 lies off the model (unit
    # (s, 0, sqrt(1 - s^2), 0): d = sqrt((s^2 + 1 + 1 - s^2) / 4) = 0.7071 whatever its score s)
    reid = CarpeId(ReidConfig(early_reid_updates=early))
    state = warm_state(None, updates=updates)
    ids = np.array([5, 8], dtype=np.int64)
    boxes = np.array([[0.0, 0.0, 10.0, 30.0], [100.0, 0.0, 110.0, 30.0]])
    vectors = np.array([scored(0.55), [rival, 0.0, np.sqrt(1.0 - rival**2), 0.0]])
    np.testing.assert_allclose(reid.distances(state, vectors), [0.2871, 0.7071], atol=1e-4)
    seen = []
    for _ in range(3):
        state, outcome = reid.step(state, ids, boxes, vectors)
        seen.append(outcome.event)
    assert seen == events
    assert state.tracked_id == (5 if events[-1] == "reid" else None)


def test_before_the_warm_up_and_the_head_the_statistics_take_a_clear_winner() -> None:
    # 2 model updates (warm-up: 10) and the head not fitted: no say. d(scored(s)) as above: 0.6 -> 0.3162,
    # 0.8 -> 0.4472, 0.9 -> 0.5311. 5 at 0.6 against 8 at 0.9: 0.3162 <= 0.7 * 0.5311 = 0.3718, a clear winner,
    # taken after confirm_frames (3) frames and put on probation.
    cold = replace(warm_state(None), updates=2, head=C.EMPTY_HEAD)
    reid = CarpeId(ReidConfig())
    state, events = cold, []
    for _ in range(3):
        state, outcome = reid.step(state, *frame((5, 0.6, 0.0), (8, 0.9, 100.0)))
        events.append((outcome.target_id, outcome.event))
    assert events == [(None, "pending"), (None, "pending"), (5, "reid")] and state.probation == 10
    # 5 at 0.8: 0.4472 > 0.3718, no clear winner; alone in view, no contest: nobody, however long
    for people in (((5, 0.8, 0.0), (8, 0.9, 100.0)), ((5, 0.6, 0.0),)):
        state = cold
        for _ in range(5):
            state, outcome = reid.step(state, *frame(*people))
            assert outcome.target_id is None and state.pending_id is None
    # a blacklisted track is never the cold choice; and cold_reid off (sessions recorded before it): nobody
    blocked = replace(cold, blacklist=((5, 0),), blacklist_looks=(scored(0.6),))
    assert reid.step(blocked, *frame((5, 0.6, 0.0), (8, 0.9, 100.0)))[0].pending_id is None
    off = CarpeId(ReidConfig(cold_reid=False))
    assert off.step(cold, *frame((5, 0.6, 0.0), (8, 0.9, 100.0)))[0].pending_id is None


def test_everyone_is_embedded_while_an_id_is_on_probation() -> None:
    reid = CarpeId(ReidConfig(embed_others_every=5))
    state = warm_state(5, blacklist=((2, 0),), blacklist_looks=(scored(0.9),))
    ids = np.array([2, 5, 7], dtype=np.int64)
    assert reid.needs(state, ids, 1).tolist() == [False, True, False]  # kept and trusted: the others 1 frame in 5
    assert reid.needs(replace(state, probation=4), ids, 1).tolist() == [True, True, True]


def test_a_blacklisted_id_out_of_view_too_long_is_forgotten() -> None:
    # 2 and 3 blacklisted; the target 1 is kept. 2 stays in view, 3 has left (the tracker dropped it for good)
    reid = CarpeId(ReidConfig(blacklist_forget_frames=3, embed_others_every=0))
    looks = (scored(0.1), scored(0.2))
    state = warm_state(1, blacklist=((2, 0), (3, 0)), blacklist_looks=looks)  # made before the counts: 0 each
    unseen = []
    for _ in range(4):
        state, outcome = reid.step(state, *frame((1, 0.9, 0.0), (2, 0.1, 100.0)))
        assert outcome.target_id == 1
        unseen.append(dict(zip([t for t, _ in state.blacklist], state.blacklist_unseen, strict=True)))
    # 3 is counted 1, 2, 3 frames unseen, and forgotten on the frame it passes 3; 2, in view, stays at 0
    assert unseen == [{2: 0, 3: 1}, {2: 0, 3: 2}, {2: 0, 3: 3}, {2: 0}]
    assert state.blacklisted_ids == frozenset({2}) and len(state.blacklist_looks) == 1
    # 0 = never (sessions recorded before it): nothing is counted or forgotten
    never = CarpeId(ReidConfig(blacklist_forget_frames=0, embed_others_every=0))
    state = warm_state(1, blacklist=((2, 0), (3, 0)), blacklist_looks=looks)
    for _ in range(10):
        state, _ = never.step(state, *frame((1, 0.9, 0.0)))
    assert state.blacklisted_ids == frozenset({2, 3}) and state.to_dict()["blacklist_unseen"] == [0, 0]


def test_the_frames_unseen_travel_with_the_state() -> None:
    state = warm_state(
        1, blacklist=((2, 0), (3, 1)), blacklist_looks=(scored(0.1), scored(0.2)), blacklist_unseen=(0, 7)
    )
    back = ReidState.from_dict(state.to_dict())
    assert back.blacklist_unseen == (0, 7) and back == state
    values = state.to_dict()
    del values["blacklist_unseen"]  # a snapshot written before the counts existed
    assert C._entries(ReidState.from_dict(values))[3][2] == 0


# Two looks the head scores 0.1, for the crowd beside a kept ID. At sigma 0.1 around mu = e2,
# d(x) = sqrt(sum(((x - e2) / 0.1)^2) / 4): FAR (0.1, 0, sqrt(0.99), 0) -> sqrt(50) = 7.0711,
# NEAR (0.1, sqrt(0.99), 0, 0) -> sqrt((1 + 0.0501^2) / 4) = 0.5006.
FAR = np.array([0.1, 0.0, np.sqrt(0.99), 0.0])
NEAR = np.array([0.1, np.sqrt(0.99), 0.0, 0.0])


def _crowd_frame(score: float, others: int, nearer: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track 1 at head score `score`, far from the model (below), beside `others` FAR tracks 2, 3, ... (the first
    of them NEAR when `nearer`), boxes 100 px apart."""
    crowd = [NEAR if nearer and i == 0 else FAR for i in range(others)]
    vectors = np.array([[score, np.sqrt(1.0 - score**2), 0.0, 0.0], *crowd])
    boxes = np.array([[100.0 * i, 0.0, 100.0 * i + 10.0, 30.0] for i in range(others + 1)])
    return np.arange(1, others + 2, dtype=np.int64), boxes, vectors


@pytest.mark.parametrize(
    ("score", "others", "nearer", "vouch", "kept"),
    [
        (0.8, 4, False, 4, True),  # the head sure (0.8, 0.7 over everyone) and nearer than each of 4 others
        (0.8, 3, False, 4, False),  # 3 others: too few for being the nearest to say much
        (0.8, 4, True, 4, False),  # one of the 4 nearer the model
        (0.55, 4, False, 4, False),  # the head not sure: 0.55 < head_strong 0.6
        (0.8, 4, False, 0, False),  # off (sessions recorded before it)
    ],
)
def test_the_drop_gate_does_not_strike_a_kept_id_that_is_everybodys_best(score, others, nearer, vouch, kept) -> None:
    # The kept ID 1 at (s, sqrt(1 - s^2), 0, 0): d = sqrt(((10 s)^2 + (10 (sqrt(1 - s^2) - 1))^2) / 4): 0.8 -> 4.4721,
    # 0.55 -> 2.8708, both above the drop gate 1.2 * lambda_d = 2.4. Two strikes so far (drop_frames 3): a third
    # drops it, a frame that vouches for it clears them.
    reid = CarpeId(ReidConfig(vouch_others=vouch))
    state = warm_state(1, var=np.full(4, 0.01), strikes=2)
    ids, boxes, vectors = _crowd_frame(score, others, nearer)
    want = [4.4721 if score == 0.8 else 2.8708] + [0.5006 if nearer and i == 0 else 7.0711 for i in range(others)]
    np.testing.assert_allclose(reid.distances(state, vectors), want, atol=1e-4)
    after, outcome = reid.step(state, ids, boxes, vectors)
    if kept:
        assert (outcome.target_id, outcome.event, after.strikes) == (1, "kept", 0)
    else:
        assert outcome.target_id is None and after.tracked_id is None  # let go by the drop gate


def test_an_id_the_drop_gate_let_go_is_taken_back_by_the_head_alone_only_on_a_frame_that_vouches_for_it() -> None:
    # 1 at 0.8 is 4.4721 from the model (drop gate 2.4, and above the clear-winner gate 2 * lambda_d = 4): only the
    # head can re-identify it, sure of it (0.8, 0.7 over everyone). Three others are too few to vouch for it.
    reid = CarpeId(ReidConfig())
    state = warm_state(1, var=np.full(4, 0.01), strikes=2)
    after, outcome = reid.step(state, *_crowd_frame(0.8, 3))
    assert (outcome.target_id, outcome.event, after.gated, after.pending_id) == (None, "drop", (1,), None)
    # without the memory the head takes it back at once: it starts to wait again (three frames, then reported)
    old = CarpeId(ReidConfig(gate_memory=False))
    _, outcome = old.step(state, *_crowd_frame(0.8, 3))
    assert outcome.event == "pending"
    # remembered: still not taken with three others; with four, the frame vouches for it and it may wait again
    later, outcome = reid.step(after, *_crowd_frame(0.8, 3))
    assert outcome.event == "" and later.pending_id is None
    later, outcome = reid.step(after, *_crowd_frame(0.8, 4))
    assert outcome.event == "pending" and later.pending_id == 1 and later.gated == (1,)


def test_the_drop_gate_remembers_only_the_last_ids_it_let_go() -> None:
    reid = CarpeId(ReidConfig())
    state = warm_state(1, var=np.full(4, 0.01), strikes=2, gated=tuple(range(100, 100 + C.GATE_MEMORY)))
    after, _ = reid.step(state, *_crowd_frame(0.8, 3))
    assert after.gated == (*range(101, 100 + C.GATE_MEMORY), 1)  # the oldest forgotten, the newest last
    assert len(after.gated) == C.GATE_MEMORY


@pytest.mark.parametrize(("probation", "remembered"), [(5, (7, 1)), (0, (7,))])
def test_the_drop_gate_remembers_apart_the_ids_it_let_go_on_probation(probation, remembered) -> None:
    # 1, the kept ID, is let go by the drop gate (a third strike, as above); on probation it joins probation_gated,
    # trusted it leaves it (it was there from an earlier probation); 7, let go on probation before, stays
    reid = CarpeId(ReidConfig())
    state = warm_state(1, var=np.full(4, 0.01), strikes=2, probation=probation, gated=(7, 1), probation_gated=(1, 7))
    after, outcome = reid.step(state, *_crowd_frame(0.8, 3))
    assert (outcome.event, after.gated, after.probation_gated) == ("drop", (7, 1), remembered)
    back = ReidState.from_dict(after.to_dict())
    assert back.probation_gated == remembered and back == after


# 1 at head score 0.6, (0.6, 0.8, 0, 0): d = 5 |x - e2| = 5 sqrt(0.36 + 0.04) = 3.1623, above lambda_d = 2 and below
# the clear-winner gate 2 * lambda_d = 4, and 0.447 of the others' 7.0711 (the ratio 0.7): the statistics' clear
# winner, and the head sure of it (0.6, 0.5 over everyone), so adopted at once unless a rule says no.
@pytest.mark.parametrize(
    ("gated", "on_probation", "n_d", "others", "setting", "adopted"),
    [
        ((1,), (1,), 100, 3, True, False),  # let go on probation, lambda_d on its full memory: not taken back
        ((1,), (1,), 100, 3, False, True),  # the setting off (sessions recorded before it)
        ((1,), (1,), 99, 3, True, True),  # lambda_d from fewer distances than n_max: a young model's target is there
        ((1,), (), 100, 3, True, True),  # let go when trusted
        ((1,), (1,), 100, 4, True, True),  # four others, all farther, and the head sure: the frame vouches for it
    ],
)
def test_an_id_the_drop_gate_let_go_on_probation_is_no_clear_winner(
    gated, on_probation, n_d, others, setting, adopted
) -> None:
    reid = CarpeId(ReidConfig(probation_gate_memory=setting))
    state = warm_state(None, var=np.full(4, 0.01), n_d=n_d, gated=gated, probation_gated=on_probation)
    ids, boxes, vectors = _crowd_frame(0.6, others)
    np.testing.assert_allclose(reid.distances(state, vectors), [3.1623] + [7.0711] * others, atol=1e-4)
    after, outcome = reid.step(state, ids, boxes, vectors)
    if adopted:
        assert (outcome.target_id, outcome.event, after.probation) == (1, "reid", reid.config.probation_frames)
    else:
        assert (outcome.target_id, outcome.event, after.pending_id) == (None, "", None)


def test_everyone_is_embedded_while_the_drop_gate_counts_against_the_kept_id() -> None:
    reid = CarpeId(ReidConfig())  # embed_others_every 5: others on frames where id + frame is a multiple of 5
    ids = np.array([1, 2, 3, 4])
    assert list(reid.needs(warm_state(1), ids, frame_index=1)) == [True, False, False, True]
    assert list(reid.needs(warm_state(1, strikes=1), ids, frame_index=1)) == [True] * 4
    off = CarpeId(ReidConfig(vouch_others=0))
    assert list(off.needs(warm_state(1, strikes=1), ids, frame_index=1)) == [True, False, False, True]


@pytest.mark.parametrize(("updates", "warm_gate", "learnt"), [(3, True, True), (50, True, False), (3, False, False)])
def test_the_update_gate_is_armed_after_the_warm_up(updates, warm_gate, learnt) -> None:
    # The kept ID 1 alone at head score 0.8: d = 4.4721 (sigma 0.1, as above), three times the update gate
    # 1.5 * lambda_d = 3. The head is silent (not fitted), so nothing else keeps the update from happening.
    # Within the warm-up (10 updates) a lambda_d from a few distances is too tight to refuse learning on.
    # (compact_embeddings off: the distance as worked out by hand, not of the int8-rounded vector)
    reid = CarpeId(ReidConfig(update_gate_warm=warm_gate, compact_embeddings=False))
    state = replace(warm_state(1, var=np.full(4, 0.01), updates=updates), head=C.EMPTY_HEAD)
    after, outcome = reid.step(state, *_crowd_frame(0.8, 0))
    assert outcome.target_id == 1 and outcome.distance == pytest.approx(4.4721, abs=1e-4)
    assert after.updates == updates + (1 if learnt else 0)


# A leader above lambda_d at sigma 0.1 around mu = e2 (d(x) = sqrt(sum(((x - e2) / 0.1)^2) / 4)): LEADER =
# (0.7, sqrt(0.51), 0, 0), the head's 0.7, d = sqrt((7^2 + 2.8586^2) / 4) = sqrt(57.1714 / 4) = 3.7806: above
# lambda_d 2, below clear_winner_gate * lambda_d = 4; beside FAR (d 7.0711, the head's 0.1): nearer than
# 0.9 * 7.0711 and 0.6 ahead on the head.
LEADER = np.array([0.7, np.sqrt(0.51), 0.0, 0.0])


def _leader_frame(rival: float = 0.1) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Track 5 at LEADER beside track 2 at FAR, whose head score is `rival` (its first coordinate)."""
    far = np.array([rival, 0.0, np.sqrt(1.0 - rival**2), 0.0])
    return np.array([2, 5], dtype=np.int64), np.array([[100.0, 0, 110, 30], [0.0, 0, 10, 30]]), np.stack([far, LEADER])


def test_a_track_leading_both_models_for_leader_frames_frames_is_adopted_blacklisted_and_above_lambda() -> None:
    reid = CarpeId(ReidConfig(compact_embeddings=False))
    # 5 is blacklisted with the look it shows (blocked: cosine 1 >= blacklist_min_cos) and above lambda_d, so
    # the head cannot un-block it: no other rule may take it
    state = warm_state(None, var=np.full(4, 0.01), blacklist=((5, 0),), blacklist_looks=(LEADER,))
    view = reid._view(state, *_leader_frame())
    assert view.dists.tolist() == pytest.approx([7.0711, 3.7806], abs=1e-4) and reid._leader(state, view) == 5
    counts = []
    for _ in range(9):
        state, outcome = reid.step(state, *_leader_frame())
        assert outcome.target_id is None
        counts.append(state.leader_count)
    assert counts == list(range(1, 10)) and state.leader_id == 5
    state, outcome = reid.step(state, *_leader_frame())
    assert (outcome.target_id, outcome.source, outcome.event) == (5, "reid", "reid")
    assert state.tracked_id == 5 and state.probation == 10 and state.blacklisted_ids == frozenset()
    assert (state.leader_id, state.leader_count) == (None, 0)
    # off (sessions recorded before it): never
    old = CarpeId(ReidConfig(compact_embeddings=False, leader_frames=0))
    state = warm_state(None, var=np.full(4, 0.01), blacklist=((5, 0),), blacklist_looks=(LEADER,))
    for _ in range(12):
        state, outcome = old.step(state, *_leader_frame())
        assert outcome.target_id is None and state.leader_count == 0


@pytest.mark.parametrize(("rival", "leads"), [(0.45, True), (0.55, False)])
def test_the_leader_must_lead_the_head_by_leader_margin(rival, leads) -> None:
    # 0.7 - 0.45 = 0.25 >= 0.2; 0.7 - 0.55 = 0.15 < 0.2: the count starts again
    reid = CarpeId(ReidConfig(compact_embeddings=False))
    state = warm_state(None, var=np.full(4, 0.01), leader_id=5, leader_count=4)
    view = reid._view(state, *_leader_frame(rival))
    state, adopted = reid._count_leader(state, view)
    assert adopted is None and (state.leader_id, state.leader_count) == ((5, 5) if leads else (None, 0))


def test_a_leader_another_enrolled_face_is_on_is_none_and_the_count_ends_when_the_target_is_back() -> None:
    reid = CarpeId(ReidConfig(compact_embeddings=False))
    state = warm_state(None, var=np.full(4, 0.01), leader_id=5, leader_count=9)
    view = reid._view(state, *_leader_frame())
    assert reid._count_leader(state, view, faced=(5,)) == (replace(state, leader_id=None, leader_count=0), None)
    kept = replace(state, tracked_id=5)  # the target back under its ID (one drop-gate strike): the count ends
    after, outcome = reid.step(kept, *_leader_frame())
    assert (outcome.target_id, outcome.event, after.strikes) == (5, "kept", 1)
    assert (after.leader_id, after.leader_count) == (None, 0)


def test_an_id_rejected_on_probation_stays_blocked_to_the_head() -> None:
    # as in test_a_blacklisted_id_the_head_unblocks_waits_confirm_frames, but 2 was rejected on probation: the
    # head's sure frames (d 0.53 < lambda_d, 0.9 alone) do not un-block it; alone in view, it leads nobody either
    reid = CarpeId(ReidConfig(probation_frames=0))
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),), rejected=(2,))
    for _ in range(12):
        state, outcome = reid.step(state, *frame((2, 0.9, 0.0)))
        assert outcome.target_id is None and outcome.event != "pending"
    old = CarpeId(ReidConfig(probation_frames=0, rejected_stay_blocked=False))
    state = warm_state(None, blacklist=((2, 0),), blacklist_looks=(scored(0.9),), rejected=(2,))
    assert old.step(state, *frame((2, 0.9, 0.0)))[1].event == "pending"  # un-blocked: it waits confirm_frames


def test_a_rejection_is_remembered_while_the_id_is_on_the_blacklist() -> None:
    reid = CarpeId(ReidConfig(probation_frames=10))
    state = _adopted(CarpeId(ReidConfig(confirm_frames=1, probation_frames=10)), 0.7)
    after, outcome = reid.step(state, *frame((5, 0.7, 0.0), (8, 0.95, 100.0)))  # 8 outscores 5 on probation
    assert outcome.event == "reject" and after.rejected == (5,) and after.blacklisted_ids == frozenset({5})
    assert CarpeId._unblacklist(after, 5).rejected == ()  # off the blacklist (a face, the leader): forgotten
    assert ReidState.from_dict(after.to_dict()) == after and ReidState.from_dict(after.to_dict()).rejected == (5,)
    old = CarpeId(ReidConfig(probation_frames=10, rejected_stay_blocked=False))
    assert old.step(state, *frame((5, 0.7, 0.0), (8, 0.95, 100.0)))[0].rejected == ()


def _watched(reid: CarpeId, frames: int, score: float = 0.3) -> ReidState:
    """Track 5 alone at `score` for `frames` frames while the target is missing (d 0.0239 < lambda_d, but the
    head below head_accept: nobody is taken)."""
    state = warm_state(None)
    for _ in range(frames):
        state, outcome = reid.step(state, *frame((5, score, 0.0)))
        assert outcome.target_id is None and outcome.event == ""
    return state


def test_a_track_the_head_has_scored_low_for_known_other_frames_untouched_is_not_re_identified() -> None:
    reid = CarpeId(ReidConfig(known_other_frames=30))
    state = _watched(reid, 29)
    assert (state.record_ids, state.record_frames) == ((5,), (29,))
    assert reid._known_others(state) == frozenset()
    state = _watched(reid, 30)
    assert (state.record_ids, state.record_frames) == ((5,), (30,)) and reid._known_others(state) == {5}
    # at 0.9 alone (d 0.5311 < lambda_d, the head sure) 5 would be adopted at once; known, it is passed over, and
    # its count stays at the limit whatever the head says now
    for _ in range(12):
        state, outcome = reid.step(state, *frame((5, 0.9, 0.0)))
        assert outcome.target_id is None and outcome.event == "" and state.record_frames == (30,)
    # one frame short of the limit, or with the setting off (sessions recorded before it): adopted at once
    for short in (CarpeId(ReidConfig(known_other_frames=30)), CarpeId(ReidConfig(known_other_frames=0))):
        watched = _watched(short, 29)
        after, outcome = short.step(watched, *frame((5, 0.9, 0.0)))
        assert (outcome.target_id, outcome.event) == (5, "reid")
    assert _watched(CarpeId(ReidConfig(known_other_frames=0)), 30).record_ids == ()


def test_a_track_s_record_ends_when_its_box_touches_another_or_it_leaves_the_view_or_the_head_accepts_it() -> None:
    reid = CarpeId(ReidConfig(known_other_frames=30))
    known = _watched(reid, 30)
    # 8's box (x 9.5-19.5) overlaps 5's (0-10) by 0.5 x 30: the tracker could swap them, both records end
    touched, _ = reid.step(known, *frame((5, 0.3, 0.0), (8, 0.1, 9.5)))
    assert touched.record_ids == ()
    # 8 just beside it (x 10-20, no area in common): 5 stays known, 8 begins a record
    beside, _ = reid.step(known, *frame((5, 0.3, 0.0), (8, 0.1, 10.0)))
    assert (beside.record_ids, beside.record_frames) == ((5, 8), (30, 1))
    # a frame out of view (or not embedded): the ID may come back on someone else
    gone, _ = reid.step(known, *frame((8, 0.1, 100.0)))
    assert (gone.record_ids, gone.record_frames) == ((8,), (1,))
    # before the limit, a frame the head scores >= head_accept starts the count again (no entry)
    young = _watched(reid, 20)
    accepted, outcome = reid.step(young, *frame((2, 0.1, 100.0), (5, 0.5, 0.0)))
    assert accepted.record_ids == (2,) and outcome.target_id is None
    # the kept ID keeps no record, followed (0.6) or held in doubt (0.3 < head_accept), and a new pick forgets all
    assert CarpeId.select(known, 5).record_ids == ()
    for score, followed in ((0.6, 5), (0.3, None)):
        kept = replace(known, tracked_id=5, record_ids=(), record_frames=())
        kept, outcome = reid.step(kept, *frame((5, score, 0.0)))
        assert outcome.target_id == followed and kept.record_ids == ()


def test_the_leader_may_adopt_a_track_known_to_be_someone_else() -> None:
    # as test_a_track_leading_both_models_for_leader_frames_frames_is_adopted_blacklisted_and_above_lambda, with 5
    # known to be someone else instead of blacklisted: only the leader takes it, on its 10th frame
    reid = CarpeId(ReidConfig(compact_embeddings=False, known_other_frames=30))
    state = warm_state(None, var=np.full(4, 0.01), record_ids=(5,), record_frames=(30,))
    for count in range(1, 10):
        state, outcome = reid.step(state, *_leader_frame())
        assert outcome.target_id is None and state.leader_count == count and reid._known_others(state) == {5}
    state, outcome = reid.step(state, *_leader_frame())
    assert (outcome.target_id, outcome.event, state.probation) == (5, "reid", 10)
    assert ReidState.from_dict(state.to_dict()) == state


def test_head_switch_lets_the_kept_id_go_when_it_is_in_doubt_and_both_models_call_another_the_target() -> None:
    state = warm_state(1)
    # the kept ID 1 at 0.48 (below head_accept 0.5, above head_drop 0.45: in doubt, no drop strike); 2 at 0.95:
    # the head is sure of it (>= head_strong 0.6, 0.47 >= head_margin 0.3 over 1), and it is below lambda_d
    ids, boxes, vectors = frame((1, 0.48, 0.0), (2, 0.95, 100.0))
    reid = CarpeId(ReidConfig(compact_embeddings=False))
    assert reid.distances(state, vectors)[1] < state.lambda_d
    after, outcome = reid.step(state, ids, boxes, vectors)
    # let go at once (the tracker handed the ID over as the target walked on), and 2 is the candidate that waits
    assert (after.tracked_id, outcome.target_id, outcome.event) == (None, None, "pending")
    assert (after.pending_id, after.pending_count) == (2, 1)
    # without the switch test the ID is held in doubt (not reported) and nobody else is taken meanwhile
    held, outcome = CarpeId(ReidConfig(compact_embeddings=False, head_switch=False)).step(state, ids, boxes, vectors)
    assert (held.tracked_id, held.doubt, outcome.target_id, outcome.event) == (1, 1, None, "doubt")
    # no sure rival (2 at 0.7: 0.22 over 1, < head_margin): held in doubt, switch test or not
    held, outcome = reid.step(state, *frame((1, 0.48, 0.0), (2, 0.7, 100.0)))
    assert (held.tracked_id, outcome.event) == (1, "doubt")


def test_head_hold_keeps_a_waiting_candidate_s_count_through_a_frame_it_is_not_sure_enough() -> None:
    # the target is missing; 5 has won one frame (pending 5, count 1). This frame it scores 0.55: still the head's
    # first and >= head_accept, but not sure (< head_strong 0.6), and far from the statistical model (sigma^2 0.004:
    # above clear_winner_gate * lambda_d, no clear winner either), as is 6 (its look along e3, away from mu = e2),
    # so nobody is proposed
    state = warm_state(None, var=np.full(4, 0.004), pending_id=5, pending_count=1)

    def people(other_score: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        ids, boxes, vectors = frame((5, 0.55, 0.0), (6, other_score, 100.0))
        vectors[1] = [other_score, 0.0, np.sqrt(1.0 - other_score**2), 0.0]
        return ids, boxes, vectors

    reid = CarpeId(ReidConfig(compact_embeddings=False))
    assert all(reid.distances(state, people(0.2)[2]) > reid.config.clear_winner_gate * state.lambda_d)
    kept, outcome = reid.step(state, *people(0.2))
    assert (kept.pending_id, kept.pending_count, outcome.target_id) == (5, 1, None)  # a frame of doubt: held
    reset, _ = CarpeId(ReidConfig(compact_embeddings=False, head_hold=False)).step(state, *people(0.2))
    assert (reset.pending_id, reset.pending_count) == (None, 0)
    # 5 no longer the head's first (6 at 0.6, itself not sure: 0.05 over 5): the count starts again, held or not
    rival, _ = reid.step(state, *people(0.6))
    assert (rival.pending_id, rival.pending_count) == (None, 0)


@pytest.mark.parametrize(
    ("source", "distance", "gate", "trusted"),
    [
        ("mot", 1.9, 1.0, True),  # within blacklist_gate * lambda_d (2.0)
        ("mot", 2.1, 1.0, False),  # the kept ID farther than lambda_d: maybe a tracker swap, nobody blacklisted
        ("mot", 2.1, 1.1, True),  # 2.1 <= 1.1 * 2.0
        ("mot", 9.0, 0.0, True),  # 0: the paper, whenever the target keeps its MOT ID
        ("reid", 0.1, 1.0, False),  # a frame adopted by re-identification never blacklists
        ("face", 9.0, 1.0, True),  # the face is sure
    ],
)
def test_blacklist_gate_blacklists_others_only_while_the_kept_id_is_near_the_model(
    source, distance, gate, trusted
) -> None:
    assert CarpeId(ReidConfig(blacklist_gate=gate))._trusted(source, distance, 2.0) is trusted


def test_blacklist_gate_in_a_step_a_far_kept_id_blacklists_nobody() -> None:
    # sigma^2 0.05: the kept ID 1 (score 0.9, the head sure of it) lies at 2.38, above lambda_d 2.0 but within the
    # drop gate (1.2 * 2.0): followed, and this frame is no evidence that the others are distractors
    state = warm_state(1, var=np.full(4, 0.05))
    ids, boxes, vectors = frame((1, 0.9, 0.0), (2, 0.1, 100.0))
    reid = CarpeId(ReidConfig(compact_embeddings=False))
    own = reid.distances(state, vectors)[0]
    assert state.lambda_d < own < reid.config.drop_gate * state.lambda_d
    after, outcome = reid.step(state, ids, boxes, vectors)
    assert outcome.target_id == 1 and after.blacklisted_ids == frozenset()
    paper, outcome = CarpeId(ReidConfig(compact_embeddings=False, blacklist_gate=0.0)).step(state, ids, boxes, vectors)
    assert outcome.target_id == 1 and paper.blacklisted_ids == frozenset({2})
