"""Re-ID extractors: OSNet module vs torchreid checkpoints, torch vs ONNX, re-ID quality on PETS, robustness."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
import torch
from scipy.stats import rankdata

from carpe import models
from carpe.boxes import box_iou
from carpe.config import ExtractorConfig
from carpe.errors import ModelError
from carpe.perception import quantize
from carpe.perception.extractor import (
    OnnxReidExtractor,
    QuantizedReidExtractor,
    TorchReidExtractor,
    build_extractor,
    crop_box,
    crops_of,
    osnet_input,
)
from carpe.perception.osnet import OSBlock, OSNet, load_osnet_x0_25, osnet_x0_25
from carpe.types import Frame, Tracks
from tests.conftest import PETS_DIR, PETS_GT, PETS_VIDEO

PETS_FRAMES = tuple(range(0, 795, 50))  # 16 frames spread over the whole sequence
# PETS gt gives a person who leaves and re-enters a new id; these are the same people (shared/data/README).
SAME_PERSON = {11: 3, 12: 4, 10: 6, 19: 1, 13: 2, 9: 5, 14: 8, 18: 8}

# ROC-AUC of "same person is closer" over all pairs of unoccluded gt crops of PETS_FRAMES (75 crops,
# 11 people). Measured: MSMT17 .pth 0.965, MSMT17 .onnx 0.980, Intel retail-0288 0.870. With occluded
# crops kept (lamp post, crossings) the .pth drops to 0.91-0.96 depending on the frames.
AUC_FLOORS = {"osnet_x0_25_msmt17": 0.93, "osnet_x0_25_msmt17_onnx": 0.95, "person-reidentification-retail-0288": 0.83}


def require(name: str) -> Path:
    try:
        return models.resolve(name)
    except models.ModelError as error:
        pytest.skip(f"model {name!r} not available: {error}")


@pytest.fixture(scope="module")
def pets() -> dict[int, tuple[np.ndarray, np.ndarray]]:
    """PETS_FRAMES: 0-based index -> (BGR image, gt rows of that frame)."""
    video, gt_file = PETS_VIDEO, PETS_GT
    if not (video.is_file() and gt_file.is_file()):
        pytest.skip(f"PETS 2009 S2L1 not found under {PETS_DIR} (set CARPE_DATA to the shared data folder)")
    gt = np.loadtxt(gt_file, delimiter=",")
    capture = cv2.VideoCapture(str(video))
    out: dict[int, tuple[np.ndarray, np.ndarray]] = {}
    for index in range(max(PETS_FRAMES) + 1):
        ok, image = capture.read()
        assert ok, f"could not read frame {index} of {video}"
        if index in PETS_FRAMES:
            out[index] = (image, gt[gt[:, 0] == index + 1])
    capture.release()
    return out


def gt_tracks(index: int, rows: np.ndarray, width: int = 768, height: int = 576, clean: bool = False) -> Tracks:
    """Tracks from MOT gt rows; `clean` keeps only boxes inside the image that overlap no other gt box."""
    boxes = rows[:, 2:6].copy()
    boxes[:, 2:] += boxes[:, :2]
    keep = np.ones(len(rows), bool)
    if clean:
        for i, box in enumerate(boxes):
            others = np.delete(boxes, i, axis=0)
            inside = box[0] >= 0 and box[1] >= 0 and box[2] <= width and box[3] <= height
            keep[i] = inside and (len(others) == 0 or box_iou(box, others).max() == 0)
    return Tracks(index, rows[keep, 1].astype(np.int64), boxes[keep], np.ones(int(keep.sum())))


@pytest.fixture(scope="module")
def frame_and_tracks(pets: dict[int, tuple[np.ndarray, np.ndarray]]) -> tuple[Frame, Tracks]:
    """A frame with 7 people (frame 150)."""
    image, rows = pets[150]
    tracks = gt_tracks(150, rows)
    assert len(tracks) == 7
    return Frame(150, 0, image), tracks


@pytest.fixture(scope="module")
def torch_extractor() -> TorchReidExtractor:
    require("osnet_x0_25_msmt17")
    return TorchReidExtractor(ExtractorConfig(batch_size=16, threads=2))


@pytest.fixture(scope="module")
def onnx_extractor() -> OnnxReidExtractor:
    return OnnxReidExtractor(ExtractorConfig(model="osnet_x0_25_msmt17_onnx"), require("osnet_x0_25_msmt17_onnx"))


# --- the OSNet module against torchreid checkpoints -------------------------------------------------


@pytest.mark.parametrize(("name", "classes"), [("osnet_x0_25_msmt17", 1041), ("osnet_x0_25_market1501", 751)])
def test_osnet_loads_torchreid_checkpoints_strictly(name: str, classes: int) -> None:
    path = require(name)
    state = torch.load(path, map_location="cpu", weights_only=True)
    model = load_osnet_x0_25(path)
    assert list(model.state_dict()) == list(state)  # same keys, same order: torchreid's module tree
    assert model.classifier.out_features == classes and not model.training
    x = torch.zeros(2, 3, 64, 32)  # small: only shapes matter here
    with torch.inference_mode():
        assert model(x).shape == (2, 512)  # eval: the fc feature, as torchreid
        assert model.train()(x).shape == (2, classes)  # train: identity logits
    assert sum(p.numel() for n, p in model.named_parameters() if not n.startswith("classifier")) == 201864


def test_osnet_loads_wrapped_and_features_only_checkpoints(tmp_path: Path) -> None:
    path = require("osnet_x0_25_market1501")
    state = torch.load(path, map_location="cpu", weights_only=True)
    reference = load_osnet_x0_25(path)
    x = torch.rand(1, 3, 128, 64, generator=torch.Generator().manual_seed(0))
    wrapped = tmp_path / "wrapped.pth"
    torch.save({"state_dict": {f"module.{k}": v for k, v in state.items()}, "epoch": 150}, wrapped)
    features_only = tmp_path / "features.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("classifier.")}, features_only)
    with torch.inference_mode():
        for other in (wrapped, features_only):
            assert torch.equal(load_osnet_x0_25(other)(x), reference(x))
    broken = tmp_path / "broken.pth"
    torch.save({k: v for k, v in state.items() if not k.startswith("conv5.")}, broken)
    with pytest.raises(RuntimeError, match="conv5"):
        load_osnet_x0_25(broken)


# --- torch vs ONNX ------------------------------------------------------------------------------------


def _onnx_weights(path: Path) -> tuple[list[tuple[str, ...]], dict[str, np.ndarray]]:
    """Conv nodes (inputs) in graph order and float initializers of an ONNX file, read from the protobuf
    wire format directly (the `onnx` package is not a dependency)."""

    def fields(data: bytes) -> list[tuple[int, int | bytes]]:
        out, i = [], 0
        while i < len(data):
            key, i = varint(data, i)
            number, kind = key >> 3, key & 7
            if kind == 0:
                value, i = varint(data, i)
            elif kind == 2:
                size, i = varint(data, i)
                value, i = data[i : i + size], i + size
            else:  # fixed32 / fixed64
                size = 4 if kind == 5 else 8
                value, i = data[i : i + size], i + size
            out.append((number, value))
        return out

    def varint(data: bytes, i: int) -> tuple[int, int]:
        value = shift = 0
        while True:
            byte = data[i]
            i += 1
            value |= (byte & 0x7F) << shift
            shift += 7
            if byte < 0x80:
                return value, i

    graph = next(v for f, v in fields(path.read_bytes()) if f == 7)  # ModelProto.graph
    convs, tensors = [], {}
    for number, value in fields(graph):
        if number == 1:  # NodeProto: 1 input, 4 op_type
            node = fields(value)
            if any(f == 4 and v == b"Conv" for f, v in node):
                convs.append(tuple(v.decode() for f, v in node if f == 1))
        elif number == 5:  # TensorProto: 1 dims, 2 data_type (1 = float), 8 name, 9 raw_data
            tensor = fields(value)
            if (2, 1) in tensor:
                dims = [v for f, v in tensor if f == 1]
                name = next(v for f, v in tensor if f == 8).decode()
                raw = next(v for f, v in tensor if f == 9)
                tensors[name] = np.frombuffer(raw, np.float32).reshape(dims).copy()
    return convs, tensors


def osnet_from_onnx(path: Path) -> OSNet:
    """OSNet x0.25 carrying the weights of a BN-folded torchreid ONNX export.

    The exporter folded every Conv+BatchNorm pair into one Conv with bias, under generated names, in
    forward order; the others (LightConv 1x1, gates, fc) keep torchreid's names. Each folded Conv is
    put back with an identity BatchNorm (var = 1 - eps, so (x - 0) / sqrt(var + eps) = x).
    """
    convs, tensors = _onnx_weights(path)
    model = osnet_x0_25(1041).eval()
    state = model.state_dict()
    folded_modules = ["conv1"]
    for stage in ("conv2", "conv3", "conv4"):
        for i, block in enumerate(getattr(model, stage)):
            prefix = f"{stage}.{i}"
            if not isinstance(block, OSBlock):
                folded_modules.append(f"{prefix}.0")  # transition Conv1x1
                continue
            streams = [f"{prefix}.conv2a"] + [
                f"{prefix}.conv2{s}.{j}" for s, n in (("b", 2), ("c", 3), ("d", 4)) for j in range(n)
            ]
            folded_modules += [f"{prefix}.conv1", *streams, f"{prefix}.conv3"]
            folded_modules += [f"{prefix}.downsample"] if block.downsample is not None else []
    folded_modules.append("conv5")
    folded = [inputs for inputs in convs if inputs[1] not in state]
    assert len(folded) == len(folded_modules)
    new = {k: torch.from_numpy(tensors[k]) if k in tensors else v.clone() for k, v in state.items()}
    for module, (_, weight, bias) in zip(folded_modules, folded, strict=True):
        parts = module.split(".")  # LightConv3x3 keeps its depthwise conv as `conv2`, the others as `conv`
        stream = parts[-1] == "conv2a" or (len(parts) > 1 and parts[-2] in ("conv2b", "conv2c", "conv2d"))
        conv = "conv2" if stream else "conv"
        assert new[f"{module}.{conv}.weight"].shape == tensors[weight].shape, module
        new[f"{module}.{conv}.weight"] = torch.from_numpy(tensors[weight])
        channels = tensors[weight].shape[0]
        new[f"{module}.bn.weight"], new[f"{module}.bn.bias"] = torch.ones(channels), torch.from_numpy(tensors[bias])
        new[f"{module}.bn.running_mean"] = torch.zeros(channels)
        new[f"{module}.bn.running_var"] = torch.full((channels,), 1 - model.conv1.bn.eps)
    model.load_state_dict(new, strict=True)
    return model


def _cosines(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return np.sum(a * b, axis=1) / (np.linalg.norm(a, axis=1) * np.linalg.norm(b, axis=1))


def test_torch_and_onnx_backends_agree_on_the_same_weights(
    onnx_extractor: OnnxReidExtractor, frame_and_tracks: tuple[Frame, Tracks]
) -> None:
    """The torch module and pipeline reproduce the ONNX graph when given the ONNX file's weights."""
    frame, tracks = frame_and_tracks
    mirror = TorchReidExtractor(ExtractorConfig(threads=2))
    mirror.model = osnet_from_onnx(onnx_extractor.model_path)
    torch_vectors = mirror.extract(frame, tracks).vectors
    onnx_vectors = onnx_extractor.extract(frame, tracks).vectors
    assert np.all(_cosines(torch_vectors, onnx_vectors) > 0.99)
    np.testing.assert_allclose(torch_vectors, onnx_vectors, atol=1e-4)  # measured max difference ~3e-6


