"""The compiled kernels (blepos.engine.kernels) give the numbers of the formulas they implement.

Each reference is a straightforward float64 numpy computation written from the formula in the docstring
it names (the path-loss mean of blepos.core.pathloss.PathLoss, DbGaussian's density, the epoch offset of
common_offset, self-calibration's profile and conjugate update in blepos.engine.selfcal), not from the
kernel's loops; float32 kernels agree to float32 rounding, float64 ones to float64 rounding, and the
white-noise-acceleration move bit for bit with its numpy expression.
"""

from __future__ import annotations

import math

import numpy as np
import pytest

from blepos.engine import kernels as kn

ULP32 = np.finfo(np.float32).eps


def _apply(fn, x):
    from numba import njit

    @njit
    def loop(a, out):
        for i in range(a.size):
            out[i] = fn(a[i])
    out = np.empty_like(x)
    loop(x, out)
    return out


def test_log32_is_within_two_and_a_half_ulp_of_the_exact_log():
    """numpy's own float32 log is off by up to 2.46 ulp on the same values."""
    rng = np.random.default_rng(0)
    x = np.concatenate([np.exp(rng.uniform(-80, 80, 200_000)), [1.0, 0.5, 2.0, 1e-30, 3e38],
                        np.nextafter(np.float32(1.0), 0) ** np.arange(1, 50)]).astype(np.float32)
    got = _apply(kn.log32, x).astype(float)
    want = np.log(x.astype(float))
    ulp = np.spacing(np.abs(want).astype(np.float32)).astype(float)
    assert np.max(np.abs(got - want) / ulp) <= 2.5
    assert _apply(kn.log32, np.ones(3, np.float32))[0] == 0.0


def test_exp32_is_within_two_ulp_of_the_exact_exp_and_flushes_below_the_normal_range():
    rng = np.random.default_rng(1)
    x = np.concatenate([rng.uniform(-87, 0, 200_000), rng.uniform(0, 88, 1000), [0.0, -1e-7, -87.0]])
    x = x.astype(np.float32)
    got = _apply(kn.exp32, x).astype(float)
    want = np.exp(x.astype(float))
    ulp = np.spacing(want.astype(np.float32)).astype(float)
    assert np.max(np.abs(got - want) / ulp) <= 2.0
    assert np.all(_apply(kn.exp32, np.array([-87.5, -200.0, -1e30], np.float32)) == 0.0)


