"""The int8 extractor (carpe.perception.quantize): the real OSNet weights, quantized with real MOT17 crops."""

from __future__ import annotations

import numpy as np
import pytest

from carpe import models
from carpe.config import ExtractorConfig
from carpe.cpu import cpu_features
from carpe.errors import CarpeError
from carpe.perception import quantize
from carpe.perception.extractor import QuantizedReidExtractor, build_extractor, crops_of
from carpe.perception.osnet import load_osnet_x0_25
from carpe.sources import open_source
from carpe.types import Tracks
from tests.conftest import PETS_GT, PETS_VIDEO, needs_pets

CALIBRATION = quantize.data_dir() / "mot17-mini"
needs_calibration = pytest.mark.skipif(
    not CALIBRATION.is_dir() or models.find("osnet_x0_25_msmt17") is None,
    reason=f"MOT17 calibration sequences ({CALIBRATION}) or the OSNet weights not found",
)


@pytest.fixture(scope="module")
def int8() -> QuantizedReidExtractor:
    return build_extractor(ExtractorConfig())  # the default backend


@pytest.fixture(scope="module")
def pets_frame_and_tracks():
    """PETS frame 100 and its gt people as tracks."""
    rows = np.loadtxt(PETS_GT, delimiter=",", ndmin=2)
    here = rows[rows[:, 0] == 101]
    frame = next(f for f in open_source(str(PETS_VIDEO)) if f.index == 100)
    boxes = np.column_stack([here[:, 2], here[:, 3], here[:, 2] + here[:, 4], here[:, 3] + here[:, 5]])
    return frame, Tracks(100, here[:, 1].astype(np.int64), boxes, np.ones(len(here)))


@needs_calibration
def test_the_calibration_crops_are_mot17_people_cut_as_the_extractor_cuts() -> None:
    calibration = quantize.calibration_crops("")
    assert calibration.crops.shape == (quantize.CALIBRATION_CROPS, 256, 128, 3)
    assert calibration.crops.dtype == np.uint8 and calibration.crops.std() > 20  # real images, not blank
    again = quantize.calibration_crops("")  # from the cache now
    assert again.digest == calibration.digest == quantize.crops_digest(again.crops)


@needs_calibration
def test_quantizing_again_gives_the_cached_model_byte_for_byte(int8) -> None:
    calibration = quantize.calibration_crops("")
    name = quantize.int8_name(models.entry("osnet_x0_25_msmt17").sha256, calibration)
    assert int8.weights_hash == name
    cached = (models.cache_dir() / "int8" / f"osnet_x0_25-{name[:16]}.onnx").read_bytes()
    model = load_osnet_x0_25(models.resolve("osnet_x0_25_msmt17"))
    assert quantize.quantize_osnet(quantize.export_onnx(model), calibration.crops) == cached


@needs_calibration
@needs_pets
def test_int8_embeddings_are_the_float_models_and_do_not_depend_on_the_batch(int8, pets_frame_and_tracks) -> None:
    frame, tracks = pets_frame_and_tracks
    torch_extractor = build_extractor(ExtractorConfig(backend="torch"))
    fast, exact = int8.extract(frame, tracks), torch_extractor.extract(frame, tracks)
    cosine = np.sum(fast.vectors * exact.vectors, axis=1)
    # measured here, on this CPU: the default recipe cannot saturate, so the bar holds on every CPU (over every PETS
    # and TUD track crop: benchmarks/int8_agreement.py)
    print(
        f"int8 ({int8.recipe.name}) vs float cosine of six PETS crops on {cpu_features().describe()}: {cosine.round(4)}"
    )
    assert cosine.mean() > 0.99 and cosine.min() > 0.98, cosine
    # a crop's embedding is the same alone or beside others: embedding fewer tracks changes nobody's
    crops = crops_of(frame, tracks)
    alone = np.concatenate([int8._embed([crop]) for crop in crops])
    assert np.array_equal(alone, int8._embed(crops))


@needs_calibration
@needs_pets
def test_a_weight_swap_is_quantized_with_the_same_crops(pets_frame_and_tracks) -> None:
    frame, tracks = pets_frame_and_tracks
    extractor = build_extractor(ExtractorConfig())
    before = extractor.extract(frame, tracks)
    market = models.resolve("osnet_x0_25_market1501")  # other weights of the same architecture, as adapted ones
    checkpoint = market.read_bytes()
    extractor.swap_weights(checkpoint, models.sha256_of(market))
    after = extractor.extract(frame, tracks)
    calibration = quantize.calibration_crops("")
    assert after.weights_hash == quantize.int8_name(models.sha256_of(market), calibration) != before.weights_hash
    reference = build_extractor(ExtractorConfig(model="osnet_x0_25_market1501")).extract(frame, tracks)
    assert np.array_equal(after.vectors, reference.vectors)  # what a run on those weights computes
    assert not np.allclose(after.vectors, before.vectors, atol=0.05)


