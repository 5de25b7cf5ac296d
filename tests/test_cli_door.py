"""The CLI's front door, as a script meets it: every bad value refused in one line before any work, exit statuses a
script can trust, one overwrite rule, one box convention, JSON where a script wants it, plain progress lines off a
terminal. Real `python -m carpe` processes on a few real PETS frames.

"Before the models load" is shown with a corrupt YOLOX first on the model search path (CARPE_MODELS): a check made
after the models load would end in the model's "corrupted" error instead of its own line."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import cv2
import pytest

from carpe import models
from carpe.decisions_io import read_decisions
from carpe.targets import parse_target
from tests.conftest import FACES, PETS_GT, PETS_VIDEO, needs_faces, needs_pets

ROOT = Path(__file__).resolve().parents[1]
EXISTS = "exists (pass --overwrite to replace it)"


def carpe(*args: object, env: dict[str, str] | None = None) -> subprocess.CompletedProcess:
    """A real `python -m carpe ARGS` process (stderr is a pipe: not a terminal)."""
    return subprocess.run(
        [sys.executable, "-m", "carpe", *map(str, args)],
        cwd=ROOT,
        env={**os.environ, "PYTHONPATH": str(ROOT), **(env or {})},
        capture_output=True,
        text=True,
        timeout=180,
    )


def refused(done: subprocess.CompletedProcess, line: str, status: int = 1) -> None:
    """`done` ended with `status` and one `Error:` line holding `line`, no traceback, nothing run."""
    assert done.returncode == status, done.stdout + done.stderr
    assert "Traceback" not in done.stderr and "corrupted" not in done.stderr, done.stderr
    errors = [text for text in done.stderr.splitlines() if text.startswith("Error:")]
    assert len(errors) == 1 and line in errors[0], done.stderr
    if status == 1:
        assert done.stderr == errors[0] + "\n" and done.stdout == "", done.stdout + done.stderr


@pytest.fixture(scope="module")
def broken_models(tmp_path_factory) -> dict[str, str]:
    """The environment of a run whose detector cannot load: a corrupt YOLOX first on the search path."""
    source = models.find("yolox_nano_416x416")
    if source is None:
        pytest.skip("YOLOX model not present")
    folder = tmp_path_factory.mktemp("broken-models")
    broken = folder / source.name
    shutil.copyfile(source, broken)
    with broken.open("r+b") as handle:
        handle.seek(1000)
        handle.write(b"\x00" * 16)
    return {"CARPE_MODELS": str(folder)}


@pytest.fixture(scope="module")
def listing(tmp_path_factory) -> dict:
    """`carpe targets PETS --seconds 1 --json`."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    sheet = tmp_path_factory.mktemp("targets") / "sheet.png"
    done = carpe("targets", PETS_VIDEO, "--seconds", "1", "--out", sheet, "--json")
    assert done.returncode == 0, done.stderr
    assert cv2.imread(str(sheet)) is not None
    return json.loads(done.stdout)


@pytest.fixture(scope="module")
def json_run(listing, tmp_path_factory) -> tuple[subprocess.CompletedProcess, Path]:
    """A 5-frame run at --fps 5 over existing outputs (--overwrite), following the first track `carpe targets`
    listed by its box spec, with --json and the progress on (stderr is not a terminal)."""
    folder = tmp_path_factory.mktemp("run")
    for name in ("d.jsonl", "s.mcap"):
        (folder / name).write_text("an older output")
    spec = listing["tracks"][0]["target"]
    args = ["--decisions", folder / "d.jsonl", "--record", folder / "s.mcap", "--overwrite"]
    done = carpe("run", PETS_VIDEO, "--target", spec, "--max-frames", 5, "--fps", 5, "--json", *args)
    assert done.returncode == 0, done.stderr
    return done, folder


# -- 1. one overwrite rule, checked before the models load --------------------------------------------------------


