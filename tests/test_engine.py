"""blepos.engine: spec strings, the dB measurement models against direct computations, the dt-scaled
motion against its closed-form covariance, and the paper's filters unchanged through the engine."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from scipy import integrate, stats

from blepos.core import pf
from blepos.core.pathloss import PathLoss
from blepos.engine import Engine, EngineParams, Geometry, parse_spec
from blepos.engine.fit import RadioMap, WallLoss
from blepos.engine.model import Model
from blepos.engine.tracker import Epoch, Tracker

ANCHORS = np.array([[0.0, 0.0, 2.5], [10.0, 0.0, 2.0], [0.0, 8.0, 2.5], [10.0, 8.0, 1.5]])
IDS = ("a", "b", "c", "d")
BOUNDS = (0.0, 10.0, 0.0, 8.0)
HEIGHT = 1.2


def _geometry(walls=np.zeros((0, 4))):
    return Geometry(IDS, ANCHORS, BOUNDS, walls, HEIGHT)


def _params(**kw) -> EngineParams:
    per = PathLoss(np.array([-55.0, -60.0, -58.0, -62.0]), np.array([2.0, 2.4, 1.8, 2.2]),
                   np.array([5.0, 6.0, 4.0, 7.0]), 1.78)
    glob = PathLoss(np.full(4, -58.0), np.full(4, 2.1), np.full(4, 6.0), 1.78)
    return dataclasses.replace(EngineParams(IDS, glob, per, fitted=True), **kw)


def test_spec_strings_round_trip_and_name_their_errors():
    for text in ("PFG", "PFG-C", "PFL-C+per-anchor+walls+tuned", "PFL+wall-loss+walls+tuned",
                 "PFL+radio-map+walls+relative+tuned", "PFL-M+walls+tuned", "PFL+per-anchor+relative+tuned"):
        assert parse_spec(text).name == text
        assert parse_spec(text.lower()) == parse_spec(text)
    assert parse_spec("PFL-M+walls+tuned").uses_classifier and not parse_spec("PFL+tuned").uses_classifier
    assert parse_spec("PFL+walls").uses_map and parse_spec("PFL+radio-map+tuned").uses_map
    assert not parse_spec("PFL-C+per-anchor+tuned").uses_map
    with pytest.raises(ValueError, match="magic"):
        parse_spec("PFG+magic")
    with pytest.raises(ValueError, match="dB-domain"):
        parse_spec("PFG+wall-loss")
    with pytest.raises(ValueError, match="relative"):
        parse_spec("PFG+relative")
    with pytest.raises(ValueError, match="base"):
        parse_spec("KF")
    assert parse_spec("PFL-C+per-anchor+tuned").plain == parse_spec("PFL+per-anchor+tuned")
    assert parse_spec("PFL-M+walls+tuned").plain == parse_spec("PFL+walls+tuned")
    with pytest.raises(ValueError, match="per-anchor fits already"):
        parse_spec("PFL-N+per-anchor+tuned")


def _cloud(rng, n=7):
    X = np.zeros((1, n, 4))
    X[0, :, 0] = rng.uniform(0, 10, n)
    X[0, :, 2] = rng.uniform(0, 8, n)
    return X


def test_db_likelihood_is_the_outlier_mixture_of_gaussians_in_db_tempered(rng):
    """PFL+per-anchor+tuned, written out with scipy.stats: sum over readings of
    log((1 - eps) N(r; mu_k(d), s_k) + eps / 60 dB), divided by the temperature."""
    params = _params(temperature=3.0, outlier_share=0.1)
    eng = Engine("PFL+per-anchor+tuned", params, _geometry())
    idx = np.array([[0, 2, 3]])
    r = np.array([[-70.0, -40.0, -75.0]])  # the second reading is an outlier (far too strong)
    X = _cloud(rng)
    got = eng.loglik(idx, np.ones((1, 3)), r, np.ones((1, 3), bool))(X)[0]
    want = np.zeros(X.shape[1])
    for i in range(X.shape[1]):
        for j, k in enumerate(idx[0]):
            d = math.dist((X[0, i, 0], X[0, i, 2], HEIGHT), ANCHORS[k])
            mu = params.anchor_pl.a_dbm[k] - 10 * params.anchor_pl.gamma[k] * math.log10(d / 1.78)
            dens = 0.9 * stats.norm.pdf(r[0, j], mu, params.anchor_pl.sigma_db[k]) + 0.1 / 60.0
            want[i] += math.log(dens)
    np.testing.assert_allclose(got, want / 3.0, rtol=1e-10)


def test_relative_likelihood_is_the_offset_marginal_up_to_a_constant(rng):
    """+relative against quadrature: log of the integral over a common offset b (flat prior) of
    prod_k N(r_k - b; mu_k(x), s_k) differs from the engine's value by the same constant at every x."""
    params = _params(temperature=1.0, outlier_share=0.0)
    eng = Engine("PFL+per-anchor+relative+tuned", params, _geometry())
    idx = np.array([[0, 1, 2, 3]])
    r = np.array([[-72.0, -80.0, -66.0, -85.0]])
    X = _cloud(rng, 6)
    got = eng.loglik(idx, np.ones((1, 4)), r, np.ones((1, 4), bool))(X)[0]
    pl = params.anchor_pl
    ref = []
    for i in range(X.shape[1]):
        d = np.array([math.dist((X[0, i, 0], X[0, i, 2], HEIGHT), a) for a in ANCHORS])
        mu = pl.a_dbm - 10 * pl.gamma * np.log10(d / 1.78)
        f = lambda b: float(np.prod(stats.norm.pdf(r[0] - b, mu, pl.sigma_db)))  # noqa: E731
        val, _ = integrate.quad(f, -80, 80, points=[float(np.mean(r[0] - mu))], limit=200)
        ref.append(math.log(val))
    diff = got - np.array(ref)
    np.testing.assert_allclose(diff, diff[0], atol=1e-6)


