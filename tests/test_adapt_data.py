"""adapt.data: the harvest index, batch plans drawn as sample_batch draws them, DataLoader workers that never
change the weights, and bad crop files as clear errors (on a real PETS09 harvest)."""

from __future__ import annotations

import multiprocessing
import re
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch
from click.testing import CliRunner

import adapt.offline as offline_module
from adapt.checkpoint import read_checkpoint
from adapt.config import AdaptError, TrainConfig
from adapt.data import CropRef, loaded_batches, plan_batches, read_index
from adapt.harvest import HarvestError, read_harvest
from adapt.memory import Memory, generator
from adapt.offline import adapt_offline
from carpe.cli import main
from tests.conftest import needs_pets

pytestmark = needs_pets


def _memory(items) -> Memory:
    memory = Memory()
    memory.extend(items)
    return memory


def test_the_index_holds_the_records_and_decodes_nothing(harvest_dir):
    crops, refs = read_harvest(harvest_dir), read_index(harvest_dir)
    assert len(refs) == len(crops) > 16
    for index, (ref, crop) in enumerate(zip(refs, crops, strict=True)):
        assert isinstance(ref, CropRef) and ref.index == index and not hasattr(ref, "image")
        assert (ref.label, ref.key) == (crop.label, crop.key)
        assert {k: v for k, v in ref.record.items() if k != "image"} == crop.to_record()
        assert Path(ref.path) == harvest_dir / "crops" / crop.file_name
    assert [ref.index for ref in read_index(harvest_dir, start=7)[:2]] == [7, 8]
    with pytest.raises(HarvestError, match="not a harvest"):
        read_index(harvest_dir / "crops")


def test_plans_draw_what_sample_batch_draws_with_the_state_after_each_draw(harvest_dir):
    crops, refs = read_harvest(harvest_dir), read_index(harvest_dir)
    decoded, indexed = _memory(crops), _memory(refs)
    rng, plan_rng = generator(3), generator(3)
    plans = list(plan_batches(indexed, plan_rng, range(4, 10), 4, 4))
    assert [plan.step for plan in plans] == list(range(4, 10))
    for plan in plans:
        expected = decoded.sample_batch(4, 4, rng=rng)
        assert [crops[index].key for index in plan.indices] == [crop.key for crop in expected.crops]
        assert plan.pools == expected.pools
        assert plan.rng_state == rng.bit_generator.state  # what a checkpoint after this step must save


@pytest.mark.parametrize("workers", [0, 2])
def test_loaded_batches_are_the_decoded_crops_in_plan_order(harvest_dir, workers):
    crops, refs = read_harvest(harvest_dir), read_index(harvest_dir)
    decoded, rng = _memory(crops), generator(0)
    plans = plan_batches(_memory(refs), generator(0), range(6), 4, 4)
    with loaded_batches(refs, plans, workers) as batches:
        got = list(batches)
        assert len(multiprocessing.active_children()) == workers
    assert not multiprocessing.active_children()  # the workers are stopped on leaving
    assert [plan.step for plan, _ in got] == list(range(6))
    for _, batch in got:
        expected = decoded.sample_batch(4, 4, rng=rng)
        assert batch.crops == expected.crops and batch.pools == expected.pools  # Crop equality: records and pixels
        assert all(not crop.image.flags.writeable for crop in batch.crops)


@pytest.fixture(scope="module")
def runs(harvest_dir, tmp_path_factory):
    """4 steps with workers 0 and 2, checkpoints every 2 steps, each checkpoint also copied to OUT.stepN."""
    folder = tmp_path_factory.mktemp("runs")
    save = offline_module.save_checkpoint

    def save_and_keep(checkpoint, out):
        save(checkpoint, out)
        shutil.copyfile(out, out.with_name(f"{out.name}.step{checkpoint['step']}"))

    with pytest.MonkeyPatch.context() as patch:
        patch.setattr(offline_module, "save_checkpoint", save_and_keep)
        return {
            workers: adapt_offline(
                [harvest_dir],
                folder / f"w{workers}.pt",
                TrainConfig(steps=4, workers=workers),
                progress=False,
                checkpoint_every=2,
            )
            for workers in (0, 2)
        }


