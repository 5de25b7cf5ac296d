"""Fine-tuning OSNet x0.25 on harvested crops: a soft-triplet loss on target-vs-distractor batches, kept near
the original weights by a regulariser. Deterministic on CPU; offline over many harvests, resumable.

Loss. Embeddings are L2-normalised (as the pipeline matches them, `ExtractorConfig.normalize`) and compared
by Euclidean distance d. Only the target crops are anchors: distractors are of several unknown people, so
two distractors are never known to be the same person. For an anchor a the soft-margin (margin-free)
triplet term is log(1 + exp(d(a, p) - d(a, n))) (Hermans et al. 2017, "In defense of the triplet loss"):

* `mining="hard"` (the default, batch-hard): per anchor, p = its farthest other target and n = its nearest
  distractor, averaged over the anchors;
* `mining="all"`: averaged over every (anchor, other target, distractor) triplet of the batch.

Regulariser (`regulariser`, weighted by `reg_weight`):

* "distill": mean over the batch of ||e - e0||^2, e and e0 the normalised embeddings of the same crops by
  the adapted and by the frozen starting model (= 2 - 2 cos; 0 at the start);
* "l2sp": sum over the trained parameters of ||w - w0||^2 (Li et al. 2018, L2-SP), w0 the starting weights;
* "none".

BatchNorm stays in eval mode throughout (`model.eval()` is never undone): its running statistics are those
of the pretraining set; batch statistics of 4 + 4 crops of mostly one person would wreck them, and train
mode would make an embedding depend on the rest of its batch. The affine BatchNorm parameters and the
convolution / linear weights are trained. OSNet x0.25 has no dropout, so eval mode holds no randomness.
`train_blocks="last"` trains only `conv4.1` (the last omni-scale block), `conv5` and `fc`; the classifier
(identity logits of the pretraining set) is never trained nor used.

Determinism: every step runs with `torch.use_deterministic_algorithms(True)`, `torch.set_num_threads(threads)`
and denormals flushed to zero (as `TorchReidExtractor` does); the first two are restored afterwards. Batches
are drawn from an explicit PCG64 generator whose state is saved in a checkpoint.

Usage::

    from pathlib import Path
    from adapt.trainer import TrainConfig, adapt_offline, load_adapted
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
import dataclasses
import hashlib
import math
import os
import time
from collections import OrderedDict
from collections.abc import Iterator, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adapt.data import CropRef, PlannedBatch, loaded_batches, plan_batches, read_index
from adapt.harvest import JSONL, Crop, HarvestError
from adapt.memory import Batch, Memory, generator
from carpe import models
from carpe.models import sha256_of
from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH, osnet_input
from carpe.perception.osnet import OSNet, load_osnet_x0_25, osnet_x0_25

ARCHITECTURE = "osnet_x0_25"
CHECKPOINT_FORMAT = "carpe.adapt.checkpoint"
CHECKPOINT_VERSION = 1
BASE_MODEL = "osnet_x0_25_msmt17"  # registry name of the default starting weights
MINING = ("hard", "all")
REGULARISERS = ("distill", "l2sp", "none")
TRAIN_BLOCKS: dict[str, tuple[str, ...]] = {
    "all": ("conv1.", "conv2.", "conv3.", "conv4.", "conv5.", "fc."),
    "last": ("conv4.1.", "conv5.", "fc."),  # the last OSBlock, the final 1x1 conv, the embedding layer
}


RUNTIME_FIELDS = ("workers",)  # TrainConfig fields that change how a run goes, never its result


class AdaptError(ValueError):
    """Training cannot start or go on as asked: bad config, no positives, an unreadable or foreign checkpoint."""


def _check_int(name: str, value: Any, low: int) -> None:
    if isinstance(value, bool) or not isinstance(value, int) or value < low:
        raise AdaptError(f"TrainConfig.{name} must be an integer >= {low}, got {value!r}")


def _check_float(name: str, value: Any, positive: bool) -> None:
    ok = isinstance(value, int | float) and not isinstance(value, bool) and math.isfinite(value)
    if not ok or value < 0 or (positive and value == 0):
        raise AdaptError(f"TrainConfig.{name} must be a finite number {'> 0' if positive else '>= 0'}, got {value!r}")


@dataclass(frozen=True)
class TrainConfig:
    """What a fine-tuning run does. Every field but those of `RUNTIME_FIELDS` goes into the checkpoint's lineage;
    a resumed run must have the same values except `steps` (which it may raise). `workers` says only how the
    crops are loaded: it is not in the lineage, a resume may change it, and it never changes the weights."""

    steps: int = 100  # optimiser steps (one batch each), counted from the start of the first run
    lr: float = 3.5e-4  # Adam, as the CARPE authors' code
    n_target: int = 4  # target crops per batch (the anchors and positives)
    n_distractor: int = 4  # distractor crops per batch (the negatives)
    mining: str = "hard"  # "hard": farthest positive / nearest negative per anchor; "all": every triplet
    regulariser: str = "distill"  # "distill" (to the frozen start model), "l2sp" (to the start weights), "none"
    reg_weight: float = 1.0  # weight of the regulariser in the loss
    train_blocks: str = "all"  # "all", or "last": conv4.1 + conv5 + fc only
    seed: int = 0  # torch seed, the batch generator, the memory's reservoir
    threads: int = 1  # torch CPU threads while training (results depend on the count: keep it fixed)
    short_term: int = 32  # Memory sizes (adapt.memory): the last crops of each label,
    long_term: int = 512  # the class-balanced reservoir,
    anchors: int = 8  # the first target crops, in every batch
    workers: int = 0  # DataLoader processes decoding the crops (adapt.data); 0: in the main process

    def __post_init__(self) -> None:
        _check_int("steps", self.steps, 1)
        _check_float("lr", self.lr, positive=True)
        _check_int("n_target", self.n_target, 2)  # an anchor needs another target as its positive
        _check_int("n_distractor", self.n_distractor, 1)
        _check_float("reg_weight", self.reg_weight, positive=False)
        _check_int("seed", self.seed, 0)
        _check_int("threads", self.threads, 1)
        _check_int("short_term", self.short_term, 1)
        _check_int("long_term", self.long_term, 2)
        _check_int("anchors", self.anchors, 0)
        _check_int("workers", self.workers, 0)
        for name, allowed in (("mining", MINING), ("regulariser", REGULARISERS), ("train_blocks", TRAIN_BLOCKS)):
            if getattr(self, name) not in allowed:
                raise AdaptError(f"TrainConfig.{name} must be one of {tuple(allowed)}, got {getattr(self, name)!r}")

    def to_dict(self) -> dict[str, Any]:
        """The fields that decide the result (the lineage's config): all but `RUNTIME_FIELDS`."""
        values = dataclasses.asdict(self)
        for name in RUNTIME_FIELDS:
            del values[name]
        return values

    @staticmethod
    def from_dict(values: Mapping[str, Any]) -> TrainConfig:
        names = {field.name for field in dataclasses.fields(TrainConfig)}
        unknown = sorted(set(values) - names)
        if unknown:
            raise AdaptError(f"TrainConfig: unknown field(s) {unknown}")
        return TrainConfig(**dict(values))


# -- hashing ----------------------------------------------------------------------------------------------


def weights_sha256(model: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """sha256 of a state_dict's tensors (buffers included) in sorted key order: name, dtype, shape, bytes.
    Two runs with the same inputs and seed give the same hash; any changed value changes it."""
    state = model.state_dict() if isinstance(model, nn.Module) else model
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def harvest_sha256(harvest_dir: str | Path, refs: Sequence[CropRef]) -> str:
    """sha256 of a written harvest: its records file, then every crop file in record order (`refs`, its
    `adapt.data.read_index`, so the records are not parsed again)."""
    digest = hashlib.sha256((Path(harvest_dir) / JSONL).read_bytes())
    for ref in refs:
        digest.update(ref.record["image"].encode() + b"|" + Path(ref.path).read_bytes())
    return digest.hexdigest()


# -- the training step ------------------------------------------------------------------------------------


@contextlib.contextmanager
def deterministic(threads: int) -> Iterator[None]:
    """Deterministic algorithms and a fixed CPU thread count for the duration (both restored after).
    Denormals are flushed to zero and stay so (torch has no getter; the extractor sets the same)."""
    threads_before = torch.get_num_threads()
    deterministic_before = torch.are_deterministic_algorithms_enabled()
    torch.set_num_threads(threads)
    torch.use_deterministic_algorithms(True)
    torch.set_flush_denormal(True)
    try:
        yield
    finally:
        torch.use_deterministic_algorithms(deterministic_before)
        torch.set_num_threads(threads_before)


def crops_tensor(crops: Sequence[Crop | np.ndarray]) -> torch.Tensor:
    """Crops (BGR uint8, any size) as the OSNet input: resized to 256 x 128 as `extractor.crops_of` does
    (cv2.INTER_LINEAR), then `extractor.osnet_input` (RGB, ImageNet mean/std)."""
    images = [crop.image if isinstance(crop, Crop) else crop for crop in crops]
    resized = [cv2.resize(image, (CROP_WIDTH, CROP_HEIGHT), interpolation=cv2.INTER_LINEAR) for image in images]
    return torch.from_numpy(osnet_input(resized))


def pairwise_distances(embeddings: torch.Tensor) -> torch.Tensor:
    """Euclidean distances between L2-normalised rows (clamped away from 0, where sqrt has no gradient)."""
    squared = (2.0 - 2.0 * embeddings @ embeddings.T).clamp_min(1e-12)
    return squared.sqrt()


def soft_triplet_loss(embeddings: torch.Tensor, is_target: torch.Tensor, mining: str = "hard") -> torch.Tensor:
    """The margin-free soft triplet loss of the module docstring; targets are the anchors."""
    if mining not in MINING:
        raise AdaptError(f"mining must be one of {MINING}, got {mining!r}")
    targets = torch.nonzero(is_target).flatten()
    others = torch.nonzero(~is_target).flatten()
    if len(targets) < 2 or len(others) < 1:
        raise AdaptError(f"a batch needs >= 2 targets and >= 1 distractor, got {len(targets)} and {len(others)}")
    distances = pairwise_distances(embeddings)
    d_tt = distances[targets][:, targets]  # anchor x positive (diagonal: the anchor itself)
    d_tn = distances[targets][:, others]  # anchor x negative
    off_diagonal = ~torch.eye(len(targets), dtype=torch.bool)
    if mining == "hard":
        d_ap = d_tt.masked_fill(~off_diagonal, float("-inf")).amax(dim=1)
        d_an = d_tn.amin(dim=1)
        return F.softplus(d_ap - d_an).mean()
    d_ap = d_tt[off_diagonal].view(len(targets), len(targets) - 1)
    return F.softplus(d_ap[:, :, None] - d_tn[:, None, :]).mean()


class Trainer:
    """Fine-tunes a copy of OSNet x0.25 (from a torchreid checkpoint path, or a module that is deep-copied).

    `trainer.model` is the adapted module (always in eval mode: see the module docstring). `step(batch)`
    makes one Adam step on a `Batch` (adapt.memory) and returns the loss minimised.
    """

    def __init__(self, weights: str | Path | nn.Module | None = None, config: TrainConfig = TrainConfig()) -> None:
        if not isinstance(config, TrainConfig):
            raise AdaptError(f"config must be a TrainConfig, got {type(config).__name__}")
        self.config = config
        torch.manual_seed(config.seed)  # nothing random is drawn from torch today; seeded for what may come
        if weights is None:
            weights = models.resolve(BASE_MODEL)
        if isinstance(weights, nn.Module):
            model = copy.deepcopy(weights)
            self.base_file_sha256: str | None = None
        else:
            path = Path(weights)
            try:
                model = load_osnet_x0_25(path)
            except Exception as error:  # torch's load errors have many types; the message names the cause
                raise AdaptError(
                    f"{path}: not OSNet x0.25 starting weights ({type(error).__name__}: {error})"
                ) from None
            self.base_file_sha256 = sha256_of(path)
        _check_architecture(model.state_dict(), "the starting model")
        self.model: OSNet = model.eval()  # type: ignore[assignment]
        self.base_sha256 = weights_sha256(self.model)
        prefixes = TRAIN_BLOCKS[config.train_blocks]
        self.trained_names = [name for name, _ in self.model.named_parameters() if name.startswith(prefixes)]
        for name, parameter in self.model.named_parameters():
            parameter.requires_grad_(name in self.trained_names)
        named = dict(self.model.named_parameters())
        self._trained = [named[name] for name in self.trained_names]
        self.teacher: OSNet | None = None
        self._start_weights: list[torch.Tensor] = []
        if config.regulariser == "distill":
            self.teacher = copy.deepcopy(self.model).eval()
            for parameter in self.teacher.parameters():
                parameter.requires_grad_(False)
        elif config.regulariser == "l2sp":
            self._start_weights = [parameter.detach().clone() for parameter in self._trained]
        self.optimizer = torch.optim.Adam(self._trained, lr=config.lr)
        self.steps_done = 0

    def losses(self, batch: Batch) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """(total, triplet, regulariser) of a batch under the current weights (with gradients)."""
        x = crops_tensor(batch.crops)
        is_target = torch.tensor([label == "target" for label in batch.labels], dtype=torch.bool)
        embeddings = F.normalize(self.model.features(x), dim=1)
        triplet = soft_triplet_loss(embeddings, is_target, self.config.mining)
        if self.teacher is not None:
            with torch.no_grad():
                reference = F.normalize(self.teacher.features(x), dim=1)
            regulariser = ((embeddings - reference) ** 2).sum(dim=1).mean()
        elif self._start_weights:
            regulariser = sum(((w - w0) ** 2).sum() for w, w0 in zip(self._trained, self._start_weights, strict=True))
        else:
            regulariser = torch.zeros(())
        return triplet + self.config.reg_weight * regulariser, triplet, regulariser

    def step(self, batch: Batch) -> float:
        """One Adam step on `batch` (needs >= 2 targets and >= 1 distractor); returns the loss minimised."""
        if any(module.training for module in self.model.modules()):
            raise AdaptError("Trainer.model was put in train mode: BatchNorm statistics must stay frozen (.eval())")
        with deterministic(self.config.threads):
            total, triplet, regulariser = self.losses(batch)
            self.optimizer.zero_grad(set_to_none=True)
            total.backward()
            self.optimizer.step()
        self.steps_done += 1
        return total.item()

    def state_dict(self) -> dict[str, Any]:
        return {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict(), "step": self.steps_done}

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        self.model.load_state_dict(state["model"], strict=True)
        self.optimizer.load_state_dict(state["optimizer"])
        self.steps_done = int(state["step"])


# -- checkpoints ------------------------------------------------------------------------------------------


def _check_architecture(state: Mapping[str, Any], what: str) -> None:
    """AdaptError unless `state` has exactly OSNet x0.25's keys and shapes (any classifier size)."""
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise AdaptError(f"{what}: the model entry is not a state_dict of tensors")
    classifier = state.get("classifier.weight")
    classes = int(classifier.shape[0]) if isinstance(classifier, torch.Tensor) and classifier.dim() == 2 else 1000
    reference = {name: tuple(t.shape) for name, t in osnet_x0_25(num_classes=classes).state_dict().items()}
    missing = sorted(set(reference) - set(state))
    unexpected = sorted(set(state) - set(reference))
    shapes = sorted(n for n in set(reference) & set(state) if tuple(state[n].shape) != reference[n])
    if missing or unexpected or shapes:
        found = (("missing", missing), ("unexpected", unexpected), ("wrong shape", shapes))
        parts = [f"{label} {names[:5]}{' ...' if len(names) > 5 else ''}" for label, names in found if names]
        raise AdaptError(f"{what} is not {ARCHITECTURE}: " + "; ".join(parts))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by `adapt_offline`, checked: readable with torch.load(weights_only=True) (no code
    is ever unpickled), our format, OSNet x0.25 keys and shapes, weights matching their recorded hash."""
    path = Path(path)
    if not path.is_file():
        raise AdaptError(f"checkpoint {path} does not exist or is not a file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as error:  # truncated zip, foreign pickle (weights_only refuses it), not a torch file ...
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise AdaptError(
            f"checkpoint {path} cannot be read (corrupted or not a torch checkpoint): {type(error).__name__}: "
            f"{first_line}"
        ) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise AdaptError(f"checkpoint {path} is not a carpe adapt checkpoint (no format {CHECKPOINT_FORMAT!r})")
    if checkpoint.get("version") != CHECKPOINT_VERSION:
        raise AdaptError(
            f"checkpoint {path}: version {checkpoint.get('version')!r}, this carpe reads {CHECKPOINT_VERSION}"
        )
    if checkpoint.get("architecture") != ARCHITECTURE:
        raise AdaptError(f"checkpoint {path} holds a {checkpoint.get('architecture')!r} model, not {ARCHITECTURE}")
    _check_architecture(checkpoint.get("model"), f"checkpoint {path}")
    if weights_sha256(checkpoint["model"]) != checkpoint.get("weights_sha256"):
        raise AdaptError(f"checkpoint {path}: the weights do not match their recorded sha256 (corrupted)")
    return checkpoint


def load_adapted(path: str | Path) -> OSNet:
    """The adapted OSNet x0.25 of a checkpoint, in eval mode (`model.features(x)`: 512-d, not normalised)."""
    checkpoint = read_checkpoint(path)
    state = checkpoint["model"]
    model = osnet_x0_25(num_classes=int(state["classifier.weight"].shape[0]))
    model.load_state_dict(state, strict=True)
    return model.eval()


PLAIN_TYPES = (dict, OrderedDict, list, tuple, str, int, float, bool, type(None))  # what weights_only reads


def check_plain(value: Any, where: str = "checkpoint") -> None:
    """TypeError unless `value` is tensors and plain values only (exact types: no subclass, no object), so
    that torch.load(weights_only=True) reads it back."""
    if isinstance(value, torch.Tensor):
        return
    if type(value) not in PLAIN_TYPES:
        raise TypeError(f"{where} is a {type(value).__name__}: a checkpoint holds only tensors and plain values")
    if type(value) in (dict, OrderedDict):
        for key, item in value.items():
            check_plain(key, f"{where} key {key!r}")
            check_plain(item, f"{where}[{key!r}]")
    elif type(value) in (list, tuple):
        for index, item in enumerate(value):
            check_plain(item, f"{where}[{index}]")


def _save_atomically(checkpoint: dict[str, Any], out: Path) -> None:
    check_plain(checkpoint)
    temporary = out.with_name(f".{out.name}.{os.getpid()}.partial")
    try:
        torch.save(checkpoint, temporary)
        os.replace(temporary, out)
    except BaseException:
        temporary.unlink(missing_ok=True)
        raise


# -- offline fine-tuning ----------------------------------------------------------------------------------


@dataclass(frozen=True)
class AdaptReport:
    out: Path
    steps: int  # steps done in total (resumed runs included)
    start_step: int  # the step this run started from (0 unless resumed)
    losses: tuple[float, ...]  # per step, from step 0 (a resumed run's earlier steps from its checkpoint)
    step_seconds: tuple[float, ...]  # wall time of each step of this run
    weights_sha256: str
    lineage: dict[str, Any]

    def describe(self) -> str:
        median = 1000 * float(np.median(self.step_seconds)) if self.step_seconds else float("nan")
        first, last = self.losses[: min(5, len(self.losses))], self.losses[-min(5, len(self.losses)) :]
        return (
            f"adapted {ARCHITECTURE} for {self.steps} steps (this run from step {self.start_step}, median "
            f"{median:.0f} ms/step) on {sum(len(h['sessions']) for h in self.lineage['harvests'])} session(s) -> "
            f"{self.out}; loss {np.mean(first):.4f} (first 5) -> {np.mean(last):.4f} (last 5); "
            f"weights {self.weights_sha256[:12]}"
        )


def _read_harvests(harvest_dirs: Sequence[str | Path]) -> tuple[list[CropRef], list[dict[str, Any]]]:
    """The crops of all the folders as refs (adapt.data: records read, files checked, nothing decoded), in
    folder then record order, and each folder's lineage entry."""
    if not harvest_dirs:
        raise AdaptError("no harvest folder given")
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
    config: TrainConfig = TrainConfig(),
    resume: str | Path | None = None,
    progress: bool = True,
    *,
    weights: str | Path | None = None,
    checkpoint_every: int = 25,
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
    place). Everything is checked before the first step (records, and that every crop file is there and
    whole), and a refused run writes nothing; a crop file that is there but does not decode stops the run
    with an AdaptError naming it when a batch first draws it.
    """
    out = Path(out)
    _check_int("checkpoint_every", checkpoint_every, 1)
    if not isinstance(config, TrainConfig):
        raise AdaptError(f"config must be a TrainConfig, got {type(config).__name__}")
    in_place = resume is not None and Path(resume).resolve() == out.resolve()
    if out.exists() and not in_place:
        raise AdaptError(f"{out} exists: choose another name, or resume in place with resume={out}")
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
        _save_atomically(checkpoint, out)

    from tqdm import tqdm

    seconds: list[float] = []
    plans = plan_batches(memory, rng, range(start, config.steps), config.n_target, config.n_distractor)
    with contextlib.ExitStack() as stack:
        bar = stack.enter_context(
            tqdm(total=config.steps, initial=start, unit="step", disable=not progress, desc="carpe adapt")
        )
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
            bar.set_postfix(loss=f"{loss:.4f}")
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
