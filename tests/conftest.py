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
