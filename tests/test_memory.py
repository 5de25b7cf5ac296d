"""adapt.memory: the short-term buffer, the class-balanced reservoir (algorithm R), anchors, batches, state round trips."""

from __future__ import annotations

import pickle

import numpy as np
import pytest

from adapt.harvest import Crop
from adapt.memory import Anchors, Memory, Reservoir, ShortTermBuffer, batch_plan, generator


def crop(label: str, index: int) -> Crop:
    """A tiny crop whose frame number names it (t3 = target frame 3, d3 = distractor frame 3)."""
    return Crop(
        session="s.mcap",
        session_sha256="0" * 64,
        frame=index,
        stamp_ns=index * 100_000_000,
        track_id=1 if label == "target" else 2,
        label=label,
        reason="test",
        box=(0.0, 0.0, 1.0, 2.0),
        score=0.9,
        distance=None,
        lambda_d=None,
        image=np.full((2, 1, 3), index % 256, np.uint8),
    )


def T(i: int) -> Crop:
    return crop("target", i)


def D(i: int) -> Crop:
    return crop("distractor", i)


def names(crops) -> list[str]:
    return [("t" if c.label == "target" else "d") + str(c.frame) for c in crops]


def reference_reservoir(stream: list[Crop], per_label: int, seed: int) -> dict[str, list[str]]:
    """Algorithm R written out plainly, one generator for both labels."""
    rng = np.random.Generator(np.random.PCG64(seed))
    kept: dict[str, list[str]] = {"target": [], "distractor": []}
    seen = {"target": 0, "distractor": 0}
    for item in stream:
        seen[item.label] += 1
        if len(kept[item.label]) < per_label:
            kept[item.label].append(names([item])[0])
        else:
            j = rng.integers(0, seen[item.label])
            if j < per_label:
                kept[item.label][j] = names([item])[0]
    return kept


def test_short_term_keeps_the_last_capacity_crops_of_each_label():
    buffer = ShortTermBuffer(2)
    for item in (T(0), D(0), T(1), T(2), D(1), T(3)):
        buffer.add(item)
    assert names(buffer.items("target")) == ["t2", "t3"]
    assert names(buffer.items("distractor")) == ["d0", "d1"]
    assert names(buffer.items()) == ["t2", "t3", "d0", "d1"] and len(buffer) == 4


def test_anchors_are_the_first_targets_never_replaced():
    anchors = Anchors(2)
    assert [anchors.add(item) for item in (D(0), T(1), T(2), T(3))] == [False, True, True, False]
    assert names(anchors.items()) == ["t1", "t2"]


def test_reservoir_by_hand_capacity_two_per_label_seed_0():
    # PCG64(0): rng.integers(0, i) for i = 3..8 gives 2, 2, 2, 1, 2, 0. With k = 2 slots: t2, t3, t4 are
    # dropped (j = 2 >= k), t5 replaces slot 1, t6 is dropped, t7 replaces slot 0. The distractors fill their
    # two free slots and draw nothing, so they do not shift the targets' draws.
    stream = [T(0), T(1), D(0), T(2), D(1), T(3), T(4), T(5), T(6), T(7)]
    reservoir = Reservoir(capacity=4, seed=0)
    kept = [reservoir.add(item) for item in stream]
    assert names(reservoir.items("target")) == ["t7", "t5"]
    assert names(reservoir.items("distractor")) == ["d0", "d1"]
    assert names(reservoir.items()) == ["t7", "t5", "d0", "d1"]
    assert kept == [True, True, True, False, True, False, False, True, False, True]
    assert reservoir.seen == {"target": 8, "distractor": 2}
    # PCG64(1): 1, 2, 3, 5, 0, 1 -> t2 into slot 1, t6 into slot 0, t7 into slot 1.
    other = Reservoir(capacity=4, seed=1)
    for item in stream:
        other.add(item)
    assert names(other.items("target")) == ["t6", "t7"]


def test_reservoir_matches_a_plain_reference_on_an_interleaved_stream():
    rng = generator(7)
    stream = [T(i) if rng.random() < 0.3 else D(i) for i in range(300)]
    for seed in (0, 1, 2):
        reservoir = Reservoir(capacity=8, seed=seed)
        for item in stream:
            reservoir.add(item)
        expected = reference_reservoir(stream, 4, seed)
        assert names(reservoir.items("target")) == expected["target"]
        assert names(reservoir.items("distractor")) == expected["distractor"]


def test_reservoir_keeps_every_crop_with_probability_k_over_n():
    # 6 crops of each label, 2 slots each: each crop is kept with probability 2/6 whatever its position.
    stream = [item for i in range(6) for item in (T(i), D(i))]
    runs = 3000
    counts = np.zeros((2, 6))
    for seed in range(runs):
        reservoir = Reservoir(capacity=4, seed=seed)
        for item in stream:
            reservoir.add(item)
        for c in reservoir.items():
            counts[0 if c.label == "target" else 1, c.frame] += 1
    assert np.abs(counts / runs - 1 / 3).max() < 0.035, counts / runs


