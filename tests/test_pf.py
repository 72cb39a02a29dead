"""Tests of blepos.core.pf and blepos.core.range_likelihood (SIR particle filters, paper Sec. V).

References: Table I values, the closed forms of eqs. 3-4 evaluated with the
math module and scipy.stats, a Kalman filter written here (exact for the
linear-Gaussian CV model), numpy's weighted average / covariance, a per-row
searchsorted systematic resampler, hypothesis properties, the true position
for the paper's filters run through the Tracker (the driver of the services
and the experiments), and the Tracker written out with the pf functions.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from blepos.core import pf
from blepos.core.range_likelihood import log_likelihood
from blepos.core.surface import Grid, interp_curves
from blepos.engine.tracker import Epoch, Tracker

HYP = settings(
    max_examples=60,
    deadline=None,
    suppress_health_check=[HealthCheck.function_scoped_fixture],
)

# A 10 m x 10 m room: anchors near the ceiling on the corners and two walls.
ANCHORS_XYZ = np.array(
    [
        [0.0, 0.0, 2.5],
        [10.0, 0.0, 2.5],
        [10.0, 10.0, 2.5],
        [0.0, 10.0, 2.5],
        [5.0, -0.5, 2.0],
        [5.0, 10.5, 2.0],
    ]
)
BOUNDS_XY = (0.0, 10.0, 0.0, 10.0)


def true_ranges(p_xy: np.ndarray, anchors_xyz: np.ndarray, h_m: float = 1.0) -> np.ndarray:
    """Exact 3-D ranges from a position (2,) to anchors (K, 3): (K,)."""
    d2 = ((p_xy[None, :] - anchors_xyz[:, :2]) ** 2).sum(axis=1) + (h_m - anchors_xyz[:, 2]) ** 2
    return np.sqrt(d2)


# ---------------------------------------------------------------------------
# Configuration
# ---------------------------------------------------------------------------


def test_table_i_defaults():
    cfg = pf.FilterConfig()
    assert cfg.n_particles == 100
    assert cfg.n_threshold == 20.0
    assert cfg.sigma_u_m == 0.1 and cfg.sigma_v_mps == 0.05
    assert cfg.sigma_n_m == 3.0 and cfg.sigma_ln == 0.4
    assert cfg.p_los == 0.4 and cfg.d0_m == 1.78
    assert cfg.p_rand is None
    assert cfg.p_rand_value == 0.1
    lognormal = pf.make_config("PFL")
    assert lognormal.p_rand_value == pytest.approx(1.0 / (1.78 * 0.4 * math.sqrt(2 * math.pi)))
    assert pf.make_config("PFL", p_rand=0.25).p_rand_value == 0.25
    np.testing.assert_allclose(cfg.process_cov, np.diag([0.01, 0.0025, 0.01, 0.0025]))


def test_specs_and_make_config():
    expected = {
        "PFG": ("gaussian", False),
        "PFG-C": ("gaussian", True),
        "PFL": ("lognormal", False),
        "PFL-C": ("lognormal", True),
    }
    assert set(pf.SPECS) == set(expected)
    for name, (likelihood, use_classifier) in expected.items():
        cfg = pf.make_config(name)
        assert (cfg.likelihood, cfg.use_classifier) == (likelihood, use_classifier)
    assert pf.make_config("pfg-c", n_particles=500).n_particles == 500
    with pytest.raises(ValueError, match="PFG, PFG-C, PFL, PFL-C"):
        pf.make_config("PFX")
    with pytest.raises(TypeError):
        pf.make_config("PFG", not_a_field=1)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"likelihood": "cauchy"},
        {"p_los": 1.5},
        {"sigma_n_m": 0.0},
        {"sigma_u_m": -0.1},
        {"n_particles": 0},
        {"p_rand": 0.0},
        {"n_threshold": float("nan")},
    ],
)
def test_config_validation(kwargs):
    with pytest.raises(ValueError):
        pf.FilterConfig(**kwargs)


# ---------------------------------------------------------------------------
# Motion model and initialisation
# ---------------------------------------------------------------------------


def test_cv_model_unchanged():
    F = pf.cv_transition(0.5)
    np.testing.assert_array_equal(
        F, [[1, 0.5, 0, 0], [0, 1, 0, 0], [0, 0, 1, 0.5], [0, 0, 0, 1]]
    )
    np.testing.assert_allclose(pf.cv_process_cov(0.1, 0.05), np.diag([0.01, 0.0025] * 2))


def test_predict_noise_free_is_cv_transition(rng):
    cfg = pf.make_config("PFG", sigma_u_m=0.0, sigma_v_mps=0.0)
    X = rng.normal(size=(3, 7, 4))
    dt_s = np.array([0.0, 0.4, 2.5])
    Xp = pf.predict(X, dt_s, cfg, rng)
    for t in range(3):
        np.testing.assert_allclose(Xp[t], X[t] @ pf.cv_transition(dt_s[t]).T, rtol=0, atol=1e-12)
    with pytest.raises(ValueError):
        pf.predict(X, -1.0, cfg, rng)


def test_predict_noise_covariance_is_q(rng):
    """x' - F x ~ N(0, Q): sample covariance of 2e5 draws within 5 standard errors."""
    cfg = pf.make_config("PFG")
    n = 200_000
    X = np.tile([1.0, 0.3, -2.0, 0.1], (1, n, 1))
    u = pf.predict(X, 0.7, cfg, rng)[0] - X[0] @ pf.cv_transition(0.7).T
    Q = cfg.process_cov
    # SE of a sample variance is sqrt(2/n) relative; of a covariance sqrt(1/n) * sd sd.
    assert np.all(np.abs(u.mean(axis=0)) <= 5 * np.sqrt(np.diag(Q) / n))
    C = np.cov(u.T)
    sd = np.sqrt(np.diag(Q))
    assert np.all(np.abs(C - Q) <= 5 * np.sqrt(2.0 / n) * np.outer(sd, sd))