def test_wall_loss_and_radio_map_means_at_each_particle(rng):
    """+wall-loss subtracts wall_db per wall crossed between particle and anchor; +radio-map adds the
    map's residual of the particle's cell: checked against the geometry computed here."""
    walls = np.array([[5.0, -1.0, 5.0, 9.0]])  # one wall across the room at x = 5
    wl = WallLoss(PathLoss(np.array([-55.0, -60.0, -58.0, -62.0]), np.full(4, 2.0), np.full(4, 5.0), 1.78),
                  np.array([6.0, 4.0, 5.0, 3.0]), np.zeros(4))
    res = np.zeros((11, 9, 4), np.float32)
    res[:, :, 1] = np.arange(11)[:, None]  # anchor b's residual grows with x: 1 dB per metre
    rm = RadioMap(np.array([0.0, 0.0]), 1.0, res, np.full(4, 5.0), 1.0, {})
    params = _params(wall_loss=wl, radio_map=rm, temperature=1.0, outlier_share=0.0)
    X = _cloud(rng, 9)
    idx = np.array([[0, 1]])
    r = np.array([[-70.0, -75.0]])
    for spec in ("PFL+wall-loss+tuned", "PFL+radio-map+tuned"):
        eng = Engine(spec, params, _geometry(walls))
        got = eng.loglik(idx, np.ones((1, 2)), r, np.ones((1, 2), bool))(X)[0]
        want = np.zeros(X.shape[1])
        for i in range(X.shape[1]):
            x, y = X[0, i, 0], X[0, i, 2]
            for j, k in enumerate(idx[0]):
                d = math.dist((x, y, HEIGHT), ANCHORS[k])
                crossed = (x < 5.0) != (ANCHORS[k, 0] < 5.0)
                mu = wl.los.a_dbm[k] - 10 * wl.los.gamma[k] * math.log10(d / 1.78) - wl.wall_db[k] * crossed
                s = wl.los.sigma_db[k]
                if spec.startswith("PFL+radio-map"):
                    mu += res[int(np.clip(round(x), 0, 10)), int(np.clip(round(y), 0, 8)), k]
                    s = rm.sigma_db[k]
                want[i] += stats.norm.logpdf(r[0, j], mu, s)
        near_wall = np.abs(X[0, :, 0] - 5.0) < 0.05  # the raster's strip along the wall
        np.testing.assert_allclose(got[~near_wall], want[~near_wall], rtol=1e-9)


