"""LeRobot: a recorded PETS session exported as a LeRobot dataset reads back through lerobot's own API with the
session's images and decisions, and runs as a `carpe run` source; bad outputs and folders are refused clearly."""

from __future__ import annotations

import json
from itertools import islice
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from carpe.cli import main
from carpe.sources import SourceError
from recorder.lerobot import (
    BOX_KEY,
    CAMERA_KEY,
    DECISION_SOURCE_CODES,
    DISTANCE_KEY,
    FRAME_KEY,
    PRESENT_KEY,
    SOURCE_KEY,
    STAMP_KEY,
    TARGET_ID_KEY,
    THRESHOLD_KEY,
    LeRobotSource,
    export_session,
)
from recorder.ros2_export import ExportError
from recorder.session import Session, decode_image
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets, record_session

pytestmark = needs_pets

FRAMES = 40  # of the 200-frame session: PNG encoding is most of an export's time (about 70 ms a frame on 2 cores)
RUN_FRAMES = 20


@pytest.fixture(scope="module", autouse=True)
def datasets_cache(tmp_path_factory):
    """`datasets` copies every parquet file lerobot loads into its cache (~/.cache/huggingface): a temporary one."""
    import datasets.config

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path_factory.mktemp("hf-datasets-cache"))
        yield


@pytest.fixture(scope="module")
def exported(pets_session, tmp_path_factory) -> tuple[Path, dict]:
    out = tmp_path_factory.mktemp("lerobot") / "pets-dataset"
    return out, export_session(pets_session, out, max_frames=FRAMES, progress=False)


def _value(item: dict, key: str):
    return item[key].item()


def test_export_reads_back_through_lerobot(pets_session, exported):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, result = exported
    session = Session(pets_session)
    assert result == {"frames": FRAMES, "episode_index": 0, "skipped_frames": 0, "repo_id": "carpe/pets", "fps": 10}
    dataset = LeRobotDataset(result["repo_id"], root=out, video_backend="pyav")
    assert len(dataset) == FRAMES and dataset.num_episodes == 1 and dataset.fps == 10
    assert dataset.meta.camera_keys == [CAMERA_KEY] and dataset.meta.video_keys == []
    assert dataset.features[CAMERA_KEY]["shape"] == (576, 768, 3)
    info = json.loads((out / "meta" / "info.json").read_text())
    assert info["carpe"]["decision_sources"] == DECISION_SOURCE_CODES
    assert info["carpe"]["fps"] == session.fps and info["carpe"]["session"] == "pets.mcap"
    assert not (out / "images").exists()  # the temporary PNG files are inside the parquet data

    decisions = [decision for decision, _ in islice(session.decisions(), FRAMES)]
    seen = set()
    for index in range(FRAMES):
        item, decision = dataset[index], decisions[index]
        assert item["task"] == "follow the target" and _value(item, "episode_index") == 0
        assert _value(item, FRAME_KEY) == decision.frame == _value(item, "frame_index") == index
        assert _value(item, STAMP_KEY) == decision.stamp_ns
        assert _value(item, "timestamp") == pytest.approx(index / 10, abs=1e-6)  # LeRobot's clock: index / fps
        assert _value(item, PRESENT_KEY) == (decision.box is not None)
        assert _value(item, SOURCE_KEY) == DECISION_SOURCE_CODES[decision.source]
        box = item[BOX_KEY].numpy()
        if decision.box is None:
            assert np.isnan(box).all() and _value(item, TARGET_ID_KEY) == -1
        else:
            np.testing.assert_array_equal(box, np.asarray(decision.box, np.float32))
            assert _value(item, TARGET_ID_KEY) == decision.target_id
        for key, value in ((DISTANCE_KEY, decision.distance), (THRESHOLD_KEY, decision.threshold)):
            got = _value(item, key)  # stored float64; lerobot's tensors are float32
            assert np.isnan(got) if value is None else got == np.float32(value)
        assert tuple(item[CAMERA_KEY].shape) == (3, 576, 768)
        seen.add((decision.source, decision.distance is None))
    assert {source for source, _ in seen} >= {"mot", "none"} and {absent for _, absent in seen} == {True, False}


