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
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets, record_session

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


def test_every_candidate_while_the_target_is_missing_and_the_blacklisted_every_n_frames() -> None:
    nobody = ReidState()
    assert _mask(nobody, 1) == IDS.tolist()  # nobody followed, nobody blacklisted: all are candidates
    blacklisted = ReidState(blacklist=((3, 0), (7, 0)), blacklist_looks=(np.ones(2), np.ones(2)))
    assert _mask(blacklisted, 1) == [2, 5, 10]  # 3 + 1 and 7 + 1 are not due
    assert _mask(blacklisted, 3) == [2, 5, 7, 10]  # 7 + 3 is due
    lost = ReidState(tracked_id=4, blacklist=((3, 0),), blacklist_looks=(np.ones(2),))
    assert _mask(lost, 1) == [2, 5, 7, 10]  # the kept ID is not in view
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
def pets_default(tmp_path_factory):
    """The first 120 PETS frames recorded with the defaults (only what the decisions need is embedded)."""
    if not PETS_VIDEO.exists():
        pytest.skip("no PETS data")
    return record_session(PETS_VIDEO, PETS_TARGET, tmp_path_factory.mktemp("plan") / "default.mcap", FRAMES)


@pytest.fixture(scope="module")
def pets_all(tmp_path_factory):
    """The first 120 PETS frames recorded with every track embedded in every frame."""
    if not PETS_VIDEO.exists():
        pytest.skip("no PETS data")
    path = tmp_path_factory.mktemp("plan") / "all.mcap"
    return record_session(PETS_VIDEO, PETS_TARGET, path, FRAMES, ["reid.embed_others_every=0"])


@needs_pets
def test_a_live_run_embeds_less_and_records_which_tracks(pets_default) -> None:
    session = Session(pets_default)
    tracks = {m.frame: len(m.ids) for _, _, m in session.messages([TOPIC_TRACKS])}
    embedded = {m.frame: len(m.ids) for _, _, m in session.messages([TOPIC_EMBEDDINGS])}
    assert sum(embedded.values()) < 0.75 * sum(tracks.values())  # measured: about half on these frames
    assert all(embedded[frame] <= tracks[frame] for frame in tracks)
    assert Replay(pets_default).run(verify=True).verified  # the recorded decisions, from what was embedded


@needs_pets
def test_embedding_less_decides_as_a_replay_of_everything_masked_to_the_rule(pets_all, tmp_path) -> None:
    # The int8 extractor's embedding of a crop does not depend on the batch beside it, so a live run that embeds
    # only what it needs decides exactly as a replay of an all-embedding recording that uses only that.
    live = run_pipeline(str(PETS_VIDEO), PETS_TARGET, max_frames=FRAMES, progress=False)
    masked = Replay(pets_all, ["reid.embed_others_every=5"]).run()
    assert masked.decisions == live.decisions
    assert Replay(pets_all).run(verify=True).verified  # and the recording's own variant, embedding everybody


@needs_pets
def test_a_variant_that_needs_more_than_was_embedded_replays_from_tracks_and_says_so(pets_default) -> None:
    replay = Replay(pets_default, ["reid.threshold_k=1.5"])
    assert replay.plan.from_stage == "extractor" and "embed_others_every" in replay.plan.describe()
    assert replay.run(max_frames=60).frames == 60
    # the recorded variant needs nothing more: its decision stage replays from the embeddings
    assert Replay(pets_default).plan.from_stage == "decision"
    # asked to decide from the embeddings anyway, the first frame that needs a missing one is named
    with pytest.raises(MissingEmbeddings, match=r"frame \d+: the decision needs the embeddings of track"):
        Replay(pets_default, ["reid.embed_others_every=1"], from_stage="decision").run()
