"""The replay and adapt commands at their door: one overwrite rule, exit statuses a script can trust, inputs that do
not belong together refused, bad inputs in one line, frames from 0, --json, the adapt loss line, progress lines.

Real `python -m carpe` processes (stdout and stderr apart, stderr not a terminal) on the shared recorded sessions."""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest
from conftest import PETS_GT, PETS_VIDEO, TUD_GT, copy_session, needs_pets, needs_tud

from carpe.decisions_io import DecisionsWriter
from recorder.session import Session
from replay.groundtruth import load_mot_gt

ROOT = Path(__file__).resolve().parents[1]
pytestmark = needs_pets


def carpe(*args: object, cwd: Path = ROOT) -> subprocess.CompletedProcess:
    """`python -m carpe ARGS` as a user runs it."""
    env = {**os.environ, "PYTHONPATH": str(ROOT)}
    env.pop("CARPE_DEBUG", None)
    command = [sys.executable, "-m", "carpe", *map(str, args)]
    return subprocess.run(command, cwd=cwd, env=env, capture_output=True, text=True, timeout=300)


def refused(done: subprocess.CompletedProcess, *words: str) -> None:
    """Exit 1 with one `Error:` line on stderr that holds `words`, nothing on stdout, no traceback."""
    lines = done.stderr.strip().splitlines()
    assert done.returncode == 1, (done.returncode, done.stdout, done.stderr)
    assert len(lines) == 1 and lines[0].startswith("Error: "), done.stderr
    assert all(word in lines[0] for word in words), (words, lines[0])
    assert done.stdout == "" and "Traceback" not in done.stderr


def decisions_file(session: Path, path: Path) -> Path:
    """The session's decisions as a decisions file (what `carpe run --decisions` writes)."""
    with DecisionsWriter(path) as writer:
        for record in Session(session).decision_records():
            writer.write_record(record)
    return path


def without_last_embeddings(session: Path, path: Path) -> Path:
    """A copy of `session` whose last frame lacks its embeddings (as a recovered file's last frame can)."""
    last = max(stamp for _, stamp, _ in Session(session).messages(["/carpe/embeddings"]))
    return copy_session(session, path, lambda topic, stamp: topic == "/carpe/embeddings" and stamp == last)


def test_every_output_is_refused_when_it_exists_unless_overwrite(pets_session, harvest_dir, tmp_path):
    grid = tmp_path / "grid.toml"
    grid.write_text('[grid]\n"reid.threshold_k" = [2.0]\n', encoding="utf-8")
    taken = {name: tmp_path / name for name in ("r.mcap", "r.html", "r.csv", "crops", "a.pt")}
    for name, path in taken.items():
        (path / "keep.txt" if name == "crops" else path).parent.mkdir(exist_ok=True)
        (path / "keep.txt" if name == "crops" else path).write_text("keep me", encoding="utf-8")
    commands = {
        "r.mcap": ["replay", pets_session, "--max-frames", 3],
        "r.html": ["report", pets_session],
        "r.csv": ["sweep", pets_session, "--grid", grid],
        "crops": ["harvest", pets_session],
        "a.pt": ["adapt", harvest_dir, "--steps", 1],
    }
    for name, args in commands.items():
        done = carpe(*args, "--out", taken[name], "--quiet")
        refused(done, f"--out {taken[name]}: exists (pass --overwrite to replace it)")
    assert "--resume" in done.stderr  # adapt says how to go on training the checkpoint instead
    for name, path in taken.items():
        assert (path / "keep.txt" if name == "crops" else path).read_text(encoding="utf-8") == "keep me", name
    # --overwrite replaces; never an input, even with --overwrite
    assert carpe("replay", pets_session, "--max-frames", 3, "--out", taken["r.mcap"], "--overwrite").returncode == 0
    assert Session(taken["r.mcap"]).count("/carpe/decision") == 3
    refused(carpe("replay", pets_session, "--out", pets_session, "--overwrite"), "the same file as the input")
    refused(carpe("sweep", pets_session, "--grid", grid, "--out", grid, "--overwrite"), "the same file as the input")
    refused(carpe("harvest", pets_session, "--out", taken["crops"], "--overwrite"), "not a harvest")


