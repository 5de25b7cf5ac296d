"""Replaying recorded sessions: stage plans, exactness, byte-identical outputs, verify, diff, eval, bad input."""

from __future__ import annotations

import dataclasses
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from click.testing import CliRunner

from carpe import models
from carpe.cli import main
from carpe.config import ConfigError, Flag, OneOf, PipelineConfig, Text, apply_overrides, domain_of_setting
from recorder import codec
from recorder.session import Session
from replay.diff import diff_sessions
from replay.engine import STAGES, Replay, ReplayError, make_plan, stage_of
from replay.testing import assert_reproduces, assert_variant
from tests.conftest import PETS_GT, PETS_TARGET, PETS_VIDEO, copy_session, needs_pets, record_session

pytestmark = needs_pets


def _plan(*overrides: str, from_stage: str | None = None):
    base = PipelineConfig()
    return make_plan(base, apply_overrides(base, list(overrides)), from_stage)


@pytest.mark.parametrize(
    ("overrides", "stage", "faces"),
    [
        ((), "decision", "recorded"),
        (("reid.threshold_k=2.5",), "decision", "recorded"),
        (("camera.fx=700", "camera.fy=700"), "decision", "recorded"),
        (("record.compression=lz4", "detector.prefetch=false"), "decision", "recorded"),  # change no output
        (("extractor.model=osnet_x0_25_msmt17_onnx",), "extractor", "recorded"),
        (("tracker.match_iou=0.7", "reid.threshold_k=3"), "tracker", "recorded"),
        (("detector.score_threshold=0.4",), "detector", "recorded"),
        (("faces.tolerance=0.5",), "decision", "rematch"),
        (("faces.min_face_size=30",), "decision", "recompute"),
    ],
)
def test_the_earliest_changed_stage_is_where_a_replay_starts(overrides, stage, faces):
    plan = _plan(*overrides)
    assert (plan.from_stage, plan.faces) == (stage, faces)
    assert set(plan.changes) == {o.split("=")[0] for o in overrides}


def _another_value(key: str, value):
    """A value of `key` other than `value` and inside its domain (carpe.config)."""
    domain = domain_of_setting(key)
    if isinstance(domain, Flag):
        return not value
    if isinstance(domain, OneOf):
        return next(choice for choice in domain.choices if choice != value)
    if isinstance(domain, Text):
        return value + "1"
    return next(v for v in (value + type(value)(1), value / 2, value - 1) if v != value and domain.contains(v))


def test_a_change_of_one_setting_starts_where_the_setting_declares():
    """Every setting, changed alone: the plan follows its declared stage (carpe.config.setting), faces.* included."""
    base = apply_overrides(PipelineConfig(), ["camera.fy=700"])  # so that camera.fx may change alone (fx > 0 needs fy)
    for section in dataclasses.fields(base):
        values = getattr(base, section.name)
        for item in dataclasses.fields(values):
            key = f"{section.name}.{item.name}"
            other = _another_value(key, getattr(values, item.name))
            plan = make_plan(base, apply_overrides(base, [f"{key}={other}"]))
            declared = item.metadata["stage"]
            assert list(plan.changes) == [f"{section.name}.{item.name}"]
            assert plan.from_stage == (declared if declared in STAGES else "decision"), item.name
            assert plan.faces == {"faces": "recompute", "face-matching": "rematch"}.get(declared, "recorded")
            assert stage_of(f"{section.name}.{item.name}") == {"none": None, "face-matching": "decision"}.get(
                declared, declared
            )


def test_from_stage_forces_an_earlier_start_never_a_later_one():
    assert _plan(from_stage="extractor").from_stage == "extractor" and _plan(from_stage="extractor").forced
    assert _plan("tracker.match_iou=0.7", from_stage="decision").from_stage == "tracker"
    with pytest.raises(ReplayError, match="expected one of"):
        _plan(from_stage="faces")


def test_the_recorded_variant_verifies_ok(pets_session):
    summary = Replay(pets_session).run(verify=True)
    assert summary.verified and summary.frames == 200 and summary.plan.from_stage == "decision"
    assert summary.decisions == Session(pets_session).decision_records()
    assert_reproduces(pets_session)


