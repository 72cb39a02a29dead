"""GP classifier with EP: closed forms, brute-force quadrature, finite differences.

References:
- n = 1: log Z = log Phi(y m / sqrt(1 + k)) exactly (R&W 2006 eq. 3.82); EP is
  exact for a single probit site because moment matching of a 1-D Gaussian
  times Phi reproduces Z_hat.
- n = 2..4: the exact posterior by tensor-product Gauss-Hermite quadrature of
  Z = E_{f ~ N(m, K)} prod_i Phi(y_i f_i) (independent code, in this file). EP is
  an approximation; for the probit likelihood its log Z and posterior moments
  are known to be very close to exact (Kuss & Rasmussen 2005, JMLR 6). On these
  problems we observed gaps <= 1.1e-3 in log Z, <= 4e-4 in the posterior mean
  and <= 3e-3 in predictive probabilities, so the tolerances are 5e-3, 2e-3 and
  1e-2: tight enough that a wrong site update, a missing mean term or a wrong
  log Z term fails (each such bug we tried moved these by > 0.05).
- gradient: central finite differences of log Z_EP with EP run to tol 1e-12.
- low-rank path: the dense Alg. 3.5 on the same data is the reference. The
  pivoted-Cholesky kernel matches K entrywise to 1e-8 sf^2, so log Z, the
  posterior moments and the gradient must agree with the dense values to
  ~1e-5 (seen: 1.3e-6 in log Z at n = 1,000); an algebra slip (a missing
  Dg, a wrong sign in the trace term) moves them by > 1e-2.
"""

from __future__ import annotations

import itertools

import numpy as np
import pytest
from hypothesis import given, settings, strategies as st
from numpy.polynomial.hermite_e import hermegauss
from scipy.special import ndtr
from scipy.stats import norm

from blepos.core.ep import (
    ep_posterior,
    ep_posterior_low_rank,
    log_Z_gradient,
    log_Z_gradient_low_rank,
    low_rank_kernel,
    se_ard_kernel,
)
from blepos.core.gpc import GPClassifier


def _quadrature(X, y, m, ell, sf, Xs, deg):
    n = len(y)
    K = se_ard_kernel(X, X, ell, sf) + 1e-10 * np.eye(n)
    u, w = hermegauss(deg)
    w = w / np.sqrt(2.0 * np.pi)
    U = np.array(list(itertools.product(u, repeat=n)))
    W = np.prod(np.array(list(itertools.product(w, repeat=n))), axis=1)
    F = m + U @ np.linalg.cholesky(K).T
    lik = np.prod(ndtr(y * F), axis=1)
    Z = W @ lik
    post_mean = (W * lik) @ F / Z
    ks = se_ard_kernel(X, Xs, ell, sf)
    A = np.linalg.solve(K, ks)
    mu_s = m + (F - m) @ A
    var_s = sf**2 - np.sum(ks * A, axis=0)
    p = (W * lik) @ ndtr(mu_s / np.sqrt(1.0 + var_s)) / Z
    return np.log(Z), post_mean, p


def _problem(n, seed):
    r = np.random.default_rng(seed)
    X = r.normal(size=(n, 2))
    y = r.choice([-1.0, 1.0], n)
    m = 0.5 * r.normal()
    ell = np.exp(0.3 * r.normal(size=2))
    sf = np.exp(0.3 * r.normal()) + 0.5
    return X, y, m, ell, sf, r.normal(size=(5, 2))


@pytest.mark.parametrize("y0", [1.0, -1.0])
@pytest.mark.parametrize("m,sf", [(0.0, 1.0), (0.7, 1.5), (-1.2, 0.3)])
def test_single_point_closed_form(y0, m, sf):
    clf = GPClassifier(mean=m, lengthscales=(1.0, 2.0), signal_std=sf, jitter=0.0, tol=1e-12)
    clf.fit(np.array([[0.3, 1.0]]), [y0], optimize=False)
    assert clf.converged
    expected = norm.logcdf(y0 * m / np.sqrt(1.0 + sf**2))
    assert clf.log_marginal_likelihood() == pytest.approx(expected, abs=1e-9)


@pytest.mark.parametrize("n,deg,seed", [(2, 60, 11), (2, 60, 12), (3, 40, 13), (3, 40, 14), (4, 24, 15)])
def test_tiny_problems_against_quadrature(n, deg, seed):
    X, y, m, ell, sf, Xs = _problem(n, seed)
    lz, pm, p = _quadrature(X, y, m, ell, sf, Xs, deg)
    lz_fine, pm_fine, p_fine = _quadrature(X, y, m, ell, sf, Xs, deg + 8)
    # the reference itself has converged
    assert abs(lz - lz_fine) < 1e-6 and np.abs(p - p_fine).max() < 1e-6
    clf = GPClassifier(m, ell, sf, tol=1e-10, jitter=1e-10).fit(X, y, optimize=False)
    assert clf.converged
    assert clf.log_marginal_likelihood() == pytest.approx(lz, abs=5e-3)
    np.testing.assert_allclose(clf.ep_.mu, pm, atol=2e-3)
    np.testing.assert_allclose(clf.predict_proba(Xs), p, atol=1e-2)


