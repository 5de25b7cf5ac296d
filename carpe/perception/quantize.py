"""OSNet x0.25 in int8: the torch module exported to ONNX, then statically quantized with onnxruntime's tools.

Static quantization needs activation ranges, measured by running the float model on calibration crops. The
crops come from a sequence that no figure of ours is measured on (MOT17-02 and MOT17-04, whose first frames
ship with the data: `mot17_calibration_crops`), never from PETS09 or TUD-Stadtmitte.

A recipe (`Recipe`, chosen by `extractor.int8_recipe`) is fixed: QDQ format, int8 weights per output channel,
uint8 activations, MinMax ranges, some nodes left in float; the default (V4) keeps its weights to 7 bits so that
no CPU's int8 kernel can saturate. The start-up check (`checked_agreement`) compares the int8 model with the float
module on this machine once, and refuses a model that is degraded here. Every step is deterministic on one thread, so the same weights and crops give the same int8 file: a replay
that re-embeds rebuilds the very model its session names. Adapted weights (an online-adaptation swap) are
re-quantized with the same crops, so fine-tuning keeps working with the fast path.
"""

from __future__ import annotations

import dataclasses
import hashlib
import io
import logging
import os
import re
import sys
import tempfile
import warnings
from collections.abc import Iterable, Iterator
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from carpe import models
from carpe.errors import EnvironmentProblem, InputError, ModelError
from carpe.files import atomic_output


@dataclass(frozen=True)
class Recipe:
    """How a float OSNet export is quantized. Its `name` is part of an int8 model's name (`int8_name`), so a
    change to the exported graph or to any setting here is a new recipe with a new name."""

    name: str
    reduce_range: bool  # 7-bit weights (onnxruntime's reduce_range), see V4
    # node-name prefixes left in float, besides every OSBlock's channel gates (see quantize_osnet)
    float_prefixes: tuple[str, ...] = ()


# What sessions recorded before 7-bit weights ran (extractor.int8_recipe "v3"): 8-bit weights, which saturate on
# x86-64 CPUs without VNNI (see V4). Kept so those sessions replay with the very model they name.
V3 = Recipe("osnet-int8-qdq-minmax-gates-float-v3", False, ("/conv2/conv2.0/",))
# The default. onnxruntime runs u8 (activations) x s8 (weights) convolutions on x86-64 with AVX2 or AVX-512 but
# without VNNI through vpmaddubsw, which adds two adjacent products into a saturating signed 16-bit sum. With 8-bit
# weights (|w| <= 127) a pair reaches 2 * 255 * 127 = 64,770 > 32,767 and saturates: the embeddings then depend
# on the instruction set (measured: cosine to the float model down to 0.77 on an AVX2 CPU, 1.0 where VNNI
# adds in 32 bits). With 7-bit weights (|w| <= 64) a pair is at most 2 * 255 * 64 = 32,640 < 2^15 = 32,768: no
# kernel can saturate, and every x86-64 and ARM kernel computes the same exact integer sums.
# 7-bit weights cost precision: the first convolution (conv1), the first OSBlock (conv2.0) and the third stage
# (conv3) stay in float, which gets it back and is faster on that CPU (benchmarks/int8_agreement.py, README "Speed").
V4 = Recipe(
    "osnet-int8-qdq-minmax-7bit-float-conv1-conv2.0-conv3-gates-v4",
    True,
    ("/conv1/", "/conv2/conv2.0/", "/conv3/"),
)
RECIPES: dict[str, Recipe] = {"v3": V3, "v4": V4}
DEFAULT_RECIPE = "v4"
# the largest |quantized weight| of a recipe's (symmetric, per-channel int8) weights, by reduce_range
WEIGHT_LIMIT = {False: 127, True: 64}


def recipe(name: str) -> Recipe:
    """The recipe of `extractor.int8_recipe`."""
    if name not in RECIPES:
        raise InputError(f"extractor.int8_recipe={name!r}: expected one of {', '.join(RECIPES)}")
    return RECIPES[name]


