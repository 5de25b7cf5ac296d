"""Memory against forgetting for online fine-tuning: recent crops, a long-term reservoir, the target's anchors.

Three stores of harvested crops (`adapt.harvest.Crop`), each class-balanced so that the many distractors
never crowd out the one target:

* `ShortTermBuffer`: the last `capacity` crops of each label (plasticity: how the target looks now);
* `Reservoir`: a uniform sample of everything seen, `capacity` split evenly between the labels, kept with
  Vitter's algorithm R per label (stability: how the target looked over the whole session);
* `Anchors`: the first `count` target crops ever seen, never replaced (the person the user picked).

Defaults follow OCL-RPF's short-term 32 / long-term 512. Everything is deterministic: randomness comes only
from explicit `numpy.random.Generator(PCG64(seed))` objects, whose state is part of `state_dict()`, and every
store iterates in a fixed order (labels as in `LABELS`, then slot or arrival order).
"""

from __future__ import annotations

import copy
from collections import deque
from collections.abc import Iterable
from dataclasses import dataclass
from typing import Any

import numpy as np

from adapt.harvest import LABELS, Crop
from carpe.errors import InputError

STATE_VERSION = 1


def generator(seed: int) -> np.random.Generator:
    """The one kind of RNG used here: PCG64 with an explicit seed."""
    return np.random.Generator(np.random.PCG64(seed))


def _check_label(crop: Crop) -> str:
    if crop.label not in LABELS:
        raise ValueError(f"crop label must be one of {LABELS}, got {crop.label!r}")
    return crop.label


# Crops in a state dict are plain values (the JSON record and the pixels), so that a checkpoint does not
# depend on the Crop class being importable under the same name.
def crop_state(crop: Crop) -> dict[str, Any]:
    return {"record": crop.to_record(), "image": np.array(crop.image)}


def crop_from_state(state: dict[str, Any]) -> Crop:
    return Crop.from_record(state["record"], np.array(state["image"], dtype=np.uint8))


def _crops_state(crops: Iterable[Crop]) -> list[dict[str, Any]]:
    return [crop_state(crop) for crop in crops]


def _crops_from_state(states: Iterable[dict[str, Any]]) -> list[Crop]:
    return [crop_from_state(state) for state in states]


class ShortTermBuffer:
    """The most recent crops: the last `capacity` of each label (oldest first)."""

    def __init__(self, capacity: int = 32) -> None:
        if capacity < 1:
            raise ValueError(f"ShortTermBuffer capacity must be >= 1, got {capacity}")
        self.capacity = capacity
        self._items: dict[str, deque[Crop]] = {label: deque(maxlen=capacity) for label in LABELS}

    def add(self, crop: Crop) -> None:
        self._items[_check_label(crop)].append(crop)

    def items(self, label: str | None = None) -> list[Crop]:
        """One label's crops, or all (targets first), oldest first."""
        labels = LABELS if label is None else (label,)
        return [crop for name in labels for crop in self._items[name]]

    def __len__(self) -> int:
        return sum(len(items) for items in self._items.values())

    def state_dict(self) -> dict[str, Any]:
        return {"capacity": self.capacity, "items": {label: _crops_state(self._items[label]) for label in LABELS}}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> ShortTermBuffer:
        buffer = cls(int(state["capacity"]))
        for label in LABELS:
            buffer._items[label].extend(_crops_from_state(state["items"][label]))
        return buffer


