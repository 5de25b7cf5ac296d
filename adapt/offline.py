"""Offline fine-tuning (`adapt_offline`): train on the crops of one or more harvest folders and write the
checkpoint, resumably.

Batches are drawn from an explicit PCG64 generator whose state is saved in the checkpoint, so that a resumed
run equals an uninterrupted one.

Usage::

    from pathlib import Path
    from adapt.checkpoint import load_adapted
    from adapt.config import TrainConfig
    from adapt.offline import adapt_offline
    report = adapt_offline([Path("harvest_a"), Path("harvest_b")], Path("adapted.pt"), TrainConfig(steps=100))
    print(report.describe())
    model = load_adapted("adapted.pt")  # OSNet in eval mode; model.features(x) as with the original

    # resume an interrupted (or extend a finished) run in place: same harvests, same config but `steps`
    adapt_offline([Path("harvest_a"), Path("harvest_b")], Path("adapted.pt"), TrainConfig(steps=200),
                  resume=Path("adapted.pt"))

All the harvests must be of the same target person (the label "target" means the person followed in each
session; nothing here can check that two sessions followed the same person).
"""

from __future__ import annotations

import contextlib
import copy
import hashlib
import time
from collections.abc import Iterator, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import torch

from adapt.checkpoint import (
    ARCHITECTURE,
    CHECKPOINT_FORMAT,
    CHECKPOINT_VERSION,
    read_checkpoint,
    save_checkpoint,
    weights_sha256,
)
from adapt.config import RESUME_HINT, AdaptError, TrainConfig, check_int
from adapt.data import CropRef, PlannedBatch, loaded_batches, plan_batches, read_index
from adapt.harvest import JSONL, HarvestError
from adapt.memory import Batch, Memory, generator
from adapt.trainer import BASE_MODEL, Trainer
from carpe import models


def harvest_sha256(harvest_dir: str | Path, refs: Sequence[CropRef]) -> str:
    """sha256 of a written harvest: its records file, then every crop file in record order (`refs`, its
    `adapt.data.read_index`, so the records are not parsed again)."""
    digest = hashlib.sha256((Path(harvest_dir) / JSONL).read_bytes())
    for ref in refs:
        digest.update(ref.record["image"].encode() + b"|" + Path(ref.path).read_bytes())
    return digest.hexdigest()


