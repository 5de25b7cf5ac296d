"""scripts/test (the README's test command, what CI runs) sets CARPE_REQUIRE_DATA=1: a missing data folder stops the
run with one line, and a data-gated test that skips is a failure (tests/conftest.py). A tiny test file, run by pytest
in a subprocess with this conftest."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

from carpe import models

ROOT = Path(__file__).resolve().parents[1]
TESTS = """
import pytest
from tests.conftest import needs_pets

@needs_pets
def test_gated():
    pass

def test_the_machine_cannot():
    pytest.skip("no mount namespace here (unshare): the second node shares this disk")

def test_plain():
    pass
"""


def _pytest(folder: Path, data: Path, require: bool) -> tuple[int, str]:
    """pytest on the tiny file with CARPE_DATA=`data`, and every model file there (empty: found, never read)."""
    (folder / "test_tiny.py").write_text(TESTS, encoding="utf-8")
    (folder / "pytest.ini").write_text("", encoding="utf-8")
    (folder / "models").mkdir(exist_ok=True)
    for name in models.REGISTRY:
        (folder / "models" / models.entry(name).filename).touch()
    env = {key: value for key, value in os.environ.items() if key != "CARPE_ALLOW_SKIPS"}
    env.update(CARPE_DATA=str(data), CARPE_MODELS=str(folder / "models"), CARPE_REQUIRE_DATA="1" if require else "")
    env["PYTHONPATH"] = os.pathsep.join([str(ROOT), *filter(None, [os.environ.get("PYTHONPATH")])])
    command = [sys.executable, "-m", "pytest", "-p", "tests.conftest", "-c", str(folder / "pytest.ini")]
    command += ["--rootdir", str(folder), "-q", "-p", "no:cacheprovider", str(folder / "test_tiny.py")]
    done = subprocess.run(command, cwd=ROOT, env=env, capture_output=True, text=True, timeout=120)
    return done.returncode, done.stdout + done.stderr


def test_a_missing_data_folder_stops_the_run_with_one_line(tmp_path):
    missing = tmp_path / "no-shared" / "data"
    status, output = _pytest(tmp_path, missing, require=True)
    assert status != 0
    lines = [line for line in output.splitlines() if line.strip()]
    assert len(lines) == 1 and lines[0].startswith(f"ERROR: CARPE_REQUIRE_DATA=1: data folder {missing} not found")
    assert "CARPE_DATA / CARPE_MODELS" in lines[0] and "CARPE_ALLOW_SKIPS=1" in lines[0]


def test_a_data_gated_skip_fails_when_the_data_is_required(tmp_path):
    empty = tmp_path / "data"  # a data folder without PETS09 in it
    empty.mkdir()
    status, output = _pytest(tmp_path, empty, require=True)
    assert status == 1, output
    reason = f"PETS09-S2L1 video or ground truth not found in {empty / 'pets09-s2l1'} (set CARPE_DATA)"
    assert f"\nskipped under CARPE_REQUIRE_DATA=1 (CARPE_ALLOW_SKIPS=1 lets it skip): {reason}\n" in output
    assert "1 passed, 1 skipped, 1 error" in output  # what the machine cannot do still skips
    status, output = _pytest(tmp_path, empty, require=False)  # a developer's plain `pytest`: skips, as before
    assert status == 0 and "1 passed, 2 skipped" in output, output
