"""Expectation Propagation for a GP with a probit likelihood, on a dense or a low-rank kernel.

Ghaffari Jadidi et al. (ICRA 2018), Sec. III-B and IV-C: a GP with a constant
mean m, a squared-exponential ARD kernel

    k(x, x') = signal_std^2 * exp(-0.5 * sum_i (x_i - x'_i)^2 / ell_i^2)

and the probit likelihood p(y | f) = Phi(y f), y in {-1, +1} (+1 = LOS). The
posterior over the latent f is approximated by Expectation Propagation
(Rasmussen & Williams 2006, "R&W", Sec. 3.6); this module gives EP's fixed
point, its log marginal likelihood log Z_EP and the gradient of log Z_EP in
the hyperparameters (mean, ell_1..ell_D, signal_std), which
:class:`blepos.core.gpc.GPClassifier` maximises.

Two EP schedules are provided:
- ``"parallel"`` (default): all sites updated from the same posterior, then
  the posterior recomputed once by a Cholesky factorisation of
  B = I + S^1/2 K S^1/2 (the stable form of R&W Alg. 3.5). For the log-concave
  probit likelihood every cavity stays proper (Sigma <= S^-1 in the Loewner
  order), and with damping it converges to the same fixed point as the
  sequential schedule at a fraction of the cost (one O(n^3) step per sweep
  instead of n rank-one O(n^2) updates in Python).
- ``"sequential"``: R&W Alg. 3.5 line by line (rank-one updates of Sigma,
  posterior recomputed after each sweep). The reference; used in tests.

Site parameters are kept in f-space: tau_tilde, nu_tilde (natural parameters
of the Gaussian site approximations). With a constant prior mean m the
algebra is R&W's zero-mean algebra applied to g = f - m, whose sites are
(tau_tilde, nu_tilde - tau_tilde * m), with the likelihood Phi(y (g + m)).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy import linalg as sla
from scipy import special

__all__ = [
    "EPResult",
    "LowRankKernel",
    "cholesky_lower",
    "ep_from_sites",
    "ep_posterior",
    "ep_posterior_low_rank",
    "log_Z_gradient",
    "log_Z_gradient_low_rank",
    "low_rank_kernel",
    "pivoted_cholesky",
    "probit_moments",
    "se_ard_kernel",
]

_LOG_2PI = np.log(2.0 * np.pi)


def se_ard_kernel(
    X1: np.ndarray, X2: np.ndarray, lengthscales: np.ndarray, signal_std: float
) -> np.ndarray:
    """SE-ARD kernel matrix. X1: (n, D), X2: (m, D), lengthscales: (D,) -> (n, m)."""
    ell = np.asarray(lengthscales, dtype=float)
    A = np.asarray(X1, dtype=float) / ell
    Bm = np.asarray(X2, dtype=float) / ell
    sq = (A * A).sum(1)[:, None] + (Bm * Bm).sum(1)[None, :] - 2.0 * (A @ Bm.T)
    np.maximum(sq, 0.0, out=sq)
    K = np.exp(-0.5 * sq)
    # Entries below 1e-100 are far below the jitter and any decision they could
    # influence; zeroing them keeps BLAS away from subnormal numbers, which are
    # far slower on x86.
    K[K < 1e-100] = 0.0
    K *= signal_std**2
    return K


def probit_moments(y: np.ndarray, mu_cav: np.ndarray, var_cav: np.ndarray):
    """Moments of Phi(y f) N(f; mu_cav, var_cav), R&W eqs. 3.58.

    Returns (log Z_hat, mu_hat, var_hat), each shaped like the inputs.
    """
    s = np.sqrt(1.0 + var_cav)
    z = y * mu_cav / s
    log_Z = special.log_ndtr(z)
    # N(z)/Phi(z) on the log scale: stable for z << 0
    ratio = np.exp(-0.5 * z * z - 0.5 * _LOG_2PI - log_Z)
    mu_hat = mu_cav + y * var_cav * ratio / s
    var_hat = var_cav - var_cav**2 * ratio * (z + ratio) / (1.0 + var_cav)
    return log_Z, mu_hat, var_hat


@dataclass
class EPResult:
    """EP fixed point for one kernel matrix.

    tau_tilde, nu_tilde: (n,) site natural parameters (f-space);
    L: (n, n) lower Cholesky factor of B = I + S^1/2 K S^1/2;
    b: (n,) = (K + S^-1)^-1 (mu_tilde - m), the weight vector of the predictive mean;
    log_Z: EP log marginal likelihood (R&W eq. 3.65, constant-mean form).
    """

    tau_tilde: np.ndarray
    nu_tilde: np.ndarray
    L: np.ndarray
    b: np.ndarray
    mu: np.ndarray
    var: np.ndarray
    log_Z: float
    converged: bool
    n_iter: int


def cholesky_lower(B: np.ndarray) -> np.ndarray:
    """Lower Cholesky factor of the symmetric positive-definite B (overwritten), Fortran order."""
    L, info = sla.lapack.dpotrf(B.T, lower=1, clean=1, overwrite_a=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"B is not positive definite (potrf info={info})")
    return L


def _factor_B(K: np.ndarray, sW: np.ndarray):
    """L = chol(I + S^1/2 K S^1/2) and V = L^-1 S^1/2 K (R&W Alg. 3.5, lines 11-12)."""
    B = sW[:, None] * K * sW[None, :]
    B[np.diag_indices(K.shape[0])] += 1.0
    L = cholesky_lower(B)
    # LAPACK/BLAS directly on Fortran-ordered views (no copies):
    # (K S^1/2)^T is the Fortran layout of S^1/2 K because K is symmetric
    V = sla.blas.dtrsm(1.0, L, (K * sW[None, :]).T, side=0, lower=1, overwrite_b=1)
    return L, V


def _factor_B_var(K: np.ndarray, sW: np.ndarray):
    """L = chol(B) and the posterior variances diag(Sigma), Sigma = K - K S^1/2 B^-1 S^1/2 K.

    With S^1/2 K S^1/2 = B - I, diag(Sigma)_i = (1 - (B^-1)_ii) / tau_i, and
    (B^-1)_ii are the squared column norms of L^-1: one triangular inverse
    (n^3 / 3) instead of the solve L^-1 S^1/2 K (n^3), 1.7x less per sweep at
    n = 1,000. Sites with tau_i K_ii < 1e-6 (where 1 - (B^-1)_ii cancels) take
    the direct formula on their columns.
    """
    B = np.multiply(K, sW[:, None])
    B *= sW[None, :]
    kdiag = np.diag(K).copy()
    B[np.diag_indices(K.shape[0])] += 1.0
    L = cholesky_lower(B)
    tau = sW * sW
    direct = tau * kdiag < 1e-6
    var = np.empty_like(kdiag)
    ok = ~direct
    if ok.any():
        Linv, info = sla.lapack.dtrtri(L, lower=1)
        if info != 0:
            raise np.linalg.LinAlgError(f"trtri failed with info={info}")
        colsq = np.einsum("ij,ij->j", Linv, Linv)  # full columns: no fancy-index copies of Linv
        var[ok] = (1.0 - colsq[ok]) / tau[ok]
    if direct.any():
        V = sla.solve_triangular(L, sW[:, None] * K[:, direct], lower=True, check_finite=False)
        var[direct] = kdiag[direct] - np.einsum("ij,ij->j", V, V)
    return L, var


def _posterior(K: np.ndarray, tau_tilde: np.ndarray, nu_g: np.ndarray):
    """Posterior of g given the sites, via B = I + S^1/2 K S^1/2 (R&W Alg. 3.5, lines 11-14).

    nu_g = nu_tilde - tau_tilde * m. Returns (L, mu_g, var, b).
    """
    sW = np.sqrt(tau_tilde)
    L, var = _factor_B_var(K, sW)
    Knu = K @ nu_g
    # b = (I - S^1/2 B^-1 S^1/2 K) nu_g = (K + S^-1)^-1 mu_tilde_g; mu_g = K b
    b = nu_g - sW * sla.cho_solve((L, True), sW * Knu, check_finite=False)
    mu_g = K @ b
    return L, mu_g, var, b


# ------------------------------------------------------------------ low rank
# For smooth kernels on 2-D inputs K is numerically low-rank: at the optimum of
# the benchmark set (ell = 12 dB, 6 m over 65 dB x 12 m) 58 pivots reproduce all
# 10^6 entries of K to 1e-8 sf^2, the size of the jitter already added to its
# diagonal. K = G G^T + diag(lam) then gives every quantity of Alg. 3.5 in
# O(n m^2) instead of O(n^3): the same algorithm and the same fixed point, on a
# kernel that differs from K by no more than the jitter does.


@dataclass
class LowRankKernel:
    """K ~= G G^T + diag(lam). G: (n, m); lam: (n,) pivoted-Cholesky residual plus jitter.

    Every entry of K - (G G^T + diag(lam)) is at most ``tol * sf^2`` in size
    (the residual is positive semi-definite, so |E_ij| <= sqrt(E_ii E_jj)), and
    the diagonal is exact.
    """

    G: np.ndarray
    lam: np.ndarray

    @property
    def rank(self) -> int:
        return int(self.G.shape[1])


def pivoted_cholesky(X: np.ndarray, lengthscales, signal_std: float, tol: float, max_rank: int):
    """Greedy pivoted Cholesky of the SE-ARD K(X, X), largest residual variance first.

    Stops when every residual variance is <= tol * sf^2 or after ``max_rank``
    pivots. Returns (Gt (m, n) with K ~= Gt^T Gt, pivot indices (m,), residual
    variances (n,), converged: whether the tolerance was reached). Cost O(n m^2)
    and m kernel columns; K itself is never formed.
    """
    X = np.asarray(X, dtype=float)
    n = X.shape[0]
    max_rank = min(int(max_rank), n)
    Xs = X / np.asarray(lengthscales, dtype=float)
    sf2 = float(signal_std) ** 2
    resid = np.full(n, sf2)
    Gt = np.empty((max_rank, n))
    piv = np.empty(max_rank, dtype=int)
    thr = tol * sf2
    m = 0
    while True:
        p = int(np.argmax(resid))
        if resid[p] <= thr:
            return Gt[:m], piv[:m], resid, True
        if m == max_rank:
            return Gt[:m], piv[:m], resid, False
        col = np.exp(-0.5 * ((Xs - Xs[p]) ** 2).sum(1))
        col *= sf2
        if m:
            col -= Gt[:m, p] @ Gt[:m]
        col /= np.sqrt(resid[p])
        Gt[m], piv[m] = col, p
        resid -= col * col
        resid[p] = 0.0
        np.maximum(resid, 0.0, out=resid)
        m += 1


def low_rank_kernel(
    X: np.ndarray, lengthscales, signal_std: float, *, jitter: float = 1e-8,
    tol: float = 1e-8, max_rank: int | None = None,
) -> LowRankKernel | None:
    """K(X, X) as G G^T + diag(lam) by :func:`pivoted_cholesky` to ``tol``.

    Returns None when that needs more than ``max_rank`` pivots (the caller then
    uses the dense K).
    """
    n = np.asarray(X).shape[0]
    Gt, _, resid, ok = pivoted_cholesky(X, lengthscales, signal_std, tol, n if max_rank is None else max_rank)
    if not ok:
        return None
    return LowRankKernel(np.ascontiguousarray(Gt.T), resid + jitter * float(signal_std) ** 2)


@dataclass
class _LowRankFactor:
    """Factors of B = I + S^1/2 K S^1/2 for K = G G^T + diag(lam) (Woodbury form).

    B = Dg + S^1/2 G G^T S^1/2, Dg = 1 + tau lam; with r = tau / Dg and
    C = I_m + G^T diag(r) G = Lc Lc^T, R = S^1/2 B^-1 S^1/2 = diag(r) - Q Q^T,
    Q = diag(r) G Lc^-T.
    """

    Lc: np.ndarray
    r: np.ndarray
    Q: np.ndarray


def _posterior_low_rank(lk: LowRankKernel, tau: np.ndarray, nu_g: np.ndarray):
    """Posterior of g for K = G G^T + diag(lam): (factor, mu_g, var, b, 1/2 log det B).

    With g = G w + e, w ~ N(0, I), e ~ N(0, diag(lam)), the sites act on G w
    with precision r = tau / Dg, so w | sites has precision C; then
    var_i = |Lc^-1 G_i|^2 / Dg_i^2 + lam_i / Dg_i (two positive terms, no
    cancellation) and b = nu_g - R K nu_g, mu_g = K b.
    """
    G, lam = lk.G, lk.lam
    Dg = 1.0 + tau * lam
    r = tau / Dg
    C = G.T @ (r[:, None] * G)
    C[np.diag_indices_from(C)] += 1.0
    Lc = cholesky_lower(C)
    W = sla.blas.dtrsm(1.0, Lc, G.T, side=0, lower=1)  # Lc^-1 G^T: (m, n)
    var = np.einsum("ij,ij->j", W, W) / Dg**2 + lam / Dg
    Q = (W * r[None, :]).T  # diag(r) G Lc^-T: (n, m)
    Knu = G @ (G.T @ nu_g) + lam * nu_g
    b = nu_g - (r * Knu - Q @ (Q.T @ Knu))
    mu_g = G @ (G.T @ b) + lam * b
    half_logdet = 0.5 * np.log(Dg).sum() + np.log(np.diag(Lc)).sum()
    return _LowRankFactor(Lc, r, Q), mu_g, var, b, float(half_logdet)


def ep_posterior_low_rank(
    lk: LowRankKernel, y: np.ndarray, mean: float = 0.0, *,
    tau_tilde: np.ndarray | None = None, nu_tilde: np.ndarray | None = None,
    damping: float = 1.0, max_iter: int = 200, tol: float = 1e-6,
) -> EPResult:
    """Parallel EP (as :func:`ep_posterior`) on K = G G^T + diag(lam), O(n m^2) per sweep.

    The result's ``L`` holds the low-rank factors, not a Cholesky factor of B.
    """
    y = np.asarray(y, dtype=float)
    n = y.shape[0]
    tau = np.zeros(n) if tau_tilde is None else np.maximum(np.array(tau_tilde, dtype=float), 0.0)
    nu = np.zeros(n) if nu_tilde is None else np.array(nu_tilde, dtype=float)
    return _ep_iterate(lambda t, v: _posterior_low_rank(lk, t, v), None, y, mean, tau, nu,
                       damping, max_iter, tol)


def log_Z_gradient_low_rank(X: np.ndarray, lk: LowRankKernel, ep: EPResult, ell) -> np.ndarray:
    """d log Z_EP / d(m, log ell_j, log sf) for K = G G^T + diag(lam), in O(n m^2).

    Same formula as :func:`log_Z_gradient`, 1/2 b^T dK b - 1/2 tr(R dK), with
    dK_j = K o D_j / ell_j^2, D_j = (x_ij - x_kj)^2. Expanding D_j turns every
    Hadamard product into products with K: for vectors u, v,
    u^T (K o D_j) v = (a^2 u)^T K v - 2 (a u)^T K (a v) + u^T K (a^2 v), a = X[:, j],
    where the diag(lam) part cancels exactly (D_j is zero on the diagonal).
    """
    G, lam = lk.G, lk.lam
    f = ep.L
    b, Q, r = ep.b, f.Q, f.r
    Gb, GQ = G.T @ b, G.T @ Q
    Kb = G @ Gb + lam * b  # the posterior mean of g
    grads = [b.sum()]
    for j in range(X.shape[1]):
        a = X[:, j]
        a2 = a * a
        gab = G.T @ (a * b)
        b_term = 2.0 * (G.T @ (a2 * b)) @ Gb - 2.0 * gab @ gab
        gaQ = G.T @ (a[:, None] * Q)
        tr_QQ = 2.0 * np.einsum("ij,ij->", G.T @ (a2[:, None] * Q), GQ) - 2.0 * np.einsum("ij,ij->", gaQ, gaQ)
        # tr(R dK_j) = sum_i r_i dK_ii - tr(Q Q^T dK_j) = -tr_QQ / ell^2
        grads.append(0.5 * (b_term + tr_QQ) / ell[j] ** 2)
    # dK / d log sf = 2 K (the residual and the jitter scale with sf^2 too)
    kdiag = np.einsum("ij,ij->i", G, G) + lam
    tr_RK = r @ kdiag - np.einsum("ij,ij->", GQ, GQ) - lam @ np.einsum("ij,ij->i", Q, Q)
    grads.append(b @ Kb - tr_RK)
    return np.array(grads)


def _log_Z_ep(
    y, m, tau_tilde, nu_g, half_logdet_B, mu_g, var
) -> tuple[float, np.ndarray, np.ndarray]:
    """EP log marginal likelihood, R&W eq. 3.65 rewritten for a constant mean m.

    log Z_EP = sum log Z_hat_i - 1/2 log det B + 1/2 sum log(1 + tau_tilde/tau_cav)
               + 1/2 nu_g^T Sigma nu_g
               + 1/2 sum (tau_tilde tau_cav mu_cav^2 - 2 tau_cav mu_cav nu_g - nu_g^2)
                         / (tau_cav + tau_tilde)
    with Sigma the posterior covariance and cavities in g-space. This form has
    no 1/tau_tilde, so sites with tau_tilde = 0 are fine. Also returns the
    cavities (tau_cav, mu_cav_g).
    """
    tau_cav = 1.0 / var - tau_tilde
    mu_cav_g = (mu_g / var - nu_g) / tau_cav
    log_Zhat, _, _ = probit_moments(y, mu_cav_g + m, 1.0 / tau_cav)
    # nu^T Sigma nu = nu^T mu_g: Sigma nu_g is the posterior mean of g
    quad = nu_g @ mu_g
    log_Z = (
        log_Zhat.sum()
        - half_logdet_B
        + 0.5 * np.log1p(tau_tilde / tau_cav).sum()
        + 0.5 * quad
        + 0.5
        * (
            (tau_tilde * tau_cav * mu_cav_g**2 - 2.0 * tau_cav * mu_cav_g * nu_g - nu_g**2)
            / (tau_cav + tau_tilde)
        ).sum()
    )
    return float(log_Z), tau_cav, mu_cav_g


def ep_posterior(
    K: np.ndarray,
    y: np.ndarray,
    mean: float = 0.0,
    *,
    tau_tilde: np.ndarray | None = None,
    nu_tilde: np.ndarray | None = None,
    method: str = "parallel",
    damping: float = 1.0,
    max_iter: int = 200,
    tol: float = 1e-6,
) -> EPResult:
    """Run EP to convergence for prior N(mean * 1, K) and likelihood Phi(y f).

    K: (n, n) prior covariance; y: (n,) in {-1, +1}; tau_tilde, nu_tilde:
    optional (n,) warm-start sites. damping: step on the natural parameters,
    1 = undamped. Converged when the largest change of tau_tilde and nu_tilde
    in a sweep is below tol (relative to 1 + |value|) and log Z changes < tol.
    """
    y = np.asarray(y, dtype=float)
    n = y.shape[0]
    if method not in ("parallel", "sequential"):
        raise ValueError(f"method must be 'parallel' or 'sequential', got {method!r}")
    if not 0.0 < damping <= 1.0:
        raise ValueError(f"damping must be in (0, 1], got {damping}")
    tau = np.zeros(n) if tau_tilde is None else np.array(tau_tilde, dtype=float)
    nu = np.zeros(n) if nu_tilde is None else np.array(nu_tilde, dtype=float)
    tau = np.maximum(tau, 0.0)

    def posterior(tau_, nu_g_):
        L_, mu_g_, var_, b_ = _posterior(K, tau_, nu_g_)
        return L_, mu_g_, var_, b_, float(np.log(np.diag(L_)).sum())

    sweep = None
    if method == "sequential":
        def sweep(tau_, nu_, mu_g_, step_):
            return _sequential_sweep(K, y, mean, tau_, nu_, mu_g_, step_)
    return _ep_iterate(posterior, sweep, y, mean, tau, nu, damping, max_iter, tol)


def _ep_iterate(posterior, sweep, y, mean, tau, nu, damping, max_iter, tol) -> EPResult:
    """The EP loop, shared by the dense and the low-rank representations of K.

    posterior(tau, nu_g) -> (factor, mu_g, var, b, 1/2 log det B); sweep: None
    for parallel updates, else a function (tau, nu, mu_g, step) -> (tau, nu).
    """
    L, mu_g, var, b, hld = posterior(tau, nu - tau * mean)
    log_Z, _, _ = _log_Z_ep(y, mean, tau, nu - tau * mean, hld, mu_g, var)
    converged = False
    it = 0
    step = damping
    history: list[float] = []
    for it in range(1, max_iter + 1):
        tau_old, nu_old, log_Z_old = tau, nu, log_Z
        if sweep is None:
            tau, nu = _parallel_sweep(y, mean, tau_old, nu_old, mu_g, var, step)
        else:
            tau, nu = sweep(tau_old, nu_old, mu_g, step)
        try:
            post = posterior(tau, nu - tau * mean)
            log_Z_new, _, _ = _log_Z_ep(y, mean, tau, nu - tau * mean, post[4], post[1], post[2])
        except (np.linalg.LinAlgError, FloatingPointError):
            log_Z_new = -np.inf
        if not np.isfinite(log_Z_new) and step > 1e-3:
            # a too-long parallel step: retreat and damp harder (never silently accept)
            tau, nu, step = tau_old, nu_old, step * 0.5
            continue
        L, mu_g, var, b, _ = post
        log_Z = log_Z_new
        d_site = max(
            np.max(np.abs(tau - tau_old) / (1.0 + np.abs(tau))),
            np.max(np.abs(nu - nu_old) / (1.0 + np.abs(nu))),
        )
        if d_site < tol and abs(log_Z - log_Z_old) < tol * max(1.0, abs(log_Z)):
            converged = True
            break
        # Parallel EP can oscillate (sites flip between two states). When the
        # site change has not shrunk for 3 sweeps, damp harder (down to 0.1).
        history.append(d_site)
        if len(history) >= 4 and history[-1] >= 0.9 * min(history[-4:-1]) and step > 0.1:
            step = max(0.1, 0.5 * step)
            history.clear()
    return EPResult(tau, nu, L, b, mu_g + mean, var, log_Z, converged, it)


def _site_update(y, mean, tau_i, nu_i, mu_i, var_i):
    """Cavity, moment match and new sites (R&W Alg. 3.5 lines 5-8), vectorised.

    mu_i is the posterior mean of g = f - m; sites are in f-space.
    """
    tau_cav = 1.0 / var_i - tau_i  # line 5
    nu_cav_g = mu_i / var_i - (nu_i - tau_i * mean)
    mu_cav_f = nu_cav_g / tau_cav + mean
    _, mu_hat, var_hat = probit_moments(y, mu_cav_f, 1.0 / tau_cav)  # line 6
    tau_new = np.maximum(1.0 / var_hat - tau_cav, 0.0)  # line 7
    nu_new = mu_hat / var_hat - tau_cav * mu_cav_f  # line 8 (f-space)
    return tau_new, nu_new


def _parallel_sweep(y, mean, tau, nu, mu_g, var, damping):
    tau_new, nu_new = _site_update(y, mean, tau, nu, mu_g, var)
    return (
        (1.0 - damping) * tau + damping * tau_new,
        (1.0 - damping) * nu + damping * nu_new,
    )


def _sequential_sweep(K, y, mean, tau, nu, mu_g, damping):
    """One sweep of R&W Alg. 3.5 lines 4-10 with rank-one updates of Sigma."""
    n = y.shape[0]
    # Sigma from the current sites (Alg. 3.5 keeps it between sweeps)
    _, V = _factor_B(K, np.sqrt(tau))
    Sigma = K - V.T @ V
    mu = mu_g.copy()
    tau = tau.copy()
    nu = nu.copy()
    for i in range(n):
        t_new, n_new = _site_update(
            y[i : i + 1], mean, tau[i : i + 1], nu[i : i + 1], mu[i : i + 1],
            Sigma[i : i + 1, i],
        )
        t_new = (1.0 - damping) * tau[i] + damping * t_new[0]
        n_new = (1.0 - damping) * nu[i] + damping * n_new[0]
        d_tau = t_new - tau[i]
        tau[i], nu[i] = t_new, n_new
        s_i = Sigma[:, i].copy()
        # Alg. 3.5 line 9: Sigma <- Sigma - (dtau / (1 + dtau Sigma_ii)) s_i s_i^T
        Sigma -= (d_tau / (1.0 + d_tau * s_i[i])) * np.outer(s_i, s_i)
        mu = Sigma @ (nu - tau * mean)  # line 10 (g-space)
    return tau, nu


def log_Z_gradient(K, ep: EPResult, diff2, ell, jitter_abs) -> np.ndarray:
    """Analytic gradient of log Z_EP (R&W eq. 5.27 plus the constant-mean term).

    d log Z / d theta_j = 1/2 b^T dK_j b - 1/2 tr(R dK_j), R = S^1/2 B^-1 S^1/2,
    b = (K + S^-1)^-1 (mu_tilde - m); d log Z / d m = 1^T b. At the EP fixed
    point the implicit dependence through the sites vanishes (R&W Sec. 5.5.2).
    """
    sW = np.sqrt(ep.tau_tilde)
    # B^-1 from its Cholesky factor (LAPACK potri fills the lower triangle)
    Binv, info = sla.lapack.dpotri(ep.L, lower=1)
    if info != 0:
        raise np.linalg.LinAlgError(f"potri failed with info={info}")
    Binv = np.tril(Binv) + np.tril(Binv, -1).T
    R = sW[:, None] * Binv * sW[None, :]
    b = ep.b
    Kf = K.copy()
    Kf[np.diag_indices_from(Kf)] -= jitter_abs  # jitter does not scale with ell
    A = np.outer(b, b) - R
    grads = [b.sum()]
    for j, d2 in enumerate(diff2):
        dK = Kf * d2 / ell[j] ** 2  # dK / d log ell_j
        grads.append(0.5 * np.einsum("ij,ij->", A, dK))
    grads.append(0.5 * np.einsum("ij,ij->", A, 2.0 * K))  # dK / d log sf = 2K (jitter scales with sf^2)
    return np.array(grads)


def ep_from_sites(K: np.ndarray, y: np.ndarray, mean: float, tau_tilde: np.ndarray, nu_tilde: np.ndarray,
                  converged: bool, n_iter: int) -> EPResult:
    """The EP state at the given sites, without further sweeps (a saved model's posterior)."""
    nu_g = nu_tilde - tau_tilde * mean
    L, mu_g, var, b = _posterior(K, tau_tilde, nu_g)
    log_Z, _, _ = _log_Z_ep(y, mean, tau_tilde, nu_g, np.log(np.diag(L)).sum(), mu_g, var)
    return EPResult(tau_tilde, nu_tilde, L, b, mu_g + mean, var, log_Z, converged, n_iter)