@dataclass(frozen=True)
class AdaptReport:
    out: Path
    steps: int  # steps done in total (resumed runs included)
    start_step: int  # the step this run started from (0 unless resumed)
    losses: tuple[float, ...]  # per step, from step 0 (a resumed run's earlier steps from its checkpoint)
    step_seconds: tuple[float, ...]  # wall time of each step of this run
    weights_sha256: str
    lineage: dict[str, Any]

    @property
    def run_losses(self) -> tuple[float, ...]:
        """The losses of this run's steps (a resumed run's earlier ones are in `losses` before them)."""
        return self.losses[self.start_step :]

    def loss_windows(self) -> tuple[tuple[int, int, float], tuple[int, int, float]] | None:
        """(first step, last step, mean loss) of the first and of the last steps of this run, up to 5 each and
        never overlapping (one step: that step twice); None when this run did no step."""
        losses, start = self.run_losses, self.start_step
        if not losses:
            return None
        size = max(1, min(5, len(losses) // 2))
        first = (start, start + size - 1, float(np.mean(losses[:size])))
        end = start + len(losses)
        return first, (end - size, end - 1, float(np.mean(losses[-size:])))

    def describe(self) -> str:
        median = f", median {1000 * float(np.median(self.step_seconds)):.0f} ms/step" if self.step_seconds else ""
        sessions = sum(len(h["sessions"]) for h in self.lineage["harvests"])
        return (
            f"adapted {ARCHITECTURE} for {self.steps} steps (this run from step {self.start_step}{median}) on "
            f"{sessions} session(s) -> {self.out}; {self._loss_text()}; weights {self.weights_sha256[:12]}"
        )

    def _loss_text(self) -> str:
        windows = self.loss_windows()
        if windows is None:
            return "no step to do (the checkpoint is at its last step already)"

        def steps(a: int, b: int) -> str:
            return f"step {a}" if a == b else f"steps {a}-{b}"

        (a, b, first), (c, d, last) = windows
        if a == c:  # one step: nothing to compare it with
            return f"loss {first:.4f} ({steps(a, b)})"
        return f"loss {first:.4f} ({steps(a, b)}) -> {last:.4f} ({steps(c, d)})"

    def to_dict(self) -> dict[str, Any]:
        """The report as plain values (`carpe adapt --json`)."""
        windows = self.loss_windows()
        return {
            "out": str(self.out),
            "steps": self.steps,
            "start_step": self.start_step,
            "losses": list(self.losses),
            "loss_first": None if windows is None else _window_dict(windows[0]),
            "loss_last": None if windows is None else _window_dict(windows[1]),
            "median_step_ms": 1000 * float(np.median(self.step_seconds)) if self.step_seconds else None,
            "weights_sha256": self.weights_sha256,
            "lineage": self.lineage,
        }


def _window_dict(window: tuple[int, int, float]) -> dict[str, Any]:
    return dict(zip(("from_step", "to_step", "mean"), window, strict=True))


def _read_harvests(harvest_dirs: Sequence[str | Path]) -> tuple[list[CropRef], list[dict[str, Any]]]:
    """The crops of all the folders as refs (adapt.data: records read, files checked, nothing decoded), in
    folder then record order, and each folder's lineage entry."""
    if not harvest_dirs:
        raise AdaptError("no harvest folder given")
    folders = [Path(folder).resolve() for folder in harvest_dirs]
    twice = sorted({str(folder) for folder in folders if folders.count(folder) > 1})
    if twice:  # its crops would count twice, its sessions too
        raise AdaptError(f"harvest {twice[0]} given twice")
    refs: list[CropRef] = []
    lineage = []
    for harvest_dir in map(Path, harvest_dirs):
        try:
            these = read_index(harvest_dir, start=len(refs))
            digest = harvest_sha256(harvest_dir, these)
        except (HarvestError, OSError) as error:
            raise AdaptError(f"harvest {harvest_dir} cannot be read: {error}") from None
        sessions: dict[tuple[str, str], None] = {}
        for ref in these:
            sessions.setdefault((ref.record["session"], ref.record["session_sha256"]), None)
        lineage.append(
            {
                "path": str(harvest_dir.resolve()),
                "harvest_sha256": digest,
                "sessions": [{"name": name, "sha256": sha} for name, sha in sessions],
                "crops": len(these),
                "targets": sum(ref.label == "target" for ref in these),
            }
        )
        refs.extend(these)
    return refs, lineage


def _check_training_set(crops: Sequence[CropRef], harvest_dirs: Sequence[str | Path]) -> None:
    targets = sum(crop.label == "target" for crop in crops)
    distractors = len(crops) - targets
    where = ", ".join(str(d) for d in harvest_dirs)
    if targets == 0:
        raise AdaptError(f"no positives harvested in {where}: nothing to train the target on (no trusted frames?)")
    if targets < 2:
        raise AdaptError(f"only {targets} target crop in {where}: a triplet needs two views of the target")
    if distractors == 0:
        raise AdaptError(f"no distractor crops in {where}: nothing to separate the target from")


def _check_resume(checkpoint: dict[str, Any], path: Path, lineage: dict[str, Any], config: TrainConfig) -> None:
    saved = checkpoint.get("lineage", {})
    saved_config = dict(saved.get("config", {}))
    asked = config.to_dict()
    saved_config.pop("steps", None)
    asked.pop("steps")
    if saved_config != asked:
        changed = sorted(k for k in set(saved_config) | set(asked) if saved_config.get(k) != asked.get(k))
        raise AdaptError(f"resume {path}: the config differs in {changed} (only steps may change on resume)")
    if [h["harvest_sha256"] for h in saved.get("harvests", [])] != [h["harvest_sha256"] for h in lineage["harvests"]]:
        raise AdaptError(f"resume {path}: the checkpoint was trained on other harvests (or in another order)")
    if saved.get("base_weights_sha256") != lineage["base_weights_sha256"]:
        raise AdaptError(f"resume {path}: the checkpoint started from other base weights")
    step = int(checkpoint.get("step", -1))
    if not 0 <= step <= config.steps:
        raise AdaptError(f"resume {path}: it is at step {step}; config.steps={config.steps} would not go on from it")


def adapt_offline(
    harvest_dirs: Sequence[str | Path],
    out: str | Path,
    config: TrainConfig = TrainConfig(),  # noqa: B008  (frozen: one shared default is safe)
    resume: str | Path | None = None,
    progress: bool = True,
    *,
    weights: str | Path | None = None,
    checkpoint_every: int = 25,
    overwrite: bool = False,
) -> AdaptReport:
    """Fine-tune on the crops of one or more harvest folders (`adapt.harvest.write_harvest`) and write the
    checkpoint `out` (every `checkpoint_every` steps and at the end, each time to a temporary file renamed
    over `out`). `weights`: the starting torchreid checkpoint (default: the registry's osnet_x0_25_msmt17).

    The crops go, in folder then record order, into a `Memory` (sizes from the config, reservoir seeded with
    `config.seed`); each step draws `sample_batch(n_target, n_distractor, rng=generator(config.seed))`.
    Only the harvests' records are read up front: the Memory holds references, and each step's crops are
    decoded when it comes, by `config.workers` DataLoader processes (0: this one; adapt.data), ahead of
    training; the weights are the same for any worker count.
    `resume`: a checkpoint of the same harvests, base weights and config (bar `steps` and `workers`) to go on
    from; the result equals an uninterrupted run. `out` must not exist unless `resume == out` (resuming in
    place) or `overwrite`. Everything is checked before the first step (records, and that every crop file is there and
    whole), and a refused run writes nothing; a crop file that is there but does not decode stops the run
    with an AdaptError naming it when a batch first draws it.
    """
    out = Path(out)
    check_int("checkpoint_every", checkpoint_every, 1)
    if not isinstance(config, TrainConfig):
        raise AdaptError(f"config must be a TrainConfig, got {type(config).__name__}")
    in_place = resume is not None and Path(resume).resolve() == out.resolve()
    if out.exists() and not in_place and not overwrite:
        raise AdaptError(f"--out {out}: {RESUME_HINT.format(out=out)}")
    if not out.parent.is_dir():
        raise AdaptError(f"cannot write {out}: folder {out.parent} does not exist")
    refs, harvests = _read_harvests(harvest_dirs)
    _check_training_set(refs, harvest_dirs)
    weights_path = Path(weights) if weights is not None else models.resolve(BASE_MODEL)
    trainer = Trainer(weights_path, config)
    lineage = {
        "harvests": harvests,
        "config": config.to_dict(),
        "architecture": ARCHITECTURE,
        "base_weights": weights_path.name,
        "base_weights_sha256": trainer.base_file_sha256,
        "base_state_sha256": trainer.base_sha256,
        "trained_parameters": len(trainer.trained_names),
        "torch": str(torch.__version__),  # TorchVersion is a str subclass weights_only refuses
    }
    memory = Memory(config.short_term, config.long_term, config.anchors, seed=config.seed)
    memory.extend(refs)  # references: the draws look only at labels and keys
    rng = generator(config.seed)
    losses: list[float] = []
    if resume is not None:
        resume = Path(resume)
        checkpoint = read_checkpoint(resume)
        _check_resume(checkpoint, resume, lineage, config)
        try:
            trainer.load_state_dict(checkpoint)
            rng.bit_generator.state = checkpoint["rng"]
            losses = [float(v) for v in checkpoint["losses"]]
        except (KeyError, ValueError, TypeError, RuntimeError) as error:
            raise AdaptError(f"resume {resume}: the checkpoint's training state does not load ({error})") from None
    start = trainer.steps_done
    # Batches are drawn ahead of training (prefetch), so `rng` runs ahead: a checkpoint saves the state that
    # came with the last batch trained.
    trained_rng_state = copy.deepcopy(rng.bit_generator.state)

    def save() -> None:
        checkpoint = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "architecture": ARCHITECTURE,
            **trainer.state_dict(),
            "weights_sha256": weights_sha256(trainer.model),
            "rng": copy.deepcopy(trained_rng_state),
            "losses": list(losses),
            "lineage": lineage,
        }
        save_checkpoint(checkpoint, out)

    from carpe.progress import progress as progress_bar

    seconds: list[float] = []
    plans = plan_batches(memory, rng, range(start, config.steps), config.n_target, config.n_distractor)
    with contextlib.ExitStack() as stack:
        bar = stack.enter_context(progress_bar(config.steps, "carpe adapt", "step", enabled=progress, initial=start))
        batches: Iterator[tuple[PlannedBatch, Batch]] = iter(())
        if start < config.steps:  # a finished run resumed: nothing to load, no worker to start
            batches = stack.enter_context(loaded_batches(refs, plans, config.workers, seed=config.seed))
        while True:
            begin = time.perf_counter()  # a step's time includes waiting for its batch
            try:
                plan, batch = next(batches)
            except StopIteration:
                break
            except HarvestError as error:  # a crop file that does not decode, from a worker or this process
                raise AdaptError(str(error)) from None
            loss = trainer.step(batch)
            trained_rng_state = plan.rng_state
            seconds.append(time.perf_counter() - begin)
            losses.append(loss)
            bar.update(1)
            bar.set_postfix_str(f"loss={loss:.4f}")
            if (plan.step + 1) % checkpoint_every == 0 and plan.step + 1 < config.steps:
                save()
    save()
    return AdaptReport(
        out=out,
        steps=trainer.steps_done,
        start_step=start,
        losses=tuple(losses),
        step_seconds=tuple(seconds),
        weights_sha256=weights_sha256(trainer.model),
        lineage=lineage,
    )
