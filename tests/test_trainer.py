"""adapt.trainer, .offline, .checkpoint and adapt.evaluate: deterministic fine-tuning on a real PETS09 harvest,
resume, checkpoints, AUC."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from adapt.checkpoint import ARCHITECTURE, load_adapted, read_checkpoint, weights_sha256
from adapt.config import TRAIN_BLOCKS, AdaptError, TrainConfig
from adapt.evaluate import (
    auc,
    embedding_auc,
    embedding_drift,
    gt_person_crops,
    per_person_auc,
    separation_auc,
    split_harvest,
)
from adapt.harvest import read_harvest, write_harvest
from adapt.loss import soft_triplet_loss
from adapt.memory import Memory, generator
from adapt.offline import adapt_offline
from adapt.trainer import Trainer
from carpe import models
from carpe.models import sha256_of
from carpe.perception.osnet import OSNet, load_osnet_x0_25
from tests.conftest import PETS_GT, needs_pets

BASE = models.entry("osnet_x0_25_msmt17")


def test_auc_rank_formula_by_hand():
    # positives 3, 2, 1 against negatives 0, 1, 5: 3 beats 0 and 1 (2), 2 beats 0 and 1 (2), 1 beats 0 and ties 1 (1.5)
    assert auc([3, 2, 1], [0, 1, 5]) == pytest.approx(5.5 / 9)
    assert auc([2, 3], [0, 1]) == 1.0 and auc([0, 1], [2, 3]) == 0.0 and auc([1, 1], [1]) == 0.5
    with pytest.raises(ValueError):
        auc([], [1.0])


def test_embedding_auc_on_hand_made_2d_embeddings():
    target = np.array([[0.0, 0.0], [3.0, 4.0], [0.0, 1.0]])
    other = np.array([[0.0, 2.0]])
    # target pairs (positives): d = 5, 1, sqrt(18) = 4.24; target-other (negatives): d = 2, sqrt(13) = 3.61, 1.
    # Scores are -d. Only the positive at d = 1 beats negatives: those at 2 and 3.61 (2), tied with 1 (0.5).
    assert embedding_auc(target, other) == pytest.approx(2.5 / 9)
    far = np.array([[10.0, 10.0], [11.0, 10.0]])
    assert embedding_auc(target[[0, 2]], far) == 1.0
    with pytest.raises(ValueError):
        embedding_auc(target[:1], other)


def test_soft_triplet_loss_hard_and_all_by_hand():
    e = torch.tensor([[1.0, 0.0], [0.0, 1.0], [-1.0, 0.0]])  # two targets at distance sqrt(2), a distractor
    is_target = torch.tensor([True, True, False])
    # anchor 0: d_ap = sqrt(2), d_an = 2; anchor 1: d_ap = sqrt(2), d_an = sqrt(2)
    expected = (np.log1p(np.exp(np.sqrt(2) - 2)) + np.log1p(np.exp(0.0))) / 2
    assert float(soft_triplet_loss(e, is_target, "hard")) == pytest.approx(expected, rel=1e-5)
    assert float(soft_triplet_loss(e, is_target, "all")) == pytest.approx(expected, rel=1e-5)  # one triplet each
    with pytest.raises(AdaptError):
        soft_triplet_loss(e, torch.tensor([True, False, False]))


@pytest.mark.parametrize(
    "field, value",
    [("steps", 0), ("lr", 0.0), ("lr", float("nan")), ("n_target", 1), ("n_distractor", 0), ("reg_weight", -1.0),
     ("regulariser", "ewc"), ("train_blocks", "first"), ("mining", "semi"), ("seed", -1), ("threads", 0),
     ("steps", 2.5), ("seed", True)],
)  # fmt: skip
def test_config_is_validated(field, value):
    with pytest.raises(AdaptError, match=field):
        TrainConfig(**{field: value})


# -- on a real harvest --------------------------------------------------------------------------------------


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    return tmp_path_factory.mktemp("runs")


@pytest.fixture(scope="module")
def run20(harvest_dir, runs):
    """20 steps with the defaults (seed 0)."""
    return adapt_offline([harvest_dir], runs / "run20.pt", TrainConfig(steps=20), progress=False)


@pytest.fixture(scope="module")
def run10(harvest_dir, runs):
    """The first 10 steps of the same run."""
    return adapt_offline([harvest_dir], runs / "run10.pt", TrainConfig(steps=10), progress=False)


@needs_pets
def test_same_seed_gives_identical_weights(harvest_dir, run20, tmp_path):
    again = adapt_offline([harvest_dir], tmp_path / "again.pt", TrainConfig(steps=20), progress=False)
    assert again.weights_sha256 == run20.weights_sha256
    assert again.losses == run20.losses and len(again.losses) == 20
    assert weights_sha256(load_adapted(tmp_path / "again.pt")) == run20.weights_sha256
    assert run20.weights_sha256 != weights_sha256(load_osnet_x0_25(models.resolve(BASE.name)))  # it did train


@needs_pets
def test_another_seed_gives_other_weights(harvest_dir, run10, tmp_path):
    other = adapt_offline([harvest_dir], tmp_path / "seed1.pt", TrainConfig(steps=10, seed=1), progress=False)
    assert other.weights_sha256 != run10.weights_sha256 and other.losses != run10.losses


@needs_pets
def test_resume_equals_an_uninterrupted_run(harvest_dir, run10, run20, tmp_path):
    in_place = tmp_path / "in_place.pt"
    shutil.copyfile(run10.out, in_place)
    resumed = adapt_offline([harvest_dir], in_place, TrainConfig(steps=20), resume=in_place, progress=False)
    assert resumed.start_step == 10 and resumed.steps == 20 and len(resumed.step_seconds) == 10
    assert resumed.weights_sha256 == run20.weights_sha256
    assert resumed.losses == run20.losses  # the first 10 from the checkpoint, the rest recomputed identically
    # resuming a finished run into another file with nothing left to do copies it
    copy = adapt_offline([harvest_dir], tmp_path / "copy.pt", TrainConfig(steps=20), resume=run20.out, progress=False)
    assert copy.weights_sha256 == run20.weights_sha256 and copy.start_step == 20
    # a resume must keep the config (bar steps) and the harvests
    with pytest.raises(AdaptError, match="config differs in \\['lr'\\]"):
        adapt_offline([harvest_dir], tmp_path / "x.pt", TrainConfig(steps=20, lr=1e-3), resume=run10.out)
    with pytest.raises(AdaptError, match="step 20"):
        adapt_offline([harvest_dir], tmp_path / "y.pt", TrainConfig(steps=15), resume=run20.out)
    assert not (tmp_path / "x.pt").exists() and not (tmp_path / "y.pt").exists()


@needs_pets
def test_checkpoint_loads_weights_only_with_its_lineage(run20, pets_session, harvest_dir):
    checkpoint = torch.load(run20.out, map_location="cpu", weights_only=True)
    assert checkpoint["architecture"] == ARCHITECTURE and checkpoint["step"] == 20
    assert checkpoint["weights_sha256"] == run20.weights_sha256 == weights_sha256(checkpoint["model"])
    lineage = checkpoint["lineage"]
    assert lineage["config"] == TrainConfig(steps=20).to_dict()
    assert lineage["base_weights_sha256"] == BASE.sha256
    (harvest,) = lineage["harvests"]
    assert harvest["sessions"] == [{"name": pets_session.name, "sha256": sha256_of(pets_session)}]
    assert harvest["crops"] == len(read_harvest(harvest_dir))
    assert len(checkpoint["losses"]) == 20 and set(checkpoint["optimizer"]) == {"state", "param_groups"}
    assert isinstance(load_adapted(run20.out), OSNet) and not load_adapted(run20.out).training


@needs_pets
def test_several_harvests_are_one_training_set_with_their_lineage(harvest_dir, tmp_path):
    later = [crop for crop in read_harvest(harvest_dir) if crop.frame >= 100]
    write_harvest(later, tmp_path / "later")
    report = adapt_offline([harvest_dir, tmp_path / "later"], tmp_path / "two.pt", TrainConfig(steps=1), progress=False)
    first, second = report.lineage["harvests"]
    assert (first["crops"], second["crops"]) == (len(read_harvest(harvest_dir)), len(later))
    assert first["harvest_sha256"] != second["harvest_sha256"] and first["sessions"] == second["sessions"]
    with pytest.raises(AdaptError, match="other harvests"):
        adapt_offline([tmp_path / "later", harvest_dir], tmp_path / "x.pt", TrainConfig(steps=2), resume=report.out)
    trainer = Trainer(models.resolve(BASE.name), TrainConfig())
    trainer.model.fc.train()
    with pytest.raises(AdaptError, match="train mode"):
        trainer.step(Memory().sample_batch(rng=generator(0)))


@needs_pets
def test_corrupted_and_foreign_checkpoints_are_refused_and_left_alone(run20, harvest_dir, tmp_path):
    data = run20.out.read_bytes()
    truncated = tmp_path / "truncated.pt"
    truncated.write_bytes(data[: len(data) // 2])
    with pytest.raises(AdaptError, match="truncated.pt"):
        load_adapted(truncated)
    with pytest.raises(AdaptError, match="truncated.pt"):  # resuming in place: refused, nothing overwritten
        adapt_offline([harvest_dir], truncated, TrainConfig(steps=20), resume=truncated, progress=False)
    assert truncated.read_bytes() == data[: len(data) // 2]

    checkpoint = torch.load(run20.out, map_location="cpu", weights_only=True)
    renamed = {key.replace("conv5.", "conv6."): value for key, value in checkpoint["model"].items()}
    wrong_keys = tmp_path / "wrong_keys.pt"
    torch.save({**checkpoint, "model": renamed, "weights_sha256": weights_sha256(renamed)}, wrong_keys)
    with pytest.raises(AdaptError, match=r"wrong_keys.pt is not osnet_x0_25: missing \['conv5"):
        read_checkpoint(wrong_keys)
    wider = OSNet(10, channels=(32, 128, 192, 256)).state_dict()  # OSNet x0.5: the same keys, other shapes
    wrong_shapes = tmp_path / "wrong_shapes.pt"
    torch.save({**checkpoint, "model": wider, "weights_sha256": weights_sha256(wider)}, wrong_shapes)
    with pytest.raises(AdaptError, match="wrong_shapes.pt is not osnet_x0_25: wrong shape"):
        load_adapted(wrong_shapes)
    other_arch = tmp_path / "other_arch.pt"
    torch.save({**checkpoint, "architecture": "resnet50"}, other_arch)
    with pytest.raises(AdaptError, match="'resnet50'"):
        load_adapted(other_arch)
    flipped = tmp_path / "flipped.pt"
    model = dict(checkpoint["model"])
    model["fc.0.bias"] = model["fc.0.bias"] + 1
    torch.save({**checkpoint, "model": model}, flipped)
    with pytest.raises(AdaptError, match="do not match their recorded sha256"):
        load_adapted(flipped)
    with pytest.raises(AdaptError, match="not a carpe adapt checkpoint"):  # a torchreid state_dict
        load_adapted(models.resolve(BASE.name))


@needs_pets
def test_an_existing_out_is_refused_untouched(harvest_dir, tmp_path):
    out = tmp_path / "taken.pt"
    out.write_bytes(b"someone else's file")
    with pytest.raises(AdaptError, match="taken.pt: exists"):
        adapt_offline([harvest_dir], out, TrainConfig(steps=1), progress=False)
    assert out.read_bytes() == b"someone else's file" and sorted(p.name for p in tmp_path.iterdir()) == ["taken.pt"]


@needs_pets
def test_a_harvest_without_positives_is_refused_before_training(harvest_dir, tmp_path):
    negatives = [crop for crop in read_harvest(harvest_dir) if crop.label == "distractor"]
    write_harvest(negatives, tmp_path / "negatives")
    with pytest.raises(AdaptError, match="no positives harvested"):
        adapt_offline([tmp_path / "negatives"], tmp_path / "out.pt", TrainConfig(steps=1), progress=False)
    assert not (tmp_path / "out.pt").exists()
    with pytest.raises(AdaptError, match="not a harvest"):
        adapt_offline([tmp_path], tmp_path / "out.pt", TrainConfig(steps=1), progress=False)


@needs_pets
def test_training_lowers_the_loss_and_separates_the_target_better(run20, harvest_dir, pets_session):
    losses = np.array(run20.losses)
    print(f"\n20 steps: loss {losses[:5].mean():.4f} (first 5) -> {losses[-5:].mean():.4f} (last 5)")
    assert losses[-5:].mean() < losses[:5].mean()
    crops = read_harvest(harvest_dir)
    targets = [c for c in crops if c.label == "target"]
    distractors = [c for c in crops if c.label == "distractor"]
    base = load_osnet_x0_25(models.resolve(BASE.name))
    adapted = load_adapted(run20.out)
    before, after = separation_auc(base, targets, distractors), separation_auc(adapted, targets, distractors)
    print(f"training-crop AUC {before:.4f} -> {after:.4f}")
    assert after >= before
    assert embedding_drift(base, base, targets[:4]) == pytest.approx(1.0)
    assert 0.5 < embedding_drift(adapted, base, targets[:4]) < 1.0
    # people cut from the session at gt boxes (frames after the first 100): the helper the figures use
    people = gt_person_crops(pets_session, PETS_GT, {"1": (1, 19), "2": (2, 13), "5": (5, 9)}, range(100, 200), 10)
    assert all(len(v) for v in people.values()) and all(c.ndim == 3 for v in people.values() for c in v)
    per = per_person_auc(base, people)
    assert set(per) == set(people) and all(0.5 < v <= 1 for v in per.values())
    before_window, after_targets, after_distractors = split_harvest(crops, 100)
    assert all(c.frame < 100 for c in before_window) and all(c.label == "target" for c in after_targets)
    assert len(before_window) + len(after_targets) + len(after_distractors) == len(crops)


@needs_pets
def test_last_blocks_only_and_frozen_batchnorm(harvest_dir):
    memory = Memory()
    memory.extend(read_harvest(harvest_dir))
    rng = generator(0)
    threads, deterministic = torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()
    for blocks in ("last", "all"):
        trainer = Trainer(models.resolve(BASE.name), TrainConfig(train_blocks=blocks, regulariser="l2sp"))
        before = {k: v.clone() for k, v in trainer.model.state_dict().items()}
        for _ in range(2):
            assert np.isfinite(trainer.step(memory.sample_batch(rng=rng)))
        after = trainer.model.state_dict()
        changed = {k for k in before if not torch.equal(before[k], after[k])}
        assert changed and not any("running_" in k or "num_batches" in k for k in changed)  # BN statistics frozen
        assert not any(k.startswith("classifier.") for k in changed)
        if blocks == "last":
            assert all(k.startswith(TRAIN_BLOCKS["last"]) for k in changed), sorted(changed)[:5]
        else:
            assert any(k.startswith("conv1.") for k in changed)
        assert not trainer.model.training
    assert (torch.get_num_threads(), torch.are_deterministic_algorithms_enabled()) == (threads, deterministic)


def test_carpe_adapt_command(harvest_dir, run20, tmp_path):
    from click.testing import CliRunner

    from carpe.cli import main

    out = tmp_path / "cli.pt"
    result = CliRunner().invoke(main, ["adapt", str(harvest_dir), "--out", str(out), "--steps", "20", "--quiet"])
    assert result.exit_code == 0, result.output
    assert read_checkpoint(out)["weights_sha256"] == read_checkpoint(run20.out)["weights_sha256"]  # the same job
    again = CliRunner().invoke(main, ["adapt", str(harvest_dir), "--out", str(out), "--steps", "20", "--quiet"])
    assert again.exit_code == 1 and again.output.startswith("Error: ")


def test_the_extractor_runs_an_adapted_checkpoint_and_a_replay_uses_it(pets_session, run20, tmp_path):
    """`extractor.weights=CKPT`: embeddings from the adapted weights, replayed from tracks, hash on record."""
    from carpe import models
    from carpe.perception import quantize
    from recorder.session import Session
    from replay.engine import Replay

    out = tmp_path / "adapted.mcap"
    summary = Replay(pets_session, [f"extractor.weights={run20.out}"]).run(out=out, max_frames=15)
    assert summary.plan.from_stage == "extractor" and summary.frames == 15
    replayed = Session(out)
    (embeddings, *_) = [m for _, _, m in replayed.messages(["/carpe/embeddings"])]
    # the default int8 extractor quantizes the adapted weights: its embeddings name that int8 model
    calibration = quantize.calibration_crops("")
    assert embeddings.weights_sha256 == quantize.int8_name(models.sha256_of(run20.out), calibration)
    original = next(m for _, _, m in Session(pets_session).messages(["/carpe/embeddings"]))
    assert embeddings.compact.codes != original.compact.codes and embeddings.dim == original.dim == 512
    assert replayed.models["osnet_x0_25_msmt17"] == models.sha256_of(run20.out)
    with pytest.raises(ValueError, match="extractor.weights: no file"):
        Replay(pets_session, ["extractor.weights=/nonexistent/adapted.pt"]).run(max_frames=1)
