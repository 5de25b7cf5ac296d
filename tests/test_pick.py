"""Picking the target with --target box:...: ambiguous, empty and late picks are said, never guessed."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from carpe.cli import main
from carpe.targets import TargetError, TargetResolver, parse_target
from carpe.types import Tracks
from tests.conftest import PETS_BOX, PETS_VIDEO, needs_pets


def tracks(frame: int, boxes: dict[int, list[float]]) -> Tracks:
    ids = sorted(boxes)
    return Tracks(frame, np.array(ids), np.array([boxes[i] for i in ids], dtype=np.float32), np.ones(len(ids)))


PICK = "box:100,100,40,100@3"  # x1 y1 x2 y2 = 100 100 140 200
ON_PICK = [100, 100, 140, 200]
HALF_ON_PICK = [112, 100, 152, 200]  # IoU with the pick 28 / 52 = 0.54


def test_a_box_that_two_tracks_overlap_waits_for_a_frame_where_one_stands_clear():
    resolver = TargetResolver(parse_target(PICK), box_window=5)
    assert resolver.resolve(tracks(2, {1: ON_PICK})) is None  # before the pick's frame
    # a person half hidden behind another: both tracks overlap the box, so neither is taken
    assert resolver.resolve(tracks(3, {1: HALF_ON_PICK, 2: ON_PICK})) is None
    assert resolver.ambiguous == [(3, ((2, 1.0), (1, 0.54)))]
    # the occluder (track 1) walks on: the pick is the one track on the box
    assert resolver.resolve(tracks(4, {1: [300, 100, 340, 200], 2: ON_PICK})) == 2


def test_a_box_ambiguous_until_the_window_closes_is_an_error_naming_the_tracks():
    resolver = TargetResolver(parse_target(PICK), box_window=2)
    for frame in (3, 4, 5):
        assert resolver.resolve(tracks(frame, {1: HALF_ON_PICK, 2: ON_PICK})) is None
    with pytest.raises(TargetError, match=r"several tracks overlapped it, e.g. frame 5: track 2 \(IoU 1.00\), track 1"):
        resolver.resolve(tracks(6, {1: HALF_ON_PICK, 2: ON_PICK}))


def test_a_box_that_overlaps_nothing_is_an_error():
    resolver = TargetResolver(parse_target(PICK), box_window=1)
    for frame in (3, 4):
        assert resolver.resolve(tracks(frame, {1: [400, 10, 440, 110]})) is None
    with pytest.raises(TargetError, match="no track overlaps the box alone"):
        resolver.resolve(tracks(5, {1: [400, 10, 440, 110]}))


@needs_pets
def test_a_pick_on_the_last_frame_is_reported_as_never_picked():
    # person 1's gt box at frame 0, asked for at the last frame of a 5-frame run: a new track needs two frames
    result = CliRunner().invoke(
        main, ["run", str(PETS_VIDEO), "--target", f"{PETS_BOX}@4", "--max-frames", "5", "--quiet"]
    )
    assert result.exit_code == 3, result.output  # EXIT_NOTHING: the run ended with no target to trust
    assert "WARNING: the target was never picked" in result.output and "the source ended at frame 4" in result.output
    assert "target reported in 0 frames" in result.output


@needs_pets
def test_a_pick_past_the_end_of_the_source_is_refused_before_any_frame():
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--target", f"{PETS_BOX}@5000", "--quiet"])
    assert result.exit_code == 1 and "past the source's last frame (794)" in result.output