def test_reservoir_is_class_balanced():
    reservoir = Reservoir(capacity=8, seed=0)
    for i in range(100):
        reservoir.add(D(i))
    assert len(reservoir.items("distractor")) == 4 and len(reservoir) == 4
    assert reservoir.add(T(100)) and names(reservoir.items("target")) == ["t100"]  # a free target slot waits


def test_reservoir_same_seed_same_items_other_seed_other_items():
    stream = [T(i) for i in range(50)] + [D(i) for i in range(50)]

    def run(seed: int) -> list[str]:
        reservoir = Reservoir(capacity=6, seed=seed)
        for item in stream:
            reservoir.add(item)
        return names(reservoir.items())

    assert run(3) == run(3)
    assert run(3) != run(4)


def _states_equal(a, b) -> bool:
    if isinstance(a, dict):
        return isinstance(b, dict) and list(a) == list(b) and all(_states_equal(a[k], b[k]) for k in a)
    if isinstance(a, list | tuple):
        return len(a) == len(b) and all(_states_equal(x, y) for x, y in zip(a, b, strict=True))
    if isinstance(a, np.ndarray):
        return isinstance(b, np.ndarray) and a.dtype == b.dtype and np.array_equal(a, b)
    return type(a) is type(b) and a == b


def test_reservoir_state_round_trips_exactly_generator_included():
    first, rest = [T(i) for i in range(10)] + [D(i) for i in range(7)], [T(i) for i in range(10, 40)]
    original = Reservoir(capacity=6, seed=5)
    for item in first:
        original.add(item)
    state = pickle.loads(pickle.dumps(original.state_dict()))  # as a checkpoint would store it
    restored = Reservoir.from_state_dict(state)
    assert _states_equal(restored.state_dict(), original.state_dict())
    assert [original.add(item) for item in rest] == [restored.add(item) for item in rest]
    assert restored.items() == original.items()
    assert _states_equal(restored.state_dict(), original.state_dict())


def test_batch_plan_mix():
    assert batch_plan(4, "target", True) == [("anchor", 1), ("short_term", 2), ("reservoir", 1)]
    assert batch_plan(8, "target", True) == [("anchor", 2), ("short_term", 3), ("reservoir", 3)]
    assert batch_plan(4, "target", False) == [("anchor", 0), ("short_term", 2), ("reservoir", 2)]
    assert batch_plan(3, "distractor", True) == [("anchor", 0), ("short_term", 2), ("reservoir", 1)]


def _filled_memory() -> Memory:
    memory = Memory(short_term=4, long_term=16, anchors=2, seed=0)
    for i in range(40):
        memory.add(T(i) if i % 3 == 0 else D(i))
    return memory


def test_sample_batch_is_deterministic_balanced_and_follows_the_mix():
    memory = _filled_memory()
    batch = memory.sample_batch(4, 4, rng=generator(0))
    assert batch.labels == ("target",) * 4 + ("distractor",) * 4
    target_pools, distractor_pools = batch.pools[:4], batch.pools[4:]
    assert target_pools == ("anchor", "short_term", "short_term", "reservoir")
    assert distractor_pools == ("short_term", "short_term", "reservoir", "reservoir")
    assert batch.targets[0] in memory.anchors.items()
    assert len({c.key for c in batch.crops}) == 8  # no crop twice
    again = memory.sample_batch(4, 4, rng=generator(0))
    assert again.crops == batch.crops and again.pools == batch.pools
    others = [memory.sample_batch(4, 4, rng=generator(seed)).crops for seed in range(1, 6)]
    assert any(crops != batch.crops for crops in others)


def test_sample_batch_fills_shortfalls_and_never_duplicates():
    memory = Memory(short_term=4, long_term=16, anchors=2, seed=0)
    for item in (T(0), T(1), D(2)):
        memory.add(item)
    batch = memory.sample_batch(4, 4, rng=generator(0))
    assert sorted(names(batch.targets)) == ["t0", "t1"] and names(batch.distractors) == ["d2"]
    assert Memory().sample_batch(4, 4, rng=generator(0)).crops == ()


def test_memory_state_round_trip_continues_identically():
    memory = _filled_memory()
    restored = Memory.from_state_dict(pickle.loads(pickle.dumps(memory.state_dict())))
    assert _states_equal(restored.state_dict(), memory.state_dict())
    for i in range(40, 80):
        memory.add(T(i) if i % 2 else D(i))
        restored.add(T(i) if i % 2 else D(i))
    assert restored.sample_batch(3, 5, rng=generator(9)).crops == memory.sample_batch(3, 5, rng=generator(9)).crops
    assert _states_equal(restored.state_dict(), memory.state_dict())
    with pytest.raises(ValueError, match="version"):
        Memory.from_state_dict({**memory.state_dict(), "version": 99})
