"""Hand-computed values for CARPE-ID's equations (1)-(6) and a short DEMA sequence."""

import math

import numpy as np
import pytest

from carpe.config import paper_reid
from carpe.reid import maths
from carpe.reid.carpe_id import CarpeId, ReidState


def test_eq1_statistical_distance_by_hand():
    # z = ((1-0)/1, (2-0)/2) = (1, 1): d = sqrt((1 + 1) / 2) = 1
    assert maths.statistical_distance(np.array([1.0, 2.0]), np.zeros(2), np.array([1.0, 2.0]), 1e-6) == pytest.approx(
        1.0
    )
    # z = (3, 0, 0, 0): d = sqrt(9 / 4) = 1.5
    assert maths.statistical_distance(np.array([3.0, 0, 0, 0]), np.zeros(4), np.ones(4), 1e-6) == pytest.approx(1.5)


def test_eq1_sigma_floor_replaces_zero_sigma():
    # sigma = 0 (the paper's initial value) is floored at 0.5: z = (2, 2), d = 2
    assert maths.statistical_distance(np.ones(2), np.zeros(2), np.zeros(2), 0.5) == pytest.approx(2.0)
    rows = maths.statistical_distances(np.array([[1.0, 1.0], [0.0, 0.5]]), np.zeros(2), np.zeros(2), 0.5)
    # second row: z = (0, 1): d = sqrt(1/2)
    np.testing.assert_allclose(rows, [2.0, math.sqrt(0.5)])


def test_eq4_alpha_damp_and_its_clamp():
    assert maths.alpha_damp(3, 1.0) == pytest.approx(2 / 4)  # N_damp = 3
    assert maths.alpha_damp(10, 0.5) == pytest.approx(2 / 6)  # N_damp = 5
    # N * Delta < 1 gives 2 / (0.5 + 1) = 1.33 > 1 in the paper's formula: clamped to 1
    assert maths.alpha_damp(1, 0.5) == 1.0
    assert maths.alpha_damp(0, 1.0) == 1.0
    assert maths.alpha_damp(1, 0.5, alpha_max=2.0) == pytest.approx(4 / 3)


def test_eq3_dema():
    assert maths.dema(10.0, 20.0, 0.25) == pytest.approx(12.5)
    np.testing.assert_allclose(maths.dema(np.array([0.0, 4.0]), np.array([4.0, 0.0]), 0.5), [2.0, 2.0])


def test_eq5_delta_f():
    assert maths.delta_features(0.6) == pytest.approx(0.3)
    assert maths.delta_features(2.0) == 1.0
    assert maths.delta_features(5.0) == 1.0


def test_eq6_delta_lambda():
    assert maths.delta_threshold(1.0, 4.0) == 1.0  # 2 * 1/4 = 0.5 -> max(1, 0.5)
    assert maths.delta_threshold(3.0, 2.0) == pytest.approx(3.0)  # 2 * 3/2
    assert maths.delta_threshold(3.0, 0.0) == 1.0  # undefined threshold: neutral


def test_eq2_threshold():
    assert maths.threshold(1.2, 0.3) == pytest.approx(1.8)
    assert maths.threshold(1.2, 0.3, k=3.0) == pytest.approx(2.1)


