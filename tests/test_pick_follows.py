"""A box pick follows the person on the box, not the place: whoever comes to where the box was is never taken."""

from __future__ import annotations

import itertools

import numpy as np
import pytest

from carpe.boxes import box_iou, iou
from carpe.config import PipelineConfig
from carpe.pipeline import Follower, Pipeline
from carpe.sources import open_source
from carpe.targets import TargetError, TargetResolver, TargetSpec, parse_target
from carpe.types import Tracks
from replay.groundtruth import load_mot_gt
from tests.conftest import PETS_GT, PETS_VIDEO, needs_pets


def tracks(frame: int, boxes: dict[int, list[float]]) -> Tracks:
    ids = sorted(boxes)
    return Tracks(
        frame, np.array(ids), np.array([boxes[i] for i in ids], dtype=np.float32).reshape(-1, 4), np.ones(len(ids))
    )


PICK = "box:100,100,40,100@3"  # x1 y1 x2 y2 = 100 100 140 200
ON_PICK = [100, 100, 140, 200]
HALF_ON_PICK = [112, 100, 152, 200]  # IoU with the pick 0.54
BESIDE = [128, 100, 168, 200]  # IoU with the pick 0.18
AWAY = [300, 100, 340, 200]


def resolver() -> TargetResolver:
    return TargetResolver(parse_target(PICK), box_window=20, box_gap=2)


def test_someone_beside_the_person_who_steps_into_the_place_is_not_taken():
    pick = resolver()
    assert pick.resolve(tracks(3, {1: ON_PICK, 2: HALF_ON_PICK})) is None  # two on the box: wait
    # the person (1) walks off; the other (2) stands where the box was, alone: the old resolver took 2 here
    assert pick.resolve(tracks(4, {1: BESIDE, 2: ON_PICK})) is None
    assert pick.resolve(tracks(5, {1: AWAY, 2: ON_PICK})) is None
    with pytest.raises(
        TargetError, match=r"lost at frame 6: track 1 \(on it from frame 3\) left it at frame 4"
    ) as error:
        pick.resolve(tracks(6, {1: AWAY, 2: ON_PICK}))
    assert "track 2, alone on it at frame 6, was behind track 1 on it at frame 3" in str(error.value)


def test_someone_who_walks_in_from_elsewhere_is_not_taken():
    pick = resolver()
    assert pick.resolve(tracks(3, {2: AWAY})) is None  # the person is not tracked yet
    assert pick.resolve(tracks(4, {2: BESIDE})) is None
    assert pick.resolve(tracks(5, {2: ON_PICK})) is None  # alone on the box, but it was beside it at frame 4
    with pytest.raises(
        TargetError, match=r"no track was on it .* by frame 5; track 2, alone on it at frame 6, was beside"
    ):
        pick.resolve(tracks(6, {2: ON_PICK}))


def test_a_new_track_within_the_gap_is_the_person_and_a_later_one_is_not():
    pick = resolver()
    assert pick.resolve(tracks(3, {})) is None
    assert pick.resolve(tracks(5, {7: ON_PICK})) == 7  # confirmed on its second detection, two frames on
    late = resolver()
    for frame in (3, 4, 5):
        assert late.resolve(tracks(frame, {})) is None
    with pytest.raises(
        TargetError, match="track 8, alone on it at frame 6, was first tracked at frame 6, after frame 5"
    ):
        late.resolve(tracks(6, {8: ON_PICK}))


def test_a_person_standing_on_the_box_is_taken_once_a_passer_by_has_gone():
    pick = resolver()
    assert pick.resolve(tracks(3, {1: ON_PICK, 2: HALF_ON_PICK})) is None
    for frame in range(4, 12):  # the passer-by stays on the box far longer than the gap; 1 never leaves it
        assert pick.resolve(tracks(frame, {1: ON_PICK, 2: HALF_ON_PICK})) is None
    assert pick.resolve(tracks(12, {1: ON_PICK, 2: AWAY})) == 1


def test_a_person_untracked_longer_than_the_gap_is_lost():
    pick = resolver()
    assert pick.resolve(tracks(3, {1: ON_PICK, 2: HALF_ON_PICK})) is None
    assert pick.resolve(tracks(4, {2: HALF_ON_PICK})) is None  # alone on it now, but it was behind track 1
    assert pick.resolve(tracks(5, {2: HALF_ON_PICK})) is None
    with pytest.raises(
        TargetError, match=r"lost at frame 6: track 1 \(on it from frame 3\) was not tracked after frame 3"
    ):
        pick.resolve(tracks(6, {2: HALF_ON_PICK}))


def test_two_people_overlapped_for_the_whole_window_is_an_error_naming_them():
    pick = TargetResolver(parse_target(PICK), box_window=4, box_gap=2)
    for frame in range(3, 8):
        assert pick.resolve(tracks(frame, {1: ON_PICK, 2: HALF_ON_PICK})) is None
    with pytest.raises(TargetError, match=r"still on it, never alone: track 1 \(from frame 3\); in 5 frame\(s\)"):
        pick.resolve(tracks(8, {1: ON_PICK, 2: HALF_ON_PICK}))


