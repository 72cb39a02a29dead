"""Path-loss model and fits (Sec. IV-B, Table I); the range likelihoods are tested in test_pf.py.

References: the simulated truth (fits), the empirical spread over repeated
fits (standard errors), algebra (inverse, d0).
"""

from __future__ import annotations

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from blepos.core.pathloss import (
    PathLossFit,
    PathLoss,
    fit_pathloss,
    fit_per_anchor,
)

TRUE = PathLoss(a_dbm=-64.53, gamma=1.72, d0_m=1.78, sigma_db=4.0)


def simulate(rng, n, model=TRUE, d_lo=0.5, d_hi=20.0):
    distance_m = np.exp(rng.uniform(np.log(d_lo), np.log(d_hi), n))
    rssi_dbm = model.mean_dbm(distance_m) + rng.normal(0.0, model.sigma_db, n)
    return rssi_dbm, distance_m


# --- model -------------------------------------------------------------------------


def test_defaults_are_table_one():
    m = PathLoss()
    assert (m.a_dbm, m.gamma, m.d0_m) == (-64.53, 1.72, 1.78)
    assert m.sigma_db > 0


def test_physical_sign_rssi_falls_with_distance():
    m = PathLoss()
    d = np.array([0.5, 1.78, 5.0, 20.0])
    r = m.mean_dbm(d)
    assert np.all(np.diff(r) < 0)
    assert r[1] == pytest.approx(m.a_dbm)
    # 10 gamma dB per decade
    assert m.mean_dbm(17.8) == pytest.approx(m.a_dbm - 10 * m.gamma)


@settings(max_examples=60, deadline=None)
@given(
    a=st.floats(-90, -30),
    gamma=st.floats(0.5, 5.0),
    d0=st.floats(0.1, 5.0),
    d=st.lists(st.floats(0.05, 100.0), min_size=1, max_size=20),
)
def test_range_inverts_rssi(a, gamma, d0, d):
    m = PathLoss(a_dbm=a, gamma=gamma, d0_m=d0)
    d = np.array(d)
    np.testing.assert_allclose(m.range_m(m.mean_dbm(d)), d, rtol=1e-12)
    r = m.mean_dbm(d)
    np.testing.assert_allclose(m.mean_dbm(m.range_m(r)), r, rtol=0, atol=1e-10)


def test_vectorised_shapes():
    m = PathLoss()
    d = np.full((3, 5), 2.0)
    assert m.mean_dbm(d).shape == (3, 5)
    assert m.range_m(np.full((4, 2), -70.0)).shape == (4, 2)
    assert np.ndim(m.mean_dbm(3.0)) == 0


def test_dict_round_trip_uses_schema_names():
    m = PathLoss(a_dbm=-60.0, gamma=2.1, d0_m=1.0, sigma_db=3.5)
    d = m.to_dict()
    assert set(d) == {"a_dbm", "gamma", "d0_m", "sigma_db"}
    assert all(type(v) is float for v in d.values())
    assert PathLoss.from_dict(d) == m
    with pytest.raises(ValueError, match="unknown"):
        PathLoss.from_dict({**d, "A": 1.0})


def test_model_validation():
    with pytest.raises(ValueError):
        PathLoss(d0_m=0.0)
    with pytest.raises(ValueError):
        PathLoss(sigma_db=-1.0)
    with pytest.raises(ValueError):
        PathLoss(a_dbm=float("nan"))


# --- d0 is not identifiable ----------------------------------------------------------


def test_with_d0_is_the_same_curve():
    m = PathLoss()
    m2 = m.with_d0(1.0)
    d = np.geomspace(0.3, 30, 50)
    np.testing.assert_allclose(m2.mean_dbm(d), m.mean_dbm(d), atol=1e-12)
    assert m2.a_dbm == pytest.approx(m.a_dbm + 10 * m.gamma * np.log10(1.78))