def test_short_dema_sequence_of_the_target_model_by_hand():
    """Init with x0, then two frames kept by MOT ID; every number below is worked out by hand."""
    reid = CarpeId(paper_reid(sigma_floor=1.0, n_max=100, threshold_k=2.0, warmup_updates=1))
    state = CarpeId.select(ReidState(), 1)
    ids, boxes = np.array([1]), np.array([[0.0, 0, 10, 20]])

    state, out = reid.step(state, ids, boxes, np.array([[0.0, 0.0]]))
    assert out.event == "init" and out.source == "mot"
    np.testing.assert_array_equal(state.mu, [0.0, 0.0])
    np.testing.assert_array_equal(state.var, [0.0, 0.0])
    assert state.lambda_d is None and state.n_f == 1

    # Frame 1, x1 = (1, 1): d = sqrt(((1/1)^2 + (1/1)^2) / 2) = 1 (sigma floored at 1).
    # Delta_f = min(1, 1/2) = 0.5; alpha_f = 2 / (1 * 0.5 + 1) = 1.33 -> clamped to 1.
    # mu = x1 = (1, 1); var = (x1 - mu_old)^2 = (1, 1).
    # First threshold update: mu_d = d = 1, var_d = 0, lambda_d = 1 + 2 * 0 = 1.
    state, out = reid.step(state, ids, boxes, np.array([[1.0, 1.0]]))
    assert out.distance == pytest.approx(1.0)
    np.testing.assert_allclose(state.mu, [1.0, 1.0])
    np.testing.assert_allclose(state.var, [1.0, 1.0])
    assert (state.mu_d, state.var_d, state.lambda_d) == pytest.approx((1.0, 0.0, 1.0))

    # Frame 2, x2 = (1, 3): d = sqrt((0^2 + (2/1)^2) / 2) = sqrt(2).
    d = math.sqrt(2.0)
    # Delta_f = min(1, sqrt(2)/2) = 0.70711; alpha_f = 2 / (2 * 0.70711 + 1) = 0.828427
    alpha_f = 2.0 / (2.0 * (math.sqrt(2.0) / 2.0) + 1.0)
    assert alpha_f == pytest.approx(0.828427, abs=1e-6)
    # var sample = (x2 - mu)^2 = (0, 4); mu = (1, 1 + 2 alpha_f); var = (1 - alpha_f, 4 alpha_f + (1 - alpha_f))
    # Delta_lambda = max(1, 2 sqrt(2) / 1) = 2.828427; alpha_d = 2 / (1 * 2.828427 + 1) = 0.522408
    alpha_d = 2.0 / (2.0 * math.sqrt(2.0) + 1.0)
    assert alpha_d == pytest.approx(0.522408, abs=1e-6)
    # mu_d = alpha_d sqrt(2) + (1 - alpha_d) 1 = 1.216388; var_d = alpha_d (sqrt(2) - 1)^2 = 0.089631
    # lambda_d = 1.216388 + 2 sqrt(0.089631) = 1.815156
    state, out = reid.step(state, ids, boxes, np.array([[1.0, 3.0]]))
    assert out.distance == pytest.approx(d)
    assert out.threshold == pytest.approx(1.0)  # the threshold in force when deciding
    np.testing.assert_allclose(state.mu, [1.0, 2.656854], atol=1e-6)
    np.testing.assert_allclose(state.var, [0.171573, 3.485281], atol=1e-6)
    assert state.mu_d == pytest.approx(1.216388, abs=1e-6)
    assert state.var_d == pytest.approx(0.089631, abs=1e-6)
    assert state.lambda_d == pytest.approx(1.815156, abs=2e-6)
    assert (state.n_f, state.n_d) == (3, 2)


def test_paper_variance_readings_are_available():
    """distance_scale / threshold_scale = "variance" reproduce the pseudo-code literally."""
    reid = CarpeId(paper_reid(sigma_floor=1.0, distance_scale="variance", threshold_scale="variance", warmup_updates=1))
    state = CarpeId.select(ReidState(), 1)
    ids, boxes = np.array([1]), np.array([[0.0, 0, 10, 20]])
    for x in ([0.0, 0.0], [1.0, 1.0], [1.0, 3.0]):
        state, _ = reid.step(state, ids, boxes, np.array([x]))
    # lambda_d = mu_d + 2 var_d (not 2 sqrt(var_d)) with the same mu_d / var_d as above
    assert state.lambda_d == pytest.approx(1.216388 + 2 * 0.089631, abs=1e-6)


def test_n_counter_is_capped_at_n_max():
    reid = CarpeId(paper_reid(n_max=3, warmup_updates=1))
    state = CarpeId.select(ReidState(), 1)
    for k in range(8):
        state, _ = reid.step(state, np.array([1]), np.array([[0.0, 0, 10, 20]]), np.array([[k * 0.01, 0.0]]))
    assert state.n_f == 3 and state.n_d == 3


def test_state_round_trips_through_json_exactly():
    import json

    reid = CarpeId(paper_reid(warmup_updates=1))
    state = CarpeId.select(ReidState(), 1)
    rng = np.random.default_rng(0)
    for _ in range(5):
        state, _ = reid.step(
            state, np.array([1, 2]), np.array([[0.0, 0, 10, 20], [50, 0, 60, 20]]), rng.normal(size=(2, 8))
        )
    restored = ReidState.from_dict(json.loads(json.dumps(state.to_dict())))
    assert restored == state
    np.testing.assert_array_equal(restored.mu, state.mu)
    assert restored.blacklist == ((2, 0),)
