"""A decision-only replay at the cost of reading: it imports no stage it does not run, and the speed-ups behind it
(the head's refit, empty faces, the reader's split-part names) give exactly the values they replace.

Behaviour only: how long the imports and the replay take is measured by benchmarks/replay_speed.py.
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from carpe.reid import head
from carpe.types import Faces
from tests.conftest import needs_pets

# The libraries of the stages a replay from the recorded embeddings does not run: the tracker's Hungarian solver
# (scipy.optimize), image decoding (cv2), the extractor and face models (torch, onnxruntime, dlib), the report's
# plots (matplotlib), the sweep's cluster (ray), LeRobot and ROS 2 sources (datasets, rosbags).
NOT_IMPORTED = ("cv2", "scipy", "torch", "onnxruntime", "dlib", "matplotlib", "ray", "datasets", "rosbags")
_IMPORT_LINE = re.compile(r"^import time:\s+\d+ \|\s+\d+ \|\s*(\S+)\s*$", re.MULTILINE)


@needs_pets
def test_a_decision_only_replay_imports_no_stage_it_does_not_run(pets_session):
    command = [sys.executable, "-X", "importtime", "-m", "carpe.cli", "replay", str(pets_session)]
    command += ["--from-stage", "decision", "--verify", "--quiet"]
    done = subprocess.run(command, capture_output=True, text=True, env={**os.environ, "PYTHONWARNINGS": "ignore"})
    assert done.returncode == 0, done.stdout + done.stderr
    assert "verify: OK (200 frames" in done.stdout
    modules = set(_IMPORT_LINE.findall(done.stderr))
    assert {"replay.engine", "recorder.session", "carpe.reid.carpe_id"} <= modules  # the lines were read
    imported = sorted(name for name in modules if name.split(".")[0] in NOT_IMPORTED)
    assert imported == [], f"a decision-only replay imported {imported}"


def test_the_reader_names_the_parts_of_a_split_session_as_the_writer_does(tmp_path):
    # one function names them for both (recorder.format, which imports neither the writer nor OpenCV)
    import recorder.session
    import recorder.writer
    from recorder.format import part_path

    assert recorder.session.part_path is recorder.writer.part_path is part_path
    assert part_path(tmp_path / "session.mcap", 12, True) == tmp_path / "session_012.mcap"
    assert part_path(Path("runs") / "pets.2.mcap", 0, True) == Path("runs") / "pets.2_000.mcap"
    assert part_path(Path("x"), 3, False) == Path("x")


def _fit_by_concatenation(pos: np.ndarray, neg: np.ndarray, alpha: float) -> np.ndarray:
    """carpe.reid.head.fit as it was first written (what every session recorded before its speed-up holds)."""
    x = np.concatenate([pos, neg]).astype(np.float64)
    x = np.concatenate([x, np.ones((len(x), 1))], axis=1)
    n_pos, n_neg = len(pos), len(neg)
    y = np.concatenate([np.ones(n_pos), np.zeros(n_neg)])
    weight = np.concatenate(
        [np.full(n_pos, (n_pos + n_neg) / (2.0 * n_pos)), np.full(n_neg, (n_pos + n_neg) / (2.0 * n_neg))]
    )
    with head.one_blas_thread():
        gram = x @ x.T
        gram[np.diag_indices_from(gram)] += alpha / weight
        return x.T @ np.linalg.solve(gram, y)


def test_the_head_refit_gives_the_bits_of_the_concatenating_one():
    rng = np.random.default_rng(11)
    for _ in range(60):
        dim = int(rng.choice([3, 16, 512]))
        sizes = [int(rng.integers(0, 17)), int(rng.integers(0, 65)), int(rng.integers(0, 17)), int(rng.integers(0, 65))]
        sizes[0], sizes[2] = max(sizes[0], 1), max(sizes[2], 1)
        pos_short, pos_long, neg_short, neg_long = (head.unit_rows(rng.normal(size=(n, dim))) for n in sizes)
        alpha = float(rng.choice([0.1, 1.0, 0.37]))
        expected = _fit_by_concatenation(
            np.concatenate([pos_short, pos_long]), np.concatenate([neg_short, neg_long]), alpha
        )
        assert head._fit((pos_short, pos_long), (neg_short, neg_long), alpha).tobytes() == expected.tobytes()
        assert head.fit(np.concatenate([pos_short, pos_long]), neg_short, alpha).tobytes() == (
            _fit_by_concatenation(np.concatenate([pos_short, pos_long]), neg_short, alpha).tobytes()
        )


def test_learning_leaves_the_earlier_head_as_it_was():
    rng = np.random.default_rng(5)
    state = head.EMPTY_HEAD
    for _ in range(40):  # past the short-term memory into a full reservoir, where a row replaces a slot
        before = state
        copies = {name: np.array(rows) for name, rows in before.memories().items()}
        rows = head.unit_rows(rng.normal(size=(3, 8)))
        state = head.learn(state, rows[:1], rows[1:], short=2, long=4, alpha=0.1, min_samples=1)
        for name, rows_before in before.memories().items():
            np.testing.assert_array_equal(rows_before, copies[name])
            assert not rows_before.flags.writeable and not getattr(state, name).flags.writeable
    assert state.pos_seen > 4 and len(state.pos_long) == 4  # the reservoir was full and offered rows


def test_unit_rows_of_good_rows_are_those_of_the_masked_division():
    rng = np.random.default_rng(2)
    rows = rng.normal(size=(7, 512)).astype(np.float32)
    norms = np.sqrt(np.einsum("ij,ij->i", rows, rows, dtype=np.float64))
    expected = np.zeros_like(rows)
    expected[:] = (rows / norms[:, None]).astype(np.float32)
    assert head.unit_rows(rows).tobytes() == expected.tobytes()
    with_zero = rows.copy()
    with_zero[3] = 0.0
    units = head.unit_rows(with_zero)
    assert not units[3].any() and np.delete(units, 3, axis=0).tobytes() == np.delete(expected, 3, axis=0).tobytes()


def test_empty_faces_are_the_checked_empty_faces():
    fast, checked = Faces.empty(7), Faces(7, np.zeros((0, 4)), np.zeros(0), (), np.zeros(0))
    assert fast.frame_index == checked.frame_index == 7 and fast.names == checked.names == ()
    assert fast.vectors is None and checked.vectors is None and len(fast) == 0
    for name in ("boxes", "scores", "distances"):
        a, b = getattr(fast, name), getattr(checked, name)
        assert a.dtype == b.dtype and a.shape == b.shape and not a.flags.writeable
    with pytest.raises(ValueError):
        fast.boxes[...] = 1.0  # shared by every frame: read-only