def _readings(rng, T, K, N, D=4):
    X = np.zeros((T, N, D))
    X[..., 0], X[..., 2] = rng.uniform(-1, 21, (T, N)), rng.uniform(-1, 16, (T, N))
    X[..., 1], X[..., 3] = rng.normal(0, 1, (T, N)), rng.normal(0, 1, (T, N))
    if D == 5:
        X[..., 4] = rng.choice([1.0, 4.0], (T, N))
    A = np.column_stack([rng.uniform(0, 20, K), rng.uniform(0, 15, K), rng.uniform(0.5, 3.0, K)])
    idx = np.array([rng.permutation(K) for _ in range(T)])
    a, gam = rng.uniform(-70, -50, K), rng.uniform(1.5, 3.5, K)
    r = rng.uniform(-95, -45, (T, K))
    return X, A, idx, a, gam, r


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("D", [4, 5])
def test_log_distance_residuals_are_the_path_loss_residuals(dtype, D):
    """e = r - (a - 10 gamma log10(max(d, d_min) / d0)) and L = log10(max(d, d_min) / d0) (PathLoss.mean_dbm)."""
    from blepos.core.pathloss import MIN_DISTANCE_M

    rng = np.random.default_rng(2)
    T, K, N, h, d0 = 3, 6, 257, 1.2, 1.78
    X, A, idx, a, gam, r = _readings(rng, T, K, N, D)
    X[0, :3, 0], X[0, :3, 2] = A[idx[0, 0], 0], A[idx[0, 0], 1]  # particles under an anchor: the floor binds
    if D == 5:
        X[0, :3, 4] = A[idx[0, 0], 2]
    ft = np.dtype(dtype)
    Ak = A[idx]
    g = gam[idx]
    y0 = (r - a[idx] - 10.0 * math.log10(d0) * g).astype(ft)
    slope = ((5.0 / math.log(10.0)) * g).astype(ft)
    e, L = np.empty((T, K, N), ft), np.empty((T, K, N), ft)
    kn.log_distance_residuals(X, *(np.ascontiguousarray(Ak[..., c], ft) for c in range(3)),
                              ((h - Ak[..., 2]) ** 2).astype(ft), y0, slope, ft.type(MIN_DISTANCE_M**2), True, D == 5,
                              e, L, ft.type(0.5 / math.log(10.0)), ft.type(math.log10(d0)))
    z = X[..., 4] if D == 5 else np.full(X.shape[:2], h)
    d = np.sqrt((X[:, None, :, 0] - Ak[..., 0, None]) ** 2 + (X[:, None, :, 2] - Ak[..., 1, None]) ** 2
                + (z[:, None, :] - Ak[..., 2, None]) ** 2)
    want_L = np.log10(np.maximum(d, MIN_DISTANCE_M) / d0)
    want_e = r[..., None] - (a[idx][..., None] - 10.0 * g[..., None] * want_L)
    tol = 1e-12 if dtype == "float64" else 8 * ULP32
    np.testing.assert_allclose(L, want_L, rtol=0, atol=tol * 10)
    np.testing.assert_allclose(e, want_e, rtol=0, atol=tol * 100)


@pytest.mark.parametrize("dtype", ["float32", "float64"])
@pytest.mark.parametrize("eps", [0.0, 0.07])
@pytest.mark.parametrize("prior", [None, 0.3])
def test_db_loglik_is_dbgaussians_density_after_the_epoch_offset(dtype, eps, prior):
    """sum_k log((1 - eps) N(e_k - c; 0, s_k^2) + eps / 60) - prior c^2 / 2 over the heard readings,
    c = sum w e / (prior + sum w), w = 1 / s^2 (DbGaussian, common_offset); the kernel leaves out the
    Gaussian's constant when eps = 0."""
    from blepos.engine.measurement import OUTLIER_SPAN_DB, common_offset, db_constants

    rng = np.random.default_rng(3)
    T, K, N = 4, 7, 300
    ft = np.dtype(dtype)
    e = rng.normal(0, 6, (T, K, N)).astype(ft)
    s = rng.uniform(2, 7, (T, K))
    mask = rng.random((T, K)) < 0.8
    mask[:, 0] = True
    off = common_offset(s[:, None], mask[:, None], None if prior is None else np.full((T, 1, 1), prior))
    g, p, q, const = db_constants(s, mask, eps, ft)
    ll = np.empty((T, N))
    kn.db_loglik(e, np.ascontiguousarray(off.v, ft), off.prior_precision, g, p, q, eps > 0, ll)
    if eps == 0:
        ll += const[:, None]
    e64 = e.astype(float)
    w = np.where(mask, 1 / s**2, 0.0)
    c = (w[..., None] * e64).sum(1) / ((prior or 0.0) + w.sum(1))[:, None]  # (T, N)
    u = e64 - c[:, None]
    lg = -0.5 * (u / s[..., None]) ** 2 - np.log(s[..., None]) - 0.5 * math.log(2 * math.pi)
    if eps > 0:
        lg = np.logaddexp(math.log1p(-eps) + lg, math.log(eps / OUTLIER_SPAN_DB))
    want = np.where(mask[..., None], lg, 0.0).sum(1) - 0.5 * (prior or 0.0) * c**2
    tol = 1e-10 if dtype == "float64" else 2e-4
    np.testing.assert_allclose(ll, want, rtol=0, atol=tol)


