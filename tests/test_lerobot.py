"""LeRobot: a recorded PETS session exported as a LeRobot dataset reads back through lerobot's own API with the
session's images and decisions, and runs as a `carpe run` source; bad outputs and folders are refused clearly.

The camera is a video feature by default (AV1, lossy): LeRobotDataset (torchcodec) and carpe's source (PyAV) must
give the same pixels for each row, close to the recorded JPEGs, and a run on it must decide as the session did within
what the codec's loss moves. With an image feature (PNG) everything is lossless and equal. A dataset written here
the community's way (lerobot's batch encoder, two episodes in one video file, no carpe columns) reads too.

The export writes the format itself (recorder/lerobot_writer.py, no lerobot or torch imported): for the same frames,
its files are checked against what lerobot's own API writes (`_export_through_lerobot`, the reference)."""

from __future__ import annotations

import json
import math
import re
import shutil
import subprocess
import sys
import textwrap
import time
import warnings
from itertools import islice
from pathlib import Path

import av
import cv2
import numpy as np
import pyarrow.parquet as pq
import pytest
from click.testing import CliRunner

from carpe.boxes import iou
from carpe.cli import main
from carpe.sources import SourceError
from recorder import codec, lerobot_writer
from recorder.commands import export_lerobot
from recorder.format import TOPIC_DECISION
from recorder.lerobot import (
    BOX_KEY,
    CAMERA_FEATURES,
    CAMERA_KEY,
    DECISION_SOURCE_CODES,
    DISTANCE_KEY,
    ENCODER_THREADS,
    FRAME_KEY,
    PRESENT_KEY,
    SOURCE_KEY,
    STAMP_KEY,
    TARGET_ID_KEY,
    TASK,
    THRESHOLD_KEY,
    LeRobotSource,
    carpe_info,
    dataset_features,
    export_session,
    frame_values,
)
from recorder.lerobot_video import DEFAULT_EXPORT_CODEC, EXPORT_CODECS, VideoCodecUnavailable, check_encoder
from recorder.ros2_export import ExportError
from recorder.session import Session
from recorder.video import ImageReader
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets, record_session

pytestmark = needs_pets

FRAMES = 40  # of the 200-frame session: PNG encoding is most of an image export's time (about 70 ms a frame)
RUN_FRAMES = 20
VIDEO = "videos/observation.images.camera/chunk-000/file-000.mp4"  # the export's one video file
MIN_PSNR_DB = 35.0  # AV1 at lerobot's crf 30 against the recorded JPEGs: 38.4-39 dB measured on PETS


@pytest.fixture(scope="module", autouse=True)
def datasets_cache(tmp_path_factory):
    """`datasets` copies every parquet file lerobot loads into its cache (~/.cache/huggingface): a temporary one."""
    import datasets.config

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(datasets.config, "HF_DATASETS_CACHE", tmp_path_factory.mktemp("hf-datasets-cache"))
        yield


@pytest.fixture(scope="module")
def exported(pets_session, tmp_path_factory) -> tuple[Path, dict]:
    """The first FRAMES frames of the session, the camera as a video feature (the default)."""
    out = tmp_path_factory.mktemp("lerobot") / "pets-dataset"
    return out, export_session(pets_session, out, max_frames=FRAMES, progress=False)


IMAGE_ROWS_PER_GROUP = 16  # the image export's row groups, made smaller so that FRAMES frames take three


@pytest.fixture(scope="module")
def exported_images(pets_session, tmp_path_factory) -> tuple[Path, dict]:
    """The same frames, the camera as an image feature (PNG in the parquet files, written 16 rows at a time)."""
    out = tmp_path_factory.mktemp("lerobot") / "pets-images"
    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(lerobot_writer, "IMAGE_ROWS_PER_GROUP", IMAGE_ROWS_PER_GROUP)
        return out, export_session(pets_session, out, max_frames=FRAMES, progress=False, camera_feature="image")