@needs_pets
@pytest.mark.parametrize("option", ["--decisions", "--baseline-decisions", "--video", "--record"])
def test_every_existing_output_of_run_is_refused_before_the_models_load(option, tmp_path, broken_models):
    existing = tmp_path / ("out.mp4" if option == "--video" else "out.mcap")
    existing.write_text("keep me")
    new = [] if option == "--video" else ["--video", tmp_path / "new.mp4"]  # a new output is not made either
    done = carpe("run", PETS_VIDEO, option, existing, *new, "--max-frames", 5, env=broken_models)
    refused(done, f"{option} {existing}: {EXISTS}")
    assert sorted(p.name for p in tmp_path.iterdir()) == [existing.name] and existing.read_text() == "keep me"


@needs_pets
@pytest.mark.parametrize(
    ("value", "line"),
    [("/proc/x/d.jsonl", "--decisions /proc/x/d.jsonl: its folder /proc/x does not exist"), ("{tmp}", "is a folder")],
)
def test_an_output_that_cannot_be_written_is_refused_before_the_models_load(value, line, tmp_path, broken_models):
    done = carpe("run", PETS_VIDEO, "--decisions", value.format(tmp=tmp_path), "--max-frames", 5, env=broken_models)
    refused(done, line)


@needs_pets
def test_overwrite_replaces_the_outputs_of_a_run(json_run):
    done, folder = json_run
    assert len(read_decisions(folder / "d.jsonl")) == 5
    assert json.loads(done.stdout)["recording"]["paths"] == [str(folder / "s.mcap")]
    assert (folder / "s.mcap").read_bytes()[:8] != b"an older"


@needs_pets
def test_the_other_commands_refuse_an_existing_output_with_the_same_words(json_run, listing, tmp_path, broken_models):
    session = json_run[1] / "s.mcap"
    taken = tmp_path / "taken.mcap"
    taken.write_text("keep me")
    (tmp_path / "sheet.jpg").write_text("keep me")
    refused(carpe("targets", PETS_VIDEO, "--out", tmp_path / "sheet.jpg", env=broken_models), f"sheet.jpg: {EXISTS}")
    refused(carpe("recover", session, taken), f"FIXED {taken}: {EXISTS}")
    refused(carpe("export", "ros2", session, "--out", taken), f"--out {taken}: {EXISTS}")
    assert taken.read_text() == "keep me"
    full = tmp_path / "dataset"
    full.mkdir()
    (full / "mine.txt").write_text("keep me")
    refused(carpe("export", "lerobot", session, "--out", full), f"--out {full}: exists and is not empty")
    refused(carpe("faces", "enroll", "bob", FACES / "obama.jpg", "--gallery", tmp_path), "is a folder")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dataset", "sheet.jpg", "taken.mcap"]


@needs_pets
def test_recover_and_export_replace_with_overwrite(json_run, tmp_path):
    session = json_run[1] / "s.mcap"
    for command in (
        ["recover", session, tmp_path / "fixed.mcap"],
        ["export", "ros2", session, "--out", tmp_path / "bag.mcap"],
    ):
        Path(command[-1]).write_text("an older output")
        done = carpe(*command, "--overwrite")
        assert done.returncode == 0, done.stderr
        assert Path(command[-1]).read_bytes()[:5] == b"\x89MCAP"


# -- 2. exit statuses ---------------------------------------------------------------------------------------------


@needs_pets
def test_a_target_never_picked_writes_its_outputs_warns_on_stderr_and_exits_3(tmp_path):
    decisions = tmp_path / "d.jsonl"
    done = carpe("run", PETS_VIDEO, "--target", 999, "--max-frames", 5, "--quiet", "--decisions", decisions)
    assert done.returncode == 3, done.stdout + done.stderr
    assert "5 frames at 10 fps" in done.stdout and "WARNING" not in done.stdout
    assert (
        done.stderr
        == "WARNING: the target was never picked, so no frame has one: --target 999: MOT ID 999 never appeared\n"
    )
    assert len(read_decisions(decisions)) == 5


@needs_pets
def test_a_pick_past_max_frames_is_refused_before_the_models_load(broken_models):
    done = carpe("run", PETS_VIDEO, "--target", "box:633,242,42,81@30", "--max-frames", 10, env=broken_models)
    refused(done, "--target box:633,242,42,81@30: frame 30 is past --max-frames 10 (the run's last frame is 9")


