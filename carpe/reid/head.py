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
    if good.all():  # every row: the same divisions as through the mask, without its copies
        return (rows / norms[:, None]).astype(np.float32)
    out = np.zeros_like(rows)
    out[good] = (rows[good] / norms[good, None]).astype(np.float32)
    return out


@functools.cache
def _blas_libraries() -> tuple:
    """The BLAS libraries loaded when the head first runs (threadpoolctl's controllers of them), found once: finding
    them scans the loaded libraries."""
    from threadpoolctl import ThreadpoolController

    return tuple(ThreadpoolController().select(user_api="blas").lib_controllers)


class _OneBlasThread:
    """What `ThreadpoolController().limit(limits=1, user_api="blas")` does, without its per-call bookkeeping (it
    reads every library's full info twice a call): each BLAS library that runs on more than one thread is set to
    one on entry and back to its count on exit; one already on one thread is left alone."""

    __slots__ = ("_restore",)

    def __enter__(self) -> _OneBlasThread:
        restore = []
        for library in _blas_libraries():
            threads = library.get_num_threads()
            if threads != 1:
                library.set_num_threads(1)
                restore.append((library, threads))
        self._restore = restore
        return self

    def __exit__(self, *_: object) -> None:
        for library, threads in reversed(self._restore):
            library.set_num_threads(threads)


def one_blas_thread() -> _OneBlasThread:
    """A context in which BLAS and LAPACK run on one thread. OpenBLAS splits a product's sums among its threads,
    so the head's weights (and every decision after them) would depend on the thread count; on one thread they
    are the same bits with 1 or 2 threads configured (tested). A few microseconds a call (none to change when the
    caller holds one already, as a decision-only replay does)."""
    return _OneBlasThread()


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
    long = long if len(long) else np.zeros((0, dim), np.float32)
    owned = False  # whether `long` is this call's own array (else the caller's, read-only): copied on first write
    for row in leaving:  # algorithm R: sample t is kept with probability size_long / (t + 1)
        if len(long) < size_long:
            long, owned = np.concatenate([long, row[None, :]]), True
        else:
            slot = splitmix64(seen ^ salt) % (seen + 1)
            if slot < size_long:
                if not owned:
                    long, owned = np.array(long), True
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
    n_pos, n_neg = len(pos_short) + len(pos_long), len(neg_short) + len(neg_long)
    # fit(pos_short + pos_long, neg_short + neg_long), with the rows copied once, straight into the system
    weights = _fit((arrays[0], arrays[2]), (arrays[1], arrays[3]), alpha) if min(n_pos, n_neg) >= min_samples else None
    return HeadState(*arrays, pos_seen=pos_seen, neg_seen=neg_seen, weights=weights)


def fit(positives: np.ndarray, negatives: np.ndarray, alpha: float) -> np.ndarray:
    """Class-balanced ridge regression of 1 (target) / 0 (distractor) on [x, 1], in its dual form.

    Minimises sum_i c_i (w . [x_i, 1] - y_i)^2 + alpha |w|^2 with c_i = N / (2 N_label(i)), so that a
    memory with many more distractors than target samples still centres the target near 1. The dual
    solution w = X^T (X X^T + alpha C^-1)^-1 y solves an N x N system (N <= 4 * 80 samples) instead of a
    D x D one (D = 512). float64 throughout.
    """
    return _fit((positives,), (negatives,), alpha)


def _fit(positives: tuple[np.ndarray, ...], negatives: tuple[np.ndarray, ...], alpha: float) -> np.ndarray:
    """`fit` of the rows of `positives` (one after the other) against those of `negatives`.

    The same operations on the same values as `fit` always did, so the same bits: X = [x, 1] (float64, C order)
    is filled in place rather than concatenated twice (each row converted to float64, which is exact), and the
    ridge term alpha / c_i is added to the diagonal of X X^T label by label (c_i is one value per label, so each
    element gets the same float64 division and addition as from the per-row arrays before)."""
    parts = [rows for rows in (*positives, *negatives) if len(rows)]
    n_pos = sum(len(rows) for rows in positives)
    n = n_pos + sum(len(rows) for rows in negatives)
    n_neg = n - n_pos
    dim = parts[0].shape[1]
    x = np.empty((n, dim + 1))
    start = 0
    for rows in parts:
        x[start : start + len(rows), :dim] = rows
        start += len(rows)
    x[:, dim] = 1.0
    y = np.zeros(n)
    y[:n_pos] = 1.0
    with one_blas_thread():
        gram = x @ x.T  # numpy's syrk path for a matrix times its own transpose, as before
        diagonal = gram.reshape(-1)[:: n + 1]  # a view of the diagonal (gram is C-contiguous)
        if n_pos:
            diagonal[:n_pos] += alpha / ((n_pos + n_neg) / (2.0 * n_pos))
        if n_neg:
            diagonal[n_pos:] += alpha / ((n_pos + n_neg) / (2.0 * n_neg))
        dual = np.linalg.solve(gram, y)
        return _readonly(x.T @ dual)


def _readonly(array: np.ndarray) -> np.ndarray:
    array.setflags(write=False)
    return array
