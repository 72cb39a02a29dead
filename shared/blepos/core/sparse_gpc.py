"""Sparse GP classifier for whole calibration campaigns: FITC prior, EP, inducing inputs.

The dense :class:`blepos.core.gpc.GPClassifier` costs O(n^3) and n^2 memory: fine
for the paper's 1,000-point training set, not for the ~32,000 raw readings
of a campaign. Here the prior covariance is the FITC approximation
(Snelson & Ghahramani 2006; with EP for classification: Naish-Guzman &
Holden 2008)

    K ~= Q + diag(K - Q),   Q = K_nm K_mm^-1 K_mn,

with m inducing inputs Z (a few hundred) chosen among the training inputs
by pivoted Cholesky (greedy largest residual variance, so they cover the
data where the kernel needs them). With V = L^-1 K_mn (L L^T = K_mm) this is
``G G^T + diag(lam)`` with G = V^T: the representation
:func:`blepos.core.ep.ep_posterior_low_rank` runs EP on in O(n m^2), the same
site updates, log Z_EP and fixed point as the dense Alg. 3.5 on this prior.

Hyperparameters maximise this model's log Z_EP (analytic gradient through
V and lam, inducing inputs held fixed), by L-BFGS-B started from the dense
classifier's optimum on a random 1,000-point subsample. Predictions use
the FITC test conditional: cross-covariance Q_*n, exact prior variance k_**.

API as the dense classifier: ``fit``, ``predict_latent``, ``predict_proba``,
``log_marginal_likelihood``, ``save``/``load`` (:mod:`blepos.core.gpc_file`;
stores Z and m-sized vectors, not the training set).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from scipy import linalg as sla
from scipy import optimize, special

from blepos.core.ep import LowRankKernel, cholesky_lower, ep_posterior_low_rank, pivoted_cholesky, se_ard_kernel
from blepos.core.gpc import GPClassifier, blas_limit
from blepos.core.gpc_file import SPARSE_FORMAT, SPARSE_FORMAT_VERSION, read_model_npz, write_model_npz

__all__ = ["SparseGPClassifier", "select_inducing"]


def select_inducing(X: np.ndarray, lengthscales, signal_std: float, m: int) -> np.ndarray:
    """Indices of at most ``m`` inducing inputs among X by pivoted Cholesky (largest residual first;
    fewer when every residual variance is below 1e-12 sf^2 already)."""
    return pivoted_cholesky(X, lengthscales, signal_std, 1e-12, m)[1]


class _Fitc:
    """FITC factors at one theta for inputs X and inducing inputs Z."""

    def __init__(self, X, Z, ell, sf, jitter):
        self.ell, self.sf = np.asarray(ell, float), float(sf)
        self.jitter_abs = jitter * sf**2
        self.Kmm = se_ard_kernel(Z, Z, ell, sf)
        self.Kmm[np.diag_indices_from(self.Kmm)] += self.jitter_abs
        self.L = cholesky_lower(self.Kmm.copy())
        self.Kmn = se_ard_kernel(Z, X, ell, sf)
        self.V = sla.solve_triangular(self.L, self.Kmn, lower=True, check_finite=False)  # (m, n)
        self.lam = np.maximum(sf**2 - np.einsum("ij,ij->j", self.V, self.V), 0.0) + self.jitter_abs

    def low_rank(self) -> LowRankKernel:
        return LowRankKernel(self.V.T, self.lam)


def _phi(M: np.ndarray) -> np.ndarray:
    """Lower triangle with the diagonal halved: dL = L phi(L^-1 dK L^-T) for L = chol(K)."""
    P = np.tril(M)
    P[np.diag_indices_from(P)] *= 0.5
    return P


def _fitc_gradient(X, Z, f: _Fitc, ep) -> np.ndarray:
    """d log Z_EP / d(m, log ell_j, log sf) for the FITC prior, inducing inputs fixed.

    1/2 b^T dK~ b - 1/2 tr(R dK~) with K~ = V^T V + diag(lam):
    dV = L^-1 dK_mn - phi(L^-1 dK_mm L^-T) V, dlam = dk_diag - 2 colsum(V o dV),
    b^T dK~ b = 2 (V b).(dV b) + sum(dlam b^2), R = diag(r) - U U^T,
    tr(R dK~) = 2 [sum(r colsum(V o dV)) - sum((V U) o (dV U))] + sum(diag(R) dlam).
    """
    V, L, b = f.V, f.L, ep.b
    fac = ep.L
    r, U = fac.r, fac.Q
    Vb, VU = V @ b, V @ U
    diagR = r - np.einsum("ij,ij->i", U, U)
    grads = [b.sum()]
    D = X.shape[1]
    for j in range(D + 1):
        if j < D:
            dzx = (Z[:, j, None] - X[None, :, j]) ** 2 / f.ell[j] ** 2
            dzz = (Z[:, j, None] - Z[None, :, j]) ** 2 / f.ell[j] ** 2
            dKmn = f.Kmn * dzx
            dKmm = (f.Kmm - f.jitter_abs * np.eye(len(Z))) * dzz
            dkdiag = 0.0
        else:  # log sf: every covariance (jitter included) doubles
            dKmn, dKmm, dkdiag = 2.0 * f.Kmn, 2.0 * f.Kmm, 2.0 * (f.sf**2 + f.jitter_abs)
        M = sla.solve_triangular(L, sla.solve_triangular(L, dKmm, lower=True, check_finite=False).T,
                                 lower=True, check_finite=False).T
        dV = sla.solve_triangular(L, dKmn, lower=True, check_finite=False) - _phi(M) @ V
        vdv = np.einsum("ij,ij->j", V, dV)
        dlam = dkdiag - 2.0 * vdv
        b_term = 2.0 * Vb @ (dV @ b) + dlam @ (b * b)
        tr = 2.0 * (r @ vdv - np.einsum("ij,ij->", VU, dV @ U)) + diagR @ dlam
        grads.append(0.5 * b_term - 0.5 * tr)
    return np.array(grads)


class SparseGPClassifier:
    """FITC-EP GP classifier (constant mean, SE-ARD, probit) with ``n_inducing`` inducing inputs."""

    def __init__(self, mean: float = 0.0, lengthscales=(1.0, 1.0), signal_std: float = 1.0, *,
                 n_inducing: int = 200, init_subsample: int = 1000, tol: float = 1e-6, opt_tol: float = 1e-3,
                 max_iter: int = 200, optimizer_max_iter: int = 40, jitter: float = 1e-6,
                 random_state: int = 0, blas_threads: int | None = 1):
        self.mean = float(mean)
        self.lengthscales = np.array(lengthscales, dtype=float).ravel()
        self.signal_std = float(signal_std)
        self.n_inducing = int(n_inducing)
        self.init_subsample = int(init_subsample)
        self.tol, self.opt_tol, self.max_iter = float(tol), float(opt_tol), int(max_iter)
        self.optimizer_max_iter = int(optimizer_max_iter)
        self.jitter = float(jitter)
        self.random_state = int(random_state)
        self.blas_threads = blas_threads
        self.Z_: np.ndarray | None = None
        self.ep_ = None
        self.optimizer_result_: dict | None = None
        self._pred: dict | None = None
        self._saved_log_Z: float | None = None  # log Z of a loaded model (its sites are not stored)

    @property
    def hyperparameters(self) -> dict:
        return {"mean": self.mean, "lengthscales": [float(v) for v in self.lengthscales],
                "signal_std": self.signal_std}

    @property
    def converged(self) -> bool:
        return bool(self.ep_ is not None and self.ep_.converged)

    def _set_theta(self, theta):
        self.mean = float(theta[0])
        self.lengthscales = np.exp(theta[1:-1])
        self.signal_std = float(np.exp(theta[-1]))

    def _theta(self):
        return np.concatenate([[self.mean], np.log(self.lengthscales), [np.log(self.signal_std)]])

    def _ep(self, X, y, theta, warm, tol):
        f = _Fitc(X, self.Z_, np.exp(theta[1:-1]), float(np.exp(theta[-1])), self.jitter)
        ep = ep_posterior_low_rank(f.low_rank(), y, float(theta[0]),
                                   tau_tilde=None if warm is None else warm.tau_tilde,
                                   nu_tilde=None if warm is None else warm.nu_tilde,
                                   max_iter=self.max_iter, tol=tol)
        return f, ep

    # ------------------------------------------------------------------ fit
    def fit(self, X, y, optimize_hyper: bool = True, progress=None) -> "SparseGPClassifier":
        """Fit to X: (n, D), y in {-1, +1}: hyperparameters, inducing inputs, EP sites."""
        X, y = GPClassifier._check_xy(X, y)
        if self.lengthscales.shape[0] != X.shape[1]:
            self.lengthscales = np.repeat(self.lengthscales[:1], X.shape[1])
        rng = np.random.default_rng(self.random_state)
        with blas_limit(self.blas_threads):
            info: dict = {"n": int(len(y))}
            if optimize_hyper:
                # start from the dense optimum on a subsample (cheap, and the same surface shape)
                idx = rng.choice(len(y), min(len(y), self.init_subsample), replace=False)
                dense = GPClassifier(random_state=self.random_state).fit(X[idx], y[idx])
                self.mean, self.lengthscales, self.signal_std = dense.mean, dense.lengthscales, dense.signal_std
                info["init"] = {"subsample": int(len(idx)), **dense.hyperparameters}
            self.Z_ = X[select_inducing(X, self.lengthscales, self.signal_std, self.n_inducing)].copy()
            state: dict = {"n_eval": 0}
            if optimize_hyper:
                def fun(theta):
                    f, ep = self._ep(X, y, theta, state.get("ep"), self.opt_tol)
                    if not np.isfinite(ep.log_Z):
                        return 1e300, np.zeros_like(theta)
                    state["ep"] = ep
                    state["n_eval"] += 1
                    if progress is not None:
                        progress({"stage": "sparse", "n_eval": state["n_eval"], "log_Z": ep.log_Z})
                    return -ep.log_Z, -_fitc_gradient(X, self.Z_, f, ep)

                span = np.where(np.ptp(X, axis=0) > 0, np.ptp(X, axis=0), 1.0)
                bounds = [(-10.0, 10.0)] + [(np.log(1e-3 * s), np.log(1e2 * s)) for s in span] \
                    + [(np.log(1e-2), np.log(1e2))]
                res = optimize.minimize(fun, self._theta(), jac=True, method="L-BFGS-B", bounds=bounds,
                                        options={"maxiter": self.optimizer_max_iter, "ftol": 1e-8,
                                                 "gtol": 1e-4 * max(1.0, len(y) / 100.0)})
                self._set_theta(res.x)
                info.update(success=bool(res.success), message=str(res.message), n_eval=state["n_eval"],
                            log_Z=float(-res.fun))
            f, self.ep_ = self._ep(X, y, self._theta(), state.get("ep"), self.tol)
            info["n_inducing"] = int(len(self.Z_))
            self.optimizer_result_ = info
            self._prepare_prediction(f)
        return self

    def _prepare_prediction(self, f: _Fitc) -> None:
        """m-sized quantities for the FITC predictive: w = L^-T V b, P = L^-T (V R V^T) L^-1."""
        ep = self.ep_
        V = f.V
        VR = V * ep.L.r[None, :]
        VU = V @ ep.L.Q
        A = VR @ V.T - VU @ VU.T  # V R V^T, (m, m)
        Linv_T = sla.solve_triangular(f.L, np.eye(len(self.Z_)), lower=True, check_finite=False).T
        self._pred = {"w": Linv_T @ (V @ ep.b), "P": Linv_T @ A @ Linv_T.T}

    # -------------------------------------------------------------- predict
    def _require_fit(self):
        if self._pred is None:
            raise RuntimeError("SparseGPClassifier is not fitted: call fit(X, y) first")

    def log_marginal_likelihood(self) -> float:
        self._require_fit()
        if self.ep_ is not None:
            return float(self.ep_.log_Z)
        return float("nan") if self._saved_log_Z is None else float(self._saved_log_Z)

    def predict_latent(self, Xs, chunk: int = 8192):
        """FITC predictive mean and variance of the latent f at Xs: (k, D) -> ((k,), (k,))."""
        self._require_fit()
        Xs = np.asarray(Xs, dtype=float)
        if Xs.ndim != 2 or Xs.shape[1] != self.Z_.shape[1]:
            raise ValueError(f"Xs must have shape (k, {self.Z_.shape[1]}), got {Xs.shape}")
        w, P = self._pred["w"], self._pred["P"]
        mu = np.empty(len(Xs))
        var = np.empty(len(Xs))
        for s in range(0, len(Xs), chunk):
            Ks = se_ard_kernel(self.Z_, Xs[s:s + chunk], self.lengthscales, self.signal_std)  # (m, k)
            mu[s:s + chunk] = self.mean + Ks.T @ w
            var[s:s + chunk] = self.signal_std**2 - np.einsum("ij,ij->j", Ks, P @ Ks)
        return mu, np.maximum(var, 0.0)

    def predict_proba(self, Xs) -> np.ndarray:
        mu, var = self.predict_latent(Xs)
        return special.ndtr(mu / np.sqrt(1.0 + var))

    # ------------------------------------------------------------ save/load
    def metadata(self) -> dict:
        return {"format": SPARSE_FORMAT, "format_version": SPARSE_FORMAT_VERSION, "kernel": "se_ard",
                "likelihood": "probit", "inference": "ep-fitc", "hyperparameters": self.hyperparameters,
                "settings": {"n_inducing": self.n_inducing, "jitter": self.jitter, "tol": self.tol,
                             "random_state": self.random_state},
                "log_Z": self.log_marginal_likelihood(), "optimizer": self.optimizer_result_}

    def save(self, path, extra_metadata: dict | None = None, arrays: dict | None = None) -> Path:
        self._require_fit()
        return write_model_npz(path, self.metadata(), {"Z": self.Z_, "w": self._pred["w"], "P": self._pred["P"]},
                               extra_metadata, arrays)

    @classmethod
    def load_with_extras(cls, path):
        meta, own, arrays = read_model_npz(path, SPARSE_FORMAT, "sparse GPC", ("Z", "w", "P"))
        hp, st = meta["hyperparameters"], meta["settings"]
        clf = cls(hp["mean"], hp["lengthscales"], hp["signal_std"], n_inducing=st["n_inducing"],
                  jitter=st["jitter"], tol=st["tol"], random_state=st["random_state"])
        clf.Z_ = own["Z"]
        clf._pred = {"w": own["w"], "P": own["P"]}
        clf.optimizer_result_ = meta.get("optimizer")
        clf._saved_log_Z = meta.get("log_Z")
        return clf, meta.get("extra", {}), arrays

    @classmethod
    def load(cls, path) -> "SparseGPClassifier":
        return cls.load_with_extras(path)[0]
