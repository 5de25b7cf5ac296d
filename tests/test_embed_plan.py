"""What gets embedded (reid.embed_others_every): hand-made states for the rule, real PETS runs for the contract."""

from __future__ import annotations

import numpy as np
import pytest

from carpe.config import ReidConfig, recorded_config_from_dict
from carpe.pipeline import MissingEmbeddings, _rows_of
from carpe.reid.carpe_id import CarpeId, ReidState
from carpe.runner import run_pipeline
from carpe.types import Embeddings, Tracks
from recorder.format import TOPIC_EMBEDDINGS, TOPIC_TRACKS
from recorder.session import Session
from replay.engine import Replay
from tests.conftest import PETS_TARGET, PETS_VIDEO, TUD_TARGET, TUD_VIDEO, needs_pets, record_session

IDS = np.array([2, 3, 5, 7, 10], dtype=np.int64)


def _mask(state: ReidState, frame: int, face: int | None = None, **config) -> list[int]:
    return IDS[CarpeId(ReidConfig(**config)).needs(state, IDS, frame, face)].tolist()


def test_the_kept_target_alone_and_each_other_every_n_frames() -> None:
    kept = ReidState(tracked_id=5)
    # frame 0: (id + 0) % 5 == 0 for 5 and 10; the target 5 anyway
    assert _mask(kept, 0) == [5, 10]
    # frame 3: 2 + 3 = 5 and 7 + 3 = 10 are due
    assert _mask(kept, 3) == [2, 5, 7]
    assert _mask(kept, 1) == [5]  # nobody due: 3, 4, 6, 8, 11
    # a recognised target face on another track: that track too
    assert _mask(kept, 1, face=3) == [3, 5]
    # every 1 frame: everybody, every frame
    assert _mask(kept, 1, embed_others_every=1) == IDS.tolist()


def test_everyone_while_the_target_is_missing_and_before_embed_blacklisted_the_blacklisted_every_n_frames() -> None:
    nobody = ReidState()
    assert _mask(nobody, 1) == IDS.tolist()  # nobody followed, nobody blacklisted: all are candidates
    blacklisted = ReidState(blacklist=((3, 0), (7, 0)), blacklist_looks=(np.ones(2), np.ones(2)))
    assert _mask(blacklisted, 1) == IDS.tolist()  # missing: the blacklisted too, every frame (one may be the target)
    assert _mask(blacklisted, 1, embed_blacklisted=False) == [2, 5, 10]  # older sessions: 3 + 1, 7 + 1 not due
    assert _mask(blacklisted, 3, embed_blacklisted=False) == [2, 5, 7, 10]  # 7 + 3 is due
    lost = ReidState(tracked_id=4, blacklist=((3, 0),), blacklist_looks=(np.ones(2),))
    assert _mask(lost, 1, embed_blacklisted=False) == [2, 5, 7, 10]  # the kept ID is not in view
    assert _mask(lost, 1) == IDS.tolist()
    waiting = ReidState(tracked_id=5, pending_id=3, pending_count=1, blacklist=((3, 0),), blacklist_looks=(np.ones(2),))
    assert _mask(waiting, 1) == IDS.tolist()  # a candidate waits: re-identification is under way; 3 is it
    assert _mask(ReidState(tracked_id=5), 1, embed_others_every=0) == IDS.tolist()  # the paper


def test_mot_only_needs_the_kept_track_alone() -> None:
    assert _mask(ReidState(tracked_id=5), 0, enabled=False) == [5]
    assert _mask(ReidState(tracked_id=4), 0, enabled=False) == []  # lost for good: it never re-identifies
    assert _mask(ReidState(), 0, face=7, enabled=False) == [7]


def test_a_negative_rate_is_refused() -> None:
    with pytest.raises(ValueError, match="embed_others_every"):
        CarpeId(ReidConfig(embed_others_every=-1))


def test_sessions_recorded_before_the_rule_embedded_everybody() -> None:
    recorded = recorded_config_from_dict({"reid": {"threshold_k": 2.0}})
    assert recorded.reid.embed_others_every == 0
    assert ReidConfig().embed_others_every == 5


