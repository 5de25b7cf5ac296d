"""Compact embeddings (carpe/reid/compact.py): hand-computed codes, idempotence, and exact storage."""

from __future__ import annotations

import numpy as np

from carpe.reid import compact
from carpe.reid.head import HeadState, as_rows
from carpe.types import Embeddings
from recorder import codec


def test_codes_and_exponents_by_hand() -> None:
    # max 1.0: the smallest e with 1.0 <= 127 * 2**e is -6 (127/64 = 1.98 >= 1; 127/128 < 1)
    codes, exponents = compact.encode(np.array([[1.0, -0.5, 0.25, 0.0]], np.float32))
    assert exponents.tolist() == [-6] and codes.tolist() == [[64, -32, 16, 0]]
    # max 0.3: 0.3 * 2**9 = 153.6 > 127, 0.3 * 2**8 = 76.8 <= 127: e = -8; 0.1 * 256 = 25.6 -> 26
    codes, exponents = compact.encode(np.array([[0.3, 0.1]], np.float32))
    assert exponents.tolist() == [-8] and codes.tolist() == [[77, 26]]
    assert compact.decode(codes, exponents).tolist() == [[77 / 256, 26 / 256]]
    # exactly 127 * 2**e is the limit itself, an all-zero row stays zero
    codes, exponents = compact.encode(np.array([[127.0, 1.0], [0.0, 0.0]], np.float32))
    assert exponents.tolist() == [0, 0] and codes.tolist() == [[127, 1], [0, 0]]


def test_rounding_is_idempotent_and_close() -> None:
    rows = np.random.default_rng(7).random((300, 512)).astype(np.float32) ** 3  # non-negative, peaky, like OSNet's
    rows /= np.linalg.norm(rows, axis=1, keepdims=True)
    once = compact.round_rows(rows)
    assert np.array_equal(compact.round_rows(once).view(np.uint32), once.view(np.uint32))
    step = np.ldexp(1.0, compact.exponents_of(rows))
    assert np.all(np.abs(once - rows) <= step[:, None] / 2)  # at most half a step off
    assert compact.exact_codes(once) is not None and compact.exact_codes(rows) is None
    # float64 copies of compact rows (the blacklist's looks) are compact too; -0.0 is not 0.0
    assert compact.exact_codes(once.astype(np.float64)) is not None
    assert compact.exact_codes(np.array([[-0.0, 1.0]], np.float32)) is None


def test_compact_embeddings_and_head_memories_round_trip_bit_for_bit_in_a_quarter_of_the_bytes() -> None:
    rows = compact.round_rows(np.random.default_rng(3).random((6, 512)).astype(np.float32))
    embeddings = Embeddings(9, np.arange(6), rows, "sha")
    message = codec.embeddings_to_pb(embeddings, 900)
    assert message.HasField("compact") and not message.vectors
    back = codec.embeddings_from_pb(type(message).FromString(message.SerializeToString()))
    assert np.array_equal(back.vectors.view(np.uint32), rows.view(np.uint32))
    float_size = len(codec.embeddings_to_pb(Embeddings(9, np.arange(6), rows + 1e-7, "sha"), 900).SerializeToString())
    assert len(message.SerializeToString()) < 0.27 * float_size
    head = HeadState(pos_short=as_rows(rows[:2]), neg_short=as_rows(rows[2:] + 1e-7))  # one compact, one not
    restored = codec._head_from_pb(codec._head_to_pb(head))
    assert codec._head_to_pb(head).HasField("pos_short_compact") and not codec._head_to_pb(head).neg_short_compact.codes
    for name in HeadState.MEMORIES:
        assert np.array_equal(getattr(restored, name), getattr(head, name))
