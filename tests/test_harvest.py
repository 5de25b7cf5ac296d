"""adapt.harvest on a real recorded PETS09 session: labels against ground truth, gates, provenance, pixels, files."""

from __future__ import annotations

import json
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest

from adapt.harvest import (
    HarvestConfig,
    HarvestError,
    harvest,
    harvest_session,
    read_harvest,
    reason_kind,
    write_harvest,
)
from carpe.boxes import box_iou
from carpe.models import sha256_of
from carpe.perception.extractor import crop_box
from recorder import codec
from recorder.format import TOPIC_DECISION, TOPIC_TRACKS
from recorder.session import Session
from recorder.video import ImageReader
from replay.groundtruth import load_mot_gt
from tests.conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, needs_pets, record_session

pytestmark = needs_pets
DEFAULTS = HarvestConfig()


@pytest.fixture(scope="module")
def recorded(pets_session):
    """frame -> (decision, event, tracks, image) of the recorded session (its video decoded in order)."""
    session = Session(pets_session)
    topic = session.image_topic()
    images = ImageReader(session, topic)
    return {
        index: (
            *codec.decision_from_pb(b[TOPIC_DECISION]),
            codec.tracks_from_pb(b[TOPIC_TRACKS]),
            images.image(index, stamp, b[topic]),
        )
        for index, stamp, b in session.frames([TOPIC_DECISION, TOPIC_TRACKS, topic])
    }


@pytest.fixture(scope="module")
def crops(pets_session):
    return list(harvest(pets_session))


def _on_gt(crop, gt) -> bool:
    box = gt.get(crop.frame)
    return box is not None and float(box_iou(np.array(box), np.array([crop.box]))[0]) >= 0.5


def test_positives_are_on_the_gt_target_and_distractors_are_not(crops):
    gt = load_mot_gt(PETS_GT, [1, 19])  # 0-based frames
    positives = [c for c in crops if c.label == "target"]
    distractors = [c for c in crops if c.label == "distractor"]
    assert positives and distractors
    on = sum(_on_gt(c, gt) for c in positives) / len(positives)
    off = sum(not _on_gt(c, gt) for c in distractors) / len(distractors)
    print(
        f"\nharvest of 200 PETS frames: {len(positives)} positives, {on:.1%} on the gt target; "
        f"{len(distractors)} distractors, {off:.1%} off it"
    )
    assert on >= 0.95 and off >= 0.95, (on, off)


def test_order_and_every_gate_hold(crops, recorded):
    keys = [(c.frame, c.track_id) for c in crops]
    assert keys == sorted(keys) and len(set(keys)) == len(keys)
    last: dict[int, int] = {}
    per_frame: dict[int, int] = defaultdict(int)
    for c in crops:
        tracks = recorded[c.frame][2]
        row = int(np.flatnonzero(tracks.ids == c.track_id)[0])
        assert c.image.shape[0] >= DEFAULTS.min_height and c.image.shape[1] >= DEFAULTS.min_width
        others = np.delete(tracks.boxes, row, axis=0)
        assert not len(others) or box_iou(tracks.boxes[row], others).max() <= DEFAULTS.max_overlap
        assert c.score >= DEFAULTS.min_score
        assert c.track_id not in last or c.frame - last[c.track_id] >= DEFAULTS.spacing_frames
        last[c.track_id] = c.frame
        per_frame[c.frame] += c.label == "distractor"
    assert max(per_frame.values()) <= DEFAULTS.max_negatives_per_frame


def test_provenance_and_trust_reasons(crops, recorded, pets_session):
    sha = sha256_of(pets_session)
    for c in crops:
        decision, event, tracks, _ = recorded[c.frame]
        row = int(np.flatnonzero(tracks.ids == c.track_id)[0])
        assert (c.session, c.session_sha256, c.stamp_ns) == (Path(pets_session).name, sha, decision.stamp_ns)
        assert c.box == tuple(float(v) for v in tracks.boxes[row]) and c.score == float(tracks.scores[row])
        assert c.lambda_d == decision.threshold
        if c.label == "target":
            assert c.track_id == decision.target_id and c.distance == decision.distance
            assert reason_kind(c.reason) in ("first appearance", "mot", "face")
            if reason_kind(c.reason) == "mot":
                assert decision.source == "mot" and c.distance <= c.lambda_d
            if reason_kind(c.reason) == "first appearance":
                assert event == "init" or (decision.threshold is None and c.frame < DEFAULTS.warmup_frames)
        else:
            # a track the decision did not compare this frame (reid.embed_others_every) has no candidate entry
            candidate = next((k for k in decision.candidates if k.track_id == c.track_id), None)
            assert c.track_id != decision.target_id and c.track_id in tracks.ids
            assert c.distance == (None if candidate is None else candidate.distance)
            assert (c.reason == "blacklisted") == (candidate is not None and candidate.blacklisted)
            assert c.reason in ("blacklisted", "visible beside a trusted target")
    assert crops[0].frame == 0 and crops[0].reason == "first appearance"  # the user's pick