def test_dt_scaled_motion_has_the_white_noise_acceleration_covariance(rng):
    """Bar-Shalom et al. (2001), Sec. 6.2.2: per axis Q(dt) = q [[dt^3/3, dt^2/2], [dt^2/2, dt]]; two
    targets with different dt in one call; nothing leaves the bounds."""
    q = 0.8
    eng = Engine("PFL+tuned", _params(motion_q=q), _geometry())
    X = np.zeros((2, 200_000, 4))
    X[..., 0], X[..., 2] = 5.0, 4.0
    X[..., 1] = 0.3
    dts = np.array([0.5, 1.5])
    out = eng.predict_fn(X, dts, rng)
    for t, dt in enumerate(dts):
        Q = q * np.array([[dt**3 / 3, dt**2 / 2], [dt**2 / 2, dt]])
        for c in ((0, 1), (2, 3)):
            np.testing.assert_allclose(np.cov(out[t][:, list(c)].T), Q, rtol=0.03, atol=1e-4)
        assert abs(out[t][:, 0].mean() - (5.0 + 0.3 * dt)) < 0.01
    far = np.zeros((1, 1000, 4))
    far[..., 1] = 50.0  # 50 m/s towards +x: clipped at the bound, velocity across it zeroed
    moved = eng.predict_fn(far, 1.0, rng)
    assert moved[..., 0].max() <= BOUNDS[1] and moved[..., 0].min() >= BOUNDS[0]
    assert np.all(moved[..., 1][moved[..., 0] == BOUNDS[1]] == 0.0)


def test_paper_filter_through_the_engine_is_pf_step_itself():
    """An untuned PFG-C engine in the Tracker gives the numbers of pf.step with the same draws (Table I,
    per-step Q, the soft floor term) as written before the engine existed."""
    cfg = pf.make_config("PFG-C", n_particles=64, p_los=0.5)
    from blepos.core.surface import Grid

    grid = Grid(0.0, 20.0, 41)
    tr = Tracker(cfg, ANCHORS, BOUNDS, np.random.default_rng(5))
    rng = np.random.default_rng(5)
    X, lw = pf.init_uniform(1, 64, BOUNDS, rng)
    curves = np.linspace(0.2, 0.9, 41)[None].repeat(3, 0)
    idx = np.array([0, 1, 3])
    z = np.array([4.0, 7.0, 5.5])
    from blepos.core.surface import interp_curves

    def bounds_ll(P):
        xmin, xmax, ymin, ymax = BOUNDS
        dx = np.maximum(xmin - P[..., 0], 0) + np.maximum(P[..., 0] - xmax, 0)
        dy = np.maximum(ymin - P[..., 2], 0) + np.maximum(P[..., 2] - ymax, 0)
        return -0.5 * (dx * dx + dy * dy) / 0.25

    for k, t in enumerate((0.0, 1.0, 2.5)):
        res = tr.update([Epoch("x", t, idx, z + k, curves, grid)])[0]
        rl = pf.make_range_loglik(ANCHORS[idx][None], (z + k)[None], np.ones((1, 3), bool), cfg,
                                  lambda d: interp_curves(curves[None], grid, d))
        X, lw, info = pf.sir_step(X, lw, 0.0 if k == 0 else [1.0, 1.5][k - 1], lambda P: rl(P) + bounds_ll(P),
                                  cfg, rng)
        np.testing.assert_allclose(res.mean, info.mean[0], rtol=1e-12)


def test_model_file_round_trip_without_classifier(tmp_path):
    wl = WallLoss(PathLoss(np.arange(4.0) - 60, np.arange(4.0) + 2, np.arange(4.0) + 5, 1.78), np.arange(4.0) + 1,
                  np.arange(4.0) + 3)
    rm = RadioMap(np.array([0.5, -0.5]), 0.25, np.random.default_rng(1).normal(size=(5, 6, 4)).astype(np.float32),
                  np.full(4, 4.5), 0.5, {"0.5": [1.0]})
    params = _params(wall_loss=wl, radio_map=rm, temperature=8.0, cov_scale=1.7, motion_q=0.02)
    path = Model("PFL+radio-map+walls+tuned", params, None, {"chosen": {"spec": "x"}}).save(tmp_path / "m.npz")
    back = Model.load(path)
    assert back.los is None and back.spec == "PFL+radio-map+walls+tuned" and back.cv["chosen"]["spec"] == "x"
    p = back.params
    assert (p.temperature, p.cov_scale, p.motion_q, p.anchor_ids) == (8.0, 1.7, 0.02, IDS)
    np.testing.assert_allclose(p.anchor_pl.a_dbm, params.anchor_pl.a_dbm, atol=1e-4)
    np.testing.assert_allclose(p.wall_loss.wall_db, wl.wall_db, atol=1e-4)
    np.testing.assert_array_equal(p.radio_map.residual_dbm, rm.residual_dbm)


