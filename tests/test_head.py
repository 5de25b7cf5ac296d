"""The learned head's maths (carpe/reid/head.py) against hand-computed values."""

import numpy as np
import pytest

from carpe.reid import head
from carpe.reid.head import EMPTY_HEAD, fit, learn, scores, splitmix64, unit_rows


def test_splitmix64_is_the_reference_sequence():
    # splitmix64 seeded with 0: its first two outputs (Steele, Lea and Flood; Vigna's reference code)
    assert splitmix64(0) == 0xE220A8397B1DCDAF
    assert splitmix64(0x9E3779B97F4A7C15) == 0x6E789E6AA1B965F4


def test_ridge_fit_by_hand():
    # X = [[1, 0, 1], [0, 1, 1]] (a bias column), y = [1, 0], c = [1, 1], alpha = 1:
    # (X X^T + I) a = y -> [[3, 1], [1, 3]] a = [1, 0] -> a = [3/8, -1/8]; w = X^T a = [3/8, -1/8, 2/8]
    w = fit(np.array([[1.0, 0.0]]), np.array([[0.0, 1.0]]), alpha=1.0)
    np.testing.assert_allclose(w, [3 / 8, -1 / 8, 2 / 8], rtol=0, atol=1e-15)
    fitted = head.HeadState(weights=w)
    np.testing.assert_allclose(scores(fitted, np.array([[1.0, 0.0], [0.0, 1.0]])), [5 / 8, 1 / 8], atol=1e-15)


def test_class_balanced_dual_equals_the_primal_solution():
    # one target sample against three distractors: c = N / (2 N_label) = [2, 2/3, 2/3, 2/3]
    rng = np.random.default_rng(3)
    pos, neg = rng.normal(size=(1, 5)), rng.normal(size=(3, 5))
    x = np.concatenate([np.concatenate([pos, neg]), np.ones((4, 1))], axis=1)
    c = np.diag([2.0, 2 / 3, 2 / 3, 2 / 3])
    y = np.array([1.0, 0.0, 0.0, 0.0])
    primal = np.linalg.solve(x.T @ c @ x + 0.5 * np.eye(6), x.T @ c @ y)
    np.testing.assert_allclose(fit(pos, neg, alpha=0.5), primal, atol=1e-12)


def test_short_term_memory_lets_go_into_the_reservoir_by_algorithm_r():
    rows = np.eye(5, dtype=np.float32)  # five distinct unit rows r0..r4, learnt one at a time
    state = EMPTY_HEAD
    for k in range(5):
        state = learn(state, rows[[k]], rows[:0], short=2, long=2, alpha=1.0, min_samples=1)
    np.testing.assert_array_equal(state.pos_short, rows[[3, 4]])  # the newest two
    # r0 and r1 filled the reservoir (t = 0, 1); r2 is its t = 2: slot splitmix64(2 ^ salt) % 3 = 2, not < 2
    assert splitmix64(2 ^ head._SALT[1]) % 3 == 2
    np.testing.assert_array_equal(state.pos_long, rows[[0, 1]])
    assert state.pos_seen == 3
    assert not state.fitted  # no negatives yet


def test_zero_and_non_finite_embeddings_are_nobody_and_never_learnt():
    units = unit_rows(np.array([[3.0, 4.0], [0.0, 0.0], [np.nan, 1.0]]))
    np.testing.assert_allclose(units[0], [0.6, 0.8], rtol=1e-6)
    assert not units[1].any() and not units[2].any()
    state = learn(EMPTY_HEAD, units[[1]], units[[2]], short=4, long=4, alpha=1.0, min_samples=1)
    assert state is EMPTY_HEAD  # nothing to learn from
    fitted = head.HeadState(weights=np.array([1.0, 1.0, 0.5]))
    assert scores(fitted, units)[1] == 0.0  # a zero row scores as nobody, not as the bias


def test_scores_are_nan_until_both_labels_have_enough_samples():
    rng = np.random.default_rng(0)
    state = EMPTY_HEAD
    target = unit_rows(rng.normal(size=(1, 16)) + 3.0)
    for _ in range(2):
        state = learn(state, target, unit_rows(rng.normal(size=(2, 16))), short=8, long=8, alpha=0.1, min_samples=3)
    assert np.isnan(scores(state, target)).all()
    state = learn(state, target, unit_rows(rng.normal(size=(2, 16))), short=8, long=8, alpha=0.1, min_samples=3)
    assert state.fitted and scores(state, target)[0] > 0.8


def test_unit_rows_refuses_a_vector_that_is_not_a_matrix():
    with pytest.raises(ValueError, match="expected a"):
        unit_rows(np.zeros(4))


@pytest.mark.parametrize(
    "change", [{"head_alpha": 0.0}, {"head_short": 0}, {"head_min_samples": 0}, {"head_drop_frames": -1}]
)
def test_bad_head_settings_are_refused(change):
    from carpe.config import ReidConfig
    from carpe.reid.carpe_id import CarpeId

    with pytest.raises(ValueError, match="reid.head_"):
        CarpeId(ReidConfig(**change))