@pytest.mark.xfail(
    strict=True,
    reason="the shared osnet_x0_25_msmt17.onnx holds other weights than osnet_x0_25_msmt17.pth (conv weights "
    "differ by up to 2.2; embedding cosine ~0.5): it is not an export of that checkpoint. Remove this marker "
    "when the registry gets a true export.",
)
def test_registry_onnx_is_an_export_of_the_pth(
    torch_extractor: TorchReidExtractor, onnx_extractor: OnnxReidExtractor, frame_and_tracks: tuple[Frame, Tracks]
) -> None:
    frame, tracks = frame_and_tracks
    cosines = _cosines(torch_extractor.extract(frame, tracks).vectors, onnx_extractor.extract(frame, tracks).vectors)
    assert np.all(cosines > 0.99)


# --- re-ID quality on PETS ------------------------------------------------------------------------


def roc_auc(scores: np.ndarray, positive: np.ndarray) -> float:
    """P(score of a positive > score of a negative), ties counting one half (Mann-Whitney U / n+ n-)."""
    ranks = rankdata(scores)
    n_pos, n_neg = int(positive.sum()), int((~positive).sum())
    return float((ranks[positive].sum() - n_pos * (n_pos + 1) / 2) / (n_pos * n_neg))


@pytest.mark.parametrize("name", sorted(AUC_FLOORS))
def test_same_person_is_closer_on_pets(name: str, pets: dict[int, tuple[np.ndarray, np.ndarray]]) -> None:
    require(name)
    extractor = build_extractor(ExtractorConfig(model=name))
    vectors, people = [], []
    for index, (image, rows) in pets.items():
        embeddings = extractor.extract(Frame(index, 0, image), gt_tracks(index, rows, clean=True))
        vectors.append(embeddings.vectors)
        people += [SAME_PERSON.get(int(i), int(i)) for i in embeddings.ids]
    v, person = np.concatenate(vectors), np.array(people)
    assert len(person) == 75 and len(set(people)) == 11
    pairs = np.triu_indices(len(person), 1)
    similarity = (v @ v.T)[pairs]
    auc = roc_auc(similarity, (person[:, None] == person[None, :])[pairs])
    assert auc >= AUC_FLOORS[name], f"{name}: ROC-AUC {auc:.4f}"


