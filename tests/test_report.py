"""`replay.report.write_report`: one self-contained HTML page per session (or two side by side), rendered by Chromium."""

from __future__ import annotations

import re
import shutil
import subprocess
from pathlib import Path

import cv2
import numpy as np
import pytest

from recorder.session import Session, SessionError
from replay.groundtruth import load_mot_gt, load_mot_others
from replay.metrics import evaluate
from replay.report import SECTIONS, write_report
from replay.report_data import MAX_CROPS
from tests.conftest import PETS_GT

PETS_IDS = [1, 19]
PLOTS_PER_SESSION = 3  # distance, timeline, histograms
SHOT_W, SHOT_H = 1400, 3000


def _reids(path: Path) -> int:
    return sum(1 for _, event in Session(path).decisions() if event == "reid")


def _row(page: str, label: str) -> list[str]:
    """The cells of the metrics row named `label`."""
    match = re.search(rf"<th>{re.escape(label)}</th>((?:<td[^>]*>[^<]*</td>)+)</tr>", page)
    assert match, f"no metrics row {label!r}"
    return re.findall(r"<td[^>]*>([^<]*)</td>", match.group(1))


def _check_self_contained(page: str) -> None:
    for reference in ("http://", "https://", 'src="/', "file:"):
        assert reference not in page, f"the report refers to {reference!r}: it must be self-contained"


def _check_images(page: str, sessions: list[Path]) -> None:
    crops = sum(min(_reids(path), MAX_CROPS) for path in sessions)
    assert page.count("data:image/png;base64,") == PLOTS_PER_SESSION * len(sessions)
    assert page.count("data:image/jpeg;base64,") == crops
    assert page.count("<img") == PLOTS_PER_SESSION * len(sessions) + crops


@pytest.fixture(scope="module")
def variant(pets_session, tmp_path_factory) -> Path:
    from replay.engine import Replay

    out = tmp_path_factory.mktemp("variant") / "variant.mcap"
    Replay(pets_session, ["reid.threshold_k=2.5"]).run(out=out)
    return out