def _value(item: dict, key: str):
    return item[key].item()


def _bgr(tensor) -> np.ndarray:
    """LeRobotDataset's C x H x W float RGB (uint8 / 255) back to H x W x 3 uint8 BGR, exactly."""
    return cv2.cvtColor(np.rint(tensor.numpy().transpose(1, 2, 0) * 255.0).astype(np.uint8), cv2.COLOR_RGB2BGR)


def _recorded_images(session: Session, count: int) -> list[np.ndarray]:
    topic = session.image_topic()
    images = ImageReader(session, topic)
    return [images.image(i, stamp, bundle[topic]) for i, stamp, bundle in islice(session.frames([topic]), count)]


def test_video_export_reads_back_through_lerobot(pets_session, exported):
    """LeRobotDataset with its default video backend (torchcodec, the system's FFmpeg) gives, for every row, the
    frame carpe's source (PyAV, its own FFmpeg) gives: the same pixels, not merely close ones."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, result = exported
    assert result == {
        "frames": FRAMES,
        "episode_index": 0,
        "skipped_frames": 0,
        "repo_id": "carpe/pets",
        "fps": 10,
        "camera_feature": "video",
        "vcodec": "libsvtav1",
    }
    assert sorted(p.name for p in out.iterdir()) == ["data", "meta", "videos"]  # no PNG or temporary files left
    dataset = LeRobotDataset(result["repo_id"], root=out)
    assert dataset.video_backend == "torchcodec"
    assert dataset.meta.video_keys == [CAMERA_KEY] and dataset.features[CAMERA_KEY]["info"]["video.codec"] == "av1"
    _check_rows(Session(pets_session), dataset)
    recorded = _recorded_images(Session(pets_session), FRAMES)
    for index, frame in enumerate(LeRobotSource(out)):
        np.testing.assert_array_equal(_bgr(dataset[index][CAMERA_KEY]), frame.image, err_msg=f"row {index}")
        assert cv2.PSNR(recorded[index], frame.image) > MIN_PSNR_DB, index
    assert index == FRAMES - 1


def test_image_export_reads_back_through_lerobot(pets_session, exported_images):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    out, result = exported_images
    assert (result["camera_feature"], result["vcodec"]) == ("image", None)
    dataset = LeRobotDataset(result["repo_id"], root=out, video_backend="pyav")
    assert dataset.meta.camera_keys == [CAMERA_KEY] and dataset.meta.video_keys == []
    assert not (out / "images").exists() and not (out / "videos").exists()  # the PNG files are in the parquet data
    _check_rows(Session(pets_session), dataset)
    for index, image in enumerate(_recorded_images(Session(pets_session), 3)):
        np.testing.assert_array_equal(_bgr(dataset[index][CAMERA_KEY]), image)  # lossless


def _check_rows(session: Session, dataset) -> None:
    """Every row of a FRAMES-frame export holds the session's decision of that frame."""
    assert len(dataset) == FRAMES and dataset.num_episodes == 1 and dataset.fps == 10
    assert dataset.meta.camera_keys == [CAMERA_KEY]
    assert dataset.features[CAMERA_KEY]["shape"] == (576, 768, 3)
    info = dataset.meta.info
    assert info["carpe"]["decision_sources"] == DECISION_SOURCE_CODES
    assert info["carpe"]["fps"] == session.fps and info["carpe"]["session"] == "pets.mcap"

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


# -- the writer against lerobot's own API ------------------------------------------------------------------