# --- robustness and determinism ---------------------------------------------------------------------


def test_crop_box_clips_and_keeps_a_minimum_size() -> None:
    assert crop_box(np.array([10.2, 20.7, 30.5, 40.0]), 100, 50) == (10, 20, 31, 40)
    assert crop_box(np.array([-20, -5, 10, 60]), 100, 50) == (0, 0, 10, 50)
    assert crop_box(np.array([5, 5, 5.5, 5.5]), 100, 50) == (4, 4, 6, 6)
    assert crop_box(np.array([150, 70, 200, 90]), 100, 50) == (98, 48, 100, 50)  # wholly outside
    assert crop_box(np.array([-9, -9, -1, -1]), 100, 50) == (0, 0, 2, 2)
    assert crop_box(np.array([30, 30, 20, 20]), 100, 50) == (24, 24, 26, 26)  # inverted


@pytest.mark.parametrize(
    "name", ["osnet_x0_25_msmt17", "osnet_x0_25_msmt17_onnx", "person-reidentification-retail-0288"]
)
def test_border_and_tiny_boxes_do_not_crash(name: str, frame_and_tracks: tuple[Frame, Tracks]) -> None:
    require(name)
    extractor = build_extractor(ExtractorConfig(model=name))
    frame = frame_and_tracks[0]
    boxes = [
        [-50, -50, 10, 10],  # over the top-left corner
        [760, 570, 900, 700],  # over the bottom-right corner
        [1000, 1000, 1100, 1100],  # wholly outside
        [100, 100, 101, 101],  # 1 pixel
        [300, 300, 300, 300],  # zero area
        [50, 50, 40, 40],  # inverted
        [0, 0, 768, 576],  # the whole frame
    ]
    tracks = Tracks(frame.index, np.arange(1, 8), boxes, np.ones(7))
    embeddings = extractor.extract(frame, tracks)
    assert embeddings.vectors.shape == (7, extractor.dim) and embeddings.ids.tolist() == list(range(1, 8))
    np.testing.assert_allclose(np.linalg.norm(embeddings.vectors, axis=1), 1, atol=1e-5)
    if isinstance(extractor, QuantizedReidExtractor):  # the int8 model is named after its float weights
        calibration = quantize.calibration_crops(extractor.config.calibration)
        assert embeddings.weights_hash == quantize.int8_name(models.entry(name).sha256, calibration)
    else:
        assert embeddings.weights_hash == models.entry(name).sha256
    empty = extractor.extract(frame, Tracks(frame.index, [], np.zeros((0, 4)), []))
    assert empty.vectors.shape == (0, extractor.dim) and len(empty) == 0


