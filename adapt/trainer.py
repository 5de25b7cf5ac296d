"""One fine-tuning step at a time (`Trainer`): OSNet x0.25 trained on a batch of harvested crops with the soft
triplet loss (adapt.loss) plus a regulariser that keeps it near its starting weights; deterministic on CPU.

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
and denormals flushed to zero (as `TorchReidExtractor` does); the first two are restored afterwards.
"""

from __future__ import annotations

import contextlib
import copy
from collections.abc import Iterator, Mapping, Sequence
from pathlib import Path
from typing import Any

import cv2
import numpy as np
import torch
import torch.nn.functional as F
from torch import nn

from adapt.checkpoint import check_architecture, weights_sha256
from adapt.config import TRAIN_BLOCKS, AdaptError, TrainConfig
from adapt.harvest import Crop
from adapt.loss import soft_triplet_loss
from adapt.memory import Batch
from carpe import models
from carpe.errors import ModelError
from carpe.models import sha256_of
from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH, osnet_input
from carpe.perception.osnet import OSNet, load_osnet_x0_25

BASE_MODEL = "osnet_x0_25_msmt17"  # registry name of the default starting weights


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


class Trainer:
    """Fine-tunes a copy of OSNet x0.25 (from a torchreid checkpoint path, or a module that is deep-copied).

    `trainer.model` is the adapted module (always in eval mode: see the module docstring). `step(batch)`
    makes one Adam step on a `Batch` (adapt.memory) and returns the loss minimised.
    """

    def __init__(
        self,
        weights: str | Path | nn.Module | None = None,
        config: TrainConfig = TrainConfig(),  # noqa: B008  (frozen: one shared default is safe)
    ) -> None:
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
            except ModelError as error:
                raise AdaptError(
                    f"{path}: not OSNet x0.25 starting weights ({type(error).__name__}: {error})"
                ) from None
            self.base_file_sha256 = sha256_of(path)
        check_architecture(model.state_dict(), "the starting model")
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