@pytest.mark.parametrize("sigmas", [(0.1, 0.05), (0.3, 0.0), (0.0, 0.2)])
def test_predict_adds_the_factor_times_the_drawn_normals(sigmas):
    # predict picks and scales columns instead of multiplying by Q's factor S (Q is diagonal): the
    # same numbers bit for bit as F x + u S^T with the normals u the generator draws (T N x 4)
    cfg = pf.make_config("PFG", sigma_u_m=sigmas[0], sigma_v_mps=sigmas[1])
    X = np.random.default_rng(1).normal(size=(5, 40, 4))
    dt_s = np.linspace(0.0, 2.0, 5)
    got = pf.predict(X, dt_s, cfg, np.random.default_rng(9))
    u = np.random.default_rng(9).standard_normal((5 * 40, 4))
    S = pf._sqrt_psd(pf.cv_process_cov(*sigmas), "Q")
    np.testing.assert_allclose(S @ S.T, pf.cv_process_cov(*sigmas), atol=1e-15)
    want = (u @ S.T).reshape(5, 40, 4) + X
    want[..., 0] += dt_s[:, None] * X[..., 1]
    want[..., 2] += dt_s[:, None] * X[..., 3]
    np.testing.assert_array_equal(got, want)


def test_init_uniform(rng):
    X, lw = pf.init_uniform(2, 500, (1.0, 4.0, -2.0, 3.0), rng)
    assert X.shape == (2, 500, 4) and lw.shape == (2, 500)
    np.testing.assert_allclose(lw, -math.log(500))
    assert np.all((X[..., 0] >= 1.0) & (X[..., 0] <= 4.0))
    assert np.all((X[..., 2] >= -2.0) & (X[..., 2] <= 3.0))
    np.testing.assert_array_equal(X[..., [1, 3]], 0.0)
    X, _ = pf.init_uniform(1, 500, BOUNDS_XY, rng, speed_std_mps=0.5)
    assert X[..., 1].std() > 0.3
    with pytest.raises(ValueError):
        pf.init_uniform(1, 10, (1.0, 0.0, 0.0, 1.0), rng)


# ---------------------------------------------------------------------------
# Measurement model, eqs. 3-4
# ---------------------------------------------------------------------------


def test_particle_distances():
    # A 3-4-12 box: distance 13.
    X = np.array([[[3.0, 0.0, 4.0, 0.0], [0.0, 0.0, 0.0, 0.0]]])
    anchors = np.array([[0.0, 0.0, 13.0], [0.0, 4.0, 1.0]])
    d = pf.particle_distances(X, anchors, receiver_height_m=1.0)
    np.testing.assert_allclose(d, [[[13.0, 3.0], [12.0, 4.0]]])
    X2 = np.concatenate([X, X + np.array([1.0, 0.0, 0.0, 0.0])])
    d2 = pf.particle_distances(X2, np.stack([anchors, anchors]), 1.0)
    np.testing.assert_allclose(d2[0], d[0])
    np.testing.assert_allclose(d2[1, 1, 0], math.sqrt(1 + 144))


def _gauss_log(z, d, s):
    return -0.5 * ((z - d) / s) ** 2 - math.log(s * math.sqrt(2 * math.pi))


def _lognorm_log(z, d, s):
    log_ratio = math.log(z) - math.log(d)
    return -math.log(z * s * math.sqrt(2 * math.pi)) - log_ratio**2 / (2 * s * s)