def test_missing_calibration_sequences_are_one_clear_error(tmp_path, monkeypatch) -> None:
    monkeypatch.setenv("CARPE_CACHE", str(tmp_path / "cache"))
    with pytest.raises(CarpeError, match="extractor.calibration=DIR"):
        quantize.calibration_crops(str(tmp_path / "nothing-here"))
    (tmp_path / "seq" / "gt").mkdir(parents=True)
    (tmp_path / "seq" / "gt" / "gt.txt").write_text("not,a,gt\n")
    with pytest.raises(CarpeError, match="MOT17 ground-truth|columns"):
        quantize.calibration_crops(str(tmp_path / "seq"))


@needs_calibration
def test_the_start_up_check_passes_the_default_recipe_here_and_says_what_it_measured(int8) -> None:
    agreement = int8.agreement
    print(agreement.describe())
    assert agreement.recipe == quantize.V4.name and agreement.cpu == cpu_features().describe()
    assert agreement.crops == quantize.CALIBRATION_CROPS
    assert agreement.ok and agreement.mean >= quantize.CHECK_MEAN_FLOOR, agreement.describe()


def _damaged_copy(model: bytes) -> bytes:
    """The int8 model with the quantized weights of every convolution of the last stage reversed in order."""
    import onnx
    from onnx import numpy_helper

    graph = onnx.load_from_string(model)
    damaged = 0
    for index, tensor in enumerate(graph.graph.initializer):
        values = numpy_helper.to_array(tensor)
        if values.dtype == np.int8 and values.ndim == 4 and tensor.name.startswith("onnx::Conv") and values.size > 4096:
            graph.graph.initializer[index].CopyFrom(numpy_helper.from_array(values[::-1].copy(), tensor.name))
            damaged += 1
    assert damaged, "no int8 convolution weights found to damage"
    return graph.SerializeToString()


@needs_calibration
def test_the_start_up_check_refuses_a_damaged_int8_model_and_says_why(int8, tmp_path, monkeypatch) -> None:
    calibration = quantize.calibration_crops("")
    name = int8.weights_hash
    real = (models.cache_dir() / "int8" / f"osnet_x0_25-{name[:16]}.onnx").read_bytes()
    monkeypatch.setenv("CARPE_CACHE", str(tmp_path / "cache"))
    cached = models.cache_dir() / "int8" / f"osnet_x0_25-{name[:16]}.onnx"
    cached.parent.mkdir(parents=True)
    cached.write_bytes(_damaged_copy(real))  # as if the cache had been damaged, or the kernels were wrong here
    (models.cache_dir() / "calibration").mkdir()
    np.save(
        models.cache_dir() / "calibration" / f"default-MOT17-02-FRCNN-MOT17-04-FRCNN-{quantize.CALIBRATION_CROPS}.npy",
        calibration.crops,
    )
    with pytest.raises(quantize.Int8Degraded) as refused:
        QuantizedReidExtractor(ExtractorConfig())
    message = str(refused.value)
    print(message)
    assert "degraded embeddings on this machine" in message and "extractor.backend=torch" in message
    assert "probably damaged" in message  # 7-bit weights cannot saturate: the file, not the CPU
    assert cpu_features().describe() in message  # names avx2 / avx512 / vnni / amx (or neon ...) as they are here
    # the verdict is kept with the model: a second start refuses without measuring again
    assert list((models.cache_dir() / "int8").glob(f"osnet_x0_25-{name[:16]}.check-*.json"))
    monkeypatch.setattr(quantize, "agreement", lambda *a, **k: pytest.fail("measured again"))
    with pytest.raises(quantize.Int8Degraded):
        QuantizedReidExtractor(ExtractorConfig())


def test_quantizing_hides_only_onnxruntimes_axis_warning_on_a_norm_scale(caplog) -> None:
    """An adapted checkpoint's quantization logged `WARNING:root:Axis 1 is out-of-range for weight
    'inner.fc.1.weight'` (the 1-D BatchNorm1d scale, quantized per tensor: harmless); that line alone is hidden while
    onnxruntime quantizes, every other message passes."""
    import logging

    from carpe.perception import quantize

    with caplog.at_level(logging.WARNING), quantize._quiet_norm_scale_axis():
        logging.warning("Axis 1 is out-of-range for weight 'inner.fc.1.weight' with rank 1")
        logging.warning("Axis 1 is out-of-range for weight 'conv.weight' with rank 4")  # not a norm scale: kept
        logging.warning("something else")
    logging.warning("Axis 1 is out-of-range for weight 'inner.fc.1.weight' with rank 1")  # outside the call: kept
    assert [r.getMessage() for r in caplog.records] == [
        "Axis 1 is out-of-range for weight 'conv.weight' with rank 4",
        "something else",
        "Axis 1 is out-of-range for weight 'inner.fc.1.weight' with rank 1",
    ]
