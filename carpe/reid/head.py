"""A learned target model beside CARPE-ID's statistical one: an online ridge-regression head over embeddings.

CARPE-ID models the target alone (a mean and a variance per dimension); it cannot tell the target from a
person who looks alike in the dimensions it happens to weigh. The head learns target *vs distractors*
from the embeddings of the frames the re-identifier trusts: the target as positive (label 1), the other
people in view beside it as negatives (label 0). It is refitted in closed form whenever it learns
something, as OCL-RPF's ridge heads are (Ye et al., RA-L 2024; see the project's notes), from two
memories per label that `adapt/memory.py` also keeps for the extractor's trainer:

- a short-term buffer of the newest `short` samples (the look of the last seconds), and
- a long-term reservoir of `long` samples (algorithm R over everything the buffer let go), so that an
  old look of the target, or a distractor seen minutes ago, is not forgotten.

Everything is a pure function of (head state, inputs, config): the reservoir's random slot comes from a
counter-based hash (splitmix64 of how many samples it was offered), not from an RNG, so the whole head is
part of `ReidState`, restored by snapshots and replayed bit for bit.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field
from typing import Any, ClassVar

import numpy as np

_EMPTY = np.zeros((0, 0), np.float32)
_EMPTY.setflags(write=False)
_MASK64 = (1 << 64) - 1
# Salts that give the two labels' reservoirs independent slot sequences.
_SALT = {1: 0x9E3779B97F4A7C15, 0: 0xD1B54A32D192ED03}


@dataclass(frozen=True, eq=False)
class HeadState:
    """The head's whole memory: four sample memories (unit float32 rows) and the fitted weights.

    `weights` is w (D) followed by the bias, float64; None until both labels have `min_samples`.
    `*_seen` count the samples offered to each reservoir (algorithm R's t).
    """

    pos_short: np.ndarray = field(default_factory=lambda: _EMPTY)
    neg_short: np.ndarray = field(default_factory=lambda: _EMPTY)
    pos_long: np.ndarray = field(default_factory=lambda: _EMPTY)
    neg_long: np.ndarray = field(default_factory=lambda: _EMPTY)
    pos_seen: int = 0
    neg_seen: int = 0
    weights: np.ndarray | None = None

    @property
    def positives(self) -> int:
        return len(self.pos_short) + len(self.pos_long)

    @property
    def negatives(self) -> int:
        return len(self.neg_short) + len(self.neg_long)

    @property
    def fitted(self) -> bool:
        return self.weights is not None

    # the fields that hold sample memories (unit float32 rows), and the reservoirs' counters
    MEMORIES: ClassVar[tuple[str, ...]] = ("pos_short", "neg_short", "pos_long", "neg_long")
    COUNTERS: ClassVar[tuple[str, ...]] = ("pos_seen", "neg_seen")

    def memories(self) -> dict[str, np.ndarray]:
        """The sample memories by field name (for serialisation)."""
        return {name: getattr(self, name) for name in self.MEMORIES}

    def to_dict(self) -> dict[str, Any]:
        """A JSON-serialisable copy (for `ReidState.to_dict`); float32 and float64 survive JSON exactly."""
        return {
            **{name: rows.tolist() for name, rows in self.memories().items()},
            **{name: getattr(self, name) for name in self.COUNTERS},
            "weights": None if self.weights is None else self.weights.tolist(),
        }

    @staticmethod
    def from_dict(values: dict[str, Any] | None) -> HeadState:
        """The inverse of `to_dict`; None (a state written before the head existed) is the empty head."""
        if values is None:
            return EMPTY_HEAD
        weights = values["weights"]
        return HeadState(
            **{name: as_rows(np.asarray(values[name], np.float32)) for name in HeadState.MEMORIES},
            **{name: int(values[name]) for name in HeadState.COUNTERS},
            weights=None if weights is None else _readonly(np.asarray(weights, np.float64)),
        )


EMPTY_HEAD = HeadState()


def as_rows(array: np.ndarray) -> np.ndarray:
    """A memory as stored: read-only float32 rows; an empty one is the shared (0, 0) array."""
    return _EMPTY if array.size == 0 else _readonly(array)


def splitmix64(value: int) -> int:
    """One step of splitmix64 (Steele et al.): a well-mixed 64-bit hash of a counter."""
    z = (value + 0x9E3779B97F4A7C15) & _MASK64
    z = ((z ^ (z >> 30)) * 0xBF58476D1CE4E5B9) & _MASK64
    z = ((z ^ (z >> 27)) * 0x94D049BB133111EB) & _MASK64
    return z ^ (z >> 31)


def unit_rows(vectors: np.ndarray) -> np.ndarray:
    """Each row scaled to length 1, as float32; a zero (or non-finite) row stays zero: it carries no
    appearance, so it scores as nobody (see `scores`) and is never learned (see `learn`)."""
    rows = np.asarray(vectors, dtype=np.float32)
    if rows.ndim != 2:
        raise ValueError(f"head: expected a (n, D) array of embeddings, got shape {rows.shape}")
    norms = np.sqrt(np.einsum("ij,ij->i", rows, rows, dtype=np.float64))
    good = np.isfinite(norms) & (norms > 0)
    out = np.zeros_like(rows)
    out[good] = (rows[good] / norms[good, None]).astype(np.float32)
    return out


@functools.cache
def _blas():
    from threadpoolctl import ThreadpoolController  # found once: it scans the loaded libraries

    return ThreadpoolController()


def one_blas_thread():
    """A context in which BLAS and LAPACK run on one thread. OpenBLAS splits a product's sums among its threads,
    so the head's weights (and every decision after them) would depend on the thread count; on one thread they
    are the same bits with 1 or 2 threads configured (tested). About 10 us a call."""
    return _blas().limit(limits=1, user_api="blas")


def scores(head: HeadState, units: np.ndarray) -> np.ndarray:
    """The head's target score of each unit row (about 1 = target, about 0 = distractor); NaN while the head
    is not fitted. A zero row scores 0."""
    if head.weights is None:
        return np.full(len(units), np.nan)
    w = head.weights
    with one_blas_thread():
        out = np.asarray(units, dtype=np.float64) @ w[:-1] + w[-1]
    empty = ~np.any(units != 0, axis=1)
    out[empty] = 0.0
    return out


def _push(
    short: np.ndarray, long: np.ndarray, seen: int, rows: np.ndarray, size_short: int, size_long: int, salt: int
) -> tuple[np.ndarray, np.ndarray, int]:
    """Append `rows` to the short-term buffer; what it lets go (oldest first) is offered to the reservoir."""
    dim = rows.shape[1]
    short = np.array(rows, dtype=np.float32) if len(short) == 0 else np.concatenate([short, rows])
    overflow = len(short) - size_short
    if overflow <= 0:
        return short, long, seen
    leaving, short = short[:overflow], short[overflow:]
    long = np.array(long) if len(long) else np.zeros((0, dim), np.float32)
    for row in leaving:  # algorithm R: sample t is kept with probability size_long / (t + 1)
        if len(long) < size_long:
            long = np.concatenate([long, row[None, :]])
        else:
            slot = splitmix64(seen ^ salt) % (seen + 1)
            if slot < size_long:
                long[slot] = row
        seen += 1
    return short, long, seen


def learn(
    head: HeadState,
    positives: np.ndarray,
    negatives: np.ndarray,
    *,
    short: int,
    long: int,
    alpha: float,
    min_samples: int,
) -> HeadState:
    """The head after learning these unit rows (zero rows are skipped), refitted when anything was learnt."""
    positives = positives[np.any(positives != 0, axis=1)] if len(positives) else positives
    negatives = negatives[np.any(negatives != 0, axis=1)] if len(negatives) else negatives
    if len(positives) == 0 and len(negatives) == 0:
        return head
    pos_short, pos_long, pos_seen = head.pos_short, head.pos_long, head.pos_seen
    neg_short, neg_long, neg_seen = head.neg_short, head.neg_long, head.neg_seen
    if len(positives):
        pos_short, pos_long, pos_seen = _push(pos_short, pos_long, pos_seen, positives, short, long, _SALT[1])
    if len(negatives):
        neg_short, neg_long, neg_seen = _push(neg_short, neg_long, neg_seen, negatives, short, long, _SALT[0])
    arrays = [_readonly(a) for a in (pos_short, neg_short, pos_long, neg_long)]
    pos = _stack(arrays[0], arrays[2])
    neg = _stack(arrays[1], arrays[3])
    weights = fit(pos, neg, alpha) if len(pos) >= min_samples and len(neg) >= min_samples else None
    return HeadState(*arrays, pos_seen=pos_seen, neg_seen=neg_seen, weights=weights)


def fit(positives: np.ndarray, negatives: np.ndarray, alpha: float) -> np.ndarray:
    """Class-balanced ridge regression of 1 (target) / 0 (distractor) on [x, 1], in its dual form.

    Minimises sum_i c_i (w . [x_i, 1] - y_i)^2 + alpha |w|^2 with c_i = N / (2 N_label(i)), so that a
    memory with many more distractors than target samples still centres the target near 1. The dual
    solution w = X^T (X X^T + alpha C^-1)^-1 y solves an N x N system (N <= 4 * 80 samples) instead of a
    D x D one (D = 512). float64 throughout.
    """
    x = np.concatenate([positives, negatives]).astype(np.float64)
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    n_pos, n_neg = len(positives), len(negatives)
    y = np.concatenate([np.ones(n_pos), np.zeros(n_neg)])
    weight = np.concatenate(
        [np.full(n_pos, (n_pos + n_neg) / (2.0 * n_pos)), np.full(n_neg, (n_pos + n_neg) / (2.0 * n_neg))]
    )
    with one_blas_thread():
        gram = x @ x.T
        gram[np.diag_indices_from(gram)] += alpha / weight
        dual = np.linalg.solve(gram, y)
        return _readonly(x.T @ dual)


def _stack(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    if len(a) == 0:
        return b
    if len(b) == 0:
        return a
    return np.concatenate([a, b])


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