HAND_D = np.array([[[2.0, 5.0, 7.5], [3.5, 1.0, 9.0]]])  # (T=1, N=2, K=3)
HAND_Z = np.array([[2.5, 4.0, np.nan]])
HAND_MASK = np.array([[True, True, False]])


@pytest.mark.parametrize("spec", ["PFG", "PFL"])
def test_log_likelihood_plain_direct_formula(spec):
    cfg = pf.make_config(spec)
    ll = log_likelihood(cfg, HAND_D, HAND_Z, HAND_MASK)
    f = _gauss_log if spec == "PFG" else _lognorm_log
    s = cfg.sigma_n_m if spec == "PFG" else cfg.sigma_ln
    expected = [[f(2.5, 2.0, s) + f(4.0, 5.0, s), f(2.5, 3.5, s) + f(4.0, 1.0, s)]]
    np.testing.assert_allclose(ll, expected, rtol=1e-12)


@pytest.mark.parametrize("spec, sigma", [("PFG", 3.0), ("PFG", 0.7), ("PFL", 0.4), ("PFL", 1.3)])
def test_range_densities_match_scipy(spec, sigma):
    """Each reading's log-density: N(z; d, sigma_n^2) (PFG), the log-normal with median d (PFL)."""
    from scipy import stats

    rng = np.random.default_rng(3)
    z = rng.uniform(0.1, 20.0, size=(1, 7))
    d = rng.uniform(0.1, 20.0, size=(1, 50, 7))
    mask = np.zeros((1, 7), bool)
    if spec == "PFG":
        cfg, ref = pf.make_config(spec, sigma_n_m=sigma), stats.norm.logpdf(z[:, None, :], loc=d, scale=sigma)
    else:
        cfg, ref = pf.make_config(spec, sigma_ln=sigma), stats.lognorm.logpdf(z[:, None, :], s=sigma, scale=d)
    for k in range(7):  # one reading at a time: the log-likelihood of a particle is that reading's density
        mask[:] = False
        mask[0, k] = True
        np.testing.assert_allclose(log_likelihood(cfg, d, z, mask), ref[..., k], rtol=1e-12)


def test_p_rand_lognormal_is_the_density_at_d0():
    """eq. 4's constant for PFL: the log-normal pdf's normaliser at z = d0, 1 / (d0 sigma_ln sqrt(2 pi))."""
    from scipy import stats

    for d0, s in ((1.78, 0.4), (2.5, 0.3)):
        cfg = pf.make_config("PFL", d0_m=d0, sigma_ln=s)
        assert cfg.p_rand_value == pytest.approx(stats.lognorm.pdf(d0, s=s, scale=d0), rel=1e-12)


@pytest.mark.parametrize("spec", ["PFG-C", "PFL-C"])
def test_log_likelihood_classifier_eqs_3_4(spec):
    """w = p(c|z,x) p(z|x) if p(c|z,x) > p_los else p_rand, product over readings."""
    cfg = pf.make_config(spec)
    p = np.array([[[0.9, 0.4, 0.99], [0.1, 0.75, 0.0]]])  # 0.4 == p_los: rejected (strict >)
    ll = log_likelihood(cfg, HAND_D, HAND_Z, HAND_MASK, p)
    f = _gauss_log if spec == "PFG-C" else _lognorm_log
    s = cfg.sigma_n_m if spec == "PFG-C" else cfg.sigma_ln
    p_rand = 0.1 if spec == "PFG-C" else 1.0 / (1.78 * 0.4 * math.sqrt(2 * math.pi))
    w0 = 0.9 * math.exp(f(2.5, 2.0, s)) * p_rand
    w1 = p_rand * 0.75 * math.exp(f(4.0, 1.0, s))
    np.testing.assert_allclose(ll, [[math.log(w0), math.log(w1)]], rtol=1e-12)

    # With every probability 1 the classifier's spec equals the plain one.
    plain = pf.make_config(spec.removesuffix("-C"))
    np.testing.assert_allclose(
        log_likelihood(cfg, HAND_D, HAND_Z, HAND_MASK, np.ones((1, 1, 3))),
        log_likelihood(plain, HAND_D, HAND_Z, HAND_MASK),
        rtol=1e-12,
    )


