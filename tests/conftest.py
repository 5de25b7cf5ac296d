"""Shared locations: the real data and models live outside the project (see README, "Data and models")."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

DATA = Path(os.environ.get("CARPE_DATA", Path(__file__).resolve().parents[1].parent / "shared" / "data"))
PETS_DIR = DATA / "pets09-s2l1"
PETS_VIDEO = PETS_DIR / "vtest.avi"
PETS_GT = PETS_DIR / "gt" / "gt.txt"
TUD_DIR = DATA / "tud-stadtmitte"
TUD_VIDEO = TUD_DIR / "TUD-Stadtmitte.mp4"
TUD_GT = TUD_DIR / "gt" / "gt.txt"
FACES = DATA / "faces"

# A data set is there when its video and its ground truth are (the tests use one, the other or both).
needs_pets = pytest.mark.skipif(
    not (PETS_VIDEO.exists() and PETS_GT.exists()),
    reason=f"PETS09-S2L1 video or ground truth not found in {PETS_DIR} (set CARPE_DATA)",
)
needs_tud = pytest.mark.skipif(
    not (TUD_VIDEO.exists() and TUD_GT.exists()),
    reason=f"TUD-Stadtmitte video or ground truth not found in {TUD_DIR} (set CARPE_DATA)",
)
needs_faces = pytest.mark.skipif(not FACES.is_dir(), reason=f"face data not found at {FACES} (set CARPE_DATA)")

# scripts/test (the README's test command, what CI runs) sets CARPE_REQUIRE_DATA=1 unless CARPE_ALLOW_SKIPS=1: a green
# run with the data-gated tests skipped would prove nothing. Then a missing data folder or model file stops the run at
# once with one line, and a test that skips fails with its reason, unless the reason is one of MACHINE_SKIPS (what
# this machine cannot do, not data it lacks).
REQUIRE_DATA = os.environ.get("CARPE_REQUIRE_DATA") == "1"
MACHINE_SKIPS = ("no mount namespace here", "needs /proc")
_HOW = (
    "put the shared data and models beside the checkout (../shared/data, ../shared/models) or point CARPE_DATA / "
    "CARPE_MODELS at them; CARPE_ALLOW_SKIPS=1 runs without them, skipping the tests that need them"
)
_SKIPPED = "skipped under CARPE_REQUIRE_DATA=1 (CARPE_ALLOW_SKIPS=1 lets it skip)"


def missing_data() -> str | None:
    """What CARPE_REQUIRE_DATA=1 finds missing, as one line (None: the data folder and every model file are there)."""
    if not DATA.is_dir():
        return f"data folder {DATA} not found: {_HOW}"
    from carpe import models

    missing = [models.entry(name).filename for name in sorted(models.REGISTRY) if models.find(name) is None]
    if missing:
        folders = ", ".join(str(folder) for folder in models.search_dirs())
        return f"model file(s) {', '.join(missing)} not found in {folders}: {_HOW}"
    return None


def pytest_configure(config) -> None:
    if REQUIRE_DATA and (problem := missing_data()):
        raise pytest.UsageError(f"CARPE_REQUIRE_DATA=1: {problem}")


def _required_failure(excinfo) -> pytest.ExceptionInfo | None:
    """A skip that CARPE_REQUIRE_DATA=1 turns into a failure (with its reason), or None."""
    if not REQUIRE_DATA or excinfo is None or not excinfo.errisinstance(pytest.skip.Exception):
        return None
    reason = str(excinfo.value.msg)
    if any(allowed in reason for allowed in MACHINE_SKIPS):
        return None
    try:
        pytest.fail(f"{_SKIPPED}: {reason}", pytrace=False)
    except pytest.fail.Exception:
        return pytest.ExceptionInfo.from_current()


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    failure = _required_failure(call.excinfo)
    if failure is not None:
        call.excinfo = failure
    yield


@pytest.hookimpl(hookwrapper=True)
def pytest_make_collect_report(collector):
    outcome = yield
    report = outcome.get_result()
    if REQUIRE_DATA and report.skipped and isinstance(report.longrepr, tuple):  # a module-level skip (importorskip)
        reason = report.longrepr[2].removeprefix("Skipped: ")
        if not any(allowed in reason for allowed in MACHINE_SKIPS):
            report.outcome = "failed"
            report.longrepr = f"{_SKIPPED}: {reason}"


PETS_BOX = "box:633,242,42,81"  # gt person 19 in frame 0, x y w h; gt person 1 is the same person later
PETS_TARGET = f"{PETS_BOX}@0"  # gt persons 1 + 19, picked at first appearance
TUD_TARGET = "box:181,95,76,227@0"  # gt person 2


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


# The shared sessions are recorded with the defaults: the recorder embeds every track the decisions did not need
# (record.embed_every_track), so that any decision variant or target replays from their embeddings (the decision
# stage, what most replay tests are about). tests/test_embed_plan.py tests that contract.


@pytest.fixture(scope="session")
def pets_session(tmp_path_factory) -> Path:
    """The first 200 PETS09 frames recorded (the target's first re-identifications happen in them)."""
    if not PETS_VIDEO.exists():
        pytest.skip(f"PETS09 data not found at {PETS_VIDEO}")
    path = tmp_path_factory.mktemp("sessions") / "pets.mcap"
    return record_session(PETS_VIDEO, PETS_TARGET, path, 200)


@pytest.fixture(scope="session")
def tud_session(tmp_path_factory) -> Path:
    """TUD-Stadtmitte recorded whole (179 frames)."""
    if not TUD_VIDEO.exists():
        pytest.skip(f"TUD-Stadtmitte not found at {TUD_VIDEO}")
    return record_session(TUD_VIDEO, TUD_TARGET, tmp_path_factory.mktemp("sessions") / "tud.mcap", None)


@pytest.fixture(scope="module")
def harvest_dir(pets_session, tmp_path_factory) -> Path:
    """The harvest of `pets_session` (one per test module), with enough of both kinds of crop to train on."""
    from adapt.harvest import harvest_session

    out = tmp_path_factory.mktemp("harvest") / "harvest"
    summary = harvest_session(pets_session, out)
    assert summary.positives >= 8 and summary.distractors >= 8, summary.describe()
    return out


def copy_session(session: Path, path: Path, drop) -> Path:
    """A copy of a recorded session without the messages for which `drop(topic, log_time)` is true (what a recorder
    that never wrote them, or a recovered file that lost them, would hold), with the same metadata."""
    from mcap.reader import make_reader
    from mcap.writer import Writer

    with open(session, "rb") as source, open(path, "wb") as target:
        reader, writer = make_reader(source), Writer(target)
        writer.start("carpe", "test")
        for record in reader.iter_metadata():
            writer.add_metadata(record.name, dict(record.metadata))
        channels: dict[int, int] = {}
        for schema, channel, message in reader.iter_messages(log_time_order=False):
            if drop(channel.topic, message.log_time):
                continue
            if channel.id not in channels:
                schema_id = writer.register_schema(schema.name, schema.encoding, schema.data)
                channels[channel.id] = writer.register_channel(channel.topic, channel.message_encoding, schema_id)
            writer.add_message(
                channels[channel.id], message.log_time, message.data, message.publish_time, message.sequence
            )
        writer.finish()
    return path