def worst_pair_sum(reduce_range: bool) -> int:
    """The largest |u8 activation x s8 weight| sum of two adjacent products that a recipe's weights allow: what
    the 16-bit intermediate of an AVX2 / AVX-512 (non-VNNI) int8 kernel must hold."""
    return 2 * 255 * WEIGHT_LIMIT[reduce_range]


CALIBRATION_BATCH = 16
MIN_CALIBRATION_CROPS = 32
CALIBRATION_CROPS = 64  # spread evenly over the sequences' crops; more (206) measured no better, and slower
DEFAULT_CALIBRATION = ("mot17-mini/train/MOT17-02-FRCNN", "mot17-mini/train/MOT17-04-FRCNN")  # in the data folder


class CalibrationError(InputError):
    """The calibration crops cannot be made or read."""


def export_onnx(model) -> bytes:
    """The eval-mode OSNet module (`carpe.perception.osnet.OSNet`) as ONNX bytes: input `input` N x 3 x 256 x 128
    (any N), output `features` N x 512, the module's `features()`."""
    import torch

    from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH

    class Features(torch.nn.Module):
        def __init__(self, inner) -> None:
            super().__init__()
            self.inner = inner

        def forward(self, x):
            return self.inner.features(x)

    if model.training:
        raise RuntimeError("export_onnx: the module is in train mode; call .eval() first")
    keep_denormals()  # folding BatchNorm into the convolutions is float maths: the same flags every time
    buffer = io.BytesIO()
    example = torch.zeros(2, 3, CROP_HEIGHT, CROP_WIDTH)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the TorchScript exporter's deprecation notice: it is the one that
        # needs no onnxscript and gives a plain, stable graph
        torch.onnx.export(
            Features(model).eval(),  # the exporter restores the wrapper's mode, and so its child's, afterwards
            (example,),
            buffer,
            input_names=["input"],
            output_names=["features"],
            dynamic_axes={"input": {0: "n"}, "features": {0: "n"}},
            opset_version=17,
            dynamo=False,
        )
    return buffer.getvalue()


def keep_denormals() -> None:
    """Denormal floats kept (not flushed to zero) on this thread. The torch extractor flushes them, and the
    flag is the calling thread's (MXCSR), so a process that built one would otherwise export, calibrate and
    run the int8 model with other float maths than one that did not: the exported bytes differ (measured)."""
    import torch

    torch.set_flush_denormal(False)


def quantize_osnet(float_onnx: bytes, crops: np.ndarray, how: Recipe = V4) -> bytes:
    """int8 ONNX bytes of a float OSNet export, its activation ranges measured on `crops` (N x 256 x 128 x 3
    BGR uint8), quantized as `how` says."""
    from carpe.perception.extractor import osnet_input

    if len(crops) < MIN_CALIBRATION_CROPS:
        raise CalibrationError(f"{len(crops)} calibration crops; at least {MIN_CALIBRATION_CROPS} are needed")
    batches = [
        {"input": osnet_input(list(crops[start : start + CALIBRATION_BATCH]))}
        for start in range(0, len(crops), CALIBRATION_BATCH)
    ]
    # Left in float (`Recipe.float_prefixes`, _float_nodes): the channel gates (pool, two 1x1 convs, sigmoid, product),
    # which rescale every channel of every stream, and the first OSBlock, at the highest resolution. Mean /
    # 1st-percentile / lowest cosine to the float model's embeddings of PETS gt crops (v3, on a VNNI CPU): all
    # int8 0.980 / 0.916 / 0.880; gates float 0.994 / 0.967 / 0.953; both 0.996 / 0.991 / 0.989. The first block
    # costs speed (6 crops: 23 -> 54 ms, torch 78 ms), and was chosen on the follow suite: with the gates alone
    # one PETS target (3+11) went 3.8 % of its frames to another person. v4 (7-bit weights) on an AVX2 CPU without
    # VNNI, every PETS / TUD track crop (benchmarks/int8_agreement.py): with v3's float nodes 0.9928 / 0.9875 and
    # 0.9915 / 0.9815 (mean / 1st percentile); conv3 too 0.9952 / 0.9919, 0.9944 / 0.9869; conv1 and conv3 too
    # (v4) 0.9957 / 0.9930, 0.9954 / 0.9921 (a third of PETS' crops), and no slower.
    return quantize_static_model(float_onnx, batches, how, lambda prepared: _float_nodes(prepared, how.float_prefixes))


