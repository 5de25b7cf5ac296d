"""Behaviour of the CARPE-ID re-identifier on synthetic appearance vectors."""

import numpy as np
import pytest

from carpe.config import ReidConfig, paper_reid
from carpe.reid.carpe_id import CarpeId, FaceEvidence, ReidState

DIM = 32


def person(seed: int) -> np.ndarray:
    vector = np.random.default_rng(seed).normal(size=DIM)
    return vector / np.linalg.norm(vector)


def noisy(base: np.ndarray, rng: np.random.Generator, scale: float = 0.02) -> np.ndarray:
    return base + rng.normal(scale=scale, size=base.shape)


def box(x: float) -> list[float]:
    return [x, 0.0, x + 10.0, 30.0]


def run(reid, state, frames):
    """frames: list of [(track_id, vector, x)]; returns final state and outcomes."""
    outcomes = []
    for people in frames:
        ids = np.array([p[0] for p in people], dtype=np.int64)
        vectors = np.array([p[1] for p in people]).reshape(len(people), DIM)
        boxes = np.array([box(p[2]) for p in people]).reshape(len(people), 4)
        state, outcome = reid.step(state, ids, boxes, vectors)
        outcomes.append(outcome)
    return state, outcomes


@pytest.fixture
def warm():
    """30 frames of target 1 beside distractor 2 (so 2 is blacklisted)."""
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10))
    rng = np.random.default_rng(1)
    target, distractor = person(10), person(20)
    state = CarpeId.select(ReidState(), 1)
    state, outcomes = run(
        reid, state, [[(1, noisy(target, rng), 0), (2, noisy(distractor, rng), 100)] for _ in range(30)]
    )
    assert all(o.target_id == 1 and o.source == "mot" for o in outcomes)
    return reid, state, rng, target, distractor


def test_id_jump_of_the_target_is_recovered(warm):
    reid, state, rng, target, distractor = warm
    # The tracker loses the target and gives it a new ID 3; distractor 2 stays.
    state, outcomes = run(
        reid, state, [[(2, noisy(distractor, rng), 100), (3, noisy(target, rng), 5)] for _ in range(5)]
    )
    assert outcomes[0].source == "reid" and outcomes[0].target_id == 3
    assert outcomes[0].distance < outcomes[0].threshold
    assert all(o.target_id == 3 and o.source == "mot" for o in outcomes[1:])
    assert state.tracked_id == 3


def test_a_blacklisted_id_is_never_adopted(warm):
    reid, state, rng, target, _ = warm
    assert 2 in state.blacklisted_ids
    # Only the blacklisted ID is in view, and it now looks exactly like the target model.
    state, outcomes = run(reid, state, [[(2, state.mu.copy(), 100)] for _ in range(10)])
    assert all(o.target_id is None and o.source == "none" for o in outcomes)
    assert outcomes[0].candidates[0].blacklisted and outcomes[0].candidates[0].distance == pytest.approx(0.0)


def test_nothing_is_adopted_above_lambda(warm):
    reid, state, rng, _, _ = warm
    stranger = person(30)
    state, outcomes = run(reid, state, [[(4, noisy(stranger, rng), 50)] for _ in range(10)])
    assert all(o.target_id is None for o in outcomes)
    assert all(o.candidates[0].distance > o.threshold for o in outcomes)


def test_no_reidentification_before_warmup():
    reid = CarpeId(paper_reid(warmup_updates=10))
    rng = np.random.default_rng(2)
    target = person(10)
    state = CarpeId.select(ReidState(), 1)
    state, _ = run(reid, state, [[(1, noisy(target, rng), 0)] for _ in range(5)])
    state, outcomes = run(reid, state, [[(3, noisy(target, rng), 0)]])
    assert outcomes[0].target_id is None  # only 5 updates < warmup_updates