@pytest.mark.parametrize("spec", ["PFG", "PFG-C", "PFL", "PFL-C"])
def test_float32_likelihood_agrees_with_float64(spec, rng):
    """likelihood_dtype="float32": the per-reading arithmetic in float32, the sum in float64.
    Reference: the float64 path (itself checked against the closed forms above). float32 carries
    ~7 digits, so each per-reading term is within ~1e-6 of its value; the sums agree to 1e-5."""
    cfg64 = pf.make_config(spec)
    cfg32 = pf.make_config(spec, likelihood_dtype="float32")
    T, N, K = 5, 200, 6
    X = np.stack([rng.uniform(-1, 11, (T, N)), rng.normal(0, 0.3, (T, N)),
                  rng.uniform(-1, 11, (T, N)), rng.normal(0, 0.3, (T, N))], axis=-1)
    A = np.broadcast_to(ANCHORS_XYZ, (T, K, 3))
    z = rng.uniform(0.5, 12.0, (T, K))
    mask = rng.uniform(size=(T, K)) < 0.8
    mask[0] = False  # a target without readings: 0
    p = rng.uniform(0.0, 1.0, (T, 1, K))  # per reading, so a 0.4 threshold splits them
    d64 = pf.particle_distances(X, A, 1.0)
    d32 = pf.particle_distances(X, A, 1.0, np.float32)
    assert d32.dtype == np.float32 and d64.dtype == np.float64
    np.testing.assert_allclose(d32, d64, rtol=1e-6)
    ll64 = pf.make_range_loglik(A, z, mask, cfg64, p)(X)
    ll32 = pf.make_range_loglik(A, z, mask, cfg32, p)(X)
    assert ll32.dtype == np.float64 and ll32.shape == (T, N)
    np.testing.assert_array_equal(ll32[0], 0.0)
    np.testing.assert_allclose(ll32, ll64, rtol=1e-5, atol=1e-5)
    with pytest.raises(ValueError, match="likelihood_dtype"):
        pf.make_config(spec, likelihood_dtype="float16")


def test_log_likelihood_input_checks():
    with pytest.raises(ValueError, match="p_los_particles"):
        log_likelihood(pf.make_config("PFG-C"), HAND_D, HAND_Z, HAND_MASK, None)
    with pytest.raises(ValueError):
        log_likelihood(pf.make_config("PFL"), HAND_D, [[2.5, 0.0, 1.0]], HAND_MASK)
    with pytest.raises(ValueError):
        log_likelihood(pf.make_config("PFG"), HAND_D, [[np.nan, 1.0, 1.0]], HAND_MASK)
    # No valid reading: log-likelihood 0 for every particle.
    ll = log_likelihood(pf.make_config("PFG"), HAND_D, HAND_Z, np.zeros((1, 3), bool))
    np.testing.assert_array_equal(ll, 0.0)


# ---------------------------------------------------------------------------
# Weights, n_eff, resampling, estimate
# ---------------------------------------------------------------------------


def test_normalise():
    lw = np.array([[0.0, 1.0, -np.inf, 2.0], [-1000.0, -1001.0, -1002.0, -1003.0]])
    out = pf.normalise(lw)
    np.testing.assert_allclose(np.exp(out).sum(axis=1), 1.0)
    np.testing.assert_allclose(pf.normalise(lw + 123.0), out)
    assert out[0, 2] == -np.inf
    with pytest.raises(ValueError):
        pf.normalise(np.full((1, 3), -np.inf))
    with pytest.raises(ValueError):
        pf.normalise(np.array([[0.0, np.nan]]))


log_weight_rows = hnp.arrays(
    np.float64,
    hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=40),
    elements=st.one_of(
        st.just(-np.inf), st.floats(-1000.0, 1000.0, allow_nan=False, allow_infinity=False)
    ),
)


@HYP
@given(lw=log_weight_rows)
def test_n_eff_bounds(lw):
    lw[:, 0] = np.where(np.isfinite(lw).any(axis=1), lw[:, 0], 0.0)
    ess = pf.n_eff(lw)
    N = lw.shape[1]
    assert np.all(ess >= 1.0) and np.all(ess <= N)
    w = np.exp(lw - lw.max(axis=1, keepdims=True))
    w /= w.sum(axis=1, keepdims=True)
    np.testing.assert_allclose(ess, np.clip(1.0 / (w**2).sum(axis=1), 1.0, N), rtol=1e-9)


def test_n_eff_extremes():
    N = 37
    assert pf.n_eff(np.full((2, N), -3.0)) == pytest.approx([N, N])
    degenerate = np.full((1, N), -np.inf)
    degenerate[0, 5] = 0.0
    assert pf.n_eff(degenerate)[0] == 1.0


weight_rows = hnp.arrays(
    np.float64,
    hnp.array_shapes(min_dims=2, max_dims=2, min_side=1, max_side=60),
    elements=st.one_of(st.just(0.0), st.floats(1e-300, 1.0)),
)