def test_the_logistic_normal_cdf_is_within_its_published_error():
    """Bowling et al. (2009): 1 / (1 + exp(-(1.5976 u + 0.07056 u^3))) is within 1.42e-4 of Phi(u) for
    every u, 1.4e-4 rounded (scipy.special.ndtr on a fine grid)."""
    from scipy import special

    u = np.linspace(-10, 10, 200_001)
    approx = 1.0 / (1.0 + np.exp(-(kn.PHI_A * u + kn.PHI_B * u**3)))
    assert np.abs(approx - special.ndtr(u)).max() < 1.42e-4  # 1.4145e-4 at u = 1.476


@pytest.mark.parametrize("dtype", ["float32", "float64"])
def test_silence_loglik_is_the_censored_readings_log_probability(dtype):
    """sum_j log(1 - hear_j Phi((c - e_j) / s_j)) over the silent anchors (scipy.special.ndtr), added to
    what ll holds; hear 0 is an empty slot. The logistic Phi is within 1.42e-4, so each term within
    hear 1.42e-4 / (1 - hear), plus float32 rounding."""
    from scipy import special

    rng = np.random.default_rng(5)
    T, J, N = 3, 6, 400
    ft = np.dtype(dtype)
    e = rng.normal(0, 8, (T, J, N)).astype(ft)
    c = rng.normal(0, 3, (T, N)).astype(ft)
    s = rng.uniform(2, 7, (T, J))
    hear = np.where(rng.random((T, J)) < 0.8, rng.uniform(0.3, 0.9, (T, J)), 0.0)
    ll = np.full((T, N), 1.5)
    kn.silence_loglik(e, c, (1 / s).astype(ft), hear.astype(ft), ll)
    u = (c[:, None, :].astype(float) - e.astype(float)) / s[..., None]
    want = 1.5 + np.log1p(-hear[..., None] * special.ndtr(u)).sum(1)
    per_term = (hear * 1.42e-4 / (1 - hear)).sum(1)[:, None]
    assert np.all(np.abs(ll - want) <= per_term + (1e-12 if dtype == "float64" else 3e-5))
    assert np.ptp(ll) > 1.0


@pytest.mark.parametrize("eps", [0.0, 0.05])
def test_profile_loglik_is_the_profiles_density(eps):
    """sum_k log(a_k exp(-u^2) + b_k), u = (10 dgamma_g L + base - pred_g - c_g) h_k (SelfCalibration.update),
    in float32 against float64."""
    rng = np.random.default_rng(4)
    T, G, K, M = 3, 7, 6, 48
    base, Lp = rng.normal(0, 8, (T, K, M)), rng.uniform(0, 1.2, (T, K, M))
    pred, c = rng.normal(0, 3, (T, G, K)), rng.normal(0, 2, (T, G, M))
    dg = np.array([-1.5, -1.0, -0.5, 0.0, 0.5, 1.0, 1.5])
    s, mask = rng.uniform(2, 6, (T, K)), rng.random((T, K)) < 0.8
    h = np.where(mask, math.sqrt(0.5) / s, 0.0)
    a = np.where(mask, (1 - eps) / (s * math.sqrt(2 * math.pi)), 0.0) if eps else np.zeros((T, K))
    b = np.where(mask, eps / 60.0, 1.0) if eps else np.ones((T, K))
    f = np.float32
    out = np.empty((T, G, M), f)
    kn.profile_loglik(*(np.ascontiguousarray(v, f) for v in (base, Lp, pred, c, 10 * dg, h, a, b)), eps > 0, out)
    u = (10 * dg[None, :, None, None] * Lp[:, None] + base[:, None] - pred[..., None] - c[:, :, None, :]) \
        * h[:, None, :, None]
    want = (np.log(a[:, None, :, None] * np.exp(-u * u) + b[:, None, :, None]) if eps else -u * u).sum(2)
    np.testing.assert_allclose(out, want, rtol=0, atol=5e-4 * max(1.0, np.abs(want).max() / 100))


