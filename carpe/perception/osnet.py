"""OSNet x0.25 (Zhou et al., "Omni-Scale Feature Learning for Person Re-Identification", ICCV 2019).

A re-implementation of torchreid's `osnet_x0_25` whose module tree, and so whose state_dict keys, match
torchreid's exactly: the published torchreid checkpoints load with strict key checking. torchreid itself
is not a dependency (it pins old packages and pulls in training code we do not need).

Like torchreid, `forward` returns the 512-d feature `v` (the output of fc = Linear + BatchNorm1d + ReLU)
in eval mode and the classifier logits in train mode, so the module can be fine-tuned later.
"""

from __future__ import annotations

import io
import pickle
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from carpe.errors import ModelError


class ConvLayer(nn.Module):
    """Convolution + BatchNorm + ReLU (torchreid `ConvLayer`, used for the 7x7 stem)."""

    def __init__(self, in_channels: int, out_channels: int, kernel_size: int, stride: int = 1, padding: int = 0):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, kernel_size, stride=stride, padding=padding, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.conv(x)))


class Conv1x1(nn.Module):
    """1x1 convolution + BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.conv(x)))


class Conv1x1Linear(nn.Module):
    """1x1 convolution + BatchNorm, no activation (block output and shortcut projection)."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.bn = nn.BatchNorm2d(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.bn(self.conv(x))


class LightConv3x3(nn.Module):
    """Lite 3x3: pointwise 1x1 then depthwise 3x3, BatchNorm + ReLU."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, out_channels, 1, bias=False)
        self.conv2 = nn.Conv2d(out_channels, out_channels, 3, padding=1, bias=False, groups=out_channels)
        self.bn = nn.BatchNorm2d(out_channels)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.relu(self.bn(self.conv2(self.conv1(x))))


class ChannelGate(nn.Module):
    """Unified aggregation gate shared by the four streams of an OSBlock (sigmoid, reduction 16)."""

    def __init__(self, in_channels: int, reduction: int = 16):
        super().__init__()
        self.global_avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc1 = nn.Conv2d(in_channels, in_channels // reduction, 1, bias=True)
        self.relu = nn.ReLU(inplace=True)
        self.fc2 = nn.Conv2d(in_channels // reduction, in_channels, 1, bias=True)
        self.gate_activation = nn.Sigmoid()

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        gate = self.gate_activation(self.fc2(self.relu(self.fc1(self.global_avgpool(x)))))
        return x * gate


class OSBlock(nn.Module):
    """Omni-scale residual block: four streams of 1..4 lite 3x3 convolutions, gated and summed."""

    def __init__(self, in_channels: int, out_channels: int, bottleneck_reduction: int = 4):
        super().__init__()
        mid = out_channels // bottleneck_reduction
        self.conv1 = Conv1x1(in_channels, mid)
        self.conv2a = LightConv3x3(mid, mid)
        self.conv2b = nn.Sequential(*(LightConv3x3(mid, mid) for _ in range(2)))
        self.conv2c = nn.Sequential(*(LightConv3x3(mid, mid) for _ in range(3)))
        self.conv2d = nn.Sequential(*(LightConv3x3(mid, mid) for _ in range(4)))
        self.gate = ChannelGate(mid)
        self.conv3 = Conv1x1Linear(mid, out_channels)
        self.downsample = Conv1x1Linear(in_channels, out_channels) if in_channels != out_channels else None
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x1 = self.conv1(x)
        x2 = self.gate(self.conv2a(x1)) + self.gate(self.conv2b(x1)) + self.gate(self.conv2c(x1))
        x2 = x2 + self.gate(self.conv2d(x1))
        identity = x if self.downsample is None else self.downsample(x)
        return self.relu(self.conv3(x2) + identity)


def _make_stage(in_channels: int, out_channels: int, blocks: int, reduce_spatial_size: bool) -> nn.Sequential:
    layers: list[nn.Module] = [OSBlock(in_channels, out_channels)]
    layers += [OSBlock(out_channels, out_channels) for _ in range(1, blocks)]
    if reduce_spatial_size:
        # torchreid puts the transition in a nested Sequential, hence keys like `conv2.2.0.conv.weight`.
        layers.append(nn.Sequential(Conv1x1(out_channels, out_channels), nn.AvgPool2d(2, stride=2)))
    return nn.Sequential(*layers)


class OSNet(nn.Module):
    """OSNet with torchreid's layout. Input N x 3 x 256 x 128, RGB, ImageNet mean/std."""

    def __init__(
        self,
        num_classes: int,
        channels: tuple[int, int, int, int] = (16, 64, 96, 128),
        layers: tuple[int, int, int] = (2, 2, 2),
        feature_dim: int = 512,
    ):
        super().__init__()
        self.feature_dim = feature_dim
        self.conv1 = ConvLayer(3, channels[0], 7, stride=2, padding=3)
        self.maxpool = nn.MaxPool2d(3, stride=2, padding=1)
        self.conv2 = _make_stage(channels[0], channels[1], layers[0], reduce_spatial_size=True)
        self.conv3 = _make_stage(channels[1], channels[2], layers[1], reduce_spatial_size=True)
        self.conv4 = _make_stage(channels[2], channels[3], layers[2], reduce_spatial_size=False)
        self.conv5 = Conv1x1(channels[3], channels[3])
        self.global_avgpool = nn.AdaptiveAvgPool2d(1)
        self.fc = nn.Sequential(nn.Linear(channels[3], feature_dim), nn.BatchNorm1d(feature_dim), nn.ReLU(inplace=True))
        self.classifier = nn.Linear(feature_dim, num_classes)

    def featuremaps(self, x: torch.Tensor) -> torch.Tensor:
        x = self.maxpool(self.conv1(x))
        return self.conv5(self.conv4(self.conv3(self.conv2(x))))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """The re-ID feature `v` (N x feature_dim), whatever the mode."""
        return self.fc(torch.flatten(self.global_avgpool(self.featuremaps(x)), 1))

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        v = self.features(x)
        # As torchreid: features for matching in eval, identity logits for softmax training.
        return v if not self.training else self.classifier(v)