def test_runs_as_a_source(pets_session, exported, tmp_path):
    out, _ = exported
    session = Session(pets_session)
    source = LeRobotSource(out)
    assert source.camera_key == CAMERA_KEY
    assert (source.info.width, source.info.height, source.info.num_frames, source.fps) == (768, 576, FRAMES, 10.0)
    recorded = list(islice(session.frames([session.image_topic()]), 3))
    for frame, (index, stamp, bundle) in zip(source, recorded, strict=False):
        assert (frame.index, frame.stamp_ns) == (index, stamp)
        np.testing.assert_array_equal(frame.image, decode_image(bundle[session.image_topic()]))  # lossless, BGR

    decisions = tmp_path / "decisions.jsonl"
    args = ["run", str(out), "--target", PETS_TARGET, "--max-frames", str(RUN_FRAMES), "--quiet"]
    result = CliRunner().invoke(main, [*args, "--decisions", str(decisions)])
    assert result.exit_code == 0, result.output
    assert f"lerobot:pets-dataset:{CAMERA_KEY}: {RUN_FRAMES} frames at 10 fps" in result.output
    records = [json.loads(line) for line in decisions.read_text().splitlines()]
    expected = session.decision_records()[:RUN_FRAMES]
    assert [(r["frame"], r["stamp_ns"]) for r in records] == [(r["frame"], r["stamp_ns"]) for r in expected]
    assert sum(r["target_id"] is not None for r in records) > RUN_FRAMES // 2  # the box@0 target is followed


def test_export_refuses_existing_output_and_bad_sessions(pets_session, tmp_path):
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "keep.txt").write_text("mine")
    with pytest.raises(ExportError, match="exists and is not empty"):
        export_session(pets_session, taken, progress=False)
    result = CliRunner().invoke(main, ["export", "lerobot", str(pets_session), "--out", str(taken), "--quiet"])
    assert result.exit_code == 1 and "Error:" in result.output and "never overwrites" in result.output
    assert [p.name for p in taken.iterdir()] == ["keep.txt"] and (taken / "keep.txt").read_text() == "mine"
    (tmp_path / "file").write_text("x")
    with pytest.raises(ExportError, match="not a folder"):
        export_session(pets_session, tmp_path / "file", progress=False)
    with pytest.raises(ExportError, match="does not exist"):
        export_session(pets_session, tmp_path / "no" / "such", progress=False)
    garbage = tmp_path / "garbage.mcap"
    garbage.write_bytes(b"not an mcap file at all")
    with pytest.raises(ExportError):
        export_session(garbage, tmp_path / "out", progress=False)
    no_images = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "no-images.mcap", 3, ["record.image_format=none"])
    with pytest.raises(ExportError, match="without images"):
        export_session(no_images, tmp_path / "out", progress=False)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file", "garbage.mcap", "no-images.mcap", "taken"]

    empty = tmp_path / "empty"  # an existing empty folder is taken, with a repo id of one's own
    empty.mkdir()
    result = export_session(pets_session, empty, repo_id="me/pets", progress=False, max_frames=2)
    assert result["frames"] == 2 and result["repo_id"] == "me/pets" and (empty / "meta" / "info.json").is_file()
    assert not [p for p in tmp_path.iterdir() if p.name.startswith(".")]  # no partial folder left


def test_source_refuses_what_is_not_a_dataset(exported, tmp_path):
    out, _ = exported
    with pytest.raises(SourceError, match="not found"):
        LeRobotSource(tmp_path / "missing")
    assert not (tmp_path / "missing").exists()  # lerobot would have created it
    with pytest.raises(SourceError, match="is not a LeRobot dataset: no meta/info.json"):
        LeRobotSource(tmp_path)
    (tmp_path / "meta").mkdir()
    (tmp_path / "meta" / "info.json").write_text("{ broken")
    result = CliRunner().invoke(main, ["run", str(tmp_path), "--max-frames", "1", "--quiet"])
    assert result.exit_code == 1 and "not readable JSON" in result.output
    info = json.loads((out / "meta" / "info.json").read_text())
    (tmp_path / "meta" / "info.json").write_text(json.dumps(info))  # meta only: lerobot would go to the hub
    with pytest.raises(SourceError, match="incomplete .*meta/tasks.parquet.*data/"):
        LeRobotSource(tmp_path)
    with pytest.raises(SourceError, match=f"no camera feature 'left'; found: {CAMERA_KEY} \\(image\\)"):
        LeRobotSource(out, camera_key="left")
    with pytest.raises(SourceError, match=r"no episode 3; it has 1 \(0..0\)"):
        LeRobotSource(out, episode=3)
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--camera-key", "x", "--quiet"])
    assert result.exit_code == 1 and "for LeRobot dataset sources" in result.output
    help_text = CliRunner().invoke(main, ["export", "lerobot", "--help"])
    assert help_text.exit_code == 0 and "--repo-id" in help_text.output