def test_crops_are_the_recorded_pixels_at_the_box(crops, recorded):
    for c in crops:
        image = recorded[c.frame][3]
        x1, y1, x2, y2 = crop_box(np.array(c.box, np.float32), image.shape[1], image.shape[0])
        assert np.array_equal(c.image, image[y1:y2, x1:x2])


def test_write_read_back_and_byte_identical_harvests(crops, pets_session, tmp_path):
    summary = write_harvest(crops, tmp_path / "a", DEFAULTS)
    again = harvest_session(pets_session, tmp_path / "b", DEFAULTS)
    assert summary.positives == again.positives == sum(c.label == "target" for c in crops) > 0
    assert summary.distractors == sum(c.label == "distractor" for c in crops) and summary.crops == len(crops)
    files_a = sorted(p.relative_to(tmp_path / "a") for p in (tmp_path / "a").rglob("*") if p.is_file())
    files_b = sorted(p.relative_to(tmp_path / "b") for p in (tmp_path / "b").rglob("*") if p.is_file())
    assert files_a == files_b and len(files_a) == len(crops) + 2
    for name in files_a:
        assert (tmp_path / "a" / name).read_bytes() == (tmp_path / "b" / name).read_bytes(), name
    back = read_harvest(tmp_path / "a")
    assert [c.to_record() for c in back] == [c.to_record() for c in crops]
    for original, read in zip(crops, back, strict=True):
        assert read.image.shape == original.image.shape  # JPEG quality 95: close, not equal
        # a JPEG q95 round trip of crops of the video's frames
        assert np.abs(read.image.astype(int) - original.image).mean() < 4
    assert read_harvest(tmp_path / "a") == back  # decoding is exact from then on
    assert not [p for p in tmp_path.iterdir() if p.name.endswith(".partial")]
    written = json.loads((tmp_path / "a" / "summary.json").read_text())
    assert written["by_label"] == {"target": summary.positives, "distractor": summary.distractors}
    assert sum(written["by_reason"].values()) == len(crops) and written["by_reason"] == summary.by_reason
    assert written["config"] == DEFAULTS.to_dict() and written["sessions"][0]["name"] == Path(pets_session).name
    first = json.loads((tmp_path / "a" / "harvest.jsonl").read_text().splitlines()[0])
    assert list(first) == [*crops[0].to_record(), "image"] and first["image"] == crops[0].file_name


def test_a_non_empty_out_dir_is_refused_and_left_alone(crops, tmp_path):
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("mine")
    with pytest.raises(HarvestError, match="exists"):
        write_harvest(crops, out)
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "mine"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out"]  # no temporary folder left
    with pytest.raises(HarvestError, match="does not exist"):
        write_harvest(crops, tmp_path / "missing" / "out")
    (out / "keep.txt").unlink()
    assert write_harvest(crops[:3], out).crops == 3  # an empty folder is fine


def test_no_positives_still_writes_and_says_so(crops, tmp_path):
    summary = write_harvest([c for c in crops if c.label == "distractor"], tmp_path / "neg")
    assert summary.positives == 0 and "no positives" in summary.describe()
    assert "no positives" in (tmp_path / "neg" / "summary.json").read_text()


def test_blacklisted_mode_and_strict_gates(pets_session):
    crops = list(harvest(pets_session, HarvestConfig(negatives="blacklisted", max_negatives_per_frame=1)))
    distractors = [c for c in crops if c.label == "distractor"]
    assert distractors and all(c.reason == "blacklisted" for c in distractors)
    assert len({c.frame for c in distractors}) == len(distractors)  # at most one per frame
    assert list(harvest(pets_session, HarvestConfig(min_height=10_000))) == []
    with pytest.raises(HarvestError, match="negatives"):
        HarvestConfig(negatives="everyone")


def test_a_session_without_images_is_refused(tmp_path):
    path = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "noimg.mcap", 5, ["record.image_format=none"])
    with pytest.raises(HarvestError, match="no images"):
        harvest(path)  # at once, not at the first crop


def test_carpe_harvest_command(pets_session, tmp_path):
    from click.testing import CliRunner

    from carpe.cli import main

    out = tmp_path / "crops"
    result = CliRunner().invoke(
        main, ["harvest", str(pets_session), "--out", str(out), "--spacing-frames", "10", "--quiet"]
    )
    assert result.exit_code == 0, result.output
    crops = read_harvest(out)
    assert (
        crops and "harvested" in result.output and f"({sum(c.label == 'target' for c in crops)} target" in result.output
    )
    again = CliRunner().invoke(main, ["harvest", str(pets_session), "--out", str(out)])
    assert again.exit_code == 1 and "Error:" in again.output
