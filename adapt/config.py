"""What a fine-tuning run is asked to do (`TrainConfig`, checked when made), and `AdaptError`, which every part
of adapt/ raises when it cannot train as asked."""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass
from typing import Any

from carpe.errors import InputError

MINING = ("hard", "all")
REGULARISERS = ("distill", "l2sp", "none")
TRAIN_BLOCKS: dict[str, tuple[str, ...]] = {
    "all": ("conv1.", "conv2.", "conv3.", "conv4.", "conv5.", "fc."),
    "last": ("conv4.1.", "conv5.", "fc."),  # the last OSBlock, the final 1x1 conv, the embedding layer
}


RUNTIME_FIELDS = ("workers",)  # TrainConfig fields that change how a run goes, never its result


class AdaptError(InputError):
    """Training cannot start or go on as asked: bad config, no positives, an unreadable or foreign checkpoint."""


# An existing checkpoint: the one overwrite rule's words, and how to go on training it instead.
RESUME_HINT = "exists (pass --overwrite to replace it); --resume {out} goes on training it"


def check_int(name: str, value: Any, low: int) -> None:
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
        check_int("steps", self.steps, 1)
        _check_float("lr", self.lr, positive=True)
        check_int("n_target", self.n_target, 2)  # an anchor needs another target as its positive
        check_int("n_distractor", self.n_distractor, 1)
        _check_float("reg_weight", self.reg_weight, positive=False)
        check_int("seed", self.seed, 0)
        check_int("threads", self.threads, 1)
        check_int("short_term", self.short_term, 1)
        check_int("long_term", self.long_term, 2)
        check_int("anchors", self.anchors, 0)
        check_int("workers", self.workers, 0)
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
