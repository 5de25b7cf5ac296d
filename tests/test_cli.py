"""The `carpe` command line: help everywhere, clear errors, real runs on short real clips."""

from __future__ import annotations

import json
import math
import shutil

import pytest
from click.testing import CliRunner

from carpe import models
from carpe.cli import main
from tests.conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, needs_pets

COMMANDS = [
    [],
    ["run"],
    ["eval"],
    ["targets"],
    ["faces"],
    ["faces", "enroll"],
    ["faces", "list"],
    ["models"],
    ["models", "list"],
    ["models", "verify"],
    ["models", "pull"],
    ["config"],
    ["info"],
    ["recover"],
    ["export"],
    ["export", "ros2"],
    ["replay"],
    ["diff"],
    ["report"],
    ["sweep"],
    ["harvest"],
    ["adapt"],
]


def run_pets(frames: int, *args: str):
    """`carpe run` on the first `frames` PETS frames following gt person 1+19, picked at first appearance."""
    return run_pets_source(str(PETS_VIDEO), frames, *args)


def run_pets_source(source: str, frames: int, *args: str):
    """`carpe run` on SOURCE (PETS frames from a video, a bag, ...), following gt person 1+19."""
    target = ["--target", PETS_TARGET, "--max-frames", str(frames), "--quiet"]
    return CliRunner().invoke(main, ["run", source, *target, *args])


@pytest.mark.parametrize("command", COMMANDS, ids=lambda c: " ".join(c) or "carpe")
def test_every_command_has_help(command):
    result = CliRunner().invoke(main, [*command, "--help"])
    assert result.exit_code == 0, result.output
    assert "Usage:" in result.output


def test_models_verify_checks_every_registered_file():
    result = CliRunner().invoke(main, ["models", "verify"])
    if any(models.find(name) is None for name in models.REGISTRY):
        pytest.skip("not every model file is present here")
    assert result.exit_code == 0, result.output
    # every file, then the int8 extractor's start-up check on this machine (its measured agreement, and the CPU)
    assert result.output.count("OK ") == len(models.REGISTRY) + 1
    assert "int8 v4: int8 vs float cosine on 64 calibration crops: mean" in result.output.splitlines()[-1]


def _corrupt_yolox(tmp_path, monkeypatch):
    """A copy of the YOLOX model with 16 bytes zeroed, first in the model search path (CARPE_MODELS)."""
    source = models.find("yolox_nano_416x416")
    if source is None:
        pytest.skip("YOLOX model not present")
    broken = tmp_path / "yolox_nano_416x416.onnx"
    shutil.copyfile(source, broken)
    with broken.open("r+b") as handle:
        handle.seek(1000)
        handle.write(b"\x00" * 16)
    monkeypatch.setenv("CARPE_MODELS", str(tmp_path))
    return broken


def test_corrupt_model_is_a_clear_error_naming_file_and_hash(tmp_path, monkeypatch):
    broken = _corrupt_yolox(tmp_path, monkeypatch)
    result = CliRunner().invoke(main, ["models", "verify", "yolox_nano_416x416"])
    assert result.exit_code == 1
    assert str(broken) in result.output and models.entry("yolox_nano_416x416").sha256 in result.output


@needs_pets
def test_a_run_with_a_corrupt_model_is_a_clear_error(tmp_path, monkeypatch):
    broken = _corrupt_yolox(tmp_path, monkeypatch)
    run = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--quiet", "--max-frames", "1"])
    assert run.exit_code == 1 and "corrupted" in run.output and str(broken) in run.output


def test_missing_model_is_a_clear_error(monkeypatch, tmp_path):
    monkeypatch.setattr(models, "search_dirs", lambda: [tmp_path])
    with pytest.raises(models.ModelError, match="not found: no file yolox_nano_416x416.onnx .sha256 695e750a"):
        models.resolve("yolox_nano_416x416")


def test_config_overrides_and_errors():
    result = CliRunner().invoke(main, ["config", "--set", "reid.threshold_k=3"])
    assert result.exit_code == 0 and json.loads(result.output)["reid"]["threshold_k"] == 3.0
    bad = CliRunner().invoke(main, ["config", "--set", "reid.no_such_key=1"])
    assert bad.exit_code == 1 and "unknown key 'no_such_key'" in bad.output
    wrong_type = CliRunner().invoke(main, ["config", "--set", "reid.confirm_frames=many"])
    assert wrong_type.exit_code == 1 and "expected int" in wrong_type.output