def test_selfcal_information_is_the_conjugate_update():
    """The weighted moments, the Huber-weighted precisions, the tau^2 statistics and the summed information
    vectors of SelfCalibration.update against a float64 computation of its formulas, two slots."""
    rng = np.random.default_rng(5)
    T, M, K, G, P = 5, 48, 4, 3, 7
    Q = P + 1
    e0, Lq = rng.normal(0, 5, (T, M, K)), rng.uniform(0, 1.2, (T, M, K))
    wp = rng.random((T, M))
    wp /= wp.sum(1, keepdims=True)
    dg = np.array([-0.5, 0.0, 0.5])
    s2, mask = rng.uniform(4, 30, (T, K)), rng.random((T, K)) < 0.8
    m = mask.astype(float)
    pred, tau2, var0 = rng.normal(0, 2, (T, G, K)), rng.uniform(0.5, 4, T), rng.uniform(0.1, 2, (T, G))
    huber, jb = 2.5, rng.integers(0, G, T)
    idx = np.array([rng.permutation(P - 1)[:K] for _ in range(T)])
    col = np.where(mask, idx + 1, P)
    slots = np.array([3, 1, 3, 3, 1])
    u, inv = np.unique(slots, return_inverse=True)
    tau_stats = np.zeros((4, 3))
    outer, wsum, vsum = np.zeros((2, G, Q, Q)), np.zeros((2, G, Q)), np.zeros((2, G, Q))
    kn.selfcal_information(e0, Lq, wp, dg, s2, pred, tau2, var0, m, huber, jb, col, inv, tau_stats, slots,
                           outer, wsum, vsum)
    want_tau, want_outer = np.zeros((4, 3)), np.zeros((2, G, Q, Q))
    want_w, want_v = np.zeros((2, G, Q)), np.zeros((2, G, Q))
    for t in range(T):
        me, mL = wp[t] @ e0[t], wp[t] @ Lq[t]
        ve, vL = wp[t] @ (e0[t] - me) ** 2, wp[t] @ (Lq[t] - mL) ** 2
        cv = wp[t] @ ((e0[t] - me) * (Lq[t] - mL))
        for j in range(G):
            y = me + 10 * dg[j] * mL
            D = np.maximum(s2[t] + ve + 20 * dg[j] * cv + 100 * dg[j] ** 2 * vL, 1e-6)
            z = np.abs(y - pred[t, j]) / np.sqrt(D + tau2[t] + var0[t, j])
            prec = m[t] * np.minimum(1, huber / np.maximum(z, 1e-12)) / D
            if j == jb[t]:
                tb = max(prec.sum(), 1e-12)
                want_tau[slots[t]] += [((prec * (y - pred[t, j])).sum() / tb) ** 2, 1 / tb, 1]
            sc = 1 / tau2[t] + prec.sum()
            w, v = np.zeros(Q), np.zeros(Q)
            w[0], v[0] = prec.sum(), (prec * y).sum()
            w[col[t]], v[col[t]] = prec, prec * y
            v -= w * (prec * y).sum() / sc
            want_outer[inv[t], j] += np.outer(w, w) / sc
            want_w[inv[t], j] += w
            want_v[inv[t], j] += v
    for got, want in ((tau_stats, want_tau), (outer, want_outer), (wsum, want_w), (vsum, want_v)):
        np.testing.assert_allclose(got, want, rtol=1e-12, atol=1e-12)