def test_parameters_follow_the_sites_anchor_order():
    """A model learned with anchors in another order (and without one of them) is reordered by id; the
    missing anchor takes the global fit."""
    per = PathLoss(np.array([-61.0, -50.0, -52.0]), np.array([2.0, 2.5, 3.0]), np.ones(3), 1.78)
    glob = PathLoss(np.full(3, -57.0), np.full(3, 2.2), np.ones(3), 1.78)
    eng = Engine("PFL+per-anchor+tuned", EngineParams(("d", "a", "b"), glob, per, fitted=True), _geometry())
    np.testing.assert_array_equal(eng.params.anchor_pl.a_dbm, [-50.0, -52.0, -57.0, -61.0])


def test_nlos_density_is_the_convolution_of_gaussian_and_exponential_loss():
    """log_emg against numerical integration of N(r + L; mu, s) Exp(L; lam) over L >= 0."""
    from blepos.engine.fit import log_emg

    for r, mu, s, lam in ((-80.0, -70.0, 4.0, 6.0), (-60.0, -70.0, 5.0, 3.0), (-70.0, -70.0, 2.0, 10.0)):
        val, _ = integrate.quad(lambda L: stats.norm.pdf(r + L, mu, s) * stats.expon.pdf(L, scale=lam), 0, 200,
                                limit=200)
        assert float(log_emg(np.array(r), mu, s, lam)) == pytest.approx(math.log(val), rel=1e-7)


def test_classifier_mixture_weighs_each_reading_by_the_clouds_average_p_los(rng):
    """PFL-NC, written out: per reading w_k = sum_i w_i p(LOS | r_k, d_k(x_i)) over the cloud's weights,
    then log(w_k N(r_k; mu_k(d), s_k) + (1 - w_k) EMG(r_k; mu_k(d), s_k, lam_k)) at every particle, the
    same w_k for all; PFL-N uses the anchor's LOS share instead. No particle can score a reading higher
    by making it look NLOS: its weight does not depend on the particle."""
    from blepos.engine.fit import LosNlosModel

    ln = LosNlosModel(PathLoss(np.array([-52.0, -55.0, -50.0, -58.0]), np.array([2.0, 1.8, 2.2, 2.0]),
                               np.array([4.0, 5.0, 4.5, 3.5]), 1.78),
                      np.array([6.0, 8.0, 5.0, 7.0]), np.array([0.4, 0.6, 0.3, 0.5]))
    params = _params(los_nlos=ln, temperature=1.0, outlier_share=0.0)
    X = _cloud(rng, 8)
    lw = np.log(rng.dirichlet(np.ones(8)))[None]
    idx = np.array([[0, 2, 3]])
    r = np.array([[-68.0, -75.0, -62.0]])

    def p_los(d):  # a made-up classifier: LOS likelier near the anchor
        return 1.0 / (1.0 + np.exp(d - 5.0))

    for spec in ("PFL-N+tuned", "PFL-NC+tuned"):
        eng = Engine(spec, params, _geometry())
        got = eng.loglik(idx, np.ones((1, 3)), r, np.ones((1, 3), bool), p_los, prior_lw=lw)(X)[0]
        d = np.array([[math.dist((X[0, i, 0], X[0, i, 2], HEIGHT), ANCHORS[k]) for k in idx[0]] for i in range(8)])
        if spec == "PFL-NC+tuned":
            wk = (np.exp(lw[0])[:, None] * p_los(d)).sum(0)
        else:
            wk = ln.los_share[idx[0]]
        want = np.zeros(8)
        for i in range(8):
            for j, k in enumerate(idx[0]):
                mu = ln.los.a_dbm[k] - 10 * ln.los.gamma[k] * math.log10(d[i, j] / 1.78)
                f_los = stats.norm.pdf(r[0, j], mu, ln.los.sigma_db[k])
                f_nlos, _ = integrate.quad(lambda L: stats.norm.pdf(r[0, j] + L, mu, ln.los.sigma_db[k])
                                           * stats.expon.pdf(L, scale=ln.nlos_db[k]), 0, 200, limit=200)
                want[i] += math.log(wk[j] * f_los + (1 - wk[j]) * f_nlos)
        np.testing.assert_allclose(got, want, rtol=1e-6)