def test_a_run_that_starts_after_the_pick_frame_cannot_have_followed_the_person():
    with pytest.raises(TargetError, match="followed from its frame 3 on, but this run's first frame is 4"):
        resolver().resolve(tracks(4, {1: ON_PICK}))


def test_the_resolver_is_a_function_of_the_frames():
    frames = [
        tracks(3, {1: ON_PICK, 2: HALF_ON_PICK}),
        tracks(4, {1: ON_PICK, 2: HALF_ON_PICK}),
        tracks(5, {1: ON_PICK}),
    ]
    for _ in range(2):  # what a replay of the same tracks gives: the state is only what these frames built
        pick = resolver()
        assert [pick.resolve(t) for t in frames] == [None, None, 1]


# --- real tracks: PETS09-S2L1 frames 0..45, the default detector and tracker ---------------------------

FRAMES = 46


@pytest.fixture(scope="module")
def pets_tracks() -> list[Tracks]:
    """Every track of PETS09 frames 0..45 from the real detector and ByteTrack (defaults, as `carpe run`)."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    pipeline = Pipeline(PipelineConfig(), parse_target("auto"), frame_rate=10.0, lazy=True)
    source = open_source(str(PETS_VIDEO))
    out = [pipeline.tracker.update(pipeline.detector.detect(frame)) for frame in itertools.islice(source, FRAMES)]
    assert [t.frame_index for t in out] == list(range(FRAMES))
    return out


def gt_person(path, frame: int, box) -> tuple[int | None, float]:
    """The gt id whose box at `frame` overlaps `box` most, and that IoU."""
    with path.open(encoding="utf-8") as handle:
        rows = [line.split(",") for line in handle if line.strip()]
    best = (None, 0.0)
    for row in rows:
        if int(float(row[0])) - 1 == frame:
            x, y, w, h = (float(v) for v in row[2:6])
            overlap = iou(tuple(float(v) for v in box), (x, y, x + w, y + h))
            if overlap > best[1]:
                best = (int(float(row[1])), overlap)
    return best


def place_pick(spec: TargetSpec, frames: list[Tracks], window: int) -> tuple[int, int] | None:
    """What the previous resolver did: the first frame from F on where one track overlaps the box *as drawn at F*
    by IoU >= 0.5 and no other by >= 0.3, and that track."""
    box = np.asarray(spec.box, dtype=np.float64)
    for t in frames[spec.frame : spec.frame + window + 1]:
        if len(t) == 0:
            continue
        ious = box_iou(box, t.boxes.astype(np.float64))
        order = np.argsort(-ious, kind="stable")
        if ious[order[0]] >= 0.5 and not (len(order) > 1 and ious[order[1]] >= 0.3):
            return t.frame_index, int(t.ids[order[0]])
    return None


def follow(spec: TargetSpec, frames: list[Tracks]) -> tuple[int, int] | TargetError | None:
    """What `carpe run` picks (Follower's resolver, at PETS's 10 fps): (frame, track), the error, or None."""
    resolver = Follower(PipelineConfig(), spec, frame_rate=10.0).resolver
    try:
        for t in frames[spec.frame :]:
            chosen = resolver.resolve(t)
            if chosen is not None:
                return t.frame_index, chosen
    except TargetError as error:
        return error
    return None


@needs_pets
def test_pets_person_9_at_frame_21_is_refused_where_the_place_pick_took_person_15(pets_tracks):
    # PETS gt person 9 at frame 21, walking left into a group; untracked (hidden) for the next frames. Person 15
    # walks into the place where 9 stood: the place pick took 15's track at frame 41 (20 frames on).
    box = load_mot_gt(PETS_GT, [9])[21]
    spec = TargetSpec("box", box=box, frame=21)
    taken = place_pick(spec, pets_tracks, window=20)
    assert taken is not None
    frame, track = taken
    person, overlap = gt_person(PETS_GT, frame, pets_tracks[frame].box_of(track))
    assert person != 9 and overlap >= 0.5, (taken, person, overlap)
    assert iou(tuple(pets_tracks[frame].box_of(track)), load_mot_gt(PETS_GT, [9])[frame]) < 0.3  # 9 is elsewhere

    result = follow(spec, pets_tracks)
    if isinstance(result, TargetError):  # what the real tracks give today: refused within 0.3 s, with the reason
        assert str(result).startswith(f"--target {spec}: the person on the box was lost at frame ")
        assert int(str(result).split("lost at frame ")[1].split(":")[0]) <= 24
    else:  # a different detector build may track 9 in time: then it must be 9
        assert result is not None
        assert gt_person(PETS_GT, result[0], pets_tracks[result[0]].box_of(result[1]))[0] == 9, result


@needs_pets
def test_pets_picks_that_wait_still_take_the_person(pets_tracks):
    # person 9 at frame 38: overlapped by 15 at 38 (ambiguous), alone on the box at 39; person 13 at frame 40:
    # first detected at 40, a track (confirmed) at 41
    for person, frame in ((9, 38), (13, 40)):
        spec = TargetSpec("box", box=load_mot_gt(PETS_GT, [person])[frame], frame=frame)
        result = follow(spec, pets_tracks)
        assert isinstance(result, tuple), (person, frame, result)
        picked, track = result
        assert frame < picked <= frame + 2
        assert gt_person(PETS_GT, picked, pets_tracks[picked].box_of(track))[0] == person