@HYP
@given(w=weight_rows, draw=st.integers(0, 2**32 - 1))
def test_systematic_resample_counts(w, draw, seed):
    """Each index is drawn floor(N w_i) or ceil(N w_i) times; rows sorted."""
    w[:, 0] = np.where(w.sum(axis=1) > 0, w[:, 0], 1.0)
    T, N = w.shape
    w_norm = w / w.sum(axis=1, keepdims=True)
    with np.errstate(divide="ignore"):
        idx = pf.systematic_resample(np.log(w), np.random.default_rng([seed, draw]))
    assert idx.shape == (T, N)
    assert np.all(np.diff(idx, axis=1) >= 0)
    counts = np.stack([np.bincount(row, minlength=N) for row in idx])
    expected = N * w_norm
    assert np.all(counts >= np.floor(expected - 1e-9))
    assert np.all(counts <= np.ceil(expected + 1e-9))
    assert np.all(counts[w == 0.0] == 0)


def test_systematic_resample_matches_searchsorted(seed):
    """Reference: per-row searchsorted at (U_t + j) / N with the same U_t."""
    rng = np.random.default_rng(seed)
    T, N = 6, 250
    lw = rng.normal(scale=3.0, size=(T, N))
    idx = pf.systematic_resample(lw, np.random.default_rng([seed, 7]))
    u = np.random.default_rng([seed, 7]).random(T)  # one uniform per target
    for t in range(T):
        w = np.exp(lw[t] - lw[t].max())
        c = np.cumsum(w / w.sum())
        ref = np.searchsorted(c, (u[t] + np.arange(N)) / N, side="right")
        np.testing.assert_array_equal(idx[t], np.minimum(ref, N - 1))


def test_resample_if_needed(rng):
    T, N = 3, 50
    X = rng.normal(size=(T, N, 4))
    lw = np.zeros((T, N))
    lw[1] = rng.normal(scale=5.0, size=N)  # degenerate: resampled
    lw[2] = rng.normal(scale=0.01, size=N)  # nearly uniform: kept
    n_eff_before = pf.n_eff(lw)
    Xr, lwr, resampled = pf.resample_if_needed(X, lw, 20.0, rng)
    np.testing.assert_array_equal(resampled, n_eff_before < 20.0)
    assert resampled.tolist() == [False, True, False]
    np.testing.assert_array_equal(Xr[[0, 2]], X[[0, 2]])
    np.testing.assert_array_equal(lwr[[0, 2]], lw[[0, 2]])
    np.testing.assert_allclose(lwr[1], -math.log(N))
    assert pf.n_eff(lwr)[1] == pytest.approx(N)
    # Every resampled particle is one of the originals of that target.
    originals = {tuple(row) for row in X[1]}
    assert all(tuple(row) in originals for row in Xr[1])


def test_estimate_matches_numpy_weighted(rng):
    T, N = 3, 400
    X = rng.normal(size=(T, N, 4)) * [1.0, 0.1, 2.0, 0.1]
    lw = rng.normal(size=(T, N))
    mean, cov_xy = pf.estimate(X, lw)
    for t in range(T):
        w = np.exp(lw[t])
        np.testing.assert_allclose(mean[t], np.average(X[t], axis=0, weights=w), rtol=1e-10)
        ref = np.cov(X[t][:, [0, 2]].T, aweights=w, bias=True)
        np.testing.assert_allclose(cov_xy[t], ref, rtol=1e-10)


# ---------------------------------------------------------------------------
# SIR against a Kalman filter (linear-Gaussian reference)
# ---------------------------------------------------------------------------

H_POS = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 0.0, 1.0, 0.0]])


def kalman_cv(m0, P0, dts, ys, Q, r_m):
    """Exact posterior of the CV model with position measurements y = H x + N(0, r^2 I)."""
    m, P = m0.copy(), P0.copy()
    R = r_m**2 * np.eye(2)
    means, covs = [], []
    for dt, y in zip(dts, ys):
        F = pf.cv_transition(dt)
        m, P = F @ m, F @ P @ F.T + Q
        S = H_POS @ P @ H_POS.T + R
        K = P @ H_POS.T @ np.linalg.inv(S)
        m = m + K @ (y - H_POS @ m)
        P = (np.eye(4) - K @ H_POS) @ P
        means.append(m)
        covs.append(P)
    return np.array(means), np.array(covs)