def test_rows_of_picks_the_needed_rows_and_names_a_missing_one() -> None:
    embeddings = Embeddings(4, np.array([2, 5, 7]), np.arange(6, dtype=np.float32).reshape(3, 2))
    view = Tracks(4, np.array([5, 7]), np.zeros((2, 4)), np.ones(2))
    assert _rows_of(embeddings, view, 4).tolist() == [[2.0, 3.0], [4.0, 5.0]]
    with pytest.raises(MissingEmbeddings, match=r"frame 4: .* track\(s\) \[3\]"):
        _rows_of(embeddings, Tracks(4, np.array([3, 5]), np.zeros((2, 4)), np.ones(2)), 4)


FRAMES = 120


@pytest.fixture(scope="module")
def pets_needed(tmp_path_factory):
    """The first 120 PETS frames recorded holding only the embeddings the decisions needed (as before
    record.embed_every_track, and as the float backends record)."""
    if not PETS_VIDEO.exists():
        pytest.skip("no PETS data")
    path = tmp_path_factory.mktemp("plan") / "needed.mcap"
    return record_session(PETS_VIDEO, PETS_TARGET, path, FRAMES, ["record.embed_every_track=false"])


def _embedded_ids(path) -> tuple[dict, dict]:
    session = Session(path)
    tracks = {m.frame: list(m.ids) for _, _, m in session.messages([TOPIC_TRACKS])}
    embedded = {m.frame: list(m.ids) for _, _, m in session.messages([TOPIC_EMBEDDINGS])}
    return tracks, embedded


@needs_pets
def test_a_default_recording_holds_every_track_and_a_needed_one_what_was_used(pets_session, pets_needed) -> None:
    tracks, embedded = _embedded_ids(pets_session)
    assert embedded == tracks and Session(pets_session).embeds_every_track
    tracks, embedded = _embedded_ids(pets_needed)
    assert sum(map(len, embedded.values())) < 0.75 * sum(map(len, tracks.values()))  # measured: about half
    assert all(set(embedded[frame]) <= set(tracks[frame]) for frame in tracks)
    assert not Session(pets_needed).embeds_every_track
    assert Replay(pets_needed).run(verify=True).verified  # the recorded decisions, from what was embedded


def _live(video, target, overrides, frames):
    return run_pipeline(str(video), target, overrides=overrides, max_frames=frames, progress=False).decisions


@needs_pets
@pytest.mark.parametrize("variant", [["reid.threshold_k=2.5"], ["reid.embed_others_every=0", "reid.confirm_frames=5"]])
def test_any_variant_of_a_default_pets_recording_replays_from_the_decision_stage_as_its_live_run(
    pets_session, variant
) -> None:
    # The recorder embedded what the run's decisions skipped with an extractor of its own, off the frame loop; the
    # int8 embedding of a crop does not depend on the crops beside it, so these are the variant's live embeddings.
    replay = Replay(pets_session, variant)
    assert replay.plan.from_stage == "decision"
    assert replay.run(max_frames=FRAMES).decisions == _live(PETS_VIDEO, PETS_TARGET, variant, FRAMES)


def test_a_variant_of_a_default_tud_recording_replays_from_the_decision_stage_as_its_live_run(tud_session) -> None:
    replay = Replay(tud_session, ["reid.threshold_k=2.5"])
    assert replay.plan.from_stage == "decision"
    assert replay.run().decisions == _live(TUD_VIDEO, TUD_TARGET, ["reid.threshold_k=2.5"], None)


@needs_pets
def test_a_variant_that_needs_more_than_was_embedded_replays_from_tracks_and_says_so(pets_needed) -> None:
    replay = Replay(pets_needed, ["reid.threshold_k=1.5"])
    assert replay.plan.from_stage == "extractor" and "embed_others_every" in replay.plan.describe()
    assert replay.run(max_frames=60).frames == 60
    # the recorded variant needs nothing more: its decision stage replays from the embeddings
    assert Replay(pets_needed).plan.from_stage == "decision"
    # asked to decide from the embeddings anyway, the first frame that needs a missing one is named
    with pytest.raises(MissingEmbeddings, match=r"frame \d+: the decision needs the embeddings of track"):
        Replay(pets_needed, ["reid.embed_others_every=1"], from_stage="decision").run()