def test_fit_d0_refused_as_unidentifiable(rng):
    rssi, dist = simulate(rng, 50)
    with pytest.raises(ValueError, match="identifiable"):
        fit_pathloss(rssi, dist, fit_d0=True)


def test_d0_only_shifts_a(rng):
    # Fits at two reference distances give the same gamma, residuals and curve;
    # a_dbm differs by exactly 10 gamma log10(d0'/d0).
    rssi, dist = simulate(rng, 200)
    f1 = fit_pathloss(rssi, dist, d0_m=1.78)
    f2 = fit_pathloss(rssi, dist, d0_m=1.0)
    assert f2.model.gamma == pytest.approx(f1.model.gamma, rel=1e-9)
    assert f2.rmse_db == pytest.approx(f1.rmse_db, rel=1e-9)
    assert f2.model.a_dbm == pytest.approx(f1.model.with_d0(1.0).a_dbm, abs=1e-8)


# --- fits ------------------------------------------------------------------------------


@pytest.mark.parametrize("loss", ["linear", "soft_l1", "huber"])
def test_fit_recovers_truth_within_standard_errors(rng, loss):
    rssi, dist = simulate(rng, 400)
    fit = fit_pathloss(rssi, dist, loss=loss)
    assert isinstance(fit, PathLossFit)
    assert fit.converged and fit.n == 400
    # 5 SE: failure probability ~1e-6 per check, whatever the seed.
    assert abs(fit.model.a_dbm - TRUE.a_dbm) < 5 * fit.a_dbm_se
    assert abs(fit.model.gamma - TRUE.gamma) < 5 * fit.gamma_se
    assert fit.model.d0_m == TRUE.d0_m
    # sigma from 400 residuals: relative SE ~ 3.5 % (linear), ~6 % (MAD)
    assert fit.sigma_db == pytest.approx(TRUE.sigma_db, rel=0.3)
    assert fit.model.sigma_db == fit.sigma_db


def test_linear_fit_matches_closed_form_least_squares(rng):
    rssi, dist = simulate(rng, 100)
    X = np.column_stack([np.ones(100), -10 * np.log10(dist / 1.78)])
    beta, *_ = np.linalg.lstsq(X, rssi, rcond=None)
    resid = rssi - X @ beta
    s2 = resid @ resid / (100 - 2)
    se = np.sqrt(np.diag(s2 * np.linalg.inv(X.T @ X)))
    fit = fit_pathloss(rssi, dist)
    np.testing.assert_allclose([fit.model.a_dbm, fit.model.gamma], beta, rtol=1e-9)
    np.testing.assert_allclose([fit.a_dbm_se, fit.gamma_se], se, rtol=1e-9)
    assert fit.sigma_db == pytest.approx(np.sqrt(s2), rel=1e-9)
    assert fit.rmse_db == pytest.approx(np.sqrt(np.mean(resid**2)), rel=1e-9)


@pytest.mark.parametrize("loss", ["linear", "huber"])
def test_standard_errors_match_empirical_spread(rng, loss):
    n, reps = 80, 200
    dist = np.exp(rng.uniform(np.log(0.5), np.log(20.0), n))  # fixed design
    est, se = [], []
    for _ in range(reps):
        rssi = TRUE.mean_dbm(dist) + rng.normal(0.0, TRUE.sigma_db, n)
        f = fit_pathloss(rssi, dist, loss=loss)
        est.append([f.model.a_dbm, f.model.gamma])
        se.append([f.a_dbm_se, f.gamma_se])
    ratio = np.std(est, axis=0, ddof=1) / np.sqrt(np.mean(np.square(se), axis=0))
    # sd of an sd estimate from 200 reps is ~5 %: the band is > 4 of those.
    assert np.all((ratio > 0.75) & (ratio < 1.3)), ratio