def test_wna_move_is_the_numpy_expression_bit_for_bit():
    rng = np.random.default_rng(6)
    T, N = 3, 101
    X = rng.uniform(-2, 12, (T, N, 5))
    dt, l11, l21, l22 = (rng.uniform(0, 0.5, T) for _ in range(4))
    e = rng.standard_normal((T, N, 4))
    out = np.empty_like(X)
    bounds = np.array([0.0, 10.0, 0.0, 8.0])
    far = kn.wna_move(X, dt, l11, l21, l22, e, bounds, out)
    want = X.copy()
    want[..., 0] += dt[:, None] * X[..., 1] + l11[:, None] * e[..., 0]
    want[..., 1] += l21[:, None] * e[..., 0] + l22[:, None] * e[..., 1]
    want[..., 2] += dt[:, None] * X[..., 3] + l11[:, None] * e[..., 2]
    want[..., 3] += l21[:, None] * e[..., 2] + l22[:, None] * e[..., 3]
    n_far = []
    for c, v, lo, hi in ((0, 1, 0.0, 10.0), (2, 3, 0.0, 8.0)):
        x, vx = want[..., c], want[..., v]
        below, above = x < lo, x > hi
        x[below], x[above] = 2 * lo - x[below], 2 * hi - x[above]
        vx[below | above] = 0.0
        n_far.append(int(((x < lo) | (x > hi)).sum()))
    np.testing.assert_array_equal(out, want)
    assert tuple(far) == tuple(n_far)


def test_weigh_gives_the_normalised_weights_the_estimate_and_n_eff():
    """lw + ll normalised by scipy's logsumexp, the weighted mean and (x, y) covariance, 1 / sum w^2;
    a target whose lw + ll is -inf everywhere keeps its prior weights (pf.correct)."""
    from scipy.special import logsumexp

    from blepos.core.pf_kernels import weigh

    rng = np.random.default_rng(7)
    T, N = 4, 300
    X = rng.normal(0, 3, (T, N, 5))
    lw = np.log(rng.dirichlet(np.ones(N), T))
    ll = rng.normal(-20, 5, (T, N))
    ll[1, :] = -np.inf
    ll[2, :7] = -np.inf
    out = [np.empty((T, N)), np.empty((T, N)), np.empty((T, 5)), np.empty((T, 2, 2)), np.empty(T), np.empty(T, bool)]
    assert weigh(lw, ll, X, *out) == 0
    lw_post, w, mean, cov, ess, skipped = out
    a = lw + ll
    a[1] = lw[1]
    want_lw = a - logsumexp(a, axis=1, keepdims=True)
    want_w = np.exp(want_lw)
    want_mean = (want_w[..., None] * X).sum(1)
    r = X[..., [0, 2]] - want_mean[:, None, [0, 2]]
    want_cov = (want_w[..., None, None] * r[..., :, None] * r[..., None, :]).sum(1)
    np.testing.assert_array_equal(skipped, [False, True, False, False])
    np.testing.assert_allclose(lw_post, want_lw, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(w, want_w, rtol=1e-12, atol=1e-300)
    np.testing.assert_allclose(mean, want_mean, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(cov, want_cov, rtol=1e-12, atol=1e-12)
    np.testing.assert_allclose(ess, 1 / (want_w**2).sum(1), rtol=1e-12)


def test_systematic_indices_are_searchsorted_on_the_cumulative_weights():
    from blepos.core.pf_kernels import systematic_indices

    rng = np.random.default_rng(8)
    T, N = 6, 257
    w = rng.dirichlet(np.full(N, 0.3), T)
    w[0] = 0.0
    w[0, 17] = 1.0
    u = rng.random(T)
    idx = np.empty((T, N), np.intp)
    systematic_indices(w, u, idx)
    for t in range(T):
        c = np.cumsum(w[t]) / w[t].sum()
        c[-1] = 1.0
        np.testing.assert_array_equal(idx[t], np.searchsorted(c, (u[t] + np.arange(N)) / N, side="right"))
    assert np.all(idx[0] == 17)


def test_gather_rows_is_take_along_axis_on_the_rows():
    from blepos.core.pf_kernels import gather_rows

    rng = np.random.default_rng(9)
    X = rng.normal(size=(5, 40, 5))
    rows = np.array([0, 3])
    idx = np.sort(rng.integers(0, 40, (2, 40)), axis=1)
    want = X.copy()
    want[rows] = np.take_along_axis(X[rows], idx[:, :, None], axis=1)
    gather_rows(X, rows, idx)
    np.testing.assert_array_equal(X, want)