def quantize_static_model(
    float_onnx: bytes, batches: list[dict[str, np.ndarray]], how: Recipe, keep_float=None
) -> bytes:
    """int8 ONNX bytes of any float ONNX model under a recipe: QDQ, per output channel, uint8 activations with
    MinMax ranges measured on `batches` (input name -> array), weights as `how` says; `keep_float(prepared_file)`
    names the nodes left in float."""
    try:
        from onnxruntime.quantization import CalibrationDataReader, QuantFormat, QuantType, quantize_static
        from onnxruntime.quantization.shape_inference import quant_pre_process
    except ImportError as error:  # onnxruntime's tools import the `onnx` package, a dependency of carpe
        raise EnvironmentProblem(f"int8 quantization needs onnxruntime's tools and `onnx`: {error}") from None

    class Batches(CalibrationDataReader):
        def __init__(self) -> None:
            self.batches: Iterator[dict[str, np.ndarray]] = iter(batches)

        def get_next(self) -> dict[str, np.ndarray] | None:
            return next(self.batches, None)

    keep_denormals()  # the calibration runs the float model on this thread
    with tempfile.TemporaryDirectory(prefix="carpe-quantize-") as folder:
        work = Path(folder)
        (work / "float.onnx").write_bytes(float_onnx)
        quant_pre_process(str(work / "float.onnx"), str(work / "prepared.onnx"))
        with _quiet_norm_scale_axis():
            quantize_static(
                str(work / "prepared.onnx"),
                str(work / "int8.onnx"),
                Batches(),
                quant_format=QuantFormat.QDQ,
                per_channel=True,
                activation_type=QuantType.QUInt8,
                weight_type=QuantType.QInt8,
                reduce_range=how.reduce_range,
                nodes_to_exclude=keep_float(work / "prepared.onnx") if keep_float is not None else [],
            )
        return (work / "int8.onnx").read_bytes()


# onnxruntime's QDQ quantizer asks for a normalization's scale per channel along axis 1, the channel axis of its
# N x C input. The scale of a BatchNormalization is 1-D (OSNet's fc.1, the BatchNorm1d after the last Linear: one
# value per feature), so it has no axis 1: onnxruntime logs "Axis 1 is out-of-range for weight '...fc.1.weight'
# with rank 1" on the root logger and quantizes that scale per tensor. Harmless: every int8 model of every recipe
# was quantized so, the start-up check measures it (checked_agreement), and asking for axis 0 instead would change
# the int8 bytes that recorded sessions name.
NORM_SCALE_AXIS = re.compile(r"Axis 1 is out-of-range for weight '[^']*' with rank 1$")


class _NormScaleAxisFilter(logging.Filter):
    def filter(self, record: logging.LogRecord) -> bool:
        return NORM_SCALE_AXIS.match(record.getMessage()) is None


@contextmanager
def _quiet_norm_scale_axis() -> Iterator[None]:
    """The root logger without that one message (every other message as before), for the duration of a call."""
    root, quiet = logging.getLogger(), _NormScaleAxisFilter()
    root.addFilter(quiet)
    try:
        yield
    finally:
        root.removeFilter(quiet)


@dataclass(frozen=True, eq=False)
class Calibration:
    """The crops that calibrate a quantization (N x 256 x 128 x 3 BGR uint8) and their digest."""

    crops: np.ndarray
    digest: str