def test_sir_step_matches_kalman_filter(seed, rng):
    """SIR (predict / weight / estimate / resample) vs the exact KF posterior.

    Table I process noise, irregular dt in [0.5, 1.5] s, position measurements
    with r = 1 m, N = 20000, 50 steps. Tolerance from the Monte-Carlo error:
    the SIR mean has variance c P / N with c ~ 15-20 for this model (measured
    over seeds), i.e. a typical error of 0.03 posterior sd at N = 20000. The
    error is heavy-tailed in time: a 3-sigma innovation leaves only tens of
    effective particles and the error then decays over some steps. A bug (F,
    Q, weighting, estimate) biases every step, so the statistic is the median
    over steps. Over 600 seeds the median was at most 0.09 sd for the mean and
    0.05 for the covariance; the bounds (0.2, 0.1) leave a factor 2 on those
    worst cases. A likelihood tempered by 1.3 or a constant dt = 1 s fail them.
    """
    N, M, r_m = 20_000, 50, 1.0
    cfg = pf.make_config("PFG", n_particles=N, n_threshold=N / 2)
    Q = cfg.process_cov
    m0 = np.array([1.0, 0.5, 2.0, -0.3])
    P0 = np.diag([0.5**2, 0.2**2, 0.5**2, 0.2**2])
    sim = np.random.default_rng([seed, 1])
    dts = sim.uniform(0.5, 1.5, M)
    x, ys = m0.copy(), []
    for dt in dts:
        x = pf.cv_transition(dt) @ x + sim.multivariate_normal(np.zeros(4), Q)
        ys.append(H_POS @ x + r_m * sim.standard_normal(2))
    kf_mean, kf_cov = kalman_cv(m0, P0, dts, ys, Q, r_m)

    X = m0 + rng.standard_normal((1, N, 4)) * np.sqrt(np.diag(P0))  # P0 is diagonal
    lw = np.full((1, N), -math.log(N))
    err_mean, err_cov = [], []
    for k in range(M):
        y = ys[k]

        def loglik(Xp, y=y):
            return -0.5 * ((Xp[..., [0, 2]] - y) ** 2).sum(axis=-1) / r_m**2

        X, lw, info = pf.sir_step(X, lw, dts[k], loglik, cfg, rng)
        sd = np.sqrt(np.diag(kf_cov[k]))
        err_mean.append(np.abs((info.mean[0] - kf_mean[k]) / sd).max())
        P_xy = kf_cov[k][np.ix_([0, 2], [0, 2])]
        scale = np.sqrt(np.outer(np.diag(P_xy), np.diag(P_xy)))
        err_cov.append(np.abs((info.cov_xy[0] - P_xy) / scale).max())
        np.testing.assert_array_equal(info.update_skipped, False)
    err_mean = np.array(err_mean)
    assert np.median(err_mean) < 0.2, err_mean.round(3)
    assert np.median(err_cov) < 0.1, np.round(err_cov, 3)


# ---------------------------------------------------------------------------
# Range-based filters: convergence, NLOS rejection, batching
# ---------------------------------------------------------------------------

# The paper's filters through the Tracker, with Table I noise and more particles than Table I's 100:
# with sigma_n = 3 m the posterior sd is about 1 m, so the Monte-Carlo error of a 100-particle mean
# would itself be ~0.3 m. N = 3000; the bounds below were measured over seeds (see each test).
N_RANGE = 3000
TRUTH_XY = np.array([3.2, 6.1])
LOS_GRID = Grid(0.0, 20.0, 5)


def track_static(spec, z_m, seed, p_los=None, M=50):
    """M epochs 1 s apart with the ranges z_m (K,) to ANCHORS_XYZ through the Tracker's paper filter
    (N_RANGE particles, first cloud uniform over BOUNDS_XY, the localizer's soft floor constraint): the M
    results. PFG-C and PFL-C get a constant LOS curve per reading, p_los (K,) (default 1: all LOS)."""
    cfg = pf.make_config(spec, n_particles=N_RANGE, n_threshold=N_RANGE / 2)
    tr = Tracker(cfg, ANCHORS_XYZ, BOUNDS_XY, np.random.default_rng(seed))
    K = len(z_m)
    curves = grid = None
    if cfg.use_classifier:
        p = np.ones(K) if p_los is None else np.asarray(p_los, float)
        curves, grid = np.repeat(p[:, None], LOS_GRID.n, axis=1), LOS_GRID
    return [tr.update([Epoch("t", float(m), np.arange(K), z_m, curves, grid)])[0] for m in range(M)]


def final_error_m(results, truth_xy=TRUTH_XY):
    return float(np.hypot(*(results[-1].mean[[0, 2]] - truth_xy)))


@pytest.mark.parametrize("spec", ["PFG", "PFG-C", "PFL", "PFL-C"])
def test_static_target_converges(spec, seed):
    """Reference: the true position, where exact ranges put the likelihood's peak. Over 300 seeds the
    final error stayed below 0.13 m for every spec."""
    results = track_static(spec, true_ranges(TRUTH_XY, ANCHORS_XYZ), seed)
    assert final_error_m(results) < 0.3
    assert all(r.classified == spec.endswith("-C") and 1.0 <= r.n_eff <= N_RANGE for r in results)


def test_classifier_rejects_nlos_anchor(seed):
    """Anchor 2 reads 8 m too long and the classifier says p(c|z,x) = 0.1 < p_los: PFG-C gives it the
    constant p_rand (eq. 4) and converges; PFG is pulled away. Over 300 seeds: PFG-C below 0.13 m, PFG
    3.0-3.6 m."""
    z_m = true_ranges(TRUTH_XY, ANCHORS_XYZ)
    z_m[2] += 8.0
    p_los = np.ones(len(z_m))
    p_los[2] = 0.1
    assert final_error_m(track_static("PFG-C", z_m, seed, p_los)) < 0.3
    assert final_error_m(track_static("PFG", z_m, seed)) > 1.5