class Reservoir:
    """Class-balanced reservoir sampling: `capacity // 2` slots per label, Vitter's algorithm R in each.

    The i-th crop of a label (1-based) fills a free slot while there is one; after that it replaces slot j
    when j = rng.integers(0, i) falls below the per-label capacity k, so every crop of the label is kept
    with probability k / i. One generator serves both labels, drawn in arrival order; nothing is drawn
    while a label still has free slots.
    """

    def __init__(self, capacity: int = 512, seed: int = 0) -> None:
        if capacity < len(LABELS):
            raise ValueError(f"Reservoir capacity must be >= {len(LABELS)} (one slot per label), got {capacity}")
        self.capacity = capacity
        self.seed = seed
        self.per_label = capacity // len(LABELS)
        self.rng = generator(seed)
        self.seen: dict[str, int] = {label: 0 for label in LABELS}
        self._slots: dict[str, list[Crop]] = {label: [] for label in LABELS}

    def add(self, crop: Crop) -> bool:
        """Offer one crop; True when it was kept."""
        label = _check_label(crop)
        self.seen[label] += 1
        slots = self._slots[label]
        if len(slots) < self.per_label:
            slots.append(crop)
            return True
        j = int(self.rng.integers(0, self.seen[label]))
        if j < self.per_label:
            slots[j] = crop
            return True
        return False

    def items(self, label: str | None = None) -> list[Crop]:
        """One label's crops, or all (targets first), in slot order."""
        labels = LABELS if label is None else (label,)
        return [crop for name in labels for crop in self._slots[name]]

    def __len__(self) -> int:
        return sum(len(slots) for slots in self._slots.values())

    def state_dict(self) -> dict[str, Any]:
        return {
            "capacity": self.capacity,
            "seed": self.seed,
            "seen": dict(self.seen),
            "slots": {label: _crops_state(self._slots[label]) for label in LABELS},
            "rng": copy.deepcopy(self.rng.bit_generator.state),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Reservoir:
        reservoir = cls(int(state["capacity"]), int(state["seed"]))
        reservoir.seen = {label: int(state["seen"][label]) for label in LABELS}
        reservoir._slots = {label: _crops_from_state(state["slots"][label]) for label in LABELS}
        reservoir.rng.bit_generator.state = copy.deepcopy(state["rng"])
        return reservoir


class Anchors:
    """The first `count` target crops ever seen, never replaced."""

    def __init__(self, count: int = 8) -> None:
        if count < 0:
            raise ValueError(f"Anchors count must be >= 0, got {count}")
        self.count = count
        self._items: list[Crop] = []

    def add(self, crop: Crop) -> bool:
        if _check_label(crop) != "target" or len(self._items) >= self.count:
            return False
        self._items.append(crop)
        return True

    def items(self) -> list[Crop]:
        return list(self._items)

    def __len__(self) -> int:
        return len(self._items)

    def state_dict(self) -> dict[str, Any]:
        return {"count": self.count, "items": _crops_state(self._items)}

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Anchors:
        anchors = cls(int(state["count"]))
        anchors._items = _crops_from_state(state["items"])
        return anchors


@dataclass(frozen=True)
class Batch:
    """A training batch: targets first, then distractors; `pools[i]` says which store crop i came from."""

    crops: tuple[Crop, ...]
    pools: tuple[str, ...]  # "anchor" | "short_term" | "reservoir"

    @property
    def labels(self) -> tuple[str, ...]:
        return tuple(crop.label for crop in self.crops)

    @property
    def targets(self) -> tuple[Crop, ...]:
        return tuple(crop for crop in self.crops if crop.label == "target")

    @property
    def distractors(self) -> tuple[Crop, ...]:
        return tuple(crop for crop in self.crops if crop.label == "distractor")


def batch_plan(n: int, label: str, anchors_available: bool) -> list[tuple[str, int]]:
    """How many crops of one label each store gives, before any shortfall is filled.

    Targets: a quarter of them (at least one) from the anchors, when there are anchors, so that the user's
    pick is in every batch; of the rest, half (rounded up) from the short-term buffer, the others from the
    reservoir. Distractors: half (rounded up) from the short-term buffer, half from the reservoir.
    """
    anchors = max(1, n // 4) if (label == "target" and anchors_available and n > 0) else 0
    rest = n - anchors
    recent = (rest + 1) // 2
    return [("anchor", anchors), ("short_term", recent), ("reservoir", rest - recent)]


class Memory:
    """The three stores together: every crop goes to the short-term buffer and the reservoir, targets to the anchors."""

    def __init__(self, short_term: int = 32, long_term: int = 512, anchors: int = 8, seed: int = 0) -> None:
        self.short_term = ShortTermBuffer(short_term)
        self.reservoir = Reservoir(long_term, seed)
        self.anchors = Anchors(anchors)

    def add(self, crop: Crop) -> None:
        self.short_term.add(crop)
        self.reservoir.add(crop)
        self.anchors.add(crop)

    def extend(self, crops: Iterable[Crop]) -> None:
        for crop in crops:
            self.add(crop)

    def _pool(self, name: str, label: str) -> list[Crop]:
        if name == "anchor":
            return self.anchors.items() if label == "target" else []
        if name == "short_term":
            return self.short_term.items(label)
        return self.reservoir.items(label)

    def _draw(self, label: str, n: int, rng: np.random.Generator) -> list[tuple[Crop, str]]:
        """n distinct crops of one label (fewer when memory holds fewer): each store's share of `batch_plan`,
        then any shortfall from what is left of all stores, in store order. A crop held by two stores (the
        same session, frame and track) is drawn at most once."""
        chosen: list[tuple[Crop, str]] = []
        keys: set[tuple[str, int, int]] = set()  # membership only, never iterated

        def take(name: str, want: int) -> None:
            free = [crop for crop in self._pool(name, label) if crop.key not in keys]
            for index in rng.permutation(len(free))[: max(0, want)].tolist():
                chosen.append((free[index], name))
                keys.add(free[index].key)

        plan = batch_plan(n, label, len(self.anchors) > 0)
        for name, want in plan:
            take(name, want)
        for name, _ in plan:
            take(name, n - len(chosen))
        return chosen

    def sample_batch(self, n_target: int = 4, n_distractor: int = 4, *, rng: np.random.Generator) -> Batch:
        """A batch for a soft-triplet loss: `n_target` targets and `n_distractor` distractors drawn without
        replacement with the mix of `batch_plan`. A function of the memory and `rng`'s state (memory is unchanged)."""
        drawn = self._draw("target", n_target, rng) + self._draw("distractor", n_distractor, rng)
        return Batch(tuple(crop for crop, _ in drawn), tuple(pool for _, pool in drawn))

    def __len__(self) -> int:
        """Distinct crops held."""
        return len({crop.key for crop in self.short_term.items() + self.reservoir.items() + self.anchors.items()})

    def state_dict(self) -> dict[str, Any]:
        return {
            "version": STATE_VERSION,
            "short_term": self.short_term.state_dict(),
            "reservoir": self.reservoir.state_dict(),
            "anchors": self.anchors.state_dict(),
        }

    @classmethod
    def from_state_dict(cls, state: dict[str, Any]) -> Memory:
        if state.get("version") != STATE_VERSION:
            raise InputError(f"memory state version {state.get('version')!r}; this carpe reads {STATE_VERSION}")
        memory = cls.__new__(cls)
        memory.short_term = ShortTermBuffer.from_state_dict(state["short_term"])
        memory.reservoir = Reservoir.from_state_dict(state["reservoir"])
        memory.anchors = Anchors.from_state_dict(state["anchors"])
        return memory