@pytest.mark.parametrize("loss", ["soft_l1", "huber"])
def test_robust_fit_resists_nlos_outliers(rng, loss):
    n = 500
    rssi, dist = simulate(rng, n)
    out = rng.random(n) < 0.2  # 20 % NLOS readings, 20-30 dB weaker
    rssi = rssi - out * rng.uniform(20.0, 30.0, n)
    grid = np.geomspace(0.5, 20.0, 50)

    def curve_err(fit):
        return np.sqrt(np.mean((fit.model.mean_dbm(grid) - TRUE.mean_dbm(grid)) ** 2))

    lin = fit_pathloss(rssi, dist, loss="linear")
    rob = fit_pathloss(rssi, dist, loss=loss)
    assert rob.converged
    # linear bias ~0.2 x 25 = 5 dB; the robust loss caps each outlier's pull
    assert curve_err(rob) < 0.6 * curve_err(lin)
    assert abs(rob.sigma_db - TRUE.sigma_db) < abs(lin.sigma_db - TRUE.sigma_db)


def test_fit_input_validation():
    d = np.array([1.0, 2.0, 3.0, 4.0])
    r = np.array([-60.0, -65.0, -68.0, -70.0])
    with pytest.raises(ValueError, match="distance"):
        fit_pathloss(r, np.array([1.0, 0.0, 3.0, 4.0]))
    with pytest.raises(ValueError, match="distance"):
        fit_pathloss(r, np.array([1.0, -2.0, 3.0, 4.0]))
    with pytest.raises(ValueError, match="distance"):
        fit_pathloss(r, np.array([1.0, np.inf, 3.0, 4.0]))
    with pytest.raises(ValueError, match="rssi"):
        fit_pathloss(np.array([-60.0, np.nan, -68.0, -70.0]), d)
    with pytest.raises(ValueError, match="at least 3"):
        fit_pathloss(r[:2], d[:2])
    with pytest.raises(ValueError, match="equal"):
        fit_pathloss(r, np.full(4, 2.0))
    with pytest.raises(ValueError, match="loss"):
        fit_pathloss(r, d, loss="cauchy_typo")
    with pytest.raises(ValueError, match="same length"):
        fit_pathloss(r, d[:3])


def test_max_nfev_reports_non_convergence(rng):
    rssi, dist = simulate(rng, 100)
    rssi[:20] -= 25.0
    fit = fit_pathloss(rssi, dist, loss="soft_l1", max_nfev=1)
    assert not fit.converged
    assert isinstance(fit.message, str) and fit.message


def test_fit_per_anchor_with_fallback(rng):
    models = {
        "A": PathLoss(a_dbm=-60.0, gamma=2.0, sigma_db=3.0),
        "B": PathLoss(a_dbm=-70.0, gamma=1.5, sigma_db=3.0),
    }
    ids, rs, ds = [], [], []
    for name, m in models.items():
        r, d = simulate(rng, 300, model=m)
        ids += [name] * 300
        rs.append(r)
        ds.append(d)
    r, d = simulate(rng, 4, model=models["A"])  # "C": too few points
    ids += ["C"] * 4
    rs.append(r)
    ds.append(d)
    ids, rs, ds = np.array(ids), np.concatenate(rs), np.concatenate(ds)

    fits = fit_per_anchor(ids, rs, ds, min_points=10)
    assert list(fits) == ["A", "B", "C"]
    for name, m in models.items():
        f = fits[name]
        assert not f.is_fallback and f.n == 300
        assert abs(f.model.a_dbm - m.a_dbm) < 5 * f.a_dbm_se
        assert abs(f.model.gamma - m.gamma) < 5 * f.gamma_se
    assert fits["C"].is_fallback
    pooled = fit_pathloss(rs, ds)
    assert fits["C"].model == pooled.model and fits["C"].n == ids.size

    given_fallback = fits["A"]
    fits2 = fit_per_anchor(ids, rs, ds, min_points=10, fallback=given_fallback)
    assert fits2["C"].is_fallback and fits2["C"].model == given_fallback.model
    assert not fits2["A"].is_fallback