def _toy(rng, n=40):
    X = np.column_stack([rng.uniform(-95, -55, n), rng.uniform(0.5, 12, n)])
    logit = (X[:, 0] + 75) / 6 - (X[:, 1] - 5) / 3
    y = np.where(rng.uniform(size=n) < 1 / (1 + np.exp(-logit)), 1.0, -1.0)
    return X, y


def test_gradient_matches_finite_differences(rng):
    X, y = _toy(rng)
    theta = np.array([0.3, np.log(8.0), np.log(3.0), np.log(1.7)])
    clf = GPClassifier(tol=1e-12)
    clf._set_theta(theta)
    clf.fit(X, y, optimize=False)
    g = clf.log_marginal_likelihood_gradient()
    eps = 1e-5
    fd = []
    for j in range(theta.size):
        vals = []
        for s in (+1, -1):
            c = GPClassifier(tol=1e-12)
            t = theta.copy()
            t[j] += s * eps
            c._set_theta(t)
            vals.append(c.fit(X, y, optimize=False).log_marginal_likelihood())
        fd.append((vals[0] - vals[1]) / (2 * eps))
    np.testing.assert_allclose(g, fd, rtol=1e-4, atol=1e-6)


def test_parallel_and_sequential_reach_the_same_fixed_point(rng):
    X, y = _toy(rng, 30)
    K = se_ard_kernel(X, X, [10.0, 4.0], 1.3) + 1e-8 * np.eye(30)
    a = ep_posterior(K, y, 0.3, method="parallel", tol=1e-10)
    b = ep_posterior(K, y, 0.3, method="sequential", tol=1e-10)
    assert a.converged and b.converged
    assert a.log_Z == pytest.approx(b.log_Z, abs=1e-8)
    np.testing.assert_allclose(a.tau_tilde, b.tau_tilde, atol=1e-6)
    np.testing.assert_allclose(a.mu, b.mu, atol=1e-6)


def test_optimisation_raises_log_Z_and_sets_attributes(rng):
    X, y = _toy(rng, 150)
    start = GPClassifier(n_restarts=1).fit(X, y, optimize=False).log_marginal_likelihood()
    clf = GPClassifier(n_restarts=2, random_state=3).fit(X, y, optimize=True)
    assert clf.log_marginal_likelihood() >= start - 1e-9
    assert clf.converged
    assert clf.optimizer_result_["n_eval"] > 0
    assert clf.lengthscales.shape == (2,) and np.all(clf.lengthscales > 0)
    assert clf.signal_std > 0 and np.isfinite(clf.mean)
    # at the optimum the gradient is small relative to its size at the start
    g = clf.log_marginal_likelihood_gradient()
    assert np.all(np.abs(g) < 0.5)
    # the classifier ranks held-out points better than chance on this separable toy
    Xt, yt = _toy(rng, 400)
    p = clf.predict_proba(Xt)
    assert np.mean((p > 0.5) == (yt > 0)) > 0.7


@settings(max_examples=25, deadline=None)
@given(
    st.floats(-3, 3), st.floats(0.2, 30), st.floats(0.2, 30), st.floats(0.1, 5),
    st.lists(st.tuples(st.floats(-200, 50), st.floats(-50, 100)), min_size=1, max_size=20),
)
def test_predict_proba_is_a_probability(m, l1, l2, sf, pts):
    r = np.random.default_rng(0)
    X, y = _toy(r, 15)
    clf = GPClassifier(m, (l1, l2), sf).fit(X, y, optimize=False)
    p = clf.predict_proba(np.array(pts))
    assert np.all((p >= 0) & (p <= 1))
    mu, var = clf.predict_latent(np.array(pts))
    assert np.all(var >= 0)


def test_save_load_gives_identical_predictions(tmp_path, rng):
    X, y = _toy(rng, 60)
    clf = GPClassifier(n_restarts=1).fit(X, y)
    path = clf.save(tmp_path / "m.npz", extra_metadata={"note": "x"}, arrays={"a": np.arange(3)})
    back, extra, arrays = GPClassifier.load_with_extras(path)
    Xt, _ = _toy(rng, 200)
    np.testing.assert_allclose(back.predict_proba(Xt), clf.predict_proba(Xt), rtol=0, atol=1e-12)
    assert back.hyperparameters == clf.hyperparameters
    assert extra == {"note": "x"} and list(arrays["a"]) == [0, 1, 2]
    assert GPClassifier.load(path).log_marginal_likelihood() == pytest.approx(clf.log_marginal_likelihood())


