"""Compact embeddings: each vector rounded to int8 codes times a power of two (`reid.compact_embeddings`).

The decision runs on the rounded vectors, so a recording that stores the codes (a quarter of float32's bytes)
holds exactly what was decided from, and every track's embedding of an hour fits a robot's disk.

Why a power of two and not max|v| / 127: rounding is then idempotent, `round_rows(round_rows(v)) ==
round_rows(v)` bit for bit, so the codes can be found again from the rounded float32 vector alone (a recorder or a
snapshot writer needs nothing but the vector) and a replay that rounds what it reads changes nothing. The
exponent e is the smallest with max|v| <= 127 * 2**e, so the largest code is at least 64 (else e - 1 would do),
which makes e, and with it every code, the same when the rounded vector is rounded again. Every step is exact in
IEEE arithmetic (a scaling by 2**e, round-half-even, a comparison), so the codes are the same on every CPU.
"""

from __future__ import annotations

import numpy as np

LIMIT = 127  # codes lie in [-127, 127]: symmetric, so -v rounds to -codes


def exponents_of(rows: np.ndarray) -> np.ndarray:
    """Per row, the smallest integer e with max|row| <= 127 * 2**e (0 for an all-zero row), int32."""
    peak = np.abs(rows).max(axis=1).astype(np.float64) if rows.size else np.zeros(len(rows))
    with np.errstate(divide="ignore"):
        guess = np.where(peak > 0, np.ceil(np.log2(np.where(peak > 0, peak, 1.0) / LIMIT)), 0.0).astype(np.int32)
    # log2 is not exact: settle e with exact comparisons (127 * 2**e is exact in float64)
    guess += (peak > np.ldexp(float(LIMIT), guess)).astype(np.int32)
    guess -= ((peak > 0) & (peak <= np.ldexp(float(LIMIT), guess - 1))).astype(np.int32)
    return guess


def encode(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(codes N x D int8, exponents N int32) of float32 rows: rows ~= codes * 2**exponents."""
    rows = np.asarray(rows, np.float32)
    exponents = exponents_of(rows)
    codes = np.rint(np.ldexp(rows, -exponents[:, None]))
    return codes.astype(np.int8), exponents


def decode(codes: np.ndarray, exponents: np.ndarray) -> np.ndarray:
    """The float32 rows codes * 2**exponents (exact)."""
    return np.ldexp(np.asarray(codes, np.int8).astype(np.float32), np.asarray(exponents, np.int32)[:, None])


def round_rows(rows: np.ndarray) -> np.ndarray:
    """The rows as the compact form holds them (float32); idempotent. Rows with a non-finite value come back as
    they are, for the reader's own check to name them."""
    rows = np.asarray(rows, np.float32)
    if len(rows) == 0:
        return rows
    finite = np.isfinite(rows).all(axis=1)
    if not finite.all():
        out = rows.copy()
        out[finite] = decode(*encode(rows[finite]))
        return out
    return decode(*encode(rows))


def round_vector(vector: np.ndarray) -> np.ndarray:
    """One float64 vector (a blacklist look) rounded as the embeddings are, as float64 (exact: float32 values)."""
    return round_rows(np.asarray(vector, np.float32)[None, :])[0].astype(np.float64)


def exact_codes(rows: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The codes of rows that are already rounded (decode gives them back bit for bit), else None: a writer
    stores such rows compactly and any other rows as they are."""
    rows = np.asarray(rows)
    if rows.dtype not in (np.float32, np.float64) or rows.ndim != 2 or len(rows) == 0:
        return None
    codes, exponents = encode(rows.astype(np.float32))
    if np.any(exponents < -128) or np.any(exponents > 127):
        return None
    back = decode(codes, exponents).astype(rows.dtype)
    bits = np.uint32 if rows.dtype == np.float32 else np.uint64
    if not np.array_equal(back.view(bits), np.ascontiguousarray(rows).view(bits)):  # bits: -0.0 is not 0.0
        return None
    return codes, exponents
