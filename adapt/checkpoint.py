"""The adapted model's file: a torch checkpoint of tensors and plain values (weights and their sha256, optimiser
and generator state, losses, lineage), written atomically and read back checked."""

from __future__ import annotations

import hashlib
from collections import OrderedDict
from collections.abc import Mapping
from pathlib import Path
from typing import Any

import torch
from torch import nn

from adapt.config import AdaptError
from carpe.files import atomic_output
from carpe.perception.osnet import TORCH_LOAD_ERRORS, OSNet, osnet_x0_25

ARCHITECTURE = "osnet_x0_25"
CHECKPOINT_FORMAT = "carpe.adapt.checkpoint"
CHECKPOINT_VERSION = 1


def weights_sha256(model: nn.Module | Mapping[str, torch.Tensor]) -> str:
    """sha256 of a state_dict's tensors (buffers included) in sorted key order: name, dtype, shape, bytes.
    Two runs with the same inputs and seed give the same hash; any changed value changes it."""
    state = model.state_dict() if isinstance(model, nn.Module) else model
    digest = hashlib.sha256()
    for name in sorted(state):
        tensor = state[name].detach().cpu().contiguous()
        digest.update(f"{name}|{tensor.dtype}|{tuple(tensor.shape)}|".encode())
        digest.update(tensor.reshape(-1).view(torch.uint8).numpy().tobytes())
    return digest.hexdigest()


def check_architecture(state: Mapping[str, Any], what: str) -> None:
    """AdaptError unless `state` has exactly OSNet x0.25's keys and shapes (any classifier size)."""
    if not isinstance(state, Mapping) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise AdaptError(f"{what}: the model entry is not a state_dict of tensors")
    classifier = state.get("classifier.weight")
    classes = int(classifier.shape[0]) if isinstance(classifier, torch.Tensor) and classifier.dim() == 2 else 1000
    reference = {name: tuple(t.shape) for name, t in osnet_x0_25(num_classes=classes).state_dict().items()}
    missing = sorted(set(reference) - set(state))
    unexpected = sorted(set(state) - set(reference))
    shapes = sorted(n for n in set(reference) & set(state) if tuple(state[n].shape) != reference[n])
    if missing or unexpected or shapes:
        found = (("missing", missing), ("unexpected", unexpected), ("wrong shape", shapes))
        parts = [f"{label} {names[:5]}{' ...' if len(names) > 5 else ''}" for label, names in found if names]
        raise AdaptError(f"{what} is not {ARCHITECTURE}: " + "; ".join(parts))


def read_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by `adapt_offline`, checked: readable with torch.load(weights_only=True) (no code
    is ever unpickled), our format, OSNet x0.25 keys and shapes, weights matching their recorded hash."""
    path = Path(path)
    if not path.is_file():
        raise AdaptError(f"checkpoint {path} does not exist or is not a file")
    try:
        checkpoint = torch.load(path, map_location="cpu", weights_only=True)
    except TORCH_LOAD_ERRORS as error:
        first_line = str(error).strip().splitlines()[0] if str(error).strip() else ""
        raise AdaptError(
            f"checkpoint {path} cannot be read (corrupted or not a torch checkpoint): {type(error).__name__}: "
            f"{first_line}"
        ) from None
    if not isinstance(checkpoint, dict) or checkpoint.get("format") != CHECKPOINT_FORMAT:
        raise AdaptError(f"checkpoint {path} is not a carpe adapt checkpoint (no format {CHECKPOINT_FORMAT!r})")
    if checkpoint.get("version") != CHECKPOINT_VERSION:
        raise AdaptError(
            f"checkpoint {path}: version {checkpoint.get('version')!r}, this carpe reads {CHECKPOINT_VERSION}"
        )
    if checkpoint.get("architecture") != ARCHITECTURE:
        raise AdaptError(f"checkpoint {path} holds a {checkpoint.get('architecture')!r} model, not {ARCHITECTURE}")
    check_architecture(checkpoint.get("model"), f"checkpoint {path}")
    if weights_sha256(checkpoint["model"]) != checkpoint.get("weights_sha256"):
        raise AdaptError(f"checkpoint {path}: the weights do not match their recorded sha256 (corrupted)")
    return checkpoint


def load_adapted(path: str | Path) -> OSNet:
    """The adapted OSNet x0.25 of a checkpoint, in eval mode (`model.features(x)`: 512-d, not normalised)."""
    checkpoint = read_checkpoint(path)
    state = checkpoint["model"]
    model = osnet_x0_25(num_classes=int(state["classifier.weight"].shape[0]))
    model.load_state_dict(state, strict=True)
    return model.eval()


PLAIN_TYPES = (dict, OrderedDict, list, tuple, str, int, float, bool, type(None))  # what weights_only reads


def check_plain(value: Any, where: str = "checkpoint") -> None:
    """TypeError unless `value` is tensors and plain values only (exact types: no subclass, no object), so
    that torch.load(weights_only=True) reads it back."""
    if isinstance(value, torch.Tensor):
        return
    if type(value) not in PLAIN_TYPES:
        raise TypeError(f"{where} is a {type(value).__name__}: a checkpoint holds only tensors and plain values")
    if type(value) in (dict, OrderedDict):
        for key, item in value.items():
            check_plain(key, f"{where} key {key!r}")
            check_plain(item, f"{where}[{key!r}]")
    elif type(value) in (list, tuple):
        for index, item in enumerate(value):
            check_plain(item, f"{where}[{index}]")


def save_checkpoint(checkpoint: dict[str, Any], out: Path) -> None:
    """Write `checkpoint` (`check_plain` first) to `out`, replacing it: torch.save to a temporary file beside it,
    synced and renamed over it (`carpe.files.atomic_output`), so a reader never sees half a checkpoint."""
    check_plain(checkpoint)
    with atomic_output(out, overwrite=True) as temporary:
        torch.save(checkpoint, temporary)