def test_rows_follow_track_ids(torch_extractor: TorchReidExtractor, frame_and_tracks: tuple[Frame, Tracks]) -> None:
    frame, tracks = frame_and_tracks
    reversed_ids = Tracks(frame.index, tracks.ids[::-1], tracks.boxes[::-1], tracks.scores)  # Tracks sorts by id
    every = torch_extractor.extract(frame, tracks).vectors
    np.testing.assert_array_equal(torch_extractor.extract(frame, reversed_ids).vectors, every)
    one = Tracks(frame.index, tracks.ids[3:4], tracks.boxes[3:4], tracks.scores[3:4])
    np.testing.assert_allclose(torch_extractor.extract(frame, one).vectors[0], every[3], atol=1e-5)


def test_batching_matches_one_by_one(frame_and_tracks: tuple[Frame, Tracks]) -> None:
    require("osnet_x0_25_msmt17")
    frame, tracks = frame_and_tracks
    batched = TorchReidExtractor(ExtractorConfig(batch_size=7)).extract(frame, tracks).vectors
    single = TorchReidExtractor(ExtractorConfig(batch_size=1)).extract(frame, tracks).vectors
    uneven = TorchReidExtractor(ExtractorConfig(batch_size=3)).extract(frame, tracks).vectors
    np.testing.assert_allclose(batched, single, atol=1e-5, rtol=0)
    np.testing.assert_allclose(uneven, single, atol=1e-5, rtol=0)