def test_exit_statuses_a_script_can_trust(pets_session, tmp_path):
    negative = carpe("replay", pets_session, "--max-frames", -5, "--verify", "--quiet")
    assert negative.returncode == 2 and "verify: OK" not in negative.stdout and "--max-frames" in negative.stderr
    assert carpe("replay", pets_session, "--max-frames", 5, "--verify", "--quiet").returncode == 0
    nobody = carpe("replay", pets_session, "--target", 999, "--max-frames", 20, "--quiet")
    assert nobody.returncode == 3, nobody.stderr
    assert "WARNING: the target was never picked" in nobody.stderr and "MOT ID 999 never appeared" in nobody.stderr
    assert "WARNING" not in nobody.stdout and "20 frames, target in 0" in nobody.stdout
    differs = carpe("replay", pets_session, "--set", "reid.threshold_k=3", "--verify", "--max-frames", 30, "--quiet")
    assert differs.returncode == 4 and "verify: DIFFERS" in differs.stdout, differs.stderr
    cut = without_last_embeddings(pets_session, tmp_path / "cut.mcap")
    empty = carpe("replay", cut, "--start", 199, "--verify", "--quiet")
    assert empty.returncode == 3 and "verify: OK" not in empty.stdout, (empty.stdout, empty.stderr)
    assert "WARNING: no frame was replayed" in empty.stderr and "verify: nothing compared" in empty.stdout


@needs_tud
def test_inputs_that_do_not_belong_together_are_refused_unless_force(pets_session, tud_session, tmp_path):
    decisions = decisions_file(pets_session, tmp_path / "d.jsonl")
    refused(carpe("eval", decisions, "--gt", TUD_GT, "--target-ids", 1), "past the gt's last frame 178", "--force")
    refused(carpe("eval", pets_session, "--gt", TUD_GT, "--target-ids", 1), "768x576", "640x480", "--force")
    forced = carpe("eval", pets_session, "--gt", TUD_GT, "--target-ids", 1, "--force", "--json")
    assert forced.returncode == 0 and json.loads(forced.stdout)["pets.mcap"]["frames"] == 200
    assert carpe("eval", decisions, "--gt", PETS_GT, "--target-ids", "1,19").returncode == 0  # its own gt
    refused(carpe("diff", pets_session, tud_session), "not sessions of one recording", "images 768x576 vs 640x480")
    assert carpe("diff", pets_session, tud_session, "--force").returncode == 0
    side_by_side = carpe("report", pets_session, "--vs", tud_session, "--out", tmp_path / "r.html", "--quiet")
    refused(side_by_side, "not sessions of one recording", "--force")


def test_bad_inputs_give_one_line_never_a_traceback(pets_session, harvest_dir, tmp_path):
    decisions = decisions_file(pets_session, tmp_path / "d.jsonl")
    files = {
        "short.txt": "1,2,3\n",
        "header.txt": "frame,id,x,y,w,h\n1,1,2,3,4,5\n",
        "boxes.txt": "a b c d e\n",
        "empty.jsonl": "",
        "bad.toml": "[grid\nx = 1\n",
    }
    for name, text in files.items():
        (tmp_path / name).write_text(text, encoding="utf-8")
    (tmp_path / "folder").mkdir()
    gt = ["--target-ids", "1"]
    cases = [
        (["eval", decisions, "--gt", PETS_VIDEO, *gt], "not a text file"),
        (["eval", PETS_VIDEO, "--gt", PETS_GT, *gt], "not a decisions file"),
        (["eval", decisions, "--gt", tmp_path / "short.txt", *gt], "expected frame,id,x,y,w,h"),
        (["eval", decisions, "--gt", tmp_path / "header.txt", *gt], "header.txt:1"),
        (["eval", decisions, "--gt-boxes", tmp_path / "boxes.txt"], "expected 'frame x y w h'"),
        (["eval", tmp_path / "empty.jsonl", "--gt", PETS_GT, *gt, "--fps", 7], "no decision in it"),
        (["eval", decisions, "--gt", PETS_GT, "--target-ids", "a,b"], "expected comma-separated integers"),
        (["replay", tmp_path / "missing.mcap"], "does not exist"),
        (["replay", tmp_path / "empty.jsonl"], "not an MCAP file"),
        (["replay", pets_session, "--start", 500], "beyond the session"),
        (["sweep", pets_session, "--grid", tmp_path / "bad.toml", "--out", tmp_path / "r.csv"], "not valid TOML"),
        (["harvest", tmp_path / "empty.jsonl", "--out", tmp_path / "crops"], "not an MCAP file"),
        (["adapt", harvest_dir, harvest_dir, "--out", tmp_path / "a.pt"], "given twice"),
    ]
    for args, words in cases:
        refused(carpe(*args, "--quiet") if args[0] != "eval" else carpe(*args), words)
    folder = carpe("replay", tmp_path / "folder")
    assert folder.returncode == 2 and "is a directory" in folder.stderr and "Traceback" not in folder.stderr
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([*files, "folder", "d.jsonl"])  # nothing written