@pytest.fixture(scope="module")
def vs_report(pets_session, variant, tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "vs.html"
    return write_report(pets_session, out, gt=PETS_GT, target_ids=PETS_IDS, vs=variant)


def test_report_with_gt_shows_evaluate_figures(pets_session, tmp_path):
    out = write_report(pets_session, tmp_path / "pets.html", gt=PETS_GT, target_ids=PETS_IDS, progress=True)
    page = out.read_text(encoding="utf-8")
    _check_self_contained(page)
    for heading in SECTIONS:
        assert f"<h2>{heading}</h2>" in page
    _check_images(page, [pets_session])
    session = Session(pets_session)
    decisions = [d for d, _ in session.decisions()]
    result = evaluate(
        decisions,
        load_mot_gt(PETS_GT, PETS_IDS),
        session.fps,
        len(decisions),
        others=load_mot_others(PETS_GT, PETS_IDS),
    )
    assert _row(page, "visible frames correct %") == [f"{result.visible_correct_pct:.1f}"]
    assert _row(page, "precision") == [f"{result.precision:.3f}"]
    assert _row(page, "target id switches") == [str(result.id_switches)]
    assert _row(page, "re-ID delay count") == [str(result.reid_delay_count)]
    assert _row(page, "tracking length mean s") == [f"{result.tracking_length_mean_s:.2f}"]
    assert "gt.txt, ids 1,19" in page
    assert not list(tmp_path.glob(".*.partial")), "the temporary file must be renamed into place"


def test_report_without_gt(tud_session, tmp_path):
    page = write_report(tud_session, tmp_path / "tud.html").read_text(encoding="utf-8")
    _check_self_contained(page)
    for heading in SECTIONS:
        assert f"<h2>{heading}</h2>" in page
    _check_images(page, [tud_session])
    decisions = [d for d, _ in Session(tud_session).decisions()]
    ids = [d.target_id for d in decisions]
    runs = sum(1 for t, i in enumerate(ids) if i is not None and (t == 0 or ids[t - 1] != i))
    assert _row(page, "frames with target") == [str(sum(i is not None for i in ids))]
    assert _row(page, "re-identifications") == [str(_reids(tud_session))]
    assert _row(page, "tracking runs") == [str(runs)]
    assert "Scores and re-ID delays need ground truth" in page
    assert "visible frames correct %" not in page


def test_vs_report_compares_both_sessions(pets_session, variant, vs_report):
    page = vs_report.read_text(encoding="utf-8")
    _check_self_contained(page)
    _check_images(page, [pets_session, variant])
    assert f"A: {pets_session.name}" in page and f"B: {variant.name}" in page
    assert re.search(r"<th>reid\.threshold_k</th><td[^>]*>2\.0</td><td[^>]*>2\.5</td>", page)
    assert "replay of pets.mcap from stage decision" in page  # the variant's lineage
    assert "The target agrees in" in page
    assert len(_row(page, "visible frames correct %")) == 2


def test_same_inputs_give_the_same_bytes(pets_session, variant, vs_report, tmp_path):
    again = write_report(pets_session, tmp_path / "again.html", gt=PETS_GT, target_ids=PETS_IDS, vs=variant)
    assert again.read_bytes() == vs_report.read_bytes()
    # an existing report is refused, and replaced with overwrite (the one rule of every output)
    again.write_text("old", encoding="utf-8")
    with pytest.raises(ValueError, match="exists"):
        write_report(pets_session, again, gt=PETS_GT, target_ids=PETS_IDS, vs=variant)
    assert again.read_text(encoding="utf-8") == "old"
    write_report(pets_session, again, gt=PETS_GT, target_ids=PETS_IDS, vs=variant, overwrite=True)
    assert again.read_bytes() == vs_report.read_bytes()


def test_bad_inputs_are_refused(pets_session, tmp_path):
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(b"not an mcap file")
    with pytest.raises(SessionError):
        write_report(broken, tmp_path / "broken.html")
    with pytest.raises(ValueError, match="must not overwrite"):
        write_report(pets_session, pets_session)
    with pytest.raises(ValueError, match="target_ids"):
        write_report(pets_session, tmp_path / "x.html", gt=PETS_GT)


def _colour_pixels(image: np.ndarray, rgb: tuple[int, int, int], tolerance: int = 12) -> int:
    bgr = np.array(rgb[::-1], np.int16)
    return int(np.all(np.abs(image.astype(np.int16) - bgr) <= tolerance, axis=2).sum())


def test_report_renders_in_chromium(vs_report, tmp_path):
    chromium = shutil.which("chromium")
    if chromium is None:
        pytest.fail("chromium is not on PATH: install Debian's `chromium` package (apt-get install chromium); CI does")
    shot = tmp_path / "shot.png"
    command = [
        chromium,
        "--headless",
        "--no-sandbox",
        "--disable-gpu",
        "--disable-quic",
        "--no-first-run",
        "--disable-background-networking",
        "--disable-component-update",
        "--disable-sync",
        f"--user-data-dir={tmp_path / 'chromium-profile'}",
        f"--window-size={SHOT_W},{SHOT_H}",
        f"--screenshot={shot}",
        vs_report.resolve().as_uri(),
    ]
    done = subprocess.run(command, capture_output=True, text=True, timeout=60)
    assert shot.is_file(), f"chromium wrote no screenshot (exit {done.returncode}): {done.stderr[-2000:]}"
    image = cv2.imread(str(shot))
    assert image is not None and image.shape == (SHOT_H, SHOT_W, 3)
    assert image.std() > 10, "the screenshot is blank"
    # the plots are drawn: mot points and d (tab:blue), correct frames and re-ID delays (tab:green)
    assert _colour_pixels(image, (31, 119, 180)) > 500
    assert _colour_pixels(image, (44, 160, 44)) > 500
