"""The CPU in the session: recorded beside the models, shown by `carpe info`, and named by a replay that re-embeds
on a machine with other kernels."""

from __future__ import annotations

import json

from click.testing import CliRunner

from carpe.cli import main
from carpe.cpu import CpuFeatures, cpu_features
from recorder.session import Session
from replay import engine
from replay.engine import Replay


def test_a_session_names_the_cpu_it_was_recorded_on_and_info_shows_it(pets_session) -> None:
    assert Session(pets_session).cpu == cpu_features()
    shown = CliRunner().invoke(main, ["info", str(pets_session)])
    assert shown.exit_code == 0 and f"cpu         {cpu_features().describe()}" in shown.output
    as_json = json.loads(CliRunner().invoke(main, ["info", str(pets_session), "--json"]).output)
    assert as_json["cpu"]["features"] == list(cpu_features().features)


def test_a_replay_that_re_embeds_on_another_cpu_says_so_before_it_starts(pets_session, monkeypatch) -> None:
    here = cpu_features()
    assert Replay(pets_session).other_cpu is None  # the decision stage reads the recorded embeddings
    assert Replay(pets_session, from_stage="extractor").other_cpu is None  # the same machine
    other = CpuFeatures(here.machine, tuple(sorted({*here.features} ^ {"vnni"})), "another CPU")
    monkeypatch.setattr(engine, "cpu_features", lambda: other)
    job = Replay(pets_session, from_stage="extractor")
    assert job.other_cpu == f"recorded on {here.describe()}; replayed on {other.describe()}"
    assert "embeddings are recomputed on another CPU and may differ" in job.describe().splitlines()[1]
    assert Replay(pets_session).other_cpu is None  # from the decision stage the CPU does not matter