@pytest.mark.parametrize("frames", ["0", "-3"])
def test_max_frames_below_one_is_refused(frames):
    refused(carpe("run", "video.avi", "--max-frames", frames), "Invalid value for '--max-frames'", status=2)


def test_the_exit_statuses_are_in_the_main_help():
    done = carpe("--help")
    assert done.returncode == 0
    text = " ".join(done.stdout.split())
    assert "Exit status: 0 done; 1 refused or failed" in text and "3 the run ended but has no result to trust" in text
    assert "4 a --verify found differences; 130 / 143 stopped by Ctrl-C / SIGTERM" in text


# -- 3. a portrait shows one face ---------------------------------------------------------------------------------


@needs_faces
def test_enrolling_from_an_image_with_several_faces_needs_force(tmp_path):
    gallery = tmp_path / "g.json"
    image = FACES / "two_people.jpg"
    done = carpe("faces", "enroll", "bob", image, "--gallery", gallery)
    refused(done, f"{image} shows 2 faces, not one: crop it to bob's face, or pass --force to take the largest")
    assert not gallery.exists()
    done = carpe("faces", "enroll", "bob", image, "--gallery", gallery, "--force")
    assert done.returncode == 0 and done.stderr == f"{image}: 2 faces, the largest enrolled as 'bob' (--force)\n"
    listed = carpe("faces", "list", "--gallery", gallery)
    assert listed.returncode == 0 and listed.stdout == "bob: 1 embedding(s)\n", listed.stdout + listed.stderr


# -- 4. no tracebacks: bad values are one line ------------------------------------------------------------------


@needs_pets
@pytest.mark.parametrize(
    ("args", "line", "status"),
    [
        (["targets", "{video}", "--out", "{tmp}/t.txt"], "--out {tmp}/t.txt: the contact sheet is an image", 1),
        (["targets", "{video}", "--seconds", "nan", "--out", "{tmp}/t.jpg"], "Invalid value for '--seconds'", 2),
        (["run", "{video}", "--fps", "nan"], "'nan': expected a finite number > 0", 2),
        (["run", "{video}", "--fps", "0"], "'0': expected a finite number > 0", 2),
        (["run", "{video}", "--target", "box:1,2,3"], "expected box:X,Y,W,H@FRAME: 4 numbers, got 3", 1),
        (["run", "{video}", "--target", "box:nan,2,3,4@0"], "the numbers must be finite", 1),
        (["run", "{video}", "--target", "point:1@0"], "expected point:X,Y@FRAME: 2 numbers, got 1", 1),
        (["run", "{video}", "--target", "point:1,inf@0"], "the numbers must be finite", 1),
        (["run", "{video}", "--video", "{tmp}/v.txt"], "--video {tmp}/v.txt: name it .mp4", 1),
        (["run", "{video}", "--gallery", "{tmp}/none.json"], "--gallery {tmp}/none.json: no such file", 1),
        (["run", "{video}", "--decisions", "{tmp}/a", "--baseline-decisions", "{tmp}/a"], "the same file as", 1),
        (["run", "{video}", "--decisions", "{video}", "--overwrite"], "the same file as SOURCE", 1),
    ],
)
def test_bad_values_are_one_line_before_the_models_load(args, line, status, tmp_path, broken_models):
    values = {"video": PETS_VIDEO, "tmp": tmp_path}
    short = ["--max-frames", "5"] if args[0] == "run" else []
    done = carpe(*(arg.format(**values) for arg in args), *short, env=broken_models)
    refused(done, line.format(**values), status)
    assert list(tmp_path.iterdir()) == []


# -- 5. --fps overrides the declared rate of every source kind ---------------------------------------------------


