"""Bad input gets a clear error or a defined decision, never a crash or a silent wrong answer."""

from __future__ import annotations

import numpy as np
import pytest
from click.testing import CliRunner

from carpe.cli import main
from carpe.config import ExtractorConfig
from carpe.sources import ImageSequenceSource, SourceError, open_source
from carpe.targets import TargetError, parse_target
from carpe.types import Frame, Tracks
from tests.conftest import PETS_VIDEO, needs_pets


def test_unreadable_video(tmp_path):
    garbage = tmp_path / "garbage.mp4"
    garbage.write_bytes(b"this is not a video" * 100)
    with pytest.raises(SourceError, match="cannot read video"):
        open_source(str(garbage))
    result = CliRunner().invoke(main, ["run", str(garbage), "--quiet"])
    assert result.exit_code == 1 and "cannot read video" in result.output and "Traceback" not in result.output


def test_missing_source():
    result = CliRunner().invoke(main, ["run", "no/such/video.mp4", "--quiet"])
    assert result.exit_code == 1 and "source not found" in result.output


def test_image_sequence_without_seqinfo(tmp_path):
    with pytest.raises(SourceError, match="no readable seqinfo.ini"):
        ImageSequenceSource(tmp_path)


def test_image_sequence_source(tmp_path):
    import cv2

    (tmp_path / "img1").mkdir()
    for index in range(3):
        cv2.imwrite(str(tmp_path / "img1" / f"{index + 1:06d}.jpg"), np.full((40, 60, 3), 50 * index, np.uint8))
    (tmp_path / "seqinfo.ini").write_text("[Sequence]\nname=t\nimDir=img1\nframeRate=4\nimExt=.jpg\n")
    frames = list(open_source(str(tmp_path)))
    assert [f.index for f in frames] == [0, 1, 2]
    assert [f.stamp_ns for f in frames] == [0, 250_000_000, 500_000_000]


@pytest.mark.parametrize("text", ["box:1,2,3@0", "box:1,2,0,5@0", "face:", "largest", "-3"])
def test_malformed_target_specs(text):
    with pytest.raises(TargetError):
        parse_target(text)


def test_empty_gallery_is_a_clear_error():
    from carpe.perception.faces import FaceGallery, GalleryError

    with pytest.raises(GalleryError):
        FaceGallery().match(np.zeros((1, 128)))


@needs_pets
def test_a_run_with_an_empty_gallery_is_a_clear_error(tmp_path):
    from carpe.perception.faces import FaceGallery

    empty = tmp_path / "empty.json"
    FaceGallery().save(empty)
    result = CliRunner().invoke(
        main, ["run", str(PETS_VIDEO), "--target", "face:anyone", "--gallery", str(empty), "--quiet"]
    )
    assert result.exit_code == 1 and "not enrolled" in result.output and "nobody" in result.output


def test_corrupt_gallery_file(tmp_path):
    bad = tmp_path / "bad.json"
    bad.write_text("{not json")
    result = CliRunner().invoke(main, ["faces", "list", "--gallery", str(bad)])
    assert result.exit_code == 1 and "Traceback" not in result.output


def test_boxes_at_and_beyond_the_border_are_embedded():
    from carpe.perception.extractor import build_extractor

    extractor = build_extractor(ExtractorConfig())
    frame = Frame(0, 0, np.random.default_rng(0).integers(0, 255, (120, 80, 3), dtype=np.uint8))
    boxes = [[-20, -10, 30, 60], [60, 90, 200, 300], [79.5, 119.5, 80, 120], [10, 10, 10, 10]]
    tracks = Tracks(0, np.arange(1, 5), np.array(boxes, dtype=float), np.ones(4))
    embeddings = extractor.extract(frame, tracks)
    assert embeddings.vectors.shape == (4, 512) and np.all(np.isfinite(embeddings.vectors))


@needs_pets
def test_black_frames_give_no_target_not_a_crash(tmp_path):
    """A video of black frames: no people, so every decision is 'none'."""
    import cv2

    path = tmp_path / "black.avi"
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 5, (160, 120))
    for _ in range(5):
        writer.write(np.zeros((120, 160, 3), np.uint8))
    writer.release()
    decisions = tmp_path / "d.jsonl"
    result = CliRunner().invoke(main, ["run", str(path), "--quiet", "--decisions", str(decisions)])
    assert result.exit_code == 3, result.output  # nobody to follow: no result to trust, but every output written
    lines = decisions.read_text().splitlines()
    assert len(lines) == 5 and all('"source":"none"' in line for line in lines)