@needs_pets
def test_run_then_eval_on_a_short_clip(tmp_path):
    decisions = tmp_path / "d.jsonl"
    video = tmp_path / "annotated.mp4"
    result = run_pets(
        40, "--decisions", str(decisions), "--video", str(video), "--gt", str(PETS_GT), "--target-ids", "1,19"
    )
    assert result.exit_code == 0, result.output
    assert "40 frames at 10 fps" in result.output
    # `run --gt` scores CARPE-ID and the MOT-only baseline of the same run side by side
    header = next(line for line in result.output.splitlines() if line.startswith("metric"))
    assert header.split()[1:] == ["CARPE-ID", "MOT", "only"]
    assert video.stat().st_size > 10_000
    import cv2

    capture = cv2.VideoCapture(str(video))
    assert int(capture.get(cv2.CAP_PROP_FRAME_COUNT)) == 40
    capture.release()
    evaluated = CliRunner().invoke(
        main, ["eval", str(decisions), "--gt", str(PETS_GT), "--target-ids", "1,19", "--json"]
    )
    assert evaluated.exit_code == 0, evaluated.output
    figures = json.loads(evaluated.output)["d.jsonl"]
    assert figures["frames"] == 40 and figures["visible_frames"] == 40
    # measured 57.5 %: followed by its MOT ID for 2 s, then occluded by the lamp post and lost until frame 64
    assert 50.0 <= figures["visible_correct_pct"] <= 70.0
    # the rest are frames where the kept box, cut by the lamp post, overlaps the gt box by IoU < 0.5
    assert figures["wrong"] <= 20 and figures["reidentifications"] == 0


@needs_pets
def test_targets_contact_sheet(tmp_path):
    sheet = tmp_path / "sheet.jpg"
    result = CliRunner().invoke(main, ["targets", str(PETS_VIDEO), "--seconds", "1", "--out", str(sheet)])
    assert result.exit_code == 0, result.output
    import cv2

    image = cv2.imread(str(sheet))
    assert image is not None and image.shape[0] >= 200
    assert result.output.count("  id ") == 3  # the three people of PETS's first second (gt ids 9, 15, 19)


@needs_pets
def test_eval_needs_ground_truth(tmp_path):
    decisions = tmp_path / "d.jsonl"
    decisions.write_text(
        '{"frame":0,"stamp_ns":0,"target_id":null,"box":null,"source":"none","distance":null,"threshold":null}\n'
    )
    result = CliRunner().invoke(main, ["eval", str(decisions)])
    assert result.exit_code != 0 and "--gt" in result.output
    result = CliRunner().invoke(main, ["eval", str(decisions), "--gt", str(PETS_GT)])
    assert result.exit_code != 0 and "--target-ids" in result.output