def data_dir() -> Path:
    """The data folder: CARPE_DATA, else a `shared/data` beside the project (as models.search_dirs looks)."""
    if os.environ.get("CARPE_DATA"):
        return Path(os.environ["CARPE_DATA"])
    return Path(__file__).resolve().parents[2].parent / "shared" / "data"


def calibration_crops(spec: str) -> Calibration:
    """The calibration set of `extractor.calibration` (MOT17 sequence folders, comma-separated; "" = the
    default set in the data folder), from the cache once it has been cut: a machine needs the sequences once."""
    folders = [Path(part.strip()) for part in spec.split(",") if part.strip()]
    if not folders:
        folders = [data_dir() / name for name in DEFAULT_CALIBRATION]
        key = "default-" + "-".join(Path(name).name for name in DEFAULT_CALIBRATION)
    else:
        key = hashlib.sha256("\n".join(str(f.resolve()) for f in folders).encode()).hexdigest()[:16]
    cached = models.cache_dir() / "calibration" / f"{key}-{CALIBRATION_CROPS}.npy"
    if cached.is_file():
        try:
            crops = np.load(cached, allow_pickle=False)
        except (OSError, ValueError) as error:
            raise CalibrationError(f"{cached}: unreadable calibration cache ({error}); delete it") from None
    else:
        missing = [str(f) for f in folders if not (f / "gt" / "gt.txt").is_file()]
        if missing:
            raise CalibrationError(
                f"extractor.backend=int8 calibrates on MOT17 sequences, and {', '.join(missing)} is not one "
                "(gt/gt.txt + img1/): set extractor.calibration=DIR[,DIR] or CARPE_DATA, or use extractor.backend=torch"
            )
        every = mot17_calibration_crops(folders)
        crops = every[np.linspace(0, len(every) - 1, min(CALIBRATION_CROPS, len(every))).round().astype(int)]
        cached.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(cached, overwrite=True) as part, open(part, "wb") as handle:
            np.save(handle, crops, allow_pickle=False)
    from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH

    if crops.ndim != 4 or crops.shape[1:] != (CROP_HEIGHT, CROP_WIDTH, 3) or crops.dtype != np.uint8:
        raise CalibrationError(f"{cached}: calibration crops of shape {crops.shape} {crops.dtype}; delete it")
    return Calibration(crops, crops_digest(crops))


def int8_name(source_hash: str, calibration: Calibration, how: Recipe = V4) -> str:
    """What names an int8 model (its embeddings' `weights_hash`): the float weights, the recipe, the calibration
    crops and the onnxruntime that quantized and runs it."""
    import onnxruntime

    text = f"{how.name}\n{source_hash}\n{calibration.digest}\nonnxruntime {onnxruntime.__version__}"
    return hashlib.sha256(text.encode()).hexdigest()


def cached_int8(weights: Path | bytes, source_hash: str, calibration: Calibration, how: Recipe = V4) -> bytes:
    """The int8 model of OSNet x0.25 weights (a file, or a checkpoint's bytes: an adaptation swap), quantized
    once per machine and kept in the model cache under its name (`int8_name`)."""
    name = int8_name(source_hash, calibration, how)
    cached = models.cache_dir() / "int8" / f"osnet_x0_25-{name[:16]}.onnx"
    if cached.is_file():
        return cached.read_bytes()
    from carpe.perception.osnet import load_osnet_x0_25

    if isinstance(weights, Path):
        print(f"carpe: quantizing {weights.name} to int8 (once; kept in {cached.parent})", file=sys.stderr)
    int8 = quantize_osnet(export_onnx(load_osnet_x0_25(weights).eval()), calibration.crops, how)
    cached.parent.mkdir(parents=True, exist_ok=True)
    with atomic_output(cached, overwrite=True) as part:  # two processes may race here: same bytes either way
        Path(part).write_bytes(int8)
    return int8


