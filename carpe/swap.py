"""A weight swap: new extractor weights taking effect at a frame, with the re-identifier re-calibrated to them.

Online adaptation (`carpe run --adapt`, `carpe replay --adapt`) fine-tunes the extractor while the pipeline
runs. New weights put embeddings in a new space, so the target model (mu, var), the threshold statistics
(mu_d, var_d, lambda_d) and the distractors' looks learnt under the old weights no longer fit. The trainer
re-estimates them from the crops it trained on, embedded by the new weights, and ships them with the weights.
A swap is applied before a frame is processed and recorded with that frame, so that a replay applies the
same weights and the same re-calibration at the same frame.
"""

from __future__ import annotations

import hashlib
from collections.abc import Iterable
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True, eq=False)
class Recalibration:
    """The re-identifier's appearance statistics under new weights (float64, read-only arrays)."""

    mu: np.ndarray  # D, mean unit embedding of the target's recent crops
    var: np.ndarray  # D, their per-dimension variance
    mu_d: float  # mean eq. (1) distance of those crops to (mu, var)
    var_d: float  # variance of those distances
    lambda_d: float  # mu_d + k sqrt(var_d), eq. (2)
    looks: tuple[tuple[int, np.ndarray], ...] = ()  # (track id, unit look) of distractors seen in the crops

    def __post_init__(self) -> None:
        for name in ("mu", "var"):
            array = np.array(getattr(self, name), dtype=np.float64)
            array.setflags(write=False)
            object.__setattr__(self, name, array)
        if self.mu.shape != self.var.shape or self.mu.ndim != 1:
            raise ValueError(f"Recalibration: mu {self.mu.shape} and var {self.var.shape} must be equal 1-D shapes")
        looks = []
        for track_id, look in sorted(self.looks, key=lambda item: int(item[0])):
            look = np.array(look, dtype=np.float64)
            look.setflags(write=False)
            looks.append((int(track_id), look))
        object.__setattr__(self, "looks", tuple(looks))

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, Recalibration):
            return NotImplemented
        return (
            np.array_equal(self.mu, other.mu)
            and np.array_equal(self.var, other.var)
            and (self.mu_d, self.var_d, self.lambda_d) == (other.mu_d, other.var_d, other.lambda_d)
            and len(self.looks) == len(other.looks)
            and all(a == c and np.array_equal(b, d) for (a, b), (c, d) in zip(self.looks, other.looks, strict=True))
        )

    __hash__ = None  # type: ignore[assignment]


@dataclass(frozen=True, eq=False)
class WeightSwap:
    """New OSNet weights from frame `frame` on. `checkpoint` is a `carpe adapt` checkpoint file's bytes
    (torch.save of tensors and plain values; loaded with weights_only=True); `weights_sha256` is its sha256,
    which is what the embeddings computed with it carry as their weights hash (as with `extractor.weights`)."""

    frame: int
    checkpoint: bytes
    recalibration: Recalibration | None  # None: the swap leaves the re-identifier as it is (an ablation)
    round: int  # 1 for the first swap of a run
    steps: int  # training steps behind these weights, all rounds together
    loss: float  # mean loss of the round's steps
    targets: int  # target crops in the trainer's memory when the round started
    distractors: int
    trained_until: int  # the last frame whose crops the round could use

    @property
    def weights_sha256(self) -> str:
        return hashlib.sha256(self.checkpoint).hexdigest()

    @property
    def attachment_name(self) -> str:
        return f"adapt/round_{self.round:03d}_{self.weights_sha256[:12]}.pt"

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, WeightSwap):
            return NotImplemented
        return (
            self.frame == other.frame
            and self.checkpoint == other.checkpoint
            and self.recalibration == other.recalibration
            and (self.round, self.steps, self.loss, self.targets, self.distractors, self.trained_until)
            == (other.round, other.steps, other.loss, other.targets, other.distractors, other.trained_until)
        )

    __hash__ = None  # type: ignore[assignment]


def describe_swaps(swaps: Iterable[tuple[int, str]], verb: str = "at") -> str:
    """'N weight swap(s) at frame F (sha12), ...' for the (frame, weights sha256) pairs a run or replay applied."""
    swaps = list(swaps)
    return f"{len(swaps)} weight swap(s) {verb} " + ", ".join(f"frame {frame} ({sha[:12]})" for frame, sha in swaps)