def test_workers_change_neither_the_weights_nor_the_checkpoint(runs):
    w0, w2 = runs[0], runs[2]
    assert w0.weights_sha256 == w2.weights_sha256 and w0.losses == w2.losses
    for step in (2, 4):
        a = torch.load(w0.out.with_name(f"w0.pt.step{step}"), weights_only=True)
        b = torch.load(w2.out.with_name(f"w2.pt.step{step}"), weights_only=True)
        # workers=2 drew batches ahead of training: the step-2 checkpoint still saves the state after batch 2
        assert a["rng"] == b["rng"] and a["weights_sha256"] == b["weights_sha256"] and a["step"] == step
        assert a["lineage"] == b["lineage"] and "workers" not in b["lineage"]["config"]


def test_resume_with_workers_equals_an_uninterrupted_run(runs, harvest_dir, tmp_path):
    halfway = tmp_path / "halfway.pt"
    shutil.copyfile(runs[2].out.with_name("w2.pt.step2"), halfway)  # a run stopped after its step-2 checkpoint
    resumed = adapt_offline([harvest_dir], halfway, TrainConfig(steps=4, workers=2), resume=halfway, progress=False)
    assert resumed.start_step == 2 and resumed.weights_sha256 == runs[0].weights_sha256
    assert resumed.losses == runs[0].losses
    shutil.copyfile(runs[0].out.with_name("w0.pt.step2"), halfway)  # workers may change on resume: not compared
    again = adapt_offline([harvest_dir], halfway, TrainConfig(steps=4, workers=1), resume=halfway, progress=False)
    assert again.weights_sha256 == runs[0].weights_sha256


def test_the_workers_option_and_field(runs, harvest_dir, tmp_path):
    out = tmp_path / "cli.pt"
    args = ["adapt", str(harvest_dir), "--out", str(out), "--steps", "2", "--workers", "2", "--quiet"]
    result = CliRunner().invoke(main, args)
    assert result.exit_code == 0, result.output
    expected = read_checkpoint(runs[0].out.with_name("w0.pt.step2"))["weights_sha256"]
    assert read_checkpoint(out)["weights_sha256"] == expected
    refused = CliRunner().invoke(main, ["adapt", str(harvest_dir), "--out", str(tmp_path / "x.pt"), "--workers", "-1"])
    assert refused.exit_code == 2 and "--workers" in refused.output
    with pytest.raises(AdaptError, match="workers"):
        TrainConfig(workers=-1)
    assert "workers" not in TrainConfig(workers=3).to_dict()
    assert TrainConfig.from_dict({"steps": 5, "workers": 2}) == TrainConfig(steps=5, workers=2)


@pytest.mark.parametrize(
    "damage, message",
    [("remove", "is missing"), ("garbage", "is not a whole JPEG"), ("truncate", "is not a whole JPEG")],
)
def test_a_missing_or_broken_crop_file_is_refused_before_training(harvest_dir, tmp_path, damage, message):
    harvest = tmp_path / "harvest"
    shutil.copytree(harvest_dir, harvest)
    victim = sorted((harvest / "crops").iterdir())[5]
    if damage == "remove":
        victim.unlink()
    elif damage == "garbage":
        victim.write_bytes(b"not a jpeg at all")
    else:
        victim.write_bytes(victim.read_bytes()[:-100])  # OpenCV would decode it, grey at the bottom
    with pytest.raises(AdaptError, match=re.escape(f"crop file {victim} {message}")):
        adapt_offline([harvest], tmp_path / "out.pt", TrainConfig(steps=1, workers=2), progress=False)
    assert not (tmp_path / "out.pt").exists()


def test_a_crop_that_does_not_decode_in_a_worker_is_an_adapt_error_naming_it(harvest_dir, tmp_path):
    harvest = tmp_path / "harvest"
    shutil.copytree(harvest_dir, harvest)
    refs = read_index(harvest)
    (first,) = plan_batches(_memory(refs), generator(0), range(1), 4, 4)  # what step 0 draws (seed 0)
    victim = Path(refs[first.indices[-1]].path)
    victim.write_bytes(b"\xff\xd8\xff" + bytes(np.arange(200, dtype=np.uint8)) + b"\xff\xd9")  # JPEG ends, no JPEG
    with pytest.raises(AdaptError, match=re.escape(f"crop file {victim} does not decode")) as error:
        adapt_offline([harvest], tmp_path / "out.pt", TrainConfig(steps=3, workers=2), progress=False)
    assert "Traceback" not in str(error.value) and "step 0" in str(error.value)
    assert not (tmp_path / "out.pt").exists() and not multiprocessing.active_children()