def test_mot_only_never_reidentifies(warm):
    _, state, rng, target, distractor = warm
    mot_only = CarpeId(ReidConfig(enabled=False))  # defaults otherwise: no re-identification at all
    state, outcomes = run(
        mot_only, state, [[(2, noisy(distractor, rng), 100), (3, noisy(target, rng), 5)] for _ in range(5)]
    )
    assert all(o.target_id is None for o in outcomes)


def test_confirm_frames_delays_adoption(warm):
    _, state, rng, target, distractor = warm
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10, confirm_frames=3))
    state, outcomes = run(
        reid, state, [[(2, noisy(distractor, rng), 100), (3, noisy(target, rng), 5)] for _ in range(4)]
    )
    assert [o.event for o in outcomes] == ["pending", "pending", "reid", "kept"]
    assert outcomes[2].target_id == 3


def test_drop_gate_releases_a_wrong_identity(warm):
    """The tracker hands the target's ID to a stranger: with drop_gate the ID is dropped and blacklisted."""
    _, state, rng, target, _ = warm
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10, drop_gate=2.0, drop_frames=3, update_gate=2.0))
    stranger = person(40)
    state, outcomes = run(reid, state, [[(1, noisy(stranger, rng), 0)] for _ in range(4)])
    assert [o.event for o in outcomes] == ["kept", "kept", "drop", ""]
    assert outcomes[2].target_id is None and state.tracked_id is None
    # a drop does not blacklist the dropped ID; the distractor stays blacklisted
    assert state.blacklisted_ids == {2}


def test_drop_gate_waits_for_the_warm_up():
    """A lambda_d from the first few distances is no ground to drop on: before warmup_updates model updates the
    kept ID stays kept however far it is; from then on the gate is armed."""
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=5, drop_gate=1.2, drop_frames=1, update_gate=0.0))
    rng = np.random.default_rng(3)
    target, stranger = person(10), person(40)
    state = CarpeId.select(ReidState(), 1)
    state, outcomes = run(reid, state, [[(1, noisy(target, rng), 0)] for _ in range(3)])
    assert state.warm and state.updates == 3  # lambda_d exists, the warm-up is not over
    state, outcomes = run(reid, state, [[(1, noisy(stranger, rng), 0)]])
    assert outcomes[0].event == "kept" and outcomes[0].distance > 1.2 * outcomes[0].threshold
    state, _ = run(reid, state, [[(1, noisy(target, rng), 0)] for _ in range(20)])
    assert state.updates == 24
    state, outcomes = run(reid, state, [[(1, noisy(stranger, rng), 0)]])
    assert outcomes[0].event == "drop"


def test_without_the_update_gate_the_paper_absorbs_a_stranger(warm):
    """Why update_gate exists: the paper updates the model with whatever the kept ID shows, and one
    stranger frame inflates sigma so much that the stranger's distance falls under lambda_d in 3 frames."""
    _, state, rng, _, _ = warm
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10))
    stranger = person(40)
    state, outcomes = run(reid, state, [[(1, noisy(stranger, rng), 0)] for _ in range(4)])
    assert outcomes[0].distance > 5 * outcomes[0].threshold
    assert outcomes[-1].distance < outcomes[-1].threshold


def test_face_overrides_the_mot_id(warm):
    reid, state, rng, target, distractor = warm
    ids, boxes = np.array([1, 2]), np.array([box(0), box(100)])
    vectors = np.array([noisy(target, rng), noisy(distractor, rng)])
    state, outcome = reid.step(state, ids, boxes, vectors, FaceEvidence(target_track=2))
    assert outcome.target_id == 2 and outcome.source == "face" and outcome.event == "face-switch"
    assert 2 not in state.blacklisted_ids and 1 in state.blacklisted_ids


def test_another_enrolled_face_excludes_a_track(warm):
    reid, state, rng, target, _ = warm
    # target 1 gone; 3 looks like the target but shows someone else's enrolled face
    ids, boxes = np.array([3]), np.array([box(0)])
    state, outcome = reid.step(state, ids, boxes, np.array([noisy(target, rng)]), FaceEvidence(other_tracks=(3,)))
    assert outcome.target_id is None


