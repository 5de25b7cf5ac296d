"""Online adaptation: weight swaps in a live run (background trainer) and in a replay (in the loop), recorded
and replayed exactly; the re-identifier re-calibrated to each swap."""

from __future__ import annotations

import dataclasses
import time

import cv2
import numpy as np
import pytest
from click.testing import CliRunner

from adapt.config import AdaptError
from adapt.online import BackgroundAdapter, OnlineConfig, SyncAdapter
from carpe.cli import main
from carpe.config import ReidConfig
from carpe.perception import quantize
from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH
from carpe.perception.osnet import load_osnet_x0_25
from carpe.reid.carpe_id import CarpeId, ReidState
from carpe.runner import run_pipeline
from carpe.swap import Recalibration, WeightSwap
from recorder import codec
from recorder.format import TOPIC_EMBEDDINGS, TOPIC_SWAP
from recorder.session import Session, SessionError
from recorder.writer import recorder_factory
from replay.engine import Replay
from tests.conftest import PETS_TARGET, PETS_VIDEO, needs_pets, needs_tud

QUICK = OnlineConfig(every_frames=40, steps=3, min_targets=4, min_distractors=4)


def test_recalibrate_replaces_the_statistics_and_keeps_who_is_followed():
    state = ReidState(
        tracked_id=7,
        mu=np.array([1.0, 0.0]),
        var=np.array([0.5, 0.5]),
        mu_d=3.0,
        var_d=2.0,
        lambda_d=5.0,
        n_f=12,
        n_d=11,
        updates=12,
        tenure=1,
        blacklist=((2, 0), (5, 1)),
        blacklist_looks=(np.array([0.0, 1.0]), np.array([1.0, 0.0])),
        strikes=2,
        pending_id=9,
        pending_count=1,
    )
    calibration = Recalibration(
        mu=[0.6, 0.8], var=[0.01, 0.04], mu_d=0.9, var_d=0.04, lambda_d=1.3, looks=((5, [0.0, -1.0]), (8, [1, 0]))
    )
    new = CarpeId.recalibrate(state, calibration)
    assert new.mu.tolist() == [0.6, 0.8] and new.var.tolist() == [0.01, 0.04]
    assert (new.mu_d, new.var_d, new.lambda_d) == (0.9, 0.04, 1.3)
    # ID 5's look is re-embedded, ID 2 was not in the trainer's crops and keeps its look; 8 is not blacklisted
    assert new.blacklist == ((2, 0), (5, 1))
    assert [look.tolist() for look in new.blacklist_looks] == [[0.0, 1.0], [0.0, -1.0]]
    assert (new.tracked_id, new.n_f, new.n_d, new.updates, new.tenure) == (7, 12, 11, 12, 1)
    assert (new.strikes, new.pending_id, new.pending_count) == (0, None, 0)
    # the eq. (1) distance now uses the new model: (x - mu) / sqrt(var), mean over dims, sqrt
    distance = CarpeId(ReidConfig()).distances(new, np.array([[0.7, 0.8]]))
    assert distance[0] == pytest.approx(np.sqrt((((0.7 - 0.6) / 0.1) ** 2 + 0.0) / 2))
    assert CarpeId.recalibrate(ReidState(), calibration) == ReidState()  # no model yet: nothing to re-calibrate


def test_swap_round_trips_through_its_message_and_refuses_other_bytes():
    swap = WeightSwap(
        frame=40,
        checkpoint=b"weights",
        recalibration=Recalibration(
            mu=[0.5, 0.5], var=[0.1, 0.2], mu_d=1.0, var_d=0.5, lambda_d=2.4, looks=((3, [1, 0]),)
        ),
        round=1,
        steps=3,
        loss=0.5,
        targets=4,
        distractors=6,
        trained_until=39,
    )
    message = codec.swap_to_pb(swap, 1_600_000_000)
    assert codec.swap_from_pb(message, b"weights") == swap
    with pytest.raises(ValueError, match="damaged or substituted"):
        codec.swap_from_pb(message, b"other weights")
    plain = dataclasses.replace(swap, recalibration=None)  # the no-re-calibration ablation
    assert codec.swap_from_pb(codec.swap_to_pb(plain, 0), b"weights") == plain