def test_a_changed_threshold_replays_byte_identically_twice(pets_session, tmp_path):
    first, second = tmp_path / "a.mcap", tmp_path / "b.mcap"
    Replay(pets_session, ["reid.threshold_k=2.5"]).run(out=first)
    Replay(pets_session, ["reid.threshold_k=2.5"]).run(out=second)
    assert first.read_bytes() == second.read_bytes()
    replayed = Session(first)
    assert replayed.config.reid.threshold_k == 2.5
    lineage = replayed.metadata["carpe.lineage"]
    assert lineage["input"] == "pets.mcap" and lineage["replayed_from"] == "decision"
    assert lineage["input_sha256"] == models.sha256_of(pets_session)
    assert replayed.count("/camera/image/h264") == 200  # a session like a live one, images copied
    summary = Replay(pets_session, ["reid.threshold_k=2.5"]).run(verify=True)
    assert not summary.verified and summary.first_difference["frame"] >= 0


def test_thread_counts_do_not_change_a_replay(pets_session, tmp_path):
    """1 or 2 BLAS/OpenMP threads for the decision stage: the same bytes."""
    outputs = []
    for threads in ("1", "2"):
        out = tmp_path / f"threads{threads}.mcap"
        env = dict(os.environ, OMP_NUM_THREADS=threads, OPENBLAS_NUM_THREADS=threads, MKL_NUM_THREADS=threads)
        command = [sys.executable, "-m", "carpe.cli", "replay", str(pets_session), "--set", "reid.threshold_k=2.3"]
        subprocess.run([*command, "--out", str(out), "--quiet"], check=True, env=env, capture_output=True)
        outputs.append(out.read_bytes())
    assert outputs[0] == outputs[1]


def test_replays_from_tracks_and_detections_are_deterministic(pets_session, tmp_path):
    for overrides, stage in ((["tracker.match_iou=0.7"], "tracker"), ([], "extractor")):
        outs = [tmp_path / f"{stage}{i}.mcap" for i in (1, 2)]
        for out in outs:
            summary = Replay(pets_session, overrides, from_stage="extractor" if not overrides else None).run(
                out=out, progress=False
            )
            assert summary.plan.from_stage == stage and summary.frames == 200
        assert outs[0].read_bytes() == outs[1].read_bytes()


def test_a_raw_image_session_replays_from_frames_exactly(tmp_path):
    """With the pixels the live run saw (raw images), recomputing every stage reproduces it bit for bit."""
    session = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "raw.mcap", 12, ["record.image_format=raw"])
    summary = Replay(session, from_stage="detector").run(verify=True, out=tmp_path / "again.mcap")
    assert summary.plan.from_stage == "detector" and summary.verified, summary.first_difference
    live, again = Session(session), Session(tmp_path / "again.mcap")
    # the live recording holds every track's embedding (record.embed_every_track), the replay what it needed: those
    # rows bit for bit
    for (_, _, recorded), (_, _, replayed) in zip(
        live.messages(["/carpe/embeddings"]), again.messages(["/carpe/embeddings"]), strict=True
    ):
        recorded, replayed = codec.embeddings_from_pb(recorded), codec.embeddings_from_pb(replayed)
        rows = np.isin(recorded.ids, replayed.ids)
        assert np.array_equal(recorded.ids[rows], replayed.ids) and replayed.ids.size > 0
        assert recorded.vectors[rows].tobytes() == replayed.vectors.tobytes()


def _attached_session(path: Path, overrides: list[str] | None = None) -> Path:
    """6 PETS frames recorded with `--attach-models`: the session carries its weights."""
    from carpe.runner import run_pipeline
    from recorder.writer import recorder_factory

    run_pipeline(
        str(PETS_VIDEO),
        PETS_TARGET,
        overrides=overrides,
        max_frames=6,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET, attach_models=True),
    )
    return path


def test_attached_weights_are_used_when_the_model_store_has_none(tmp_path, monkeypatch):
    # raw images: the embeddings recomputed from them are the live run's, so the replay verifies exactly
    session = _attached_session(tmp_path / "attached.mcap", ["record.image_format=raw"])
    monkeypatch.setattr(models, "search_dirs", lambda: list(models._PREFERRED))  # no model store at all
    summary = Replay(session, from_stage="extractor").run(verify=True)
    assert summary.frames == 6 and summary.verified, summary.first_difference


