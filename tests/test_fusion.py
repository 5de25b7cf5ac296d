"""Face-in-body-box fusion (Kuroiwa et al., eqs. 5-8) by hand, and end to end on the two-person clip."""

from __future__ import annotations

import json

import numpy as np
import pytest
from click.testing import CliRunner

from carpe.cli import main
from carpe.fusion import face_evidence, face_inside, owner_of_face
from carpe.types import Faces, Tracks
from tests.conftest import FACES, needs_faces


def tracks(*boxes):
    return Tracks(0, np.arange(1, len(boxes) + 1), np.array(boxes, dtype=float), np.ones(len(boxes)))


def faces(*items):
    boxes = [b for b, _ in items]
    names = tuple(n for _, n in items)
    return Faces(0, np.array(boxes, dtype=float).reshape(-1, 4), np.ones(len(items)), names, np.zeros(len(items)))


def test_eqs_5_to_8_face_inside_body():
    body = np.array([100, 50, 200, 400])
    assert face_inside(np.array([130, 60, 170, 110]), body)
    assert face_inside(np.array([100, 50, 200, 400]), body)  # equality holds in all four (>=, <=)
    assert not face_inside(np.array([90, 60, 130, 110]), body)  # eq. 5 fails: x_t_min < x_i_min
    assert not face_inside(np.array([130, 40, 170, 110]), body)  # eq. 6 fails
    assert not face_inside(np.array([130, 60, 210, 110]), body)  # eq. 7 fails
    assert not face_inside(np.array([130, 60, 170, 410]), body)  # eq. 8 fails


def test_overlapping_bodies_the_face_goes_to_the_box_it_tops():
    # two overlapping person boxes both contain the face; it sits at the top of the second one
    t = tracks([0, 0, 200, 400], [120, 100, 220, 400])
    assert owner_of_face(np.array([150, 105, 190, 145]), t) == 2
    assert owner_of_face(np.array([500, 0, 520, 20]), t) is None


def test_evidence_names_target_and_others():
    t = tracks([0, 0, 100, 300], [200, 0, 300, 300], [400, 0, 500, 300])
    f = faces(([30, 10, 60, 40], "alice"), ([230, 10, 260, 40], "bob"), ([430, 10, 460, 40], None))
    evidence = face_evidence(f, t, "alice")
    assert evidence.target_track == 1
    assert evidence.other_tracks == (2,)
    assert evidence.face_names == {1: "alice", 2: "bob"}
    # the target's face in two boxes decides nothing
    twice = faces(([30, 10, 60, 40], "alice"), ([230, 10, 260, 40], "alice"))
    assert face_evidence(twice, t, "alice").target_track is None


@pytest.fixture(scope="module")
def gallery(tmp_path_factory):
    path = tmp_path_factory.mktemp("faces") / "gallery.json"
    runner = CliRunner()
    for name in ("lin-manuel-miranda", "alex-lacamoire"):
        result = runner.invoke(main, ["faces", "enroll", name, str(FACES / f"{name}.png"), "--gallery", str(path)])
        assert result.exit_code == 0, result.output
    return path


def follow_on_clip(gallery, tmp_path, name, *extra):
    """`carpe run` on the two-person clip with --target face:NAME; the decision records."""
    out = tmp_path / f"{name}.jsonl"
    clip = str(FACES / "short_hamilton_clip.mp4")
    args = ["run", clip, "--target", f"face:{name}", "--gallery", str(gallery), "--decisions", str(out), "--quiet"]
    result = CliRunner().invoke(main, [*args, *extra])
    assert result.exit_code == 0, result.output
    return [json.loads(line) for line in out.read_text().splitlines()]


@needs_faces
def test_enrolled_gallery_file(gallery):
    data = json.loads(gallery.read_text())
    assert sorted(data["people"]) == ["alex-lacamoire", "lin-manuel-miranda"]


@needs_faces
@pytest.mark.slow
def test_target_face_follows_the_named_person_on_the_clip(gallery, tmp_path):
    records = follow_on_clip(gallery, tmp_path, "lin-manuel-miranda")
    assert len(records) == 275
    face_frames = [r["frame"] for r in records if r["source"] == "face"]
    # Lin faces the camera in frames 82-210 (and on stage in 0-13): the face carries the identity there
    assert sum(82 <= f <= 210 for f in face_frames) >= 90
    # between face sightings the stored MOT ID carries it; the decisions say so
    assert any(r["source"] == "mot" for r in records)
    # on stage (frames 0-13) Lin is the person on the right of the frame, never Alex at the piano (left)
    for r in records[:14]:
        if r["box"] is not None:
            assert (r["box"][0] + r["box"][2]) / 2 > 320
    # nobody is followed before the face has been seen
    first = min(face_frames)
    assert all(r["source"] == "none" for r in records[:first])


@needs_faces
def test_target_face_of_the_other_person(gallery, tmp_path):
    records = follow_on_clip(gallery, tmp_path, "alex-lacamoire", "--max-frames", "12")
    face = [r for r in records if r["source"] == "face"]
    assert face, "Alex's face at the piano is recognised in the first frames"
    for r in records:
        if r["box"] is not None:
            assert (r["box"][0] + r["box"][2]) / 2 < 320  # Alex is on the left, Lin on the right


@needs_faces
def test_unknown_target_name_is_a_clear_error(gallery):
    result = CliRunner().invoke(
        main,
        [
            "run",
            str(FACES / "short_hamilton_clip.mp4"),
            "--target",
            "face:nobody",
            "--gallery",
            str(gallery),
            "--quiet",
        ],
    )
    assert result.exit_code != 0
    assert "'nobody' is not enrolled" in result.output