@needs_tud
def test_replay_adapt_is_deterministic_and_its_output_replays_exactly(tud_session, tmp_path):
    adapters = []

    def adapter(pipeline):
        adapters.append((SyncAdapter(QUICK, pipeline), pipeline))
        return adapters[-1][0]

    def adapted(out):
        return Replay(tud_session, adapter_factory=adapter).run(out, max_frames=100)

    first, second = adapted(tmp_path / "a.mcap"), adapted(tmp_path / "b.mcap")
    assert [frame for frame, _ in first.swaps] == [40, 80]  # a round after every 40 frames, applied to the next
    assert first.swaps == second.swaps  # same weights hashes
    assert first.decisions == second.decisions
    session = Session(tmp_path / "a.mcap")
    swaps = session.swaps()
    assert sorted(swaps) == [40, 80]
    # the attachment is a `carpe adapt` checkpoint the extractor loads; its sha256 is what the embeddings carry
    model = load_osnet_x0_25(swaps[40].checkpoint)
    assert model.feature_dim == 512
    hashes = {m.frame: m.weights_sha256 for _, _, m in session.messages([TOPIC_EMBEDDINGS])}
    # the default int8 extractor quantizes the swapped weights: its embeddings name that int8 model
    swapped = quantize.int8_name(swaps[40].weights_sha256, quantize.calibration_crops(""))
    assert hashes[39] != swapped == hashes[40] == hashes[79] != hashes[80]
    # the recorded swaps make a replay reproduce the adapted run from its embeddings, and from its tracks
    assert Replay(tmp_path / "a.mcap").run(verify=True).verified
    from_tracks = Replay(tmp_path / "a.mcap", from_stage="extractor").run(verify=True)
    assert from_tracks.swaps == first.swaps
    info = CliRunner().invoke(main, ["info", str(tmp_path / "a.mcap")]).output
    assert f"adaptation  2 weight swap(s): frame 40 ({swaps[40].weights_sha256[:12]}, 3 steps)" in info
    # ... while the plain session replays without any swap
    assert Replay(tud_session).run(max_frames=100).swaps == []
    # the re-calibration embeds the crops as the frame loop's int8 extractor will under the swapped weights, not
    # with the float model the weights were trained as
    sync, pipeline = adapters[0]
    crops = sorted(sync.rounds.memory.short_term.items("target"), key=lambda crop: (crop.frame, crop.track_id))[:6]
    extractor = type(pipeline.extractor)(pipeline.config.extractor)
    extractor.swap_weights(swaps[80].checkpoint, swaps[80].weights_sha256)
    resized = [cv2.resize(crop.image, (CROP_WIDTH, CROP_HEIGHT), interpolation=cv2.INTER_LINEAR) for crop in crops]
    expected = extractor._embed(resized)
    expected = expected / np.linalg.norm(expected, axis=1, keepdims=True)
    assert np.allclose(sync.rounds._embed(crops), expected, atol=1e-6)
    sync.rounds._int8_session = None  # the float model's embeddings of the same crops are measurably other
    assert not np.allclose(sync.rounds._embed(crops), expected, atol=1e-3)


@needs_pets
def test_live_run_with_background_adaptation_records_swaps_that_replay_verifies(tmp_path):
    path = tmp_path / "live.mcap"
    first_swap: list[int] = []

    def paced(result):
        # A camera delivers frames at its rate and the loop idles in between; a video file does not. Pace the
        # loop, as a 10-20 fps camera would, so that the lowest-priority trainer (which also quantizes the new
        # weights for the int8 extractor, ~10 s here) gets CPU on a busy machine; the test ends soon after.
        time.sleep(0.05)
        if result.swap is not None and not first_swap:
            first_swap.append(result.frame.index)
        if first_swap and result.frame.index >= first_swap[0] + 10:
            raise KeyboardInterrupt  # stop as Ctrl-C does: the recording is closed properly

    summary = run_pipeline(
        str(PETS_VIDEO),
        target_text=PETS_TARGET,
        progress=False,
        recorder_factory=recorder_factory(path, PETS_TARGET),
        adapter_factory=lambda pipeline: BackgroundAdapter(QUICK, pipeline),
        on_frame=paced,
    )
    # the trainer runs in another process: which frame its first swap lands on depends on the machine
    assert summary.swaps, "no round finished during the whole video"
    assert summary.interrupted and summary.frames == first_swap[0] + 11
    session = Session(path)
    assert session.count(TOPIC_SWAP) == len(summary.swaps)
    assert [(f, s.weights_sha256) for f, s in sorted(session.swaps().items())] == summary.swaps
    replayed = Replay(path).run(verify=True)
    assert replayed.verified, replayed.first_difference
    assert replayed.swaps == summary.swaps


@needs_tud
def test_a_damaged_swap_attachment_is_refused(tud_session, tmp_path):
    out = tmp_path / "a.mcap"
    Replay(tud_session, adapter_factory=lambda pipeline: SyncAdapter(QUICK, pipeline)).run(out, max_frames=45)
    data = bytearray(out.read_bytes())
    swap = Session(out).swaps()[40]
    at = bytes(data).index(swap.checkpoint[-4096:])
    data[at + 100] ^= 0xFF  # one byte of the weights, inside the attachment
    broken = tmp_path / "broken.mcap"
    broken.write_bytes(bytes(data))
    with pytest.raises(SessionError, match="damaged or substituted|CRC|crc"):
        Replay(broken).run()


@needs_pets
def test_adapt_options_are_checked_before_any_model_loads():
    with pytest.raises(AdaptError, match="every_frames"):
        OnlineConfig(every_frames=0)
    result = CliRunner().invoke(main, ["run", str(PETS_VIDEO), "--adapt", "--adapt-steps", "0", "--max-frames", "1"])
    assert result.exit_code != 0 and "steps" in result.output


@needs_pets
def test_adapt_needs_the_torch_extractor(tmp_path):
    result = CliRunner().invoke(
        main,
        ["run", str(PETS_VIDEO), "--adapt", "--max-frames", "2", "--quiet", "--set", "extractor.backend=onnx"],
    )
    assert result.exit_code != 0 and "cannot take new weights" in result.output


@needs_tud
def test_replay_adapt_options_from_the_command_line(tud_session, tmp_path):
    out = tmp_path / "plain.mcap"
    args = ["replay", str(tud_session), "--adapt", "--adapt-every", "40", "--adapt-steps", "2", "--max-frames", "45"]
    result = CliRunner().invoke(main, [*args, "--adapt-no-recalibrate", "--adapt-train-blocks", "all", "--quiet"])
    assert result.exit_code == 0, result.output
    result = CliRunner().invoke(main, [*args, "--adapt-no-recalibrate", "--out", str(out), "--quiet"])
    assert result.exit_code == 0, result.output
    assert "adaptation: 1 weight swap(s) applied at frame 40" in result.output
    swap = Session(out).swaps()[40]
    assert swap.recalibration is None  # the ablation: the re-identifier keeps its statistics
    result = CliRunner().invoke(main, ["replay", str(out), "--verify", "--quiet"])
    assert result.exit_code == 0 and "verify: OK" in result.output