def test_nan_embedding_is_a_clear_error(warm):
    reid, state, _, _, _ = warm
    with pytest.raises(ValueError, match="non-finite embedding for track"):
        reid.step(state, np.array([1]), np.array([box(0)]), np.full((1, DIM), np.nan))


def test_steps_are_deterministic():
    def once():
        reid = CarpeId(ReidConfig())
        rng = np.random.default_rng(5)
        state = CarpeId.select(ReidState(), 1)
        a, b = person(1), person(2)
        frames = [[(1, noisy(a, rng), 0), (2, noisy(b, rng), 50)] for _ in range(20)]
        frames += [[(2, noisy(b, rng), 50), (7, noisy(a, rng), 0)] for _ in range(5)]
        return run(reid, state, frames)

    (s1, o1), (s2, o2) = once(), once()
    assert s1 == s2 and o1 == o2


def test_blacklist_follows_the_look_when_the_tracker_hands_an_id_to_the_target(warm):
    """With blacklist_min_cos, a blacklisted ID that now shows the target (a tracker ID swap) is not blocked."""
    _, state, rng, target, _ = warm
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10, blacklist_min_cos=0.6))
    state, outcomes = run(reid, state, [[(2, noisy(target, rng), 100)] for _ in range(2)])
    assert outcomes[0].source == "reid" and outcomes[0].target_id == 2
    paper = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10))
    _, outcomes = run(paper, warm[1], [[(2, noisy(target, rng), 100)] for _ in range(2)])
    assert all(o.target_id is None for o in outcomes)


def test_clear_winner_above_lambda(warm):
    """clear_winner_gate adopts a candidate a little above lambda_d when everybody else is far away."""
    _, state, rng, target, distractor = warm
    lam = state.lambda_d
    reid = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10, clear_winner_gate=3.0, clear_winner_ratio=0.6))
    # eq. (1) is linear along a ray from mu: scale a direction so that the distance is exactly 2 lambda
    direction = person(50)
    near = state.mu + direction * (2 * lam / reid.distances(state, np.array([state.mu + direction]))[0])
    assert reid.distances(state, np.array([near]))[0] == pytest.approx(2 * lam)
    state_paper, out = CarpeId(paper_reid(sigma_floor=0.01, warmup_updates=10)).step(
        state, np.array([2, 5]), np.array([box(100), box(0)]), np.array([noisy(distractor, rng), near])
    )
    assert out.target_id is None  # the paper: above lambda_d, never
    state, out = reid.step(
        state, np.array([2, 5]), np.array([box(100), box(0)]), np.array([noisy(distractor, rng), near])
    )
    assert out.target_id == 5 and out.source == "reid"


# -- the learned head (carpe/reid/head.py) in the decision, with the default config ------------------------


def _follow(config: ReidConfig, frames: int, seed: int = 5):
    """`frames` frames of target 1 (person 10) beside distractor 2 (person 20), from the pick on."""
    reid, rng = CarpeId(config), np.random.default_rng(seed)
    target, distractor = person(10), person(20)
    state, outcomes = run(
        reid,
        CarpeId.select(ReidState(), 1),
        [[(1, noisy(target, rng), 0), (2, noisy(distractor, rng), 100)] for _ in range(frames)],
    )
    assert all(o.target_id == 1 for o in outcomes)
    return reid, state, rng, target, distractor


def test_the_head_catches_an_id_handed_to_a_distractor_within_two_frames():
    for head_on, most_frames in ((True, 2), (False, 3)):
        reid, state, rng, target, distractor = _follow(ReidConfig(head=head_on), 30)
        # the tracker hands ID 1 to the distractor (its own ID 2 ends)
        state, outcomes = run(reid, state, [[(1, noisy(distractor, rng), 100)] for _ in range(10)])
        drop = next(i for i, o in enumerate(outcomes) if o.event == "drop")
        assert drop < most_frames
        assert all(o.target_id is None for o in outcomes[drop:])  # not re-adopted
    assert ReidConfig().head_drop_frames == 2