@needs_pets
def test_ctrl_c_ends_a_run_cleanly_and_keeps_every_decision(tmp_path):
    """A real `carpe run` process gets SIGINT mid-video: exit 130, a summary, a valid decisions file."""
    import os
    import signal
    import subprocess
    import sys
    import time

    from carpe.decisions_io import read_decisions

    decisions = tmp_path / "d.jsonl"
    process = subprocess.Popen(
        [sys.executable, "-m", "carpe.cli", "run", str(PETS_VIDEO), "--quiet", "--decisions", str(decisions)],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline and (not decisions.exists() or decisions.read_text().count("\n") < 20):
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    output, _ = process.communicate(timeout=60)
    assert process.returncode == 130, output
    assert "interrupted" in output and "Traceback" not in output
    records = read_decisions(decisions)
    assert 20 <= len(records) < 795
    assert f"{len(records)} frames at 10 fps" in output


def test_a_signal_while_a_frame_is_written_stops_the_run_after_that_frame():
    """A real SIGINT / SIGTERM sent inside `held()` is kept until the block ends, then raised as the right kind."""
    import os
    import signal

    from carpe.runner import _signals_stop_the_run, _Terminated

    for signum, kind in ((signal.SIGINT, KeyboardInterrupt), (signal.SIGTERM, _Terminated)):
        written = []
        with pytest.raises(kind) as stopped, _signals_stop_the_run() as stops:
            with stops.held():
                os.kill(os.getpid(), signum)
                written.append("decision")  # still runs: the signal waits for the frame's outputs
                written.append("recording")
            written.append("next frame")  # never reached
        assert written == ["decision", "recording"]
        assert signum != signal.SIGINT or not isinstance(stopped.value, _Terminated)
        with pytest.raises(kind), _signals_stop_the_run():
            os.kill(os.getpid(), signum)  # outside held(): at once
            for _ in range(1000):
                pass
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # handlers restored


@needs_pets
def test_target_auto_and_by_id(tmp_path):
    """auto = the largest person in the first frame with people; an ID is followed as given."""
    from carpe.decisions_io import read_decisions

    auto = tmp_path / "auto.jsonl"
    by_id = tmp_path / "id.jsonl"
    for target, out in (("auto", auto), ("2", by_id)):
        result = CliRunner().invoke(
            main, ["run", str(PETS_VIDEO), "--target", target, "--max-frames", "5", "--quiet", "--decisions", str(out)]
        )
        assert result.exit_code == 0, result.output
    first = read_decisions(auto)[0]
    # in frame 0 the largest person is gt id 19, at 633,242 (42 x 81)
    from carpe.boxes import iou

    assert iou(first["box"], (633, 242, 675, 323)) >= 0.5
    assert all(r["target_id"] == 2 for r in read_decisions(by_id))


@needs_pets
def test_eval_with_gt_boxes_file_matches_mot_gt(tmp_path):
    """The same target written as a per-frame box file (zeros when absent) scores exactly as --gt does."""
    from replay.groundtruth import load_mot_gt

    decisions = tmp_path / "d.jsonl"
    result = run_pets(30, "--decisions", str(decisions))
    assert result.exit_code == 0, result.output
    gt = load_mot_gt(PETS_GT, [1, 19])
    lines = []
    for frame in range(30):
        box = gt.get(frame)
        x, y, w, h = (0, 0, 0, 0) if box is None else (box[0], box[1], box[2] - box[0], box[3] - box[1])
        lines.append(f"{frame} {x} {y} {w} {h}")
    boxes = tmp_path / "target.txt"
    boxes.write_text("\n".join(lines) + "\n")
    a = CliRunner().invoke(main, ["eval", str(decisions), "--gt-boxes", str(boxes), "--json"])
    b = CliRunner().invoke(main, ["eval", str(decisions), "--gt", str(PETS_GT), "--target-ids", "1,19", "--json"])
    assert a.exit_code == 0 and b.exit_code == 0, a.output + b.output
    figures_a, figures_b = json.loads(a.output)["d.jsonl"], json.loads(b.output)["d.jsonl"]
    figures_b.pop("wrong_on_other_person"), figures_a.pop("wrong_on_other_person")  # only MOT gt knows the others
    assert figures_a == figures_b


@needs_pets
def test_pose_is_part_of_each_decision_when_intrinsics_are_configured(tmp_path):
    from carpe.decisions_io import read_decisions

    out = tmp_path / "pose.jsonl"
    camera = [
        "camera.fx=700",
        "camera.fy=700",
        "camera.cx=384",
        "camera.cy=288",
        "camera.height_m=6",
        "camera.pitch_rad=0.6",
    ]
    result = run_pets(3, "--decisions", str(out), *sum((["--set", kv] for kv in camera), []))
    assert result.exit_code == 0, result.output
    for record in read_decisions(out):
        u = (record["box"][0] + record["box"][2]) / 2
        assert record["bearing_rad"] == pytest.approx(math.atan((u - 384) / 700), abs=1e-5)
        v = record["box"][3]
        expected = 6 / math.tan(math.atan((v - 288) / 700) + 0.6)
        assert record["distance_m"] == pytest.approx(expected, abs=1e-3)
    plain = tmp_path / "plain.jsonl"
    run_pets(3, "--decisions", str(plain))
    assert "bearing_rad" not in plain.read_text()