def test_hyperparameters_keep_their_meaning_without_optimisation():
    X = np.array([[-70.0, 2.0], [-80.0, 5.0]])
    clf = GPClassifier(mean=0.4, lengthscales=(6.0, 2.5), signal_std=1.3).fit(X, [1, -1], optimize=False)
    assert clf.mean == 0.4 and list(clf.lengthscales) == [6.0, 2.5] and clf.signal_std == 1.3
    # the prior latent variance far from data is signal_std^2 and the mean is m
    mu, var = clf.predict_latent(np.array([[500.0, 500.0]]))
    assert mu[0] == pytest.approx(0.4) and var[0] == pytest.approx(1.69)
    k = se_ard_kernel(X[:1], X[1:], (6.0, 2.5), 1.3)[0, 0]
    assert k == pytest.approx(1.69 * np.exp(-0.5 * (100 / 36 + 9 / 6.25)))


@pytest.mark.parametrize(
    "X,y,msg",
    [
        (np.zeros((3, 2)), [1, 0, 1], "only -1"),
        (np.full((2, 2), np.nan), [1, -1], "NaN"),
        (np.zeros((3, 2)), [1, -1], "rows"),
        (np.zeros(3), [1, -1, 1], "2-D"),
    ],
)
def test_bad_input_is_rejected_clearly(X, y, msg):
    with pytest.raises(ValueError, match=msg):
        GPClassifier().fit(X, y, optimize=False)


def test_unfitted_use_is_an_error():
    with pytest.raises(RuntimeError, match="not fitted"):
        GPClassifier().predict_proba(np.zeros((1, 2)))
    with pytest.raises(ValueError, match="lengthscales"):
        GPClassifier(lengthscales=(1.0, -1.0))


def _rssi_like(rng, n):
    """(rssi_dbm, distance_m) inputs on the scales blepos uses, labels from a noisy boundary."""
    d = rng.uniform(0.5, 12.0, n)
    rssi = -64.5 - 17.2 * np.log10(d / 1.78) + rng.normal(0, 5, n)
    y = np.where(rssi + 17.2 * np.log10(d / 1.78) + 64.5 + rng.normal(0, 3, n) > 0, 1.0, -1.0)
    return np.column_stack([np.round(rssi), d]), y


def test_low_rank_kernel_matches_k_entrywise(rng):
    X, _ = _rssi_like(rng, 400)
    ell, sf = np.array([9.0, 4.0]), 2.5
    lk = low_rank_kernel(X, ell, sf, jitter=0.0, tol=1e-8)
    K = se_ard_kernel(X, X, ell, sf)
    E = K - (lk.G @ lk.G.T + np.diag(lk.lam))
    assert lk.rank < 150
    assert np.abs(E).max() <= 1e-8 * sf**2 * (1 + 1e-6)
    np.testing.assert_allclose(np.diag(E), 0.0, atol=1e-12 * sf**2)
    # too small a rank budget: the caller is told to use the dense kernel
    assert low_rank_kernel(X, ell, sf, max_rank=5) is None


@pytest.mark.parametrize("ell, sf, m", [((12.0, 6.0), 4.6, -3.8), ((5.0, 2.0), 2.0, -1.0)])
def test_low_rank_ep_matches_dense_ep(rng, ell, sf, m):
    X, y = _rssi_like(rng, 500)
    ell = np.array(ell)
    K = se_ard_kernel(X, X, ell, sf)
    K[np.diag_indices_from(K)] += 1e-8 * sf**2
    d = ep_posterior(K, y, m, tol=1e-10, max_iter=500)
    lk = low_rank_kernel(X, ell, sf, jitter=1e-8)
    lr = ep_posterior_low_rank(lk, y, m, tol=1e-10, max_iter=500)
    assert lk.rank < 0.5 * len(y)
    assert lr.log_Z == pytest.approx(d.log_Z, abs=1e-4)
    np.testing.assert_allclose(lr.mu, d.mu, atol=1e-4)
    np.testing.assert_allclose(lr.var, d.var, atol=1e-5)
    np.testing.assert_allclose(lr.b, d.b, atol=1e-5)
    diff2 = [(X[:, j, None] - X[None, :, j]) ** 2 for j in range(2)]
    g_dense = log_Z_gradient(K, d, diff2, ell, 1e-8 * sf**2)
    g_lr = log_Z_gradient_low_rank(X, lk, lr, ell)
    np.testing.assert_allclose(g_lr, g_dense, rtol=1e-3, atol=1e-4)


def test_low_rank_optimum_is_the_dense_optimum(rng):
    X, y = _rssi_like(rng, 300)
    a = GPClassifier(random_state=1, low_rank=True).fit(X, y)
    b = GPClassifier(random_state=1, low_rank=False).fit(X, y)
    assert a.optimizer_result_["n_eval_low_rank"] > 0 and b.optimizer_result_["n_eval_low_rank"] == 0
    # both end with the dense EP at their optimum: equal log Z up to the optimiser's tolerance
    assert a.log_marginal_likelihood() == pytest.approx(b.log_marginal_likelihood(), abs=1e-2)
    Xt, _ = _rssi_like(rng, 500)
    np.testing.assert_allclose(a.predict_proba(Xt), b.predict_proba(Xt), atol=5e-3)