def test_a_target_lost_before_the_warm_up_is_reidentified_by_the_head():
    config = ReidConfig()
    assert config.warmup_updates == 10
    reid, state, rng, target, distractor = _follow(config, 5)  # the picked track dies after 5 frames
    assert state.updates < config.warmup_updates and state.head.fitted
    back = [[(2, noisy(distractor, rng), 100), (3, noisy(target, rng), 5)] for _ in range(6)]
    _, outcomes = run(reid, state, back)
    assert [o.target_id for o in outcomes] == [None] * (config.confirm_frames - 1) + [3] * (7 - config.confirm_frames)
    # without the head, the statistics' clear winner (cold_reid: 3 is much nearer the model than 2), after
    # confirm_frames as well; without cold_reid they wait for their warm-up, which a lost target never completes
    reid, state, rng, target, distractor = _follow(ReidConfig(head=False), 5)
    _, outcomes = run(reid, state, back)
    assert [o.target_id for o in outcomes] == [None] * (config.confirm_frames - 1) + [3] * (7 - config.confirm_frames)
    reid, state, rng, target, distractor = _follow(ReidConfig(head=False, cold_reid=False), 5)
    _, outcomes = run(reid, state, back)
    assert all(o.target_id is None for o in outcomes)


def test_when_both_models_are_sure_the_target_is_confirmed_at_once():
    for sure_frames in (1, 3):
        reid, state, rng, target, distractor = _follow(ReidConfig(sure_confirm_frames=sure_frames), 30)
        _, outcomes = run(
            reid, state, [[(2, noisy(distractor, rng), 100), (3, noisy(target, rng), 5)] for _ in range(4)]
        )
        first = next(i for i, o in enumerate(outcomes) if o.target_id == 3)
        assert first == sure_frames - 1 and outcomes[first].event == "reid"


def test_the_head_vetoes_a_look_alike_it_learnt_as_a_distractor():
    # a person the statistics cannot tell from the target (below lambda_d), whom the head learnt beside it
    def lookalike_back(head_on: bool):
        reid, rng = CarpeId(ReidConfig(head=head_on)), np.random.default_rng(8)
        target = person(10)
        lookalike = target + 0.04 * person(30)
        lookalike /= np.linalg.norm(lookalike)
        state, _ = run(
            reid,
            CarpeId.select(ReidState(), 1),
            [[(1, noisy(target, rng), 0), (2, noisy(lookalike, rng), 100)] for _ in range(30)],
        )
        # the target leaves; the look-alike comes back under a new ID, which no blacklist holds
        return run(reid, state, [[(4, noisy(lookalike, rng), 60)] for _ in range(8)])[1]

    with_head, without = lookalike_back(True), lookalike_back(False)
    assert without[0].candidates[0].distance < without[0].threshold  # CARPE-ID alone takes the look-alike
    assert [o.target_id for o in without][-1] == 4
    assert all(o.target_id is None for o in with_head)


def test_a_zero_embedding_is_never_followed_and_nan_is_refused():
    reid, state, rng, target, distractor = _follow(ReidConfig(), 30)
    frames = [[(2, noisy(distractor, rng), 100), (5, np.zeros(DIM), 5)] for _ in range(6)]
    after, outcomes = run(reid, state, frames)
    assert all(o.target_id is None for o in outcomes)
    assert after.head.positives == state.head.positives  # nothing learnt from it
    with pytest.raises(ValueError, match="non-finite embedding for track"):
        run(reid, state, [[(5, np.full(DIM, np.nan), 5)]])


def test_the_head_is_part_of_the_state_and_round_trips():
    _, state, *_ = _follow(ReidConfig(), 40)
    assert state.head.fitted and state.head.pos_seen > 0  # the reservoir has been offered samples
    restored = ReidState.from_dict(state.to_dict())
    assert restored == state
    np.testing.assert_array_equal(restored.head.weights, state.head.weights)
