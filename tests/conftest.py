"""Shared locations: the real data and models live outside the project (see README, "Data and models")."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS_VIDEO = DATA / "pets09-s2l1" / "vtest.avi"
PETS_GT = DATA / "pets09-s2l1" / "gt" / "gt.txt"
TUD_VIDEO = DATA / "tud-stadtmitte" / "TUD-Stadtmitte.mp4"
FACES = DATA / "faces"

needs_pets = pytest.mark.skipif(
    not PETS_VIDEO.exists(), reason=f"PETS09 data not found at {PETS_VIDEO} (set CARPE_DATA)"
)
needs_faces = pytest.mark.skipif(not FACES.is_dir(), reason=f"face data not found at {FACES} (set CARPE_DATA)")

PETS_TARGET = "box:633,242,42,81@0"  # gt persons 1 + 19, picked at first appearance
TUD_GT = DATA / "tud-stadtmitte" / "gt" / "gt.txt"
TUD_TARGET = "box:181,95,76,227@0"  # gt person 2
needs_tud = pytest.mark.skipif(not TUD_VIDEO.exists(), reason=f"TUD-Stadtmitte not found at {TUD_VIDEO}")


def record_session(video: Path, target: str, path: Path, frames: int | None, overrides=()) -> Path:
    """A real recorded session: `carpe run VIDEO --record PATH` through the Python API."""
    from carpe.runner import run_pipeline
    from recorder.writer import recorder_factory

    run_pipeline(
        str(video),
        target_text=target,
        overrides=list(overrides),
        max_frames=frames,
        progress=False,
        recorder_factory=recorder_factory(path, target),
    )
    return path


@pytest.fixture(scope="session")
def pets_session(tmp_path_factory) -> Path:
    """The first 200 PETS09 frames recorded (the target's first re-identifications happen in them)."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    return record_session(PETS_VIDEO, PETS_TARGET, tmp_path_factory.mktemp("sessions") / "pets.mcap", 200)


@pytest.fixture(scope="session")
def tud_session(tmp_path_factory) -> Path:
    """TUD-Stadtmitte recorded whole (179 frames)."""
    if not TUD_VIDEO.exists():
        pytest.skip(f"TUD-Stadtmitte not found at {TUD_VIDEO}")
    return record_session(TUD_VIDEO, TUD_TARGET, tmp_path_factory.mktemp("sessions") / "tud.mcap", None)
