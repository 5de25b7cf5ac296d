"""Online adaptation: fine-tune the extractor on the crops a frame loop harvests, and swap the weights in.

Two adapters with one interface (`poll(frame) -> WeightSwap | None` before a frame, `observe(result)` after
it), used by `carpe run --adapt` (`run_pipeline(adapter_factory=...)`) and `carpe replay --adapt`
(`Replay(adapter=...)`):

* `BackgroundAdapter` (live runs) trains in a separate, low-priority process with one torch thread, so the
  frame loop never waits for it: crops go to it when a round starts, the new weights come back whenever the
  round is done, and are applied before the next frame. Which frame that is depends on the machine's speed,
  so every swap is recorded (frame, weights as an attachment, re-calibration) and a replay applies the same
  swaps at the same frames (`carpe replay --verify` reproduces the run exactly).
* `SyncAdapter` (replays) trains in the loop itself: a round starts after every `every_frames` frames and its
  swap applies to the very next frame. No clock is involved, so two replays give the same swaps, bit for bit.

A round (`Rounds.train_round`) makes `steps` trainer steps on batches drawn from the memory (adapt.memory),
then re-calibrates the re-identifier to the new weights (see carpe.swap): the newest `calibration_crops`
target crops are embedded by the new model, their mean and variance are the new target model, their
leave-one-out eq. (1) distances (each crop against the model of the others) give mu_d, var_d and lambda_d,
and the newest crop of each distractor track gives its look.
Crops are harvested as `carpe harvest` does (adapt.harvest: trusted frames only, with the quality gates).
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import multiprocessing
import os
import queue
import signal
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch
import torch.nn.functional as F

from adapt.checkpoint import ARCHITECTURE, CHECKPOINT_FORMAT, CHECKPOINT_VERSION, weights_sha256
from adapt.config import AdaptError, TrainConfig
from adapt.harvest import Crop, FrameHarvester, HarvestConfig
from adapt.memory import Memory, crop_from_state, crop_state, generator
from adapt.trainer import Trainer, crops_tensor, deterministic
from carpe.config import ExtractorConfig, ReidConfig
from carpe.reid import maths
from carpe.swap import Recalibration, WeightSwap


@dataclass(frozen=True)
class OnlineConfig:
    """When and how much to train during a run."""

    every_frames: int = 100  # a round starts at most every N frames (SyncAdapter: exactly then, when ready)
    steps: int = 20  # trainer steps per round
    min_targets: int = 8  # crops of each label the memory must hold before the first round
    min_distractors: int = 8
    calibration_crops: int = 16  # newest target crops re-embedded to re-calibrate the re-identifier
    max_rounds: int = 0  # 0: no limit
    recalibrate: bool = True  # re-estimate the re-identifier's statistics under each new weights (False: ablation)
    # Online rounds train only the last OSNet block and the head (`train_blocks="last"`): each swap moves the
    # embedding space less, and the re-identifier's gates, tuned on the original, fit better (README, measured).
    train: TrainConfig = field(default_factory=lambda: TrainConfig(steps=1, train_blocks="last"))
    harvest: HarvestConfig = field(default_factory=HarvestConfig)

    def __post_init__(self) -> None:
        for name in ("every_frames", "steps", "calibration_crops"):
            if not isinstance(getattr(self, name), int) or getattr(self, name) < 1:
                raise AdaptError(f"OnlineConfig.{name} must be an integer >= 1, got {getattr(self, name)!r}")
        if self.min_targets < max(2, self.train.n_target // 2) or self.min_distractors < 1:
            raise AdaptError("OnlineConfig: min_targets must be >= 2 and min_distractors >= 1")
        if self.calibration_crops < 2:
            raise AdaptError("OnlineConfig.calibration_crops must be >= 2 (a variance needs two crops)")

    def to_dict(self) -> dict[str, Any]:
        values = {f.name: getattr(self, f.name) for f in dataclasses.fields(self) if f.name not in ("train", "harvest")}
        return {**values, "train": self.train.to_dict(), "harvest": self.harvest.to_dict()}


# -- a training round ------------------------------------------------------------------------------------


class Rounds:
    """The trainer, its memory and batch generator, and the rounds made so far (one per process)."""

    def __init__(
        self, config: OnlineConfig, base_weights: str | Path, reid: ReidConfig, int8: ExtractorConfig | None = None
    ) -> None:
        self.config = config
        self.reid = reid
        # The int8 extractor's calibration (its swaps are quantized with it), else None: the re-calibration then
        # embeds with the quantized model, as the frame loop will, not with the float one it was trained as.
        self.int8_calibration = None
        self.int8_recipe = None
        if int8 is not None:
            from carpe.perception import quantize

            self.int8_calibration = quantize.calibration_crops(int8.calibration)
            self.int8_recipe = quantize.recipe(int8.int8_recipe)
        self._int8_session = None  # the quantized model of the round's weights (while a round re-calibrates)
        self.trainer = Trainer(base_weights, config.train)
        self.memory = Memory(config.train.short_term, config.train.long_term, config.train.anchors, config.train.seed)
        self.rng = generator(config.train.seed)
        self.rounds = 0
        self.last_frame = -1
        self.lineage = {
            "online": config.to_dict(),
            "architecture": ARCHITECTURE,
            "base_weights": Path(base_weights).name,
            "base_weights_sha256": self.trainer.base_file_sha256,
            "torch": str(torch.__version__),
        }

    def add(self, crops: list[Crop]) -> None:
        self.memory.extend(crops)
        if crops:
            self.last_frame = max(self.last_frame, max(crop.frame for crop in crops))

    def ready(self) -> bool:
        """Enough of each label for a round (and for a re-calibration), and rounds left."""
        if self.config.max_rounds and self.rounds >= self.config.max_rounds:
            return False
        targets = len(self.memory.reservoir.items("target"))
        distractors = len(self.memory.reservoir.items("distractor"))
        return targets >= self.config.min_targets and distractors >= self.config.min_distractors

    def train_round(self, next_frame: int) -> WeightSwap:
        """A round; its swap names `next_frame`, the earliest it can apply to (the adapter sets the actual one)."""
        config = self.config
        targets = len(self.memory.reservoir.items("target"))
        distractors = len(self.memory.reservoir.items("distractor"))
        losses = [
            self.trainer.step(self.memory.sample_batch(config.train.n_target, config.train.n_distractor, rng=self.rng))
            for _ in range(config.steps)
        ]
        self.rounds += 1
        checkpoint = self._checkpoint_bytes()
        if self.int8_calibration is not None:  # into the model cache, where the extractor's swap then finds it
            from carpe.perception import quantize
            from carpe.perception.onnx import cpu_session

            int8 = quantize.cached_int8(
                checkpoint, hashlib.sha256(checkpoint).hexdigest(), self.int8_calibration, self.int8_recipe
            )
            self._int8_session = cpu_session(int8, config.train.threads)
        return WeightSwap(
            frame=next_frame,
            checkpoint=checkpoint,
            recalibration=self.recalibration() if config.recalibrate else None,
            round=self.rounds,
            steps=self.trainer.steps_done,
            loss=float(np.mean(losses)),
            targets=targets,
            distractors=distractors,
            trained_until=self.last_frame,
        )

    def _embed(self, crops: list[Crop]) -> np.ndarray:
        """Unit float64 embeddings under the current weights, as the extractor would compute them: through their
        int8 model for the int8 extractor (see `extractor.QuantizedReidExtractor`), else through torch."""
        if self._int8_session is not None:
            from carpe.perception import quantize

            quantize.keep_denormals()  # the float flags the int8 model was calibrated with
            vectors = self._int8_session.run(None, {"input": crops_tensor(crops).numpy()})[0]
            # the extractor's normalisation (float32, torch's eps)
            vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), np.float32(1e-12))
            return vectors.astype(np.float64)
        with deterministic(self.config.train.threads), torch.inference_mode():
            vectors = F.normalize(self.trainer.model.features(crops_tensor(crops)), dim=1).numpy()
        return vectors.astype(np.float64)

    def recalibration(self) -> Recalibration:
        """The re-identifier's statistics under the current weights (module docstring)."""
        targets = sorted(self.memory.short_term.items("target"), key=lambda crop: (crop.frame, crop.track_id))
        targets = targets[-self.config.calibration_crops :]
        if len(targets) < 2:  # the short-term buffer holds the newest; the reservoir fills in early on
            targets = sorted(self.memory.reservoir.items("target"), key=lambda crop: (crop.frame, crop.track_id))
        vectors = self._embed(targets)
        mu = vectors.mean(axis=0)
        var = vectors.var(axis=0)
        # Each crop's distance to the model of the *other* crops (leave-one-out): a crop's distance to a model
        # fitted on it is biased low, and lambda_d must hold for crops the model has not seen.
        distances = np.array([self._distance(np.delete(vectors, i, axis=0), vectors[i]) for i in range(len(vectors))])
        mu_d, var_d = float(distances.mean()), float(distances.var())
        spread = float(np.sqrt(var_d)) if self.reid.threshold_scale == "std" else var_d
        newest: dict[int, Crop] = {}
        for crop in sorted(self.memory.short_term.items("distractor"), key=lambda crop: (crop.frame, crop.track_id)):
            newest[crop.track_id] = crop
        ids = sorted(newest)
        looks = tuple(zip(ids, self._embed([newest[i] for i in ids]), strict=True)) if ids else ()
        return Recalibration(
            mu=mu,
            var=var,
            mu_d=mu_d,
            var_d=var_d,
            lambda_d=maths.threshold(mu_d, spread, self.reid.threshold_k),
            looks=looks,
        )

    def _distance(self, others: np.ndarray, x: np.ndarray) -> float:
        var = others.var(axis=0)
        scale = np.sqrt(var) if self.reid.distance_scale == "std" else var
        return float(maths.statistical_distances(x[None, :], others.mean(axis=0), scale, self.reid.sigma_floor)[0])

    def _checkpoint_bytes(self) -> bytes:
        """The weights as a `carpe adapt` checkpoint (tensors and plain values: loads with weights_only=True)."""
        checkpoint = {
            "format": CHECKPOINT_FORMAT,
            "version": CHECKPOINT_VERSION,
            "architecture": ARCHITECTURE,
            # the backbone and the embedding layer: the pretraining classifier is never used nor trained
            "model": {k: v for k, v in self.trainer.model.state_dict().items() if not k.startswith("classifier.")},
            "step": self.trainer.steps_done,
            "weights_sha256": weights_sha256(self.trainer.model),
            "lineage": {**self.lineage, "round": self.rounds, "trained_until": self.last_frame},
        }
        buffer = io.BytesIO()
        torch.save(checkpoint, buffer)
        return buffer.getvalue()


