"""Appearance embeddings of tracked people: crop each track's box, resize to 256 x 128, embed.

Three backends with one interface (`extract(frame, tracks) -> Embeddings`, `dim`, `weights_hash`):

* `QuantizedReidExtractor` (the default, `backend = "int8"`): the OSNet weights exported to ONNX and
  statically quantized to int8 (carpe.perception.quantize), on onnxruntime; about 1.4x the torch module's speed
  at the same separation of people (README, "Speed").
* `TorchReidExtractor`: the OSNet torch module (trainable, batched).
* `OnnxReidExtractor`: onnxruntime, for torchreid-style exports (NCHW RGB, ImageNet mean/std) and the
  Intel OMZ re-ID models (NHWC BGR 0..255); the layout is read from the model's input shape.

Embeddings never contain NaN/inf: such a vector raises `ValueError` naming the frame and track, since a
NaN distance would silently compare false against every threshold downstream.
"""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import torch

from carpe import models
from carpe.config import ExtractorConfig
from carpe.errors import ModelError, UsageError
from carpe.perception import quantize
from carpe.perception.onnx import cpu_session
from carpe.perception.osnet import load_osnet_x0_25
from carpe.types import Embeddings, Frame, Tracks

CROP_HEIGHT, CROP_WIDTH = 256, 128
MIN_CROP = 2  # pixels; a degenerate box (border, 1 px) still gives a crop cv2.resize accepts
IMAGENET_MEAN = np.array([0.485, 0.456, 0.406], dtype=np.float32)
IMAGENET_STD = np.array([0.229, 0.224, 0.225], dtype=np.float32)