def track_rooms(seed, M=50):
    """T = 3 targets in one Tracker (PFL, N_RANGE particles), filtered in one batched step per epoch: each
    in its own room (shifted copies of ANCHORS_XYZ' six anchors), seeing only that room's anchors; target 1
    misses anchor 0 every other epoch. First clouds uniform over the box of all three rooms. Returns each
    target's final error (3,), m."""
    cfg = pf.make_config("PFL", n_particles=N_RANGE, n_threshold=N_RANGE / 2)
    shifts = np.array([[0.0, 0.0, 0.0], [20.0, 0.0, 0.0], [0.0, -30.0, 0.0]])
    anchors = np.concatenate([ANCHORS_XYZ + s for s in shifts])  # (18, 3): room t holds rows 6 t .. 6 t + 5
    truths = np.array([[3.2, 6.1], [26.0, 2.5], [8.0, -22.0]])
    tr = Tracker(cfg, anchors, (0.0, 30.0, -30.0, 10.0), np.random.default_rng(seed))
    K = len(ANCHORS_XYZ)
    for m in range(M):
        epochs = []
        for t in range(3):
            idx = np.arange(t * K, (t + 1) * K)
            if t == 1 and m % 2 == 0:
                idx = idx[1:]
            epochs.append(Epoch(f"target{t}", float(m), idx, true_ranges(truths[t], anchors[idx])))
        results = tr.update(epochs)
    return np.array([final_error_m([r], truths[t]) for t, r in enumerate(results)])


def test_batched_targets_converge_to_their_own_truths(seed):
    """Each target of :func:`track_rooms` ends at its own truth. Over 300 seeds the final errors stayed
    below @@B m."""
    err_m = track_rooms(seed)
    assert np.all(err_m < 0.3), err_m


# ---------------------------------------------------------------------------
# step: order of operations, the classifier callable, degenerate updates
# ---------------------------------------------------------------------------