@needs_pets
def test_fps_overrides_an_image_sequence_rate(tmp_path):
    sequence = tmp_path / "seq"
    (sequence / "img1").mkdir(parents=True)
    (sequence / "seqinfo.ini").write_text("[Sequence]\nname=seq\nimDir=img1\nframeRate=10\nseqLength=3\nimExt=.jpg\n")
    capture = cv2.VideoCapture(str(PETS_VIDEO))
    for index in range(3):
        cv2.imwrite(str(sequence / "img1" / f"{index + 1:06d}.jpg"), capture.read()[1])
    capture.release()
    decisions = tmp_path / "d.jsonl"
    done = carpe("run", sequence, "--fps", 5, "--quiet", "--decisions", decisions)
    assert done.returncode == 0, done.stderr
    assert "3 frames at 5 fps" in done.stdout
    assert [record["stamp_ns"] for record in read_decisions(decisions)] == [0, 200_000_000, 400_000_000]


@needs_pets
def test_fps_overrides_a_video_rate_and_the_help_says_so(json_run):
    done, folder = json_run
    assert json.loads(done.stdout)["fps"] == 5.0
    assert [r["stamp_ns"] for r in read_decisions(folder / "d.jsonl")][:2] == [0, 200_000_000]
    text = " ".join(carpe("run", "--help").stdout.split())
    assert "overriding the rate the source declares" in text and "stamps are frame index / FPS" in text


# -- 6. one box convention, frames from 0, and a ready-to-paste pick -------------------------------------------


def test_xyxy_is_the_same_box_pick_by_its_corners():
    assert parse_target("xyxy:633,242,675,323@4") == parse_target("box:633,242,42,81@4")
    text = " ".join(carpe("run", "--help").stdout.split())
    assert "frames count from 0" in text and "auto: the largest person in the first frame that has people" in text
    assert "xyxy:X1,Y1,X2,Y2@FRAME" in text


@needs_pets
def test_targets_lists_a_spec_per_track_that_run_picks(listing, json_run):
    first = listing["tracks"][0]
    x, y, w, h = first["box_xywh"]
    assert first["target"] == f"box:{x},{y},{w},{h}@{first['first_frame']}"
    assert first["first_frame"] == 0 and first["last_frame"] == 9 and first["frames"] == 10
    summary = json.loads(json_run[0].stdout)
    assert summary["unpicked"] is None and summary["target_frames"] == 5  # the spec picks its track at once


# -- 7. JSON for scripts ------------------------------------------------------------------------------------------


@needs_pets
def test_run_json_is_one_object_with_the_summary(json_run):
    done, _ = json_run
    summary = json.loads(done.stdout)
    assert summary["frames"] == 5 and summary["interrupted"] is False and summary["switches"] == []
    assert summary["target_by_source"]["mot"] == 5 and "total" in summary["latency_ms"]
    assert summary["recording"]["frames"] == 5


def test_run_json_with_gt_keeps_stdout_one_object():
    done = carpe("run", PETS_VIDEO, "--max-frames", 3, "--quiet", "--json", "--gt", PETS_GT, "--target-ids", "1,19")
    assert done.returncode == 0, done.stderr
    assert json.loads(done.stdout)["frames"] == 3 and "visible frames correct %" in done.stderr  # the scores: stderr


def test_models_list_and_verify_speak_json():
    listed = json.loads(carpe("models", "list", "--json").stdout)
    assert sorted(m["name"] for m in listed["models"]) == sorted(models.REGISTRY)
    if models.find("yolox_nano_416x416") is None:
        pytest.skip("YOLOX model not present")
    verified = json.loads(carpe("models", "verify", "yolox_nano_416x416", "--json").stdout)
    assert verified["ok"] is True and [r["name"] for r in verified["results"]] == ["yolox_nano_416x416"]


# -- 8. progress off a terminal: plain lines ---------------------------------------------------------------------


@needs_pets
def test_progress_off_a_terminal_is_plain_lines(json_run, tmp_path):
    done, folder = json_run
    assert "carpe run: 5/5 frame (100 %)" in done.stderr.splitlines() and "\r" not in done.stderr
    recovered = carpe("recover", folder / "s.mcap", tmp_path / "fixed.mcap")
    assert (
        recovered.returncode == 0
        and recovered.stderr.startswith("recovering s.mcap: ")
        and "\r" not in recovered.stderr
    )
    quiet = carpe("recover", folder / "s.mcap", tmp_path / "quiet.mcap", "--quiet")
    assert quiet.returncode == 0 and quiet.stderr == ""