def osnet_x0_25(num_classes: int = 1000) -> OSNet:
    """OSNet x0.25: width multiplier 0.25 of channels (64, 256, 384, 512), 512-d feature."""
    return OSNet(num_classes, channels=(16, 64, 96, 128), layers=(2, 2, 2), feature_dim=512)


def unwrap_state_dict(checkpoint: Mapping[str, object]) -> dict[str, torch.Tensor]:
    """The tensors of a torchreid checkpoint: a bare state_dict, `{'state_dict': ...}` or `{'model': ...}`,
    with DataParallel's `module.` prefixes removed."""
    state = checkpoint
    for key in ("state_dict", "model"):
        if isinstance(state.get(key), Mapping):
            state = state[key]  # type: ignore[assignment]
            break
    out: dict[str, torch.Tensor] = {}
    for name, value in state.items():
        if not isinstance(value, torch.Tensor):
            raise ModelError(f"checkpoint entry {name!r} is {type(value).__name__}, not a tensor")
        out[name.removeprefix("module.")] = value
    return out


# What torch.load raises on a file that is not a readable checkpoint, and nothing else: a truncated zip
# (RuntimeError), an empty file (EOFError), a foreign pickle that weights_only refuses (UnpicklingError), bytes
# that are neither (KeyError, UnicodeDecodeError: a ValueError), and the file system's errors.
TORCH_LOAD_ERRORS: tuple[type[Exception], ...] = (
    pickle.UnpicklingError,
    RuntimeError,
    EOFError,
    ValueError,
    KeyError,
    OSError,
)


def load_osnet_x0_25(path: str | Path | bytes) -> OSNet:
    """OSNet x0.25 with the weights of a torchreid checkpoint (a file, or its bytes), loaded strictly, in eval mode.

    The classifier is sized from the checkpoint's `classifier.weight` (1041 classes for MSMT17, 751 for
    Market-1501), so every key, the classifier included, is checked strictly. A features-only checkpoint
    (no classifier keys) is accepted too: the backbone and fc are still loaded strictly and the classifier
    keeps its random initialisation (1000 classes), since inference never uses it.
    """
    source = io.BytesIO(path) if isinstance(path, bytes) else Path(path)
    if isinstance(path, bytes):
        path = "checkpoint bytes"
    try:
        checkpoint = torch.load(source, map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as error:
        raise ModelError(f"{path}: not a readable torch checkpoint ({type(error).__name__}: {error})") from None
    if not isinstance(checkpoint, Mapping):
        raise ModelError(f"{path}: expected a state_dict, got {type(checkpoint).__name__}")
    state = unwrap_state_dict(checkpoint)
    classifier = state.get("classifier.weight")
    model = osnet_x0_25(num_classes=int(classifier.shape[0]) if classifier is not None else 1000)
    if classifier is not None:
        try:
            model.load_state_dict(state, strict=True)
        except RuntimeError as error:  # missing, unexpected or mis-shaped keys
            raise ModelError(f"{path}: not an OSNet x0.25 checkpoint: {' '.join(str(error).split())}") from None
    else:
        result = model.load_state_dict(state, strict=False)
        missing = [k for k in result.missing_keys if not k.startswith("classifier.")]
        if missing or result.unexpected_keys:
            raise ModelError(
                f"{path}: not an OSNet x0.25 checkpoint: missing {missing}, unexpected {result.unexpected_keys}"
            )
    return model.eval()