def test_a_particle_that_crosses_a_bound_is_reflected_and_stopped_across_it():
    """The tuned move with dt = 0 (no motion, no noise) only mirrors what is outside the site."""
    pl = PathLoss(np.full(2, -60.0), np.full(2, 2.0), np.full(2, 4.0), 1.78)
    g = Geometry(("a", "b"), np.array([[0.0, 0.0, 2.5], [10.0, 10.0, 2.5]]), (0.0, 10.0, 0.0, 10.0),
                 np.zeros((0, 4)), 1.0)
    eng = Engine("PFL+tuned", EngineParams(("a", "b"), pl, pl), g)
    X = np.zeros((1, 5, 4))
    X[0, :, 0] = [-0.5, 0.2, 10.3, 5.0, -25.0]
    X[0, :, 1] = [-1.0, 0.5, 2.0, -0.3, -9.0]
    X[0, :, 2], X[0, :, 3] = X[0, :, 0][::-1], X[0, :, 1][::-1]
    Y = eng.predict_fn(X, 0.0, np.random.default_rng(0))
    for c, v, order in ((0, 1, slice(None)), (2, 3, slice(None, None, -1))):
        x, vx = Y[0, order, c], Y[0, order, v]
        np.testing.assert_allclose(x[:4], [0.5, 0.2, 9.7, 5.0])
        np.testing.assert_allclose(vx[:4], [0.0, 0.5, 0.0, -0.3])
        assert 0.0 <= x[4] <= 10.0 and vx[4] == 0.0  # mirrored, still outside: drawn anew inside


def test_after_a_gap_the_cloud_spreads_over_the_site_instead_of_piling_on_its_edges():
    """A tuned cloud at rest in one corner, predicted over 10 s without data (white-noise acceleration,
    q = 0.5 m^2/s^3: 9 m of position spread on a 12 m x 9 m site): almost no particle within 5 cm of a
    bound (a uniform cloud would put 1.9 % there; clipping put most of them on the bounds)."""
    pl = PathLoss(np.full(2, -60.0), np.full(2, 2.0), np.full(2, 4.0), 1.78)
    params = EngineParams(("a", "b"), pl, pl)
    g = Geometry(("a", "b"), np.array([[0.0, 0.0, 2.5], [12.0, 9.0, 2.5]]), (0.0, 12.0, 0.0, 9.0),
                 np.zeros((0, 4)), 1.0)
    eng = Engine("PFL+tuned", params, g)
    X = np.zeros((1, 4000, 4))
    X[..., 0], X[..., 2] = 1.0, 1.0
    Y = eng.predict_fn(X, 10.0, np.random.default_rng(2))
    x, y = Y[0, :, 0], Y[0, :, 2]
    assert ((x >= 0) & (x <= 12) & (y >= 0) & (y <= 9)).all()
    near = (np.minimum(x, 12 - x) < 0.05) | (np.minimum(y, 9 - y) < 0.05)
    assert near.mean() < 0.05, near.mean()
    assert x.std() > 2.0 and y.std() > 2.0


def test_the_default_spec_keeps_out_of_walls_only_where_the_rooms_connect():
    """Two rooms side by side: with a door in the wall between them the default is the walls spec; drawn
    as closed polygons without a door (as ESPresense room outlines are) the cloud would be trapped in a
    room, so the default is the spec without walls; a site with two floors never takes the walls."""
    from blepos.core.walls import walls_connect
    from blepos.engine import DEFAULT_SPEC, DEFAULT_WALLS_SPEC, default_spec

    outer = [[0, 0, 10, 0], [10, 0, 10, 5], [10, 5, 0, 5], [0, 5, 0, 0]]
    door = np.array(outer + [[5, 0, 5, 2], [5, 3, 5, 5]], float)  # a 1 m door at y 2-3
    closed = np.array(outer + [[5, 0, 5, 5]], float)
    bounds = (-0.5, 10.5, -0.5, 5.5)
    assert walls_connect(door, bounds) and not walls_connect(closed, bounds)

    def geometry(walls, floors=()):
        return Geometry(("a",), np.array([[1.0, 1.0, 2.5]]), bounds, walls, 1.0, *floors)

    assert default_spec(geometry(door)) == DEFAULT_WALLS_SPEC
    assert default_spec(geometry(closed)) == DEFAULT_SPEC
    assert default_spec(geometry(np.zeros((0, 4)))) == DEFAULT_SPEC
    assert default_spec(geometry(door, ((1.0, 4.0), (3.0,), 10.0))) == DEFAULT_SPEC