def test_frames_count_from_zero_and_eval_names_the_gt_id_of_the_target(pets_session):
    # MOT frame 1, id 19: 633,242,42.338,81.074 is carpe's frame 0 (the offset is taken where the gt is read)
    assert load_mot_gt(PETS_GT, [19])[0] == pytest.approx((633, 242, 633 + 42.338, 242 + 81.074))
    assert "read as frame - 1" in " ".join(carpe("eval", "--help").stdout.split())
    refused(carpe("eval", pets_session, "--gt", PETS_GT), "on gt id 19", "--target-ids 19")


def test_json_summaries_of_replay_and_harvest(pets_session, tmp_path):
    ok = carpe("replay", pets_session, "--max-frames", 5, "--verify", "--json", "--quiet")
    summary = json.loads(ok.stdout)
    assert ok.returncode == 0 and summary["frames"] == summary["verify"]["frames"] == 5
    assert summary["verify"] == {"verified": True, "frames": 5, "differing_frames": 0, "first_difference": None}
    args = ("--set", "reid.threshold_k=3", "--verify", "--max-frames", 30, "--json", "--quiet")
    differs = carpe("replay", pets_session, *args)
    verify = json.loads(differs.stdout)["verify"]
    assert differs.returncode == 4 and not verify["verified"] and verify["differing_frames"] > 0
    assert verify["first_difference"]["frame"] < 30 and "recorded" in verify["first_difference"]
    done = carpe("harvest", pets_session, "--out", tmp_path / "crops", "--json", "--quiet")
    harvested = json.loads(done.stdout)
    assert done.returncode == 0 and harvested["out"] == str(tmp_path / "crops")
    assert harvested["by_label"]["target"] > 0 and harvested["crops"] == sum(harvested["by_label"].values())


def test_adapt_reports_the_loss_of_its_own_steps_and_names_resume(harvest_dir, tmp_path):
    out = tmp_path / "a.pt"
    done = carpe("adapt", harvest_dir, "--out", out, "--steps", 2, "--json", "--quiet")
    report = json.loads(done.stdout)
    first, second = report["losses"]
    assert done.returncode == 0 and first != second
    assert report["loss_first"] == {"from_step": 0, "to_step": 0, "mean": first}
    assert report["loss_last"] == {"from_step": 1, "to_step": 1, "mean": second}
    refused(carpe("adapt", harvest_dir, "--out", out, "--steps", 4), f"--resume {out}")
    resumed = carpe("adapt", harvest_dir, "--out", out, "--steps", 4, "--resume", out, "--quiet")
    # this run's steps 2 and 3, one each: not the first steps of the checkpoint, not the same window twice
    found = re.search(r"loss (\d\.\d{4}) \(step 2\) -> (\d\.\d{4}) \(step 3\)", resumed.stdout)
    assert resumed.returncode == 0 and found and found[1] != found[2], resumed.stdout
    assert f"{first:.4f}" not in found[0]


def test_progress_is_plain_lines_off_a_terminal(pets_session, tmp_path):
    replayed = carpe("replay", pets_session, "--max-frames", 5)
    assert replayed.returncode == 0 and "carpe replay: 5/5 frame (100 %)" in replayed.stderr
    grid = tmp_path / "grid.toml"
    grid.write_text('[grid]\n"reid.threshold_k" = [2.0]\n', encoding="utf-8")
    swept = carpe("sweep", pets_session, "--grid", grid, "--out", tmp_path / "r.csv")
    assert swept.returncode == 0 and "carpe sweep: 1/1 job (100 %)" in swept.stderr
    assert "\r" not in replayed.stderr + swept.stderr  # no bar redrawn in a log
    sources = [path for folder in ("replay", "adapt") for path in (ROOT / folder).glob("*.py")]
    assert [path.name for path in sources if "tqdm" in path.read_text(encoding="utf-8")] == []
