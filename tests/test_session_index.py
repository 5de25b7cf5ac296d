"""The writer's index (recorder/index.py): the counts `carpe info` shows and the snapshots a range restores, without
reading the messages, equal to what reading them gives."""

from __future__ import annotations

from collections import Counter

from recorder.format import TOPIC_STATE
from recorder.info import _index_from_decisions, session_info
from recorder.session import Session
from replay.engine import Replay
from tests.conftest import needs_pets


@needs_pets
def test_the_index_holds_what_the_messages_say(pets_session) -> None:
    session = Session(pets_session)
    index = session.index
    assert index is not None
    read = _index_from_decisions(session)
    assert (index.frames, index.first_frame, index.last_frame, index.with_target) == (
        read.frames,
        read.first_frame,
        read.last_frame,
        read.with_target,
    )
    assert index.sources == read.sources and index.events == read.events and index.frames == 200
    snapshots = [(int(m.frame), t, m.reason) for _, t, m in session.messages([TOPIC_STATE])]
    assert index.snapshots == snapshots and Counter(r for *_, r in snapshots)["final"] == 1
    info = session_info(session)
    assert info["frames"] == 200 and info["target"]["frames_with_target"] == read.with_target


@needs_pets
def test_a_range_reads_its_one_snapshot_from_its_own_chunk(pets_session) -> None:
    session = Session(pets_session)
    frame, stamp, reason = session.index.snapshots[-2]
    message = session.message_at(TOPIC_STATE, stamp, frame)
    assert message is not None and message.frame == frame and message.reason == reason
    assert session.message_at(TOPIC_STATE, stamp + 1, frame) is None
    replay = Replay(pets_session, start=150, end=170)
    assert replay.origin is not None and replay.origin.message is None  # listed from the index, not read yet
    summary = replay.run(verify=True)
    assert summary.verified and summary.frames == 20
