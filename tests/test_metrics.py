"""Position-error and ROC metrics (Sec. VI-A, Sec. IV-C).

Reference for the AUC: the Mann-Whitney statistic by brute force over all
positive-negative pairs (ties count 1/2), independent of the ROC code.
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blepos.core.metrics import (
    auc,
    choose_threshold,
    error_cdf,
    mean_se,
    percentiles,
    position_errors,
    rmse,
    roc_auc,
    roc_curve,
)


def mann_whitney_auc(y_pos: np.ndarray, score: np.ndarray) -> float:
    sp = score[y_pos]
    sn = score[~y_pos]
    wins = 0.0
    for a in sp:
        for b in sn:
            wins += 1.0 if a > b else 0.5 if a == b else 0.0
    return wins / (sp.size * sn.size)


# --- position errors ------------------------------------------------------------------


def test_position_errors_and_rmse():
    true = np.array([[0.0, 0.0], [1.0, 1.0], [2.0, 0.0]])
    est = np.array([[3.0, 4.0], [1.0, 1.0], [2.0, -1.0]])
    np.testing.assert_allclose(position_errors(est, true), [5.0, 0.0, 1.0])
    assert rmse(est, true) == pytest.approx(np.sqrt((25 + 0 + 1) / 3))
    with pytest.raises(ValueError):
        position_errors(est[:2], true)
    with pytest.raises(ValueError):
        position_errors(np.array([[np.nan, 0.0]]), np.array([[0.0, 0.0]]))


def test_error_cdf_and_percentiles(rng):
    e = rng.exponential(2.0, 1001)
    xs, cdf = error_cdf(e)
    assert np.all(np.diff(xs) >= 0) and cdf[-1] == 1.0 and cdf[0] == pytest.approx(1 / 1001)
    p = percentiles(e)
    assert set(p) == {50, 90, 95}
    assert p[50] == pytest.approx(np.median(e))
    assert p[50] <= p[90] <= p[95]
    # with 1001 points the 90th percentile is the order statistic xs[900], where the CDF is 901/1001
    assert p[90] == xs[900]
    assert cdf[900] == pytest.approx(901 / 1001)


def test_mean_se():
    m, se = mean_se([1.0, 2.0, 3.0, 4.0])
    assert m == 2.5
    assert se == pytest.approx(np.sqrt(np.var([1, 2, 3, 4], ddof=1) / 4))
    m1, se1 = mean_se([7.0])
    assert m1 == 7.0 and np.isnan(se1)
    with pytest.raises(ValueError):
        mean_se([])


# --- ROC ------------------------------------------------------------------------------


def test_roc_small_example_by_hand():
    y = np.array([1, 1, -1, 1, -1, -1])
    s = np.array([0.9, 0.8, 0.8, 0.5, 0.3, 0.1])
    fpr, tpr, thr = roc_curve(y, s)
    np.testing.assert_array_equal(thr, [np.inf, 0.9, 0.8, 0.5, 0.3, 0.1])
    np.testing.assert_allclose(tpr, [0, 1 / 3, 2 / 3, 1, 1, 1])
    np.testing.assert_allclose(fpr, [0, 0, 1 / 3, 1 / 3, 2 / 3, 1])
    # pairs: 9, of which 0.8-vs-0.8 is a tie: (7 + 0.5) / 9
    assert roc_auc(y, s) == pytest.approx(7.5 / 9)
    assert roc_auc(y, s) == pytest.approx(mann_whitney_auc(y == 1, s))


def test_label_conventions_agree(rng):
    y01 = rng.integers(0, 2, 60)
    y01[:2] = [0, 1]
    s = rng.normal(size=60) + y01
    a = roc_auc(y01, s)
    assert roc_auc(2 * y01 - 1, s) == a
    assert roc_auc(y01.astype(bool), s) == a
    with pytest.raises(ValueError):
        roc_auc(np.array([0, 1, 2]), np.array([0.1, 0.2, 0.3]))
    with pytest.raises(ValueError, match="both classes"):
        roc_curve(np.ones(5), np.arange(5.0))


def test_perfect_and_reversed_classifier():
    y = np.array([-1, -1, -1, 1, 1])
    s = np.array([0.1, 0.2, 0.3, 0.7, 0.9])
    assert roc_auc(y, s) == 1.0
    assert roc_auc(y, -s) == 0.0
    assert roc_auc(y, np.zeros(5)) == 0.5


def test_auc_matches_mann_whitney_with_ties(rng):
    for _ in range(20):
        n = int(rng.integers(2, 80))
        y = rng.integers(0, 2, n).astype(bool)
        y[0], y[1] = True, False
        s = np.round(rng.normal(size=n) + 0.7 * y, 1)  # rounding makes ties
        assert roc_auc(y, s) == pytest.approx(mann_whitney_auc(y, s), abs=1e-12)


@settings(max_examples=100, deadline=None)
@given(
    data=st.lists(st.tuples(st.booleans(), st.integers(-5, 5)), min_size=2, max_size=40).filter(
        lambda xs: any(b for b, _ in xs) and not all(b for b, _ in xs)
    )
)
def test_roc_properties(data):
    y = np.array([b for b, _ in data])
    s = np.array([float(v) for _, v in data])
    fpr, tpr, thr = roc_curve(y, s)
    assert fpr[0] == tpr[0] == 0.0 and fpr[-1] == tpr[-1] == 1.0
    assert np.all(np.diff(fpr) >= 0) and np.all(np.diff(tpr) >= 0)
    assert np.all(np.diff(thr) < 0)
    a = auc(fpr, tpr)
    assert 0.0 <= a <= 1.0
    assert a == pytest.approx(mann_whitney_auc(y, s), abs=1e-12)


def test_auc_trapezoid_and_direction():
    assert auc([0, 0.5, 1], [0, 1, 1]) == pytest.approx(0.75)
    assert auc([1, 0.5, 0], [1, 1, 0]) == pytest.approx(0.75)
    with pytest.raises(ValueError, match="monotone"):
        auc([0, 1, 0.5], [0, 1, 1])


def test_choose_threshold():
    y = np.array([1, 1, -1, 1, -1, -1])
    s = np.array([0.9, 0.8, 0.8, 0.5, 0.3, 0.1])
    fpr, tpr, thr = roc_curve(y, s)
    # J = tpr - fpr: [0, 1/3, 1/3, 2/3, 1/3, 0] -> threshold 0.5
    assert choose_threshold(fpr, tpr, thr) == 0.5
    assert choose_threshold(fpr, tpr, thr, method="target_fpr", target_fpr=0.0) == 0.9
    assert choose_threshold(fpr, tpr, thr, method="target_fpr", target_fpr=0.34) == 0.5
    assert choose_threshold(fpr, tpr, thr, method="target_fpr", target_fpr=1.0) == 0.5  # first of the tpr = 1 points
    with pytest.raises(ValueError):
        choose_threshold(fpr, tpr, thr, method="f1")
    with pytest.raises(ValueError):
        choose_threshold(fpr, tpr, thr, method="target_fpr", target_fpr=1.5)


def test_choose_threshold_consistent_with_rates(rng):
    y = rng.integers(0, 2, 300).astype(bool)
    y[:2] = [True, False]
    s = rng.normal(size=300) + 1.5 * y
    fpr, tpr, thr = roc_curve(y, s)
    t = choose_threshold(fpr, tpr, thr, method="target_fpr", target_fpr=0.1)
    pred = s >= t
    assert np.mean(pred[~y]) <= 0.1
    # no other threshold with fpr <= 0.1 has a higher tpr
    for ti in np.unique(s):
        p = s >= ti
        if np.mean(p[~y]) <= 0.1:
            assert np.mean(p[y]) <= np.mean(pred[y]) + 1e-12
