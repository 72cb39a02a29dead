"""Decision-surface lookup against the classifier it was sampled from."""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st

from blepos.core.gpc import GPClassifier
from blepos.core.surface import DecisionSurface, Grid, interp_curves, interp_rows


@pytest.fixture(scope="module")
def fitted():
    r = np.random.default_rng(7)
    n = 200
    X = np.column_stack([r.uniform(-100, -50, n), r.uniform(0.3, 15, n)])
    logit = (X[:, 0] + 75) / 5 - (X[:, 1] - 6) / 2
    y = np.where(r.uniform(size=n) < 1 / (1 + np.exp(-logit)), 1.0, -1.0)
    clf = GPClassifier(n_restarts=1).fit(X, y)
    return clf, DecisionSurface.from_classifier(clf)


def test_lookup_within_001_of_predict_proba_at_default_resolution(fitted, rng):
    clf, surf = fitted
    q = np.column_stack([rng.uniform(-110, -30, 5000), rng.uniform(0, 30, 5000)])
    err = np.abs(surf.lookup(q[:, 0], q[:, 1]) - clf.predict_proba(q))
    assert err.max() < 0.01


def test_exact_at_nodes_and_clamped_outside():
    P = np.array([[0.1, 0.2, 0.3], [0.5, 0.6, 0.9]])
    s = DecisionSurface(P, Grid(-90.0, -80.0, 2), Grid(0.0, 2.0, 3))
    assert s.lookup(-90, 1.0) == pytest.approx(0.2)
    assert s.lookup(-80, 2.0) == pytest.approx(0.9)
    # midpoint of a cell is the mean of its corners (bilinear)
    assert s.lookup(-85, 1.5) == pytest.approx(np.mean([0.2, 0.3, 0.6, 0.9]))
    assert s.lookup(-200, -5) == pytest.approx(0.1)
    assert s.lookup(0, 99) == pytest.approx(0.9)


def test_slice_then_interp_equals_lookup(fitted, rng):
    _, surf = fitted
    T, N, K = 3, 50, 4
    rssi = rng.uniform(-105, -40, (T, K))
    d = rng.uniform(0, 35, (T, N, K))
    curves = surf.slice_at(rssi.ravel()).reshape(T, K, -1)
    p = interp_curves(curves, surf.distance_grid, d)
    np.testing.assert_allclose(p, surf.lookup(rssi[:, None, :], d), atol=1e-12)


def test_float32_interpolation_agrees_and_clamps_at_the_last_node(rng):
    """float32 distances interpolate in float32: within 2e-5 of float64 (the cell position
    u = d / step, up to 121 here, carries float32's 6e-8 relative error, times a slope of up to 1
    per cell for these random curves), and at or beyond the last node the curve's last value. In
    float32 the float64 clamp (G - 1)(1 - 1e-12) rounds to G - 1, whose upper neighbour is past the
    end of the last row: the clamp must be the float32 just below G - 1."""
    T, N, K, G = 3, 40, 4, 122
    grid = Grid(0.0, 12.1, G)
    curves = rng.uniform(0.0, 1.0, (T, K, G))
    curves[:, :, -1] = 0.25
    curves[:, :, 0] = 0.75  # the next row's first value, where a clamp at G - 1 looks for the upper neighbour
    d = rng.uniform(-1.0, 13.0, (T, N, K))
    d[:, 0, :] = 12.1
    d[:, 1, :] = 1e6
    p64 = interp_curves(curves, grid, d)
    p32 = interp_curves(curves.astype(np.float32), grid, d.astype(np.float32))
    assert p32.dtype == np.float32
    np.testing.assert_allclose(p32, p64, atol=2e-5)
    np.testing.assert_allclose(p32[:, :2, :], 0.25, atol=1e-5)


@pytest.mark.parametrize("dtype", [np.float64, np.float32])
def test_rows_of_one_table_give_the_curves_interpolation_bit_for_bit(fitted, rng, dtype):
    """A run's readings sliced once into a table of distinct RSSI levels (the paper experiment's
    -C filters): picking each epoch's rows gives exactly the numbers of slicing per epoch."""
    _, surf = fitted
    T, N, K = 2, 60, 5
    levels = np.arange(-105.0, -40.0)  # whole dBm, as BLE reports
    rows = rng.integers(0, len(levels), (T, K))
    d = rng.uniform(-1.0, 35.0, (T, N, K)).astype(dtype)
    p = interp_rows(surf.slice_at(levels).astype(dtype), surf.distance_grid, rows, d)
    per_epoch = surf.slice_at(levels[rows].ravel()).reshape(T, K, -1).astype(dtype)
    assert p.dtype == dtype
    np.testing.assert_array_equal(p, interp_curves(per_epoch, surf.distance_grid, d))


@settings(max_examples=50, deadline=None)
@given(st.floats(-300, 300), st.floats(-100, 100))
def test_lookup_is_a_probability(r, d):
    P = np.random.default_rng(0).uniform(size=(5, 7))
    s = DecisionSurface(P, Grid(-100.0, -40.0, 5), Grid(0.0, 12.0, 7))
    v = s.lookup(r, d)
    assert 0.0 <= v <= 1.0


def test_round_trip_arrays(fitted):
    _, surf = fitted
    back = DecisionSurface.from_arrays(surf.to_arrays())
    np.testing.assert_array_equal(back.P, surf.P)
    assert back.rssi_grid == surf.rssi_grid and back.distance_grid == surf.distance_grid


def test_bad_surface_rejected():
    with pytest.raises(ValueError):
        DecisionSurface(np.full((2, 2), 1.5), Grid(0, 1, 2), Grid(0, 1, 2))
    with pytest.raises(ValueError):
        Grid(1.0, 0.0, 5)
