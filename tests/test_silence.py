"""Silent anchors (blepos.engine.silence, measurement.Silence): the censored reading's probability against
scipy.stats, the epoch offset it moves with, which anchors count as on the air, the floor, the
truncated-normal correction of self-calibration against scipy's truncnorm, and a sparse simulated house
where the silences carry the position."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import stats

from blepos.core.pathloss import PathLoss
from blepos.engine import Engine, EngineParams, Geometry
from blepos.engine.measurement import Silence
from blepos.engine.selfcal import SelfCalibration
from blepos.engine.silence import AirTime, SilenceSettings
from blepos.engine.tracker import Tracker, run_track

ANCHORS = np.array([[0.0, 0.0, 2.5], [10.0, 0.0, 2.0], [0.0, 8.0, 2.5], [10.0, 8.0, 1.5]])
IDS = ("a", "b", "c", "d")
HEIGHT = 1.2


def _engine(spec: str, **kw) -> Engine:
    per = PathLoss(np.array([-55.0, -60.0, -58.0, -62.0]), np.array([2.0, 2.4, 1.8, 2.2]),
                   np.array([5.0, 6.0, 4.0, 7.0]), 1.78)
    glob = PathLoss(np.full(4, -58.0), np.full(4, 2.1), np.full(4, 6.0), 1.78)
    params = dataclasses.replace(EngineParams(IDS, glob, per, fitted=True), **kw)
    return Engine(spec, params, Geometry(IDS, ANCHORS, (0.0, 10.0, 0.0, 8.0), np.zeros((0, 4)), HEIGHT))


def _cloud(rng, n=9):
    X = np.zeros((1, n, 4))
    X[0, :, 0] = rng.uniform(0, 10, n)
    X[0, :, 2] = rng.uniform(0, 8, n)
    return X


def _mu(eng: Engine, X, k: int) -> np.ndarray:
    """Anchor k's mean RSSI at each particle, from the path-loss formula."""
    pl = eng.params.anchor_pl
    d = np.array([math.dist((x[0], x[2], HEIGHT), ANCHORS[k]) for x in X[0]])
    return pl.a_dbm[k] - 10.0 * pl.gamma[k] * np.log10(d / pl.d0_m)


def test_a_silent_anchor_adds_the_probability_of_not_hearing_it_tempered(rng):
    """PFL+per-anchor+tuned: with anchors 1 and 3 silent, the log-likelihood grows by
    sum_j log(1 - hear_j Phi((mu_j(x) - floor) / s_j)) / T (scipy.stats.norm.cdf, the path-loss formula)."""
    eng = _engine("PFL+per-anchor+tuned", temperature=3.0, outlier_share=0.1)
    idx, r, mask = np.array([[0, 2]]), np.array([[-70.0, -66.0]]), np.ones((1, 2), bool)
    sil = Silence(np.array([[1, 3]]), np.ones((1, 2), bool), -88.0, np.array([[0.8, 0.6]]))
    X = _cloud(rng)
    plain = eng.loglik(idx, np.ones((1, 2)), r, mask)(X)[0]
    got = eng.loglik(idx, np.ones((1, 2)), r, mask, silence=sil)(X)[0]
    s = eng.params.anchor_pl.sigma_db
    want = sum(np.log(1.0 - h * stats.norm.cdf((_mu(eng, X, k) - (-88.0)) / s[k])) for k, h in ((1, 0.8), (3, 0.6)))
    # the kernel's Phi is the logistic approximation (test_kernels): within 1.42e-4 h / (1 - h) a silence
    np.testing.assert_allclose(got - plain, want / 3.0, rtol=0, atol=(5.7e-4 + 2.2e-4) / 3.0)
    assert np.ptp(got - plain) > 0.1  # the silences do tell the particles apart


def test_with_relative_a_silent_anchors_mean_moves_with_the_epoch_offset(rng):
    """+relative: the heard readings' offset c(x) = sum_k w_k (r_k - mu_k(x)) / sum_k w_k (w = 1 / s^2, the
    flat-prior offset's posterior mean) shifts the silent anchor's mean to mu_j(x) + c(x). A masked slot
    (the second epoch's padding) adds nothing."""
    eng = _engine("PFL+per-anchor+relative+tuned", temperature=1.0, outlier_share=0.0)
    idx, r, mask = np.array([[0, 2, 3]]), np.array([[-72.0, -66.0, -81.0]]), np.ones((1, 3), bool)
    sil = Silence(np.array([[1, 0]]), np.array([[True, False]]), -85.0, np.array([[0.8, 0.8]]))
    X = _cloud(rng)
    plain = eng.loglik(idx, np.ones((1, 3)), r, mask)(X)[0]
    got = eng.loglik(idx, np.ones((1, 3)), r, mask, silence=sil)(X)[0]
    s = eng.params.anchor_pl.sigma_db
    w = 1.0 / s[[0, 2, 3]] ** 2
    c = sum(wk * (rk - _mu(eng, X, k)) for wk, rk, k in zip(w, r[0], (0, 2, 3))) / w.sum()
    want = np.log(1.0 - 0.8 * stats.norm.cdf((_mu(eng, X, 1) + c - (-85.0)) / s[1]))
    np.testing.assert_allclose(got - plain, want, rtol=0, atol=5.7e-4)