def _base_weights(pipeline) -> Path:
    extractor = pipeline.extractor
    if not hasattr(extractor, "swap_weights"):
        raise AdaptError(
            f"--adapt fine-tunes the torch OSNet extractor; extractor {pipeline.config.extractor.model} "
            f"(backend {pipeline.config.extractor.backend}) cannot take new weights"
        )
    return Path(extractor.model_path)


class _LazyHarvester:
    """A FrameHarvester made at the first frame, which gives the image size."""

    def __init__(self, pipeline, config: OnlineConfig, name: str) -> None:
        self.config, self.name, self.face_name = config.harvest, name, pipeline.target_name
        self.harvester: FrameHarvester | None = None

    def crops(self, result) -> list[Crop]:
        if self.harvester is None:
            digest = hashlib.sha256(self.name.encode()).hexdigest()  # provenance only: a live run has no file yet
            frame = result.frame
            self.harvester = FrameHarvester(self.config, self.name, digest, frame.width, frame.height, self.face_name)
        return self.harvester.frame_crops(result.decision, result.event, result.tracks, lambda: result.frame.image)


# -- in the loop: replays ------------------------------------------------------------------------------


class SyncAdapter:
    """Rounds run inside the frame loop after every `every_frames` frames; each swap applies to the next frame."""

    def __init__(self, config: OnlineConfig, pipeline, name: str = "replay") -> None:
        self.config = config
        self.rounds = Rounds(config, _base_weights(pipeline), pipeline.config.reid, _quantized(pipeline))
        self.harvester = _LazyHarvester(pipeline, config, name)
        self._ready: WeightSwap | None = None
        self._seen = 0

    def poll(self, frame: int) -> WeightSwap | None:
        if self._ready is None:
            return None
        ready, self._ready = self._ready, None
        return dataclasses.replace(ready, frame=frame)  # the next frame (a replay skips incomplete ones)

    def observe(self, result) -> None:
        self.rounds.add(self.harvester.crops(result))
        self._seen += 1
        if self._seen % self.config.every_frames == 0 and self.rounds.ready():
            self._ready = self.rounds.train_round(result.frame.index + 1)

    def __enter__(self) -> SyncAdapter:
        return self

    def __exit__(self, *exc) -> None:
        return None


