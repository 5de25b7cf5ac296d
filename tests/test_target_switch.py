"""Live target switches: a run told mid-way to follow someone else (by a box, by a point) follows them from that
frame, records the switch, and a replay makes it at the same frame (whole, and from a snapshot after it).

The switches here come from a scripted switcher (what carpe.runner takes from any live input); the ROS 2 topic that
feeds them is tested in tests/test_ros2_node.py."""

from __future__ import annotations

from contextlib import contextmanager

import numpy as np
import pytest
from conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, needs_pets

from carpe.boxes import box_iou
from carpe.runner import run_pipeline
from carpe.targets import TargetError, TargetResolver, TargetSwitch, parse_target
from carpe.types import Tracks
from recorder.writer import recorder_factory
from replay.engine import Replay
from replay.groundtruth import load_mot_gt

FRAMES = 110
# gt person 11 stands clear of everybody at frame 40; gt person 13 at frame 70 (boxes x, y, w, h from gt.txt)
TO_BOX = TargetSwitch(40, parse_target("box:573,235,31,98@40"), "test")
TO_POINT = TargetSwitch(70, parse_target("point:605,260@70"), "test")


def _tracks(frame: int, ids: list[int], boxes: list[tuple[float, float, float, float]]) -> Tracks:
    return Tracks(frame, np.asarray(ids, dtype=np.int64), np.asarray(boxes, dtype=np.float32), np.ones(len(ids)))


def test_point_specs_parse_and_print_back():
    spec = parse_target("point:605.5,260@70")
    assert (spec.kind, spec.box, spec.frame) == ("point", (605.5, 260.0, 605.5, 260.0), 70)
    assert parse_target(str(spec)) == spec
    assert spec.at_frame(75).frame == 75 and parse_target("7").at_frame(75) == parse_target("7")
    for bad in ("point:1@3", "point:a,b", "point:1,2@-1", "point:nan,2"):
        with pytest.raises(TargetError):
            parse_target(bad)


def test_a_point_picks_the_person_in_front_of_those_whose_boxes_hold_it():
    # tracks 3 and 5 both hold (50, 60); 5's feet are lower in the image (y2 120 > 100): 5 stands in front
    tracks = _tracks(9, [3, 5, 8], [(20, 10, 80, 100), (40, 30, 90, 120), (200, 10, 260, 100)])
    assert TargetResolver(parse_target("point:50,60@9")).resolve(tracks) == 5
    assert TargetResolver(parse_target("point:230,50@9")).resolve(tracks) == 8
    assert TargetResolver(parse_target("point:50,60@10")).resolve(tracks) is None  # its frame is still to come
    with pytest.raises(TargetError, match="no tracked person under the point at frame 9"):
        TargetResolver(parse_target("point:150,50@9")).resolve(tracks)


class _Scripted:
    """Switches handed to the runner at their frames, as a live input would."""

    def __init__(self, switches: list[TargetSwitch]) -> None:
        self.switches = {switch.frame: switch for switch in switches}

    def poll(self, frame: int) -> TargetSwitch | None:
        return self.switches.get(frame)


@contextmanager
def _scripted(switches):
    yield _Scripted(switches)


@pytest.fixture(scope="module")
def switched_run(tmp_path_factory):
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    path = tmp_path_factory.mktemp("switch") / "switched.mcap"
    summary = run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        overrides=["reid.embed_others_every=0"],
        max_frames=FRAMES,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET),
        switches_factory=lambda pipeline: _scripted([TO_BOX, TO_POINT]),
    )
    return summary, path


def _on(decisions: list[dict], gt: dict, frames: range) -> tuple[float, int]:
    """Of the frames in `frames` that report a target, the share whose box is on the gt person (IoU >= 0.5), and
    how many report one."""
    reported = [frame for frame in frames if decisions[frame]["box"] is not None]
    hits = sum(
        frame in gt and box_iou(np.asarray(gt[frame]), np.asarray([decisions[frame]["box"]]))[0] >= 0.5
        for frame in reported
    )
    return hits / max(1, len(reported)), len(reported)


@needs_pets
def test_a_switched_run_follows_each_new_target_from_its_frame(switched_run):
    summary, _ = switched_run
    assert summary.switches == [(40, str(TO_BOX.target), "test"), (70, str(TO_POINT.target), "test")]
    assert "target switched 2 time(s)" in summary.describe()
    decisions = summary.decisions
    # before the first switch the recorded target (hidden from frame 23 to 40: no target then)
    on, reported = _on(decisions, load_mot_gt(PETS_GT, [1, 19]), range(0, 40))
    assert on >= 0.95 and reported >= 20
    on, reported = _on(decisions, load_mot_gt(PETS_GT, [11]), range(40, 70))
    assert on >= 0.95 and reported >= 27 and decisions[40]["box"] is not None  # picked at once: the box is clear
    on, reported = _on(decisions, load_mot_gt(PETS_GT, [13]), range(70, FRAMES))
    assert on >= 0.95 and reported >= 36 and decisions[70]["box"] is not None
    assert decisions[40]["target_id"] != decisions[39]["target_id"]


@needs_pets
def test_a_replay_makes_the_recorded_switches_at_their_frames_and_verifies(switched_run):
    summary, path = switched_run
    replay = Replay(path)
    assert sorted(replay.switches) == [40, 70]
    assert "2 recorded target switch(es) made at their frames" in replay.describe()
    result = replay.run(verify=True)
    assert result.verified, result.first_difference
    # from a state snapshot after the first switch: the target in force there is the switched-to one
    ranged = Replay(path, start=55)
    assert ranged.origin is not None and 40 <= ranged.origin.frame < 55
    assert ranged.run(verify=True).verified


@needs_pets
def test_another_target_in_a_replay_is_followed_throughout(switched_run):
    _, path = switched_run
    replay = Replay(path, target=str(TO_BOX.target))
    assert replay.switches == {}
    assert "2 target switch(es) not made (--target)" in replay.describe()