def test_step_calls_los_fn_on_predicted_distances(seed):
    cfg = pf.make_config("PFG-C", n_particles=64)
    X, lw = pf.init_uniform(2, 64, BOUNDS_XY, np.random.default_rng(seed))
    z = np.stack([true_ranges(TRUTH_XY, ANCHORS_XYZ)] * 2)
    mask = np.ones_like(z, dtype=bool)
    seen = []

    def los_fn(distance_m):
        seen.append(distance_m.copy())
        return np.full_like(distance_m, 0.9)

    rng_step = np.random.default_rng([seed, 1])
    X1, lw1, info = pf.step(X, lw, 0.5, ANCHORS_XYZ, z, mask, cfg, rng_step, los_fn)
    # Reference: predict with the same stream, then weight, estimate, resample.
    ref_rng = np.random.default_rng([seed, 1])
    Xp = pf.predict(X, 0.5, cfg, ref_rng)
    d = pf.particle_distances(Xp, ANCHORS_XYZ, cfg.receiver_height_m)
    assert len(seen) == 1
    np.testing.assert_array_equal(seen[0], d)
    lw_post = pf.normalise(lw + log_likelihood(cfg, d, z, mask, np.full_like(d, 0.9)))
    mean, cov_xy = pf.estimate(Xp, lw_post)
    # estimated before resampling; to rounding, as the reference normalises the weights twice
    np.testing.assert_allclose(info.mean, mean, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(info.cov_xy, cov_xy, rtol=1e-12, atol=1e-15)
    np.testing.assert_allclose(info.n_eff, pf.n_eff(lw_post), rtol=1e-12)
    X_ref, lw_ref, resampled = pf.resample_if_needed(Xp, lw_post, cfg.n_threshold, ref_rng)
    np.testing.assert_array_equal(info.resampled, resampled)
    np.testing.assert_array_equal(X1, X_ref)
    np.testing.assert_array_equal(lw1, lw_ref)

    # Without the classifier the callable is never evaluated.
    seen.clear()
    pf.step(X, lw, 0.5, ANCHORS_XYZ, z, mask, pf.make_config("PFG", n_particles=64),
            np.random.default_rng(seed), los_fn)
    assert seen == []


def test_correct_keeps_weights_when_every_particle_is_impossible(rng):
    cfg = pf.make_config("PFG", n_particles=10, n_threshold=0.0)
    X, lw = pf.init_uniform(2, 10, BOUNDS_XY, rng)
    lw[0] = np.log(np.arange(1, 11) / 55.0)

    def loglik(Xp):
        out = -0.5 * Xp[..., 0] ** 2
        out[0] = -np.inf
        return out

    X1, lw1, info = pf.correct(X, lw, loglik, cfg, rng)
    assert info.update_skipped.tolist() == [True, False]
    np.testing.assert_allclose(lw1[0], lw[0])
    np.testing.assert_allclose(lw1[1], pf.normalise(lw[1:] + loglik(X)[1:])[0])
    with pytest.raises(ValueError):
        pf.correct(X, lw, lambda Xp: np.full(lw.shape, np.nan), cfg, rng)


# ---------------------------------------------------------------------------
# The Tracker's paper filter is these functions
# ---------------------------------------------------------------------------


def _epochs(seed, M=12):
    """Irregular timestamps with a repeat and a step back; noisy ranges; gaps (at least one reading)."""
    sim = np.random.default_rng([seed, 99])
    t_s = np.cumsum(sim.uniform(0.1, 1.5, M))
    t_s[4] = t_s[3]  # repeated timestamp
    t_s[7] = t_s[6] - 0.3  # out of order
    z = true_ranges(TRUTH_XY, ANCHORS_XYZ)[None] + sim.normal(scale=0.5, size=(M, 6))
    mask = sim.random((M, 6)) > 0.2
    mask[np.arange(M), np.arange(M) % 6] = True
    rssi_dbm = sim.uniform(-90, -50, (M, 6))
    return t_s, z, mask, rssi_dbm


def _los_curves(rssi_dbm, grid):
    """LOS curves (K, G) on grid: any deterministic function of (RSSI, distance) stands in for the GPC's."""
    return 1.0 / (1.0 + np.exp(0.1 * (rssi_dbm[:, None] + 60.0) + 0.3 * (grid.values[None, :] - 5.0)))


def _soft_floor(P, bounds_xy=BOUNDS_XY, sigma_m=0.5):
    """The localizer's soft floor constraint: -0.5 (distance outside the bounds / 0.5 m)^2."""
    xmin, xmax, ymin, ymax = bounds_xy
    dx = np.maximum(xmin - P[..., 0], 0.0) + np.maximum(P[..., 0] - xmax, 0.0)
    dy = np.maximum(ymin - P[..., 2], 0.0) + np.maximum(P[..., 2] - ymax, 0.0)
    return -0.5 * (dx * dx + dy * dy) / sigma_m**2


@pytest.mark.parametrize("spec", ["PFG", "PFL-C"])
def test_tracker_is_sir_step_with_the_time_since_the_latest_epoch(spec, seed):
    """The paper's filter in the Tracker, written out with the pf functions and the same draws: the first
    cloud uniform over the bounds at rest; every epoch predicted with dt = t - the latest time seen, so 0
    for the first epoch, a repeated and an out-of-order one, which keeps the latest time; the epoch's
    readings (a different set each time) weighted by eqs. 3-4 plus the soft floor constraint; the reported
    estimate before resampling."""
    cfg = pf.make_config(spec, n_particles=200, n_threshold=80)
    t_s, z, mask, rssi_dbm = _epochs(seed)
    grid = Grid(0.0, 15.0, 31)
    tr = Tracker(cfg, ANCHORS_XYZ, BOUNDS_XY, np.random.default_rng(seed))
    rng = np.random.default_rng(seed)
    X, lw = pf.init_uniform(1, 200, BOUNDS_XY, rng)
    t_last = None
    for m in range(len(t_s)):
        idx = np.flatnonzero(mask[m])
        curves = _los_curves(rssi_dbm[m, idx], grid) if cfg.use_classifier else None
        res = tr.update([Epoch("t", t_s[m], idx, z[m, idx], curves, grid if cfg.use_classifier else None)])[0]

        dt = 0.0 if t_last is None else max(t_s[m] - t_last, 0.0)
        t_last = t_s[m] if t_last is None else max(t_last, t_s[m])
        los_fn = None if curves is None else (lambda d, c=curves: interp_curves(c[None], grid, d))
        range_ll = pf.make_range_loglik(ANCHORS_XYZ[idx], z[m, idx][None], np.ones((1, len(idx)), bool), cfg,
                                        los_fn)
        X, lw, info = pf.sir_step(X, lw, dt, lambda P: range_ll(P) + _soft_floor(P), cfg, rng)
        np.testing.assert_array_equal(res.mean, info.mean[0])
        np.testing.assert_array_equal(res.cov_xy, info.cov_xy[0])
        assert res.n_eff == info.n_eff[0]
        assert tr.last_t("t") == t_last
    X_tr, lw_tr = tr.particles("t")
    np.testing.assert_array_equal(X_tr, X[0])
    np.testing.assert_array_equal(lw_tr, lw[0])