def _export_through_lerobot(session_path: Path, out: Path, frames: int, camera_feature: str) -> Path:
    """The reference: a session's first `frames` frames written through lerobot 0.4.4's own API, as carpe's export
    wrote them before it wrote the format itself: LeRobotDataset.create, add_frame per frame, save_episode,
    finalize; a video camera through lerobot's streaming encoder with the export's threads, an image one as PNG."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset
    from lerobot.utils.utils import SuppressProgressBars

    session = Session(session_path)
    topic, video = session.image_topic(), camera_feature == "video"
    dataset = None
    images = ImageReader(session, topic)
    for index, stamp, bundle in islice(session.frames([topic, TOPIC_DECISION]), frames):
        rgb = cv2.cvtColor(images.image(index, stamp, bundle[topic]), cv2.COLOR_BGR2RGB)
        if dataset is None:
            features = dataset_features(*rgb.shape[:2], camera_feature)
            dataset = LeRobotDataset.create(
                "carpe/reference",
                round(session.fps),
                features=features,
                root=out,
                use_videos=video,
                video_backend="pyav",
                image_writer_threads=0 if video else 2,
                streaming_encoding=video,
                encoder_threads=ENCODER_THREADS,
                vcodec=DEFAULT_EXPORT_CODEC,
            )
            dataset.meta.info["carpe"] = carpe_info(session, session_path, topic)
        if video:  # lerobot's encoder drops a frame when its queue stays full for 0.1 s: wait for room instead
            encoder = dataset._streaming_encoder
            for key, queued in encoder._frame_queues.items():  # none before the first frame
                while queued.qsize() >= 8 and encoder._threads[key].is_alive():
                    time.sleep(0.002)
        decision, _ = codec.decision_from_pb(bundle[TOPIC_DECISION])
        dataset.add_frame({CAMERA_KEY: rgb, **frame_values(decision), "task": TASK})
    # numpy >= 2.4: datasets' Value encoder refuses the 1-element arrays add_frame wants; stored as lerobot stores
    # its own scalar columns (timestamp, frame_index)
    for key, feature in features.items():
        if key != CAMERA_KEY and tuple(feature["shape"]) == (1,):
            dataset.episode_buffer[key] = [value[0] for value in dataset.episode_buffer[key]]
    with warnings.catch_warnings(), SuppressProgressBars():
        warnings.filterwarnings("ignore", "Converting input from bool", RuntimeWarning)
        dataset.save_episode()
    dataset.finalize()
    dataset.stop_image_writer()
    shutil.rmtree(out / "images", ignore_errors=True)  # emptied: an image camera's PNG files are in the parquet data
    return out


@pytest.fixture(scope="module")
def lerobot_video(pets_session, tmp_path_factory) -> Path:
    return _export_through_lerobot(pets_session, tmp_path_factory.mktemp("lerobot") / "reference", FRAMES, "video")


@pytest.fixture(scope="module")
def lerobot_images(pets_session, tmp_path_factory) -> Path:
    return _export_through_lerobot(pets_session, tmp_path_factory.mktemp("lerobot") / "reference", FRAMES, "image")


def _nan_equal(value):
    """A value with NaN replaced by a marker, so that == says equal for NaN against NaN (and only NaN)."""
    if isinstance(value, float) and math.isnan(value):
        return "<NaN>"
    if isinstance(value, list):
        return [_nan_equal(item) for item in value]
    if isinstance(value, dict):
        return {key: _nan_equal(item) for key, item in value.items()}
    return value


def _files(root: Path) -> list[str]:
    return sorted(str(path.relative_to(root)) for path in root.rglob("*") if path.is_file())


def _assert_same_parquet(ours: Path, theirs: Path) -> None:
    """The same columns, in order, of the same Arrow types, with the same values (NaN equal to NaN)."""
    mine, reference = pq.read_table(ours), pq.read_table(theirs)
    assert mine.schema.remove_metadata() == reference.schema.remove_metadata(), ours.name
    assert _nan_equal(mine.to_pylist()) == _nan_equal(reference.to_pylist()), ours.name


def _assert_writes_what_lerobot_writes(ours: Path, theirs: Path) -> None:
    """Every file of an export against lerobot's of the same frames. Allowed to differ: the data parquet's
    "huggingface" metadata has no "fingerprint" (datasets' cache key of lerobot's in-memory table, made anew by
    datasets when it loads the file), and how its rows are grouped in the file (see recorder/lerobot_writer.py)."""
    assert _files(ours) == _files(theirs)
    # info.json and stats.json: equal, the statistics exactly (the writer does lerobot's arithmetic, step by step)
    for name in ("info.json", "stats.json"):
        mine, reference = (json.loads((root / "meta" / name).read_text()) for root in (ours, theirs))
        assert _nan_equal(mine) == _nan_equal(reference), name
    # tasks: the same pandas frame on reading (the task is its index), from the same Arrow schema and metadata
    tasks = "meta/tasks.parquet"
    assert pq.read_schema(ours / tasks) == pq.read_schema(theirs / tasks)
    assert pq.read_schema(ours / tasks).metadata == pq.read_schema(theirs / tasks).metadata  # pandas' index
    _assert_same_parquet(ours / tasks, theirs / tasks)
    episodes = "meta/episodes/chunk-000/file-000.parquet"
    _assert_same_parquet(ours / episodes, theirs / episodes)  # the statistics' columns included
    data = "data/chunk-000/file-000.parquet"
    _assert_same_parquet(ours / data, theirs / data)  # an image camera's PNG bytes included
    mine, reference = (json.loads(pq.read_schema(root / data).metadata[b"huggingface"]) for root in (ours, theirs))
    assert mine["info"] == reference["info"] and set(reference) == {"info", "fingerprint"} and set(mine) == {"info"}


def _decoded(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as container:
        return [frame.to_ndarray(format="rgb24") for frame in container.decode(video=0)]


def test_video_export_writes_what_lerobot_writes(exported, lerobot_video):
    out, _ = exported
    _assert_writes_what_lerobot_writes(out, lerobot_video)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats[CAMERA_KEY]["count"] == [FRAMES * 116 * 154]  # lerobot counts a video's pixels, every frame's
    mine, reference = _decoded(out / VIDEO), _decoded(lerobot_video / VIDEO)
    assert len(mine) == len(reference) == FRAMES
    for index, (frame, expected) in enumerate(zip(mine, reference, strict=True)):
        np.testing.assert_array_equal(frame, expected, err_msg=f"frame {index}")
    assert (out / VIDEO).read_bytes() == (lerobot_video / VIDEO).read_bytes()  # the same encoder, the same calls


def test_image_export_writes_what_lerobot_writes(exported_images, lerobot_images):
    out, _ = exported_images
    _assert_writes_what_lerobot_writes(out, lerobot_images)
    stats = json.loads((out / "meta" / "stats.json").read_text())
    assert stats[CAMERA_KEY]["count"] == [FRAMES]  # all 40 sampled: lerobot samples at least 100 frames
    groups = pq.ParquetFile(out / "data/chunk-000/file-000.parquet").metadata
    assert [groups.row_group(i).num_rows for i in range(groups.num_row_groups)] == [16, 16, 8]  # lerobot's: [40]


def test_the_export_command_imports_neither_torch_nor_lerobot(pets_session, tmp_path):
    """`carpe export lerobot` (both camera features, 3 frames each) in a fresh interpreter: none of torch,
    torchvision, lerobot or datasets is imported."""
    script = textwrap.dedent(
        """
        import functools, sys
        import recorder.lerobot
        from carpe.cli import main

        # the command calls recorder.lerobot.export_session: 3 frames of the session are enough
        recorder.lerobot.export_session = functools.partial(recorder.lerobot.export_session, max_frames=3)
        for feature in ("video", "image"):
            try:
                main(["export", "lerobot", sys.argv[1], "--out", f"{sys.argv[2]}/{feature}", "--quiet",
                      "--camera-feature", feature])
            except SystemExit as done:
                assert done.code == 0, done.code
        print(sorted({name.split(".")[0] for name in sys.modules} & {"torch", "torchvision", "lerobot", "datasets"}))
        """
    )
    done = subprocess.run(
        [sys.executable, "-c", script, str(pets_session), str(tmp_path)], capture_output=True, text=True, timeout=120
    )
    assert done.returncode == 0, done.stdout + done.stderr
    assert done.stdout.strip().splitlines()[-1] == "[]", done.stdout
    assert json.loads((tmp_path / "video" / "meta" / "info.json").read_text())["total_frames"] == 3
    assert json.loads((tmp_path / "image" / "meta" / "info.json").read_text())["total_frames"] == 3


def test_image_dataset_runs_as_a_source(pets_session, exported_images, tmp_path):
    out, _ = exported_images
    session = Session(pets_session)
    source = LeRobotSource(out)
    assert source.camera_key == CAMERA_KEY
    assert (source.info.width, source.info.height, source.info.num_frames, source.fps) == (768, 576, FRAMES, 10.0)
    recorded = list(islice(session.frames([session.image_topic()]), 3))
    images = ImageReader(session)
    for frame, (index, stamp, bundle) in zip(source, recorded, strict=False):
        assert (frame.index, frame.stamp_ns) == (index, stamp)
        np.testing.assert_array_equal(frame.image, images.image(index, stamp, bundle[images.topic]))  # lossless, BGR

    decisions = tmp_path / "decisions.jsonl"
    args = ["run", str(out), "--target", PETS_TARGET, "--max-frames", str(RUN_FRAMES), "--quiet"]
    result = CliRunner().invoke(main, [*args, "--decisions", str(decisions)])
    assert result.exit_code == 0, result.output
    assert f"lerobot:pets-images:{CAMERA_KEY}: {RUN_FRAMES} frames at 10 fps" in result.output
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
    with pytest.raises(SourceError, match=f"no camera feature 'left'; found: {CAMERA_KEY} \\(video\\)"):
        LeRobotSource(out, camera_key="left")
    with pytest.raises(SourceError, match=r"no episode 3; it has 1 \(0..0\)"):
        LeRobotSource(out, episode=3)
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--camera-key", "x", "--quiet"])
    assert result.exit_code == 1 and "for LeRobot dataset sources" in result.output
    help_text = CliRunner().invoke(main, ["export", "lerobot", "--help"])
    assert help_text.exit_code == 0 and "--repo-id" in help_text.output
    assert "--camera-feature [video|image]" in help_text.output and "[default: video]" in help_text.output
    # the command's choices are written out (commands.py imports neither module): they must stay these
    choices = {param.name: list(getattr(param.type, "choices", [])) for param in export_lerobot.params}
    assert choices["camera_feature"] == list(CAMERA_FEATURES) and choices["vcodec"] == list(EXPORT_CODECS)


# -- video features: a run on them, a dataset written the community's way, damaged and foreign videos --------


def test_video_dataset_runs_through_carpe_run(pets_session, exported, tmp_path):
    """`carpe run DATASET` on the video export decides as the session did, within what AV1's loss moves.

    Asserted: the session's frames and stamps exactly; the target's presence and MOT id the same in at least 90 %
    of the frames (measured: all 40); where both have a box, IoU >= 0.8 (measured >= 0.87, median 0.97). Not
    asserted: re-ID distances, which follow the embeddings of slightly different pixels (they differ by up to 0.7)."""
    out, _ = exported
    decisions = tmp_path / "decisions.jsonl"
    args = ["run", str(out), "--target", PETS_TARGET, "--decisions", str(decisions), "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    assert f"lerobot:pets-dataset:{CAMERA_KEY}: {FRAMES} frames at 10 fps" in result.output
    records = [json.loads(line) for line in decisions.read_text().splitlines()]
    expected = Session(pets_session).decision_records()[:FRAMES]
    assert [(r["frame"], r["stamp_ns"]) for r in records] == [(r["frame"], r["stamp_ns"]) for r in expected]
    same = [got["target_id"] == want["target_id"] for got, want in zip(records, expected, strict=True)]
    assert sum(same) >= 0.9 * FRAMES, same
    overlaps = [
        iou(got["box"], want["box"]) for got, want in zip(records, expected, strict=True) if got["box"] and want["box"]
    ]
    assert len(overlaps) >= FRAMES // 2 and min(overlaps) >= 0.8 and np.median(overlaps) >= 0.9, overlaps


COMMUNITY_CAMERA = "observation.images.front"
EPISODE_FRAMES = 6


@pytest.fixture(scope="module")
def community_dataset(pets_session, tmp_path_factory) -> Path:
    """A dataset written as LeRobot's recording scripts write one, not by carpe: lerobot's default (batch) video
    encoding, a camera named otherwise, a state vector, no carpe columns, and two episodes of EPISODE_FRAMES frames,
    which lerobot puts one after the other in one video file (the second starts at from_timestamp > 0)."""
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    root = tmp_path_factory.mktemp("lerobot") / "community"
    images = _recorded_images(Session(pets_session), 2 * EPISODE_FRAMES)
    features = {
        COMMUNITY_CAMERA: {"dtype": "video", "shape": (576, 768, 3), "names": ["height", "width", "channels"]},
        "observation.state": {"dtype": "float32", "shape": (2,), "names": ["x", "y"]},
    }
    dataset = LeRobotDataset.create("someone/walk", 10, features=features, root=root)
    for episode in range(2):
        for index in range(EPISODE_FRAMES):
            rgb = cv2.cvtColor(images[episode * EPISODE_FRAMES + index], cv2.COLOR_BGR2RGB)
            state = np.array([episode, index], dtype=np.float32)
            dataset.add_frame({COMMUNITY_CAMERA: rgb, "observation.state": state, "task": "walk"})
        dataset.save_episode()
    dataset.finalize()
    return root


def test_community_video_dataset_reads_episode_by_episode(community_dataset):
    from lerobot.datasets.lerobot_dataset import LeRobotDataset

    with pytest.raises(SourceError, match=r"2 episodes, pass one \(0..1\)"):
        LeRobotSource(community_dataset)
    with pytest.raises(SourceError, match=rf"no camera feature 'left'; found: {COMMUNITY_CAMERA} \(video\)"):
        LeRobotSource(community_dataset, camera_key="left", episode=0)
    for episode in (0, 1):
        dataset = LeRobotDataset("someone/walk", root=community_dataset, episodes=[episode])
        start = dataset.meta.episodes[episode][f"videos/{COMMUNITY_CAMERA}/from_timestamp"]
        assert (start > 0) == (episode == 1)  # the second episode is further into the same file
        source = LeRobotSource(community_dataset, episode=episode)
        assert source.info.description == f"lerobot:community:{COMMUNITY_CAMERA}:episode {episode}"
        assert (source.info.num_frames, source.fps) == (EPISODE_FRAMES, 10.0)
        frames = list(source)
        assert [frame.stamp_ns for frame in frames] == [index * 100_000_000 for index in range(EPISODE_FRAMES)]
        for index, frame in enumerate(frames):
            np.testing.assert_array_equal(frame.image, _bgr(dataset[index][COMMUNITY_CAMERA]), f"{episode}:{index}")
    result = CliRunner().invoke(main, ["run", str(community_dataset), "--episode", "1", "--quiet"])
    assert result.exit_code == 0, result.output
    assert f"lerobot:community:{COMMUNITY_CAMERA}:episode 1: {EPISODE_FRAMES} frames" in result.output


def _copy_with_video(exported, tmp_path: Path, damage) -> Path:
    """A copy of the video export whose video file `damage(bytes) -> bytes | None` rewrites (None: removes it)."""
    out, _ = exported
    copy = tmp_path / "copy"
    shutil.copytree(out, copy)
    data = damage((copy / VIDEO).read_bytes())
    if data is None:
        (copy / VIDEO).unlink()
    else:
        (copy / VIDEO).write_bytes(data)
    return copy


def test_missing_or_truncated_video_is_one_clear_error(exported, tmp_path):
    missing = _copy_with_video(exported, tmp_path / "missing", lambda data: None)
    result = CliRunner().invoke(main, ["run", str(missing), "--quiet"])
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1, result.output
    assert f"{CAMERA_KEY}'s video for episode 0 is missing ({VIDEO})" in result.output
    # nothing fetched or written: lerobot itself would download a missing video from the hub
    assert sorted(p.name for p in missing.iterdir()) == ["data", "meta", "videos"]
    assert not list((missing / "videos").rglob("*.mp4"))

    truncated = _copy_with_video(exported, tmp_path / "truncated", lambda data: data[: len(data) // 2])
    with pytest.raises(SourceError, match=r"cannot open video .*file-000.mp4 .*truncated, damaged or not a video"):
        LeRobotSource(truncated)


def test_damaged_video_fails_at_its_frame_and_keeps_the_decisions_before(exported, tmp_path):
    """Garbage in the middle of the video: the run stops with one line naming the file and the time of the first
    frame it cannot give, and the decisions of every frame before it are in the decisions file."""

    def scramble(data: bytes) -> bytes:
        middle = len(data) // 2
        noise = np.random.default_rng(1).integers(0, 256, 20_000, dtype=np.uint8).tobytes()
        return data[:middle] + noise + data[middle + len(noise) :]

    damaged = _copy_with_video(exported, tmp_path, scramble)
    decisions = tmp_path / "decisions.jsonl"
    result = CliRunner().invoke(main, ["run", str(damaged), "--decisions", str(decisions), "--quiet"])
    assert result.exit_code == 1 and len(result.output.strip().splitlines()) == 1, result.output
    found = re.search(r"file-000.mp4 is damaged before its frame at (\d+\.\d+) s", result.output)
    assert found, result.output
    lost_from = round(float(found.group(1)) * 10)  # 10 fps, from 0 s
    assert 0 < lost_from < FRAMES
    frames = [json.loads(line)["frame"] for line in decisions.read_text().splitlines()]
    assert frames == list(range(lost_from))


def test_video_in_a_codec_that_cannot_be_decoded(exported, tmp_path):
    """The video's sample entry renamed from AV1 ('av01') to a codec nobody knows: VideoCodecUnavailable, one line."""
    foreign = _copy_with_video(exported, tmp_path, lambda data: data.replace(b"av01", b"zzzz"))
    with pytest.raises(VideoCodecUnavailable, match=r"meta/info.json says av1\) that PyAV .*FFmpeg cannot decode"):
        LeRobotSource(foreign)
    result = CliRunner().invoke(main, ["run", str(foreign), "--quiet"])
    assert result.exit_code == 1 and "cannot decode" in result.output and len(result.output.strip().splitlines()) == 1


def test_export_refuses_a_codec_or_feature_it_cannot_write(pets_session, tmp_path):
    with pytest.raises(VideoCodecUnavailable, match="no such encoder; choose one of libsvtav1, h264, hevc"):
        check_encoder("no-such-encoder")
    with pytest.raises(ExportError, match="video codec 'mpeg4': choose one of libsvtav1, h264, hevc"):
        export_session(pets_session, tmp_path / "out", vcodec="mpeg4", progress=False)
    with pytest.raises(ExportError, match="camera feature 'depth': choose one of video, image"):
        export_session(pets_session, tmp_path / "out", camera_feature="depth", progress=False)
    args = ["export", "lerobot", str(pets_session), "--out", str(tmp_path / "out"), "--vcodec", "vp9"]
    assert CliRunner().invoke(main, args).exit_code == 2  # click's usage error
    assert list(tmp_path.iterdir()) == []