# The start-up check's floors: the int8 model's embeddings of the calibration crops against the float module's
# (cosine). Measured on an AVX2 CPU without VNNI (`carpe models verify`): v4 mean 0.9942, lowest 0.9886; v3
# (8-bit weights, which saturate there) 0.9751, lowest 0.8324. v3 on a VNNI CPU measured 0.996 / 0.989 on PETS.
CHECK_MEAN_FLOOR = 0.99
CHECK_LOWEST_FLOOR = 0.97


class Int8Degraded(ModelError):
    """The int8 model computes degraded embeddings on this machine's CPU (the start-up check)."""


@dataclass(frozen=True)
class Agreement:
    """How close an int8 model's embeddings are to its float module's on the calibration crops, on one CPU."""

    model: str  # the int8 model's name (int8_name)
    recipe: str
    cpu: str  # CpuFeatures.describe() of the machine that measured it
    crops: int
    mean: float  # cosine, int8 vs float
    lowest: float

    @property
    def ok(self) -> bool:
        return self.mean >= CHECK_MEAN_FLOOR and self.lowest >= CHECK_LOWEST_FLOOR

    def describe(self) -> str:
        return (
            f"int8 vs float cosine on {self.crops} calibration crops: mean {self.mean:.4f}, lowest {self.lowest:.4f} "
            f"(floors {CHECK_MEAN_FLOOR}, {CHECK_LOWEST_FLOOR}) on {self.cpu}"
        )

    def refusal(self, how: Recipe) -> str:
        """Why the model (quantized with `how`) is refused, and what to do."""
        if how.reduce_range:
            cause = (
                "its weights cannot saturate any kernel, so the cached model file is probably damaged: delete "
                f"{models.cache_dir() / 'int8'} and it is quantized again"
            )
        else:
            cause = (
                "with 8-bit weights, int8 kernels of x86-64 CPUs with AVX2 or AVX-512 but without VNNI saturate their "
                f"16-bit pair sums: use extractor.int8_recipe={DEFAULT_RECIPE}"
            )
        return (
            f"the int8 extractor (recipe {self.recipe}) computes degraded embeddings on this machine: "
            f"{self.describe()}; {cause}, or run the float module with --set extractor.backend=torch"
        )


def agreement(int8_model: bytes, weights: Path | bytes, calibration: Calibration, name: str, how: Recipe) -> Agreement:
    """Embed the calibration crops through the int8 model and through the float module of `weights`, and compare."""
    import torch

    from carpe.cpu import cpu_features
    from carpe.perception.extractor import osnet_input
    from carpe.perception.onnx import cpu_session
    from carpe.perception.osnet import load_osnet_x0_25

    session = cpu_session(int8_model, 1)
    module = load_osnet_x0_25(weights).eval()
    keep_denormals()
    quantized, floats = [], []
    for start in range(0, len(calibration.crops), CALIBRATION_BATCH):
        batch = osnet_input(list(calibration.crops[start : start + CALIBRATION_BATCH]))
        quantized.append(session.run(None, {"input": batch})[0])
        with torch.inference_mode():
            floats.append(module.features(torch.from_numpy(batch)).numpy())
    a, b = np.concatenate(quantized).astype(np.float64), np.concatenate(floats).astype(np.float64)
    cosine = (a * b).sum(1) / np.maximum(np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1), 1e-12)
    return Agreement(name, how.name, cpu_features().describe(), len(cosine), float(cosine.mean()), float(cosine.min()))