@pytest.mark.parametrize("name", ["osnet_x0_25_msmt17", "osnet_x0_25_msmt17_onnx"])
def test_two_runs_are_bitwise_identical(name: str, frame_and_tracks: tuple[Frame, Tracks]) -> None:
    require(name)
    frame, tracks = frame_and_tracks
    first = build_extractor(ExtractorConfig(model=name)).extract(frame, tracks)
    second_extractor = build_extractor(ExtractorConfig(model=name))
    for second in (second_extractor.extract(frame, tracks), second_extractor.extract(frame, tracks)):
        assert first.vectors.tobytes() == second.vectors.tobytes()


def test_non_finite_embedding_raises(frame_and_tracks: tuple[Frame, Tracks]) -> None:
    require("osnet_x0_25_msmt17")
    frame, tracks = frame_and_tracks
    extractor = TorchReidExtractor(ExtractorConfig())
    with torch.no_grad():
        extractor.model.fc[0].bias[5] = float("nan")
    with pytest.raises(ModelError, match=rf"frame 150: the embedding of track {int(tracks.ids[0])} is not finite"):
        extractor.extract(frame, tracks)
    bad_box = Tracks(frame.index, [4], [[np.nan, 0, 10, 10]], [1.0])
    with pytest.raises(ValueError, match="frame 150: track 4 has a non-finite box"):
        TorchReidExtractor(ExtractorConfig()).extract(frame, bad_box)


def test_train_mode_is_refused(frame_and_tracks: tuple[Frame, Tracks]) -> None:
    require("osnet_x0_25_msmt17")
    extractor = TorchReidExtractor(ExtractorConfig())
    extractor.model.train()
    with pytest.raises(RuntimeError, match="train mode"):
        extractor.extract(*frame_and_tracks)


def test_preprocessing_is_torchreid_and_omz(frame_and_tracks: tuple[Frame, Tracks]) -> None:
    frame, tracks = frame_and_tracks
    crops = crops_of(frame, tracks)
    assert crops[0].shape == (256, 128, 3) and crops[0].dtype == np.uint8
    blob = osnet_input(crops[:1])
    rgb = crops[0][..., ::-1].astype(np.float64) / 255
    expected = (rgb - [0.485, 0.456, 0.406]) / [0.229, 0.224, 0.225]
    np.testing.assert_allclose(blob[0], expected.transpose(2, 0, 1), atol=1e-5)
    omz = OnnxReidExtractor(ExtractorConfig(), require("person-reidentification-retail-0288"))
    assert (omz.layout, omz.batch, omz.dim) == ("nhwc", 1, 256)


def test_build_extractor_maps_registry_names() -> None:
    require("osnet_x0_25_msmt17")
    onnx_path = require("osnet_x0_25_msmt17_onnx")
    assert isinstance(build_extractor(ExtractorConfig()), QuantizedReidExtractor)
    assert isinstance(build_extractor(ExtractorConfig(backend="torch")), TorchReidExtractor)
    mapped = build_extractor(ExtractorConfig(backend="onnx"))
    assert isinstance(mapped, OnnxReidExtractor) and mapped.model_path == onnx_path and mapped.dim == 512
    assert mapped.weights_hash == models.entry("osnet_x0_25_msmt17_onnx").sha256
    assert isinstance(build_extractor(ExtractorConfig(model="osnet_x0_25_msmt17_onnx")), OnnxReidExtractor)
    with pytest.raises(models.ModelError, match="no ONNX version"):
        build_extractor(ExtractorConfig(model="osnet_x0_25_market1501", backend="onnx"))
    with pytest.raises(ValueError, match="backend"):
        build_extractor(ExtractorConfig(backend="tensorrt"))
    with pytest.raises(models.ModelError, match="unknown model"):
        build_extractor(ExtractorConfig(model="resnet50"))