# -- in the background: live runs -------------------------------------------------------------------------


def _quantized(pipeline) -> ExtractorConfig | None:
    """The config of an int8 extractor (its swaps are quantized with its calibration and recipe), else None."""
    from carpe.perception.extractor import QuantizedReidExtractor

    return pipeline.config.extractor if isinstance(pipeline.extractor, QuantizedReidExtractor) else None


def _worker(
    config: OnlineConfig, base_weights: str, reid: ReidConfig, int8: ExtractorConfig | None, inbox, outbox
) -> None:
    """The training process: rounds on request, lowest CPU priority, one torch thread, Ctrl-C left to the parent."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    try:
        os.nice(19)
    except OSError:
        pass
    torch.set_num_threads(config.train.threads)
    try:
        # the int8 extractor's swaps are quantized in the round, here, off the frame loop
        rounds = Rounds(config, base_weights, reid, int8)
        while True:
            request = inbox.get()
            if request is None:
                return
            next_frame, crops = request
            rounds.add([crop_from_state(state) for state in crops])
            outbox.put(("round", rounds.train_round(next_frame)))
    except BaseException as error:  # reported to the frame loop, which stops the run with it
        outbox.put(("error", f"{type(error).__name__}: {error}"))


class BackgroundAdapter:
    """Rounds in a separate process; the frame loop only harvests crops and polls for finished rounds.

    A round starts (its crops sent) when no round is in flight, `every_frames` frames have passed since the
    last one started and the memory is ready; its swap applies to the first frame after it came back.
    """

    def __init__(self, config: OnlineConfig, pipeline, name: str = "live") -> None:
        self.config = config
        base = _base_weights(pipeline)
        self.harvester = _LazyHarvester(pipeline, config, name)
        self._pending: list[Crop] = []  # harvested since the last round started
        self._targets = self._distractors = 0
        self._in_flight = False
        self._last_start: int | None = None
        self._rounds = 0
        context = multiprocessing.get_context("spawn")  # no fork of a process with threads and torch state
        self._inbox = context.Queue()
        self._outbox = context.Queue()
        self._process = context.Process(
            target=_worker,
            args=(config, str(base), pipeline.config.reid, _quantized(pipeline), self._inbox, self._outbox),
            name="carpe-adapt",
            daemon=True,
        )
        self._process.start()

    def poll(self, frame: int) -> WeightSwap | None:
        try:
            kind, value = self._outbox.get_nowait()
        except queue.Empty:
            if not self._process.is_alive():
                raise AdaptError(f"the adaptation process died (exit code {self._process.exitcode})") from None
            return None
        if kind == "error":
            raise AdaptError(f"online adaptation failed: {value}")
        self._in_flight = False
        return dataclasses.replace(value, frame=frame)  # whenever it came back

    def observe(self, result) -> None:
        crops = self.harvester.crops(result)
        self._pending.extend(crops)
        self._targets += sum(crop.label == "target" for crop in crops)
        self._distractors += sum(crop.label == "distractor" for crop in crops)
        frame = result.frame.index
        if self._in_flight or (self.config.max_rounds and self._rounds >= self.config.max_rounds):
            return
        if self._last_start is not None and frame - self._last_start < self.config.every_frames:
            return
        if self._targets < self.config.min_targets or self._distractors < self.config.min_distractors:
            return
        self._inbox.put((frame + 1, [crop_state(crop) for crop in self._pending]))
        self._pending = []
        self._in_flight = True
        self._last_start = frame
        self._rounds += 1

    def close(self) -> None:
        if self._process.is_alive() and not self._in_flight:
            self._inbox.put(None)
            self._process.join(timeout=5)
        if self._process.is_alive():  # mid-round: its result would be dropped anyway, so do not wait for it
            self._process.terminate()
            self._process.join(timeout=5)
        for q in (self._inbox, self._outbox):
            q.cancel_join_thread()
            q.close()

    def __enter__(self) -> BackgroundAdapter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