def _span(low: float, high: float, limit: int) -> tuple[int, int]:
    """Integer pixel range [a, b) covering [low, high] clipped to [0, limit], at least MIN_CROP wide."""
    a = int(np.floor(np.clip(low, 0, limit)))
    b = int(np.ceil(np.clip(high, 0, limit)))
    if b - a < MIN_CROP:
        size = min(MIN_CROP, limit)
        a = int(np.clip((a + b) // 2 - size // 2, 0, limit - size))
        b = a + size
    return a, b


def crop_box(box: np.ndarray, width: int, height: int) -> tuple[int, int, int, int]:
    """Pixel rectangle x1, y1, x2, y2 (exclusive) that a track box x1 y1 x2 y2 crops from a width x height image."""
    x1, x2 = _span(float(box[0]), float(box[2]), width)
    y1, y2 = _span(float(box[1]), float(box[3]), height)
    return x1, y1, x2, y2


def crops_of(frame: Frame, tracks: Tracks) -> list[np.ndarray]:
    """One 256 x 128 BGR uint8 crop per track, in the order of `tracks.ids`."""
    crops = []
    for track_id, box in zip(tracks.ids, tracks.boxes, strict=True):
        if not np.all(np.isfinite(box)):
            raise ValueError(f"frame {frame.index}: track {int(track_id)} has a non-finite box {box.tolist()}")
        x1, y1, x2, y2 = crop_box(box, frame.width, frame.height)
        patch = frame.image[y1:y2, x1:x2]
        crops.append(cv2.resize(patch, (CROP_WIDTH, CROP_HEIGHT), interpolation=cv2.INTER_LINEAR))
    return crops


def osnet_input(crops: list[np.ndarray]) -> np.ndarray:
    """torchreid preprocessing: BGR uint8 crops -> N x 3 x H x W float32, RGB, ImageNet mean/std."""
    rgb = np.stack(crops)[..., ::-1].astype(np.float32) / np.float32(255)
    return np.ascontiguousarray(((rgb - IMAGENET_MEAN) / IMAGENET_STD).transpose(0, 3, 1, 2))


def omz_input(crops: list[np.ndarray]) -> np.ndarray:
    """Intel OMZ re-ID preprocessing: N x H x W x 3 float32, BGR 0..255, no normalisation."""
    return np.ascontiguousarray(np.stack(crops), dtype=np.float32)


class _Extractor:
    """Shared `extract`: crop, embed in backend batches, check, normalise."""

    config: ExtractorConfig
    model_path: Path
    weights_hash: str
    dim: int

    def _embed(self, crops: list[np.ndarray]) -> np.ndarray:
        raise NotImplementedError

    def extract(self, frame: Frame, tracks: Tracks) -> Embeddings:
        if len(tracks) == 0:
            return Embeddings(
                frame.index, np.zeros(0, np.int64), np.zeros((0, self.dim), np.float32), self.weights_hash
            )
        vectors = self._embed(crops_of(frame, tracks)).astype(np.float32, copy=False)
        finite = np.isfinite(vectors).all(axis=1)
        if not finite.all():
            bad = int(tracks.ids[np.flatnonzero(~finite)[0]])
            raise ModelError(
                f"frame {frame.index}: the embedding of track {bad} is not finite (model {self.model_path})"
            )
        if self.config.normalize:
            # Same eps as torch.nn.functional.normalize: an all-zero vector stays zero instead of NaN.
            vectors = vectors / np.maximum(np.linalg.norm(vectors, axis=1, keepdims=True), np.float32(1e-12))
        return Embeddings(frame.index, tracks.ids, vectors, self.weights_hash)


class TorchReidExtractor(_Extractor):
    """OSNet x0.25 (torchreid checkpoint) on torch CPU, batched by `config.batch_size`."""

    def __init__(self, config: ExtractorConfig, model_path: Path | None = None):
        self.config = config
        self.model_path = Path(model_path) if model_path is not None else models.resolve(config.model)
        self.weights_hash = models.sha256_of(self.model_path)
        # Process-wide, like every torch thread setting; a fixed count keeps CPU results reproducible.
        torch.set_num_threads(config.threads)
        # Denormal floats are flushed to zero: about 10 % faster OSNet on this CPU, and just as fixed.
        torch.set_flush_denormal(True)
        self.model = load_osnet_x0_25(self.model_path).eval()
        self.dim = self.model.feature_dim

    def swap_weights(self, checkpoint: bytes, weights_hash: str) -> None:
        """Run new OSNet x0.25 weights from now on (an online adaptation swap); `weights_hash` names them."""
        self.model = load_osnet_x0_25(checkpoint).eval()
        self.weights_hash = weights_hash

    def _embed(self, crops: list[np.ndarray]) -> np.ndarray:
        if self.model.training:
            # Train-mode BatchNorm would use (and update) batch statistics: embeddings would depend on the batch.
            raise RuntimeError("TorchReidExtractor.model is in train mode; call .eval() before extracting")
        batch = max(1, self.config.batch_size)
        out = []
        torch.set_flush_denormal(True)  # its own flag, whatever an int8 extractor of this process set
        with torch.inference_mode():
            for start in range(0, len(crops), batch):
                out.append(self.model.features(torch.from_numpy(osnet_input(crops[start : start + batch]))).numpy())
        return np.concatenate(out)


class OnnxReidExtractor(_Extractor):
    """A re-ID ONNX model on onnxruntime CPU (deterministic session settings as the detector).

    Input layout from the model: N x 3 x H x W is taken as a torchreid export (RGB, ImageNet mean/std),
    N x H x W x 3 as an Intel OMZ model (BGR 0..255). A batch dimension fixed in the file (the shared
    OSNet export and the OMZ models fix it to 1) is honoured by running one crop at a time.
    """

    def __init__(self, config: ExtractorConfig, model_path: Path | None = None):
        self.config = config
        self.model_path = Path(model_path) if model_path is not None else models.resolve(config.model)
        self.weights_hash = models.sha256_of(self.model_path)
        self.session = cpu_session(self.model_path, config.threads)
        model_input = self.session.get_inputs()[0]
        self.input_name = model_input.name
        shape = list(model_input.shape)
        if len(shape) != 4 or 3 not in (shape[1], shape[3]):
            raise ModelError(f"{self.model_path}: input shape {shape} is neither N x 3 x H x W nor N x H x W x 3")
        self.layout = "nchw" if shape[1] == 3 else "nhwc"
        size = shape[2:4] if self.layout == "nchw" else shape[1:3]
        if size != [CROP_HEIGHT, CROP_WIDTH]:
            raise ModelError(f"{self.model_path}: input size {size}, expected [{CROP_HEIGHT}, {CROP_WIDTH}]")
        if isinstance(shape[0], int) and shape[0] != 1:
            raise ModelError(f"{self.model_path}: batch dimension fixed to {shape[0]}; only 1 or dynamic is supported")
        self.batch = 1 if isinstance(shape[0], int) else max(1, config.batch_size)
        out_dim = self.session.get_outputs()[0].shape[-1]
        if not isinstance(out_dim, int):  # symbolic in the file: ask the model
            out_dim = self._embed([np.zeros((CROP_HEIGHT, CROP_WIDTH, 3), np.uint8)]).shape[1]
        self.dim = int(out_dim)

    def _embed(self, crops: list[np.ndarray]) -> np.ndarray:
        prepare = osnet_input if self.layout == "nchw" else omz_input
        out = []
        for start in range(0, len(crops), self.batch):
            blob = prepare(crops[start : start + self.batch])
            out.append(self.session.run(None, {self.input_name: blob})[0].reshape(len(blob), -1))
        return np.concatenate(out)


class QuantizedReidExtractor(_Extractor):
    """OSNet x0.25 weights (the registry's .pth, `config.weights`, or a swap's checkpoint) quantized to int8 with
    the calibration crops of `config.calibration` and run on onnxruntime, batched by `config.batch_size`.

    `model_path` is the float weights file (what online adaptation fine-tunes); `weights_hash` names the int8
    model: the float weights' sha256, the recipe and the calibration crops (see quantize.int8_name).
    """

    def __init__(self, config: ExtractorConfig, model_path: Path | None = None):
        self.config = config
        self.model_path = Path(model_path) if model_path is not None else models.resolve(config.model)
        self._calibration = quantize.calibration_crops(config.calibration)
        self.recipe = quantize.recipe(config.int8_recipe)
        source_hash = models.sha256_of(self.model_path)
        # the start-up check: on this machine's CPU the int8 model must agree with the float module (once per
        # model and CPU; kept beside the cached model), else Int8Degraded says why
        self.agreement = self._load(self.model_path, source_hash, check=True)
        self.dim = int(self._embed([np.zeros((CROP_HEIGHT, CROP_WIDTH, 3), np.uint8)]).shape[1])

    def _load(self, weights: Path | bytes, source_hash: str, check: bool) -> quantize.Agreement | None:
        int8_model = quantize.cached_int8(weights, source_hash, self._calibration, self.recipe)
        name = quantize.int8_name(source_hash, self._calibration, self.recipe)
        agreement = None
        if check:
            agreement = quantize.checked_agreement(int8_model, weights, self._calibration, name, self.recipe)
        self.session = cpu_session(int8_model, self.config.threads)
        self.weights_hash = name
        return agreement

    def swap_weights(self, checkpoint: bytes, weights_hash: str) -> None:
        """New OSNet x0.25 weights (an online adaptation swap: a checkpoint and its sha256), quantized with the
        same calibration crops and recipe."""
        # quantized here unless the adaptation process already did (adapt.online warms the cache). Not checked
        # again: the start-up check is of this CPU's kernels under the recipe, which new weights do not change
        # (7-bit weights cannot saturate, whatever their values).
        self._load(checkpoint, weights_hash, check=False)

    def _embed(self, crops: list[np.ndarray]) -> np.ndarray:
        # the float parts of the int8 model run on this thread: the float flags it was calibrated with, whatever
        # another extractor of this process set
        quantize.keep_denormals()
        batch = max(1, self.config.batch_size)
        out = []
        for start in range(0, len(crops), batch):
            out.append(self.session.run(None, {"input": osnet_input(crops[start : start + batch])})[0])
        return np.concatenate(out)


def build_extractor(config: ExtractorConfig) -> TorchReidExtractor | OnnxReidExtractor | QuantizedReidExtractor:
    """The extractor for `config.model` (a registry name).

    `.onnx` models run on onnxruntime. `.pth` models run on torch, unless `config.backend == "onnx"`: then
    the registry's `<model>_onnx` entry is used. Beware: the shared `osnet_x0_25_msmt17.onnx` holds other
    weights than `osnet_x0_25_msmt17.pth` (measured cosine ~0.5 between their embeddings), so the two
    backends are not interchangeable; `weights_hash` tells their embeddings apart.
    """
    if config.backend not in ("int8", "torch", "onnx"):
        raise UsageError(f"ExtractorConfig.backend must be 'int8', 'torch' or 'onnx', got {config.backend!r}")
    if config.weights and not Path(config.weights).is_file():
        raise UsageError(f"extractor.weights: no file {config.weights}")
    if config.weights and config.backend == "onnx":
        raise UsageError("extractor.weights is an OSNet checkpoint for the int8 and torch backends")
    model = models.entry(config.model)
    if model.filename.endswith(".onnx"):
        return OnnxReidExtractor(config)  # an ONNX file is run as it is, whatever the backend
    if not model.filename.endswith(".pth"):
        raise ModelError(f"re-ID model {config.model!r} ({model.filename}) is neither .pth nor .onnx")
    weights = Path(config.weights) if config.weights else None
    if config.backend == "int8":
        return QuantizedReidExtractor(config, weights)
    if config.backend == "torch":
        return TorchReidExtractor(config, weights)
    onnx_name = f"{config.model}_onnx"
    if onnx_name not in models.REGISTRY:
        raise models.ModelError(f"no ONNX version of {config.model!r} in the registry (looked for {onnx_name!r})")
    return OnnxReidExtractor(config, models.resolve(onnx_name))