def test_a_replay_with_attachments_and_out_cleans_up_everything(tmp_path, monkeypatch):
    """The output is renamed into place, then every clean-up still runs: the attachments' temporary folder,
    the model store's preference for it, the progress bar and the adapter (it used to be dropped)."""
    import tempfile

    from adapt.online import OnlineConfig, SyncAdapter

    session = _attached_session(tmp_path / "attached.mcap")
    scratch = tmp_path / "scratch"
    scratch.mkdir()
    monkeypatch.setattr(tempfile, "tempdir", str(scratch))  # where the replay's temporary folder goes
    preferred = list(models._PREFERRED)
    closed = []

    class Noted:  # the adapter, with a note of its closing
        def __init__(self, pipeline):
            self.adapter = SyncAdapter(OnlineConfig(every_frames=100), pipeline)

        def __enter__(self):
            return self.adapter.__enter__()

        def __exit__(self, *exc):
            closed.append(True)
            return self.adapter.__exit__(*exc)

    adapter_factory = Noted

    summary = Replay(session, adapter_factory=adapter_factory).run(tmp_path / "out.mcap")
    assert summary.out == tmp_path / "out.mcap" and summary.out.exists()
    assert list(scratch.glob("carpe-replay-*")) == []  # the attachments' folder is gone (torch keeps its own there)
    assert models._PREFERRED == preferred  # the model store no longer prefers it
    assert closed == [True]  # the adapter was closed
    assert not list(tmp_path.glob(".out.mcap.partial"))
    assert Session(summary.out).count("/carpe/decision") == 6


def test_bad_input_says_what_to_do(pets_session, tmp_path):
    with pytest.raises(ConfigError, match="unknown key 'threshold_q'"):
        Replay(pets_session, ["reid.threshold_q=2"])
    bare = record_session(PETS_VIDEO, PETS_TARGET, tmp_path / "noimages.mcap", 5, ["record.image_format=none"])
    with pytest.raises(ReplayError, match="cannot be replayed from frames"):
        Replay(bare, ["detector.score_threshold=0.4"])
    result = CliRunner().invoke(main, ["replay", str(bare), "--from-stage", "extractor"])
    assert result.exit_code == 1 and "images" in result.output and "record.image_format" in result.output


