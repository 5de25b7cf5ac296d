"""The int8 recipe cannot saturate: the 16-bit pair-sum bound by hand, and one layer of extreme values run."""

from __future__ import annotations

import numpy as np
import pytest

from carpe.cpu import cpu_features, parse_cpuinfo
from carpe.perception import quantize


def test_seven_bit_weights_keep_every_u8_s8_pair_sum_inside_16_bits() -> None:
    # vpmaddubsw (AVX2 / AVX-512 without VNNI) adds two u8 x s8 products into a saturating int16
    assert quantize.worst_pair_sum(reduce_range=True) == 2 * 255 * 64 == 32640 < 2**15 - 1
    assert quantize.worst_pair_sum(reduce_range=False) == 2 * 255 * 127 == 64770 > 2**15 - 1
    assert quantize.RECIPES[quantize.DEFAULT_RECIPE].reduce_range


def _one_conv(weights: np.ndarray) -> bytes:
    """A float ONNX model: one 1x1 convolution, C inputs -> K outputs, the given K x C weights, no bias."""
    from onnx import TensorProto, helper, numpy_helper

    k, c = weights.shape
    node = helper.make_node("Conv", ["x", "w"], ["y"], name="conv", kernel_shape=[1, 1])
    graph = helper.make_graph(
        [node],
        "extreme",
        [helper.make_tensor_value_info("x", TensorProto.FLOAT, ["n", c, 1, 1])],
        [helper.make_tensor_value_info("y", TensorProto.FLOAT, ["n", k, 1, 1])],
        [numpy_helper.from_array(weights.reshape(k, c, 1, 1).astype(np.float32), "w")],
    )
    model = helper.make_model(graph, opset_imports=[helper.make_opsetid("", 17)])
    model.ir_version = 8
    return model.SerializeToString()


def test_a_layer_of_extreme_values_computes_the_exact_integer_sums_under_the_default_recipe() -> None:
    """Every input at the top of its uint8 range, every weight at the top of its int8 range, same sign: the case
    that saturates a 16-bit pair sum with 8-bit weights. The default recipe gives the float result (within one
    quantization step of the weights); the old recipe's error is measured and stated, as it depends on the CPU."""
    from carpe.perception.onnx import cpu_session

    channels = 64
    weights = np.ones((4, channels), np.float32)
    weights[1] *= -1.0  # the lowest end too
    weights[2, ::2] = 0.5  # a channel whose scale is set by other values
    weights[3] = np.linspace(-1, 1, channels)
    x = np.ones((2, channels, 1, 1), np.float32)
    x[1, ::3] = 0.0  # the activation range [0, 1]: 1.0 quantizes to 255
    exact = (weights @ x[:, :, 0, 0].T).T
    batches = [{"x": x}]
    errors = {}
    for name, how in quantize.RECIPES.items():
        model = quantize.quantize_static_model(_one_conv(weights), batches, how)
        out = cpu_session(model, 1).run(None, {"x": x})[0][:, :, 0, 0]
        errors[name] = float(np.abs(out - exact).max())
    print(f"CPU {cpu_features().describe()}: max |int8 - float| on the extreme layer: {errors}")
    # 7-bit weights: steps of 1/64 of the largest weight; 64 products, each off by at most half a weight step
    assert errors[quantize.DEFAULT_RECIPE] <= channels * 0.5 / 64 + 1e-3, errors
    assert errors[quantize.DEFAULT_RECIPE] < 0.05 * np.abs(exact).max()


@pytest.mark.parametrize(
    ("machine", "text", "expected"),
    [
        (
            "x86_64",
            "model name\t: AMD EPYC 7B13\nflags\t\t: fpu sse4_1 avx avx2 fma\n",
            "avx2, no avx512, no vnni, no amx",
        ),
        (
            "x86_64",
            "flags\t\t: avx2 avx512f avx512_vnni amx_tile amx_int8\nflags\t\t: ignored\n",
            "avx2, avx512, vnni, amx",
        ),
        ("x86_64", "flags\t\t: avx2 avx_vnni\n", "avx2, no avx512, vnni, no amx"),
        ("aarch64", "Features\t: fp asimd evtstrm asimddp\n", "neon, dotprod, no i8mm, no sve"),
    ],
)
def test_the_cpu_features_that_select_kernels_are_read_from_cpuinfo(machine, text, expected) -> None:
    assert parse_cpuinfo(text, machine).describe().endswith(expected)