def test_only_self_calibrating_filters_score_silence():
    """Self-calibration takes the truncation bias out of the level it learns; a fitted or site-file line
    alone is not corrected, and the paper's filters stay the paper's."""
    assert _engine("PFL+per-anchor+selfcal+tuned").scores_silence
    assert not _engine("PFL+per-anchor+tuned").scores_silence
    assert not _engine("PFL+per-anchor+relative+tuned").scores_silence
    assert not _engine("PFG-C").scores_silence
    assert not _engine("PFL").scores_silence


def _observe(air: AirTime, t: float, anchors, rssi) -> None:
    idx = np.array([anchors])
    air.observe(np.array([t]), idx, np.ones(idx.shape, bool), np.array([rssi], float))


def test_an_anchor_is_on_the_air_while_some_target_heard_it_within_the_window():
    air = AirTime(4, SilenceSettings(window_s=60.0, min_readings=1))
    _observe(air, 0.0, [0, 1, 2], [-60.0, -70.0, -80.0])
    _observe(air, 50.0, [0], [-61.0])
    one = (np.array([[0]]), np.ones((1, 1), bool))
    s = air.silence(np.array([55.0]), *one)
    assert s.idx[s.mask].tolist() == [1, 2]  # 3 was never heard: it may be switched off
    s = air.silence(np.array([100.0]), *one)
    assert s is None  # 1 and 2 were last heard 100 s ago: no longer counted
    # epochs of a batch each get their own silent anchors, padded
    _observe(air, 100.0, [3], [-75.0])
    s = air.silence(np.array([101.0, 101.0]), np.array([[0, 3], [3, 0]]), np.array([[True, True], [True, False]]))
    assert [s.idx[t][s.mask[t]].tolist() for t in range(2)] == [[], [0]]


def test_the_floor_is_a_low_quantile_of_the_levels_heard_and_waits_for_enough_of_them():
    air = AirTime(1, SilenceSettings(floor_quantile=0.05, min_readings=100))
    levels = np.arange(-99.0, 1.0)  # 100 readings, one at each level from -99 to 0 dBm
    air.observe(np.zeros(99), np.zeros((99, 1), np.intp), np.ones((99, 1), bool), levels[:99, None])
    assert air.floor_dbm is None
    assert air.silence(np.zeros(1), np.zeros((1, 1), np.intp), np.ones((1, 1), bool)) is None
    air.observe(np.zeros(1), np.zeros((1, 1), np.intp), np.ones((1, 1), bool), levels[99:, None])
    assert air.floor_dbm == pytest.approx(-95.5)  # the 5th of 100 readings is -95 dBm: its bin's lower edge


def test_a_heard_reading_loses_the_truncated_normals_bias():
    """Heard only above the floor f, a reading of mean mu averages E[r | r > f] (scipy.stats.truncnorm); the
    correction takes exactly that back to mu, and leaves a reading far above the floor as it is."""
    sc = SelfCalibration(np.full(2, 2.0), fitted=True, temperature=1.0, outlier_share=0.0)
    mu, s, f = np.array([-88.0, -50.0]), np.array([4.0, 4.0]), -90.0
    heard_mean = stats.truncnorm.mean((f - mu) / s, np.inf, loc=mu, scale=s)
    one = np.ones((1, 1, 2))
    got = sc._untruncated(heard_mean[None], np.ones((1, 2), bool), s[None], mu[None, None, :] * one, 0.0 * one,
                          np.ones((1, 1)), np.zeros((1, 1, 2)), np.zeros(1, np.intp), f)
    np.testing.assert_allclose(got[0], mu, atol=1e-9)
    assert heard_mean[0] - mu[0] > 2.0  # the bias is not small near the floor


def test_in_a_sparse_house_the_silences_carry_the_position():
    """The simulated two-floor house of ``blepos experiment selfcal`` 10 dB quieter than its site file says
    (exponent 2.75, gains +-4 dB): about 2.4 of 8 gateways hear the tag an epoch. With the silent gateways
    scored, the default beats the same filter without them and multilateration, after 5 minutes."""
    from blepos.tools.experiments.selfcal import Truth, building, simulate
    from blepos.core.baselines import multilaterate

    site = building("house")
    rng = np.random.default_rng(3)
    truth = Truth(2.75, -10.0, rng.uniform(-4.0, 4.0, len(site.anchors)))
    t, xy, _, rssi = simulate(site, truth, rng, 600.0)
    late = t > t[0] + 300.0
    params = EngineParams.from_site(site)
    g = Geometry.of_site(site)
    rmse = {}
    for silence in (True, False):
        eng = Engine("PFL+per-anchor+selfcal+tuned", params, g)
        tr = Tracker.from_engine(eng, np.random.default_rng(4))
        assert tr.airtime is not None
        if not silence:
            tr.airtime = None
        est, _ = run_track(tr, t, rssi, 2)
        rmse[silence] = float(np.sqrt(np.nanmean(((est - xy) ** 2).sum(-1)[:, late])))
    ml = multilaterate(site.pathloss.range_m(rssi), g.anchors_xyz, g.height_m, g.bounds_xy)
    rmse["multilateration"] = float(np.sqrt(np.nanmean(((ml - xy) ** 2).sum(-1)[late])))
    assert rmse[True] < rmse[False] and rmse[True] < rmse["multilateration"], rmse