def checked_agreement(
    int8_model: bytes, weights: Path | bytes, calibration: Calibration, name: str, how: Recipe
) -> Agreement:
    """The start-up check of an int8 model on this machine, measured once per (model, CPU) and kept beside the
    cached model; a model that fails it raises Int8Degraded naming the CPU's features."""
    import json

    from carpe.cpu import cpu_features

    cpu_key = hashlib.sha256(repr(cpu_features().kernel_key()).encode()).hexdigest()[:12]
    record = models.cache_dir() / "int8" / f"osnet_x0_25-{name[:16]}.check-{cpu_key}.json"
    result = None
    if record.is_file():
        try:
            result = Agreement(**json.loads(record.read_text()))
        except (OSError, ValueError, TypeError):
            result = None  # unreadable: measure again
    if result is None:
        result = agreement(int8_model, weights, calibration, name, how)
        record.parent.mkdir(parents=True, exist_ok=True)
        with atomic_output(record, overwrite=True) as part:
            Path(part).write_text(json.dumps(dataclasses.asdict(result), indent=1))
    if not result.ok:
        raise Int8Degraded(result.refusal(how))
    return result


def _float_nodes(model_file: Path, prefixes: tuple[str, ...]) -> list[str]:
    """The nodes left in float: the OSBlocks' channel gates (`ChannelGate`, named `.../gate...` by the exporter)
    and those under a recipe's `prefixes`."""
    import onnx

    names = [
        node.name
        for node in onnx.load(str(model_file)).graph.node
        if "/gate" in node.name or node.name.startswith(prefixes)
    ]
    if not names:
        raise RuntimeError(f"{model_file}: no channel-gate nodes; the exported graph is not the expected OSNet")
    return names


def crops_digest(crops: np.ndarray) -> str:
    """sha256 of a calibration set (its shape and pixels): part of a cached model's name."""
    digest = hashlib.sha256(repr((crops.shape, str(crops.dtype))).encode())
    digest.update(np.ascontiguousarray(crops).tobytes())
    return digest.hexdigest()


def mot17_calibration_crops(
    sequences: Iterable[Path], min_height: float = 100.0, min_visibility: float = 0.6
) -> np.ndarray:
    """Person crops of MOT17 sequences' ground truth (class 1, considered, visible >= min_visibility, at least
    min_height pixels tall) in every frame whose image is present, in (sequence, frame, id) order: N x 256 x 128
    x 3 BGR uint8, the extractor's crops."""
    import cv2

    from carpe.perception.extractor import CROP_HEIGHT, CROP_WIDTH, crop_box

    out: list[np.ndarray] = []
    for sequence in sequences:
        gt_file = Path(sequence) / "gt" / "gt.txt"
        if not gt_file.is_file():
            raise CalibrationError(f"{sequence}: no gt/gt.txt (expected a MOT17 sequence folder)")
        try:
            rows = np.loadtxt(gt_file, delimiter=",", ndmin=2)
        except ValueError as error:
            raise CalibrationError(f"{gt_file}: not a MOT17 ground-truth file ({error})") from None
        if rows.shape[1] < 9:
            raise CalibrationError(f"{gt_file}: {rows.shape[1]} columns, a MOT17 gt file has 9")
        keep = (rows[:, 6] == 1) & (rows[:, 7] == 1) & (rows[:, 8] >= min_visibility) & (rows[:, 5] >= min_height)
        rows = rows[keep]
        for frame in sorted({int(f) for f in rows[:, 0]}):
            image_file = Path(sequence) / "img1" / f"{frame:06d}.jpg"
            if not image_file.is_file():
                continue  # the gt covers the full sequence; a mini copy holds its first frames
            image = cv2.imread(str(image_file), cv2.IMREAD_COLOR)
            if image is None:
                raise CalibrationError(f"{image_file}: not a readable image")
            height, width = image.shape[:2]
            for row in sorted(rows[rows[:, 0] == frame].tolist(), key=lambda r: r[1]):
                x, y, w, h = row[2:6]
                x1, y1, x2, y2 = crop_box(np.array([x, y, x + w, y + h]), width, height)
                out.append(cv2.resize(image[y1:y2, x1:x2], (CROP_WIDTH, CROP_HEIGHT), interpolation=cv2.INTER_LINEAR))
    if not out:
        raise CalibrationError("no calibration crops: the sequences hold no visible, tall enough gt person")
    return np.stack(out)