def test_a_failed_replay_leaves_no_output(pets_session, tmp_path, monkeypatch):
    from carpe.pipeline import Pipeline

    calls = {"n": 0}
    process = Pipeline.process

    def failing(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 50:
            raise RuntimeError("disk on fire")
        return process(self, *args, **kwargs)

    monkeypatch.setattr(Pipeline, "process", failing)
    out = tmp_path / "out.mcap"
    with pytest.raises(RuntimeError, match="disk on fire"):
        Replay(pets_session, ["reid.threshold_k=3"]).run(out=out)
    assert list(tmp_path.iterdir()) == []  # neither the output nor its temporary file


def test_output_is_never_the_input_or_an_existing_file(pets_session, tmp_path):
    existing = tmp_path / "kept.mcap"
    existing.write_bytes(b"keep me")
    with pytest.raises(ReplayError, match="exists"):
        Replay(pets_session).run(out=existing)
    assert existing.read_bytes() == b"keep me"


def test_cli_replay_verify_diff_and_eval(pets_session, tmp_path):
    runner = CliRunner()
    ok = runner.invoke(main, ["replay", str(pets_session), "--verify", "--quiet"])
    assert ok.exit_code == 0 and "verify: OK (200 frames" in ok.output and "replaying from embeddings" in ok.output
    variant = tmp_path / "k3.mcap"
    changed = runner.invoke(main, ["replay", str(pets_session), "--set", "reid.threshold_k=3", "--out", str(variant)])
    assert changed.exit_code == 0 and "reid.threshold_k: 2.0 -> 3.0" in changed.output
    differs = runner.invoke(main, ["replay", str(pets_session), "--set", "reid.threshold_k=3", "--verify", "--quiet"])
    assert differs.exit_code == 4 and "verify: DIFFERS" in differs.output and "recorded:" in differs.output

    result = diff_sessions(Session(pets_session), Session(variant))
    assert result.frames == 200 and result.config_changes == {"reid.threshold_k": (2.0, 3.0)}
    assert result.first_divergence is not None and result.agree < 200 and result.events
    text = runner.invoke(main, ["diff", str(pets_session), str(variant)]).output
    assert f"first divergence at frame {result.first_divergence['frame']}" in text
    assert runner.invoke(main, ["diff", str(pets_session), str(pets_session)]).output.count("no divergence") == 1

    scored = runner.invoke(
        main, ["eval", str(pets_session), str(variant), "--gt", str(PETS_GT), "--target-ids", "1,19", "--json"]
    )
    assert scored.exit_code == 0, scored.output
    import json

    figures = json.loads(scored.output)
    assert set(figures) == {"pets.mcap", "k3.mcap"} and figures["pets.mcap"]["frames"] == 200
    # a session knows its tracks and detections: the bounds, read back from the recording. The tracker's boxes are
    # its matched detections, so a frame with a track on the target has a detection on it too
    pets = figures["pets.mcap"]
    assert 0 < pets["tracked_visible_pct"] <= pets["detected_visible_pct"] <= 100
    _, detections = Session(pets_session).bound_boxes()
    assert detections is not None and sorted(detections) == list(range(200))


def test_replay_testing_bounds(pets_session):
    check = assert_variant(
        pets_session,
        ["reid.threshold_k=2.1"],
        min_agreement_pct=50.0,
        gt=PETS_GT,
        target_ids=[1, 19],
        min_metrics={"visible_correct_pct": 10.0},
    )
    assert check.metrics is not None and check.recorded_metrics is not None
    with pytest.raises(AssertionError, match="visible_correct_pct"):
        assert_variant(
            pets_session,
            ["reid.enabled=false"],
            gt=PETS_GT,
            target_ids=[1, 19],
            min_metrics={"visible_correct_pct": 99.0},
        )
    with pytest.raises(AssertionError, match="frames differ; first at frame"):
        assert_reproduces(pets_session, ["reid.threshold_k=3"])


def test_sessions_of_other_pipelines_stay_comparable(pets_session, tmp_path):
    """A tracker variant renumbers the tracks: agreement is by box, not by ID."""
    out = tmp_path / "tracker.mcap"
    Replay(pets_session, ["tracker.track_buffer_frames=10"]).run(out=out)
    result = diff_sessions(Session(pets_session), Session(out))
    assert result.frames == 200 and 0 < result.agree <= 200
    assert Path(out).exists()


def test_a_session_without_a_stage_it_must_read_is_refused(pets_session, tmp_path):
    """A session lacking the embeddings (written here without them) cannot replay a threshold change."""
    path = copy_session(pets_session, tmp_path / "no_embeddings.mcap", lambda topic, _: topic == "/carpe/embeddings")
    with pytest.raises(ReplayError, match="has no /carpe/embeddings: it cannot be replayed from embeddings"):
        Replay(path, ["reid.threshold_k=2.5"])
    assert Replay(path, ["reid.threshold_k=2.5"], from_stage="extractor").plan.from_stage == "extractor"


def test_a_replay_can_follow_someone_else_and_each_head_variant_verifies(pets_session, tmp_path):
    # person 4 (gt 4+12), picked from the recorded embeddings of a session that followed person 1
    other = "box:724,269,25.136,99.601@21"
    out = tmp_path / "person4.mcap"
    summary = Replay(pets_session, target=other).run(out)
    followed = {record["target_id"] for record in summary.decisions if record["target_id"] is not None}
    recorded = {record["target_id"] for record in Session(pets_session).decision_records() if record["target_id"]}
    assert followed and not followed & recorded  # nobody the recording followed
    written = Session(out)
    assert written.session["target"] == other and written.metadata["carpe.lineage"]["target"] == other
    assert Replay(out).run(verify=True).verified  # the output is a session like any other
    # the variant without the learned head, recorded and replayed: verify OK too
    no_head = tmp_path / "no_head.mcap"
    Replay(pets_session, ["reid.head=false"]).run(no_head)
    assert Replay(no_head).run(verify=True).verified
    result = CliRunner().invoke(main, ["replay", str(pets_session), "--target", other, "--verify", "--quiet"])
    assert result.exit_code == 1 and "drop --target" in result.output
