"""Gaussian-process LOS/NLOS classifier with Expectation Propagation, and its hyperparameter optimiser.

Ghaffari Jadidi et al. (ICRA 2018), Sec. III-B and IV-C: a GP classifier with a
constant mean, a squared-exponential ARD kernel and the probit likelihood,
whose posterior EP approximates (:mod:`blepos.core.ep`). The hyperparameters
(mean, ell_1..ell_D, signal_std) maximise EP's log marginal likelihood, by
L-BFGS-B on its analytic gradient.

Inputs are used as given (columns [rssi_dbm, distance_m] in blepos), without
internal standardisation, so the hyperparameters keep their meaning.
The model file is :mod:`blepos.core.gpc_file`'s.
"""

from __future__ import annotations

from contextlib import nullcontext
from pathlib import Path

import numpy as np
from scipy import linalg as sla
from scipy import optimize, special

from blepos.core.ep import (
    EPResult,
    ep_from_sites,
    ep_posterior,
    ep_posterior_low_rank,
    log_Z_gradient,
    log_Z_gradient_low_rank,
    low_rank_kernel,
    se_ard_kernel,
)
from blepos.core.gpc_file import DENSE_FORMAT, DENSE_FORMAT_VERSION, read_model_npz, write_model_npz

__all__ = ["GPClassifier", "blas_limit", "input_spacing"]

# the optimiser evaluates log Z on a low-rank K when n >= this and the rank
# needed is at most this fraction of n (beyond it the dense form is cheaper)
_LOW_RANK_MIN_N = 100
_LOW_RANK_MAX_FRAC = 0.3


def blas_limit(n_threads: int | None):
    """Limit BLAS threads inside a block (threadpoolctl); None leaves them as they are."""
    if n_threads is None:
        return nullcontext()
    from threadpoolctl import threadpool_limits

    return threadpool_limits(limits=n_threads, user_api="blas")


def input_spacing(X: np.ndarray) -> np.ndarray:
    """Per input column, the median gap between consecutive distinct values: (D,).

    Calibration readings often sit at a few marked points, so an input such
    as the distance takes a few values only; the gaps between them are the
    shortest scale the data can say anything about.
    """
    out = []
    for col in np.asarray(X, float).T:
        u = np.unique(col)
        gaps = np.diff(u)
        out.append(float(np.median(gaps)) if gaps.size else 0.0)
    return np.array(out)


class GPClassifier:
    """GP binary classifier: constant mean, SE-ARD kernel, probit likelihood, EP.

    Parameters
    ----------
    mean, lengthscales, signal_std:
        Hyperparameters (see module docstring). With ``fit(optimize=False)``
        they are used exactly as given; after ``fit(optimize=True)`` they hold
        the maximum-marginal-likelihood values.
    method, damping, max_iter, tol:
        EP schedule and stopping rule (see :func:`ep_posterior`).
    opt_tol:
        EP tolerance inside the optimiser's evaluations (warm-started); the
        final fit at the optimum uses ``tol``. On 1,000 points 1e-3 reached the
        same optimum (log Z equal to 1e-6) as 1e-4 with 30 % fewer EP sweeps.
    low_rank:
        Let the optimiser evaluate log Z_EP and its gradient on a pivoted-
        Cholesky representation K = G G^T + diag(lam) whose entries match K to
        1e-8 sf^2 (the jitter's size), in O(n m^2), whenever n >= 100 and the
        rank m needed is <= 0.3 n (:func:`low_rank_kernel`). The final EP at
        the optimum, predictions and log_marginal_likelihood() always use the
        dense Alg. 3.5. log Z agrees with the dense value to about 1e-6
        (tests/test_gpc.py), for a much cheaper fit.
    blas_threads:
        BLAS threads during fit (threadpoolctl); None leaves the library's
        setting. The default 1: the fit is many small BLAS calls for which
        OpenBLAS's threads cost more than they give, and far more when other
        processes keep the cores busy.
    n_restarts:
        Extra L-BFGS-B starts drawn around the data-driven initial guess with
        ``random_state``. For large n the restarts are screened on a random
        subsample of ``restart_subsample`` points and only the best start is
        refined on all points (documented trade-off: the marginal likelihood
        surface of a subsample has the same shape at a fraction of the cost).
    """

    def __init__(
        self,
        mean: float = 0.0,
        lengthscales=(1.0, 1.0),
        signal_std: float = 1.0,
        *,
        method: str = "parallel",
        damping: float = 1.0,
        max_iter: int = 200,
        tol: float = 1e-6,
        opt_tol: float = 1e-3,
        n_restarts: int = 3,
        restart_subsample: int = 200,
        optimizer_max_iter: int = 100,
        jitter: float = 1e-8,
        random_state: int = 0,
        low_rank: bool = True,
        blas_threads: int | None = 1,
    ):
        self.mean = float(mean)
        self.lengthscales = np.array(lengthscales, dtype=float).ravel()
        self.signal_std = float(signal_std)
        self.method = method
        self.damping = float(damping)
        self.max_iter = int(max_iter)
        self.tol = float(tol)
        self.opt_tol = float(opt_tol)
        self.n_restarts = int(n_restarts)
        self.restart_subsample = int(restart_subsample)
        self.optimizer_max_iter = int(optimizer_max_iter)
        self.jitter = float(jitter)
        self.random_state = int(random_state)
        self.low_rank = bool(low_rank)
        self.blas_threads = None if blas_threads is None else int(blas_threads)
        self._check_hyper()
        self.X_: np.ndarray | None = None
        self.y_: np.ndarray | None = None
        self.ep_: EPResult | None = None
        self.optimizer_result_: dict | None = None

    # ------------------------------------------------------------------ basics
    def _check_hyper(self):
        if np.any(~np.isfinite(self.lengthscales)) or np.any(self.lengthscales <= 0):
            raise ValueError(f"lengthscales must be finite and > 0, got {self.lengthscales}")
        if not np.isfinite(self.signal_std) or self.signal_std <= 0:
            raise ValueError(f"signal_std must be finite and > 0, got {self.signal_std}")
        if not np.isfinite(self.mean):
            raise ValueError(f"mean must be finite, got {self.mean}")

    @property
    def hyperparameters(self) -> dict:
        return {
            "mean": self.mean,
            "lengthscales": [float(v) for v in self.lengthscales],
            "signal_std": self.signal_std,
        }

    @property
    def converged(self) -> bool:
        return bool(self.ep_ is not None and self.ep_.converged)

    def _kernel(self, X1, X2, ell, sf):
        return se_ard_kernel(X1, X2, ell, sf)

    def _K(self, X, ell, sf):
        K = self._kernel(X, X, ell, sf)
        K[np.diag_indices_from(K)] += self.jitter * sf**2
        return K

    @staticmethod
    def _check_xy(X, y):
        X = np.asarray(X, dtype=float)
        y = np.asarray(y, dtype=float).ravel()
        if X.ndim != 2:
            raise ValueError(f"X must be 2-D (n, D), got shape {X.shape}")
        if X.shape[0] != y.shape[0]:
            raise ValueError(f"X has {X.shape[0]} rows but y has {y.shape[0]} labels")
        if X.shape[0] == 0:
            raise ValueError("need at least one training point")
        if not np.all(np.isfinite(X)):
            raise ValueError("X contains NaN or inf")
        if not np.all(np.isin(y, (-1.0, 1.0))):
            raise ValueError("y must contain only -1 (NLOS) and +1 (LOS)")
        return X, y

    # -------------------------------------------------------------------- fit
    def fit(self, X, y, optimize: bool = True, progress=None) -> "GPClassifier":
        """Fit EP (and, if optimize, the hyperparameters) to X: (n, D), y: (n,) in {-1, +1}.

        progress: optional callable(dict) called after each optimiser
        evaluation with {"stage", "n_eval", "log_Z"} (for CLI progress bars).
        """
        X, y = self._check_xy(X, y)
        if self.lengthscales.shape[0] != X.shape[1]:
            if self.lengthscales.shape[0] == 1:
                self.lengthscales = np.repeat(self.lengthscales, X.shape[1])
            else:
                raise ValueError(
                    f"{self.lengthscales.shape[0]} lengthscales for {X.shape[1]} input columns"
                )
        self.X_, self.y_ = X, y
        with blas_limit(self.blas_threads):
            if optimize:
                self._optimize(X, y, progress)
            K = self._K(X, self.lengthscales, self.signal_std)
            warm = self.ep_ if (self.ep_ is not None and self.ep_.tau_tilde.shape[0] == len(y)) else None
            self.ep_ = self._ep(K, y, self.mean, warm)
        return self

    def _ep(self, K, y, mean, warm: EPResult | None, tol: float | None = None) -> EPResult:
        return ep_posterior(
            K, y, mean,
            tau_tilde=None if warm is None else warm.tau_tilde,
            nu_tilde=None if warm is None else warm.nu_tilde,
            method=self.method, damping=self.damping, max_iter=self.max_iter,
            tol=self.tol if tol is None else tol,
        )

    # theta = [mean, log ell_1..ell_D, log signal_std]
    def _theta(self) -> np.ndarray:
        return np.concatenate([[self.mean], np.log(self.lengthscales), [np.log(self.signal_std)]])

    def _set_theta(self, theta):
        self.mean = float(theta[0])
        self.lengthscales = np.exp(theta[1:-1])
        self.signal_std = float(np.exp(theta[-1]))

    def _objective(self, X, y, state: dict):
        """Negative log Z_EP and gradient as a function of theta, with warm-started sites."""
        D = X.shape[1]
        n = X.shape[0]
        cache: dict = {}

        def diff2():  # squared input differences for the dense gradient, built on first use
            if "d2" not in cache:
                cache["d2"] = [(X[:, j, None] - X[None, :, j]) ** 2 for j in range(D)]
            return cache["d2"]

        def f(theta):
            mean, ell, sf = theta[0], np.exp(theta[1 : 1 + D]), np.exp(theta[-1])
            warm = state.get("ep")
            lk = None
            if self.low_rank and n >= _LOW_RANK_MIN_N:
                lk = low_rank_kernel(X, ell, sf, jitter=self.jitter,
                                     max_rank=int(_LOW_RANK_MAX_FRAC * n))
            # looser EP tolerance inside the optimiser; the final fit uses self.tol
            if lk is not None:
                ep = ep_posterior_low_rank(
                    lk, y, mean, tau_tilde=None if warm is None else warm.tau_tilde,
                    nu_tilde=None if warm is None else warm.nu_tilde, damping=self.damping,
                    max_iter=self.max_iter, tol=self.opt_tol)
            else:
                K = self._K(X, ell, sf)
                ep = self._ep(K, y, mean, warm, tol=self.opt_tol)
            if not np.isfinite(ep.log_Z):
                return 1e300, np.zeros_like(theta)
            state["ep"] = ep
            if lk is not None:
                grad = log_Z_gradient_low_rank(X, lk, ep, ell)
                state["n_low_rank"] = state.get("n_low_rank", 0) + 1
            else:
                grad = log_Z_gradient(K, ep, diff2(), ell, self.jitter * sf**2)
            state["n_eval"] = state.get("n_eval", 0) + 1
            if state.get("progress"):
                state["progress"](
                    {"stage": state.get("stage", "fit"), "n_eval": state["n_eval"], "log_Z": ep.log_Z}
                )
            return -ep.log_Z, -grad

        return f

    def _bounds(self, X):
        """L-BFGS-B bounds of theta = [mean, log ell_1..D, log sf]: each lengthscale between the input's
        :func:`input_spacing` (a shorter one cannot be learnt from these inputs: the marginal likelihood
        is then free to fit each cluster of equal inputs alone) and 100 times its span."""
        span = np.ptp(X, axis=0)
        span = np.where(span > 0, span, 1.0)
        lo = [(-10.0, 10.0)]
        lo += [(np.log(max(1e-3 * s, min(g, 0.5 * s))), np.log(1e2 * s)) for s, g in zip(span, input_spacing(X))]
        lo += [(np.log(1e-2), np.log(1e2))]
        return lo

    def _starts(self, X, rng):
        span = np.ptp(X, axis=0)
        span = np.where(span > 0, span, 1.0)
        base = np.concatenate([[0.0], np.log(0.2 * span), [np.log(1.0)]])
        starts = [self._theta(), base]
        for _ in range(self.n_restarts):
            starts.append(base + rng.normal(0.0, [0.5] + [1.0] * X.shape[1] + [0.7]))
        bounds = np.array(self._bounds(X))
        return [np.clip(s, bounds[:, 0], bounds[:, 1]) for s in starts]

    def _run_lbfgs(self, X, y, theta0, stage, progress, maxiter):
        state = {"stage": stage, "progress": progress}
        f = self._objective(X, y, state)
        res = optimize.minimize(
            f, theta0, jac=True, method="L-BFGS-B", bounds=self._bounds(X),
            options={"maxiter": maxiter, "ftol": 1e-8, "gtol": 1e-4 * max(1.0, len(y) / 100.0)},
        )
        return res, state

    def _optimize(self, X, y, progress):
        rng = np.random.default_rng(self.random_state)
        n = X.shape[0]
        starts = self._starts(X, rng)
        if n > self.restart_subsample and len(starts) > 1:
            idx = rng.choice(n, self.restart_subsample, replace=False)
            Xs, ys = X[idx], y[idx]
        else:
            Xs, ys = X, y
        screened = []
        for k, theta0 in enumerate(starts):
            # screening starts need only locate the basin: fewer iterations unless it is the final fit
            maxiter = self.optimizer_max_iter if Xs is X else min(40, self.optimizer_max_iter)
            res, state = self._run_lbfgs(Xs, ys, theta0, f"start {k + 1}/{len(starts)}", progress,
                                         maxiter)
            screened.append((res.fun, k, res, state))
        _, _, res, state = min(screened, key=lambda r: (r[0], r[1]))
        if Xs is not X:
            # refine the best screened start on all points
            res, state = self._run_lbfgs(X, y, res.x, "refine", progress, self.optimizer_max_iter)
        self._set_theta(res.x)
        self.ep_ = state.get("ep")
        self.optimizer_result_ = {
            "success": bool(res.success),
            "message": str(res.message),
            "n_eval": int(state.get("n_eval", 0)),
            "n_eval_low_rank": int(state.get("n_low_rank", 0)),
            "log_Z": float(-res.fun),
            "n_starts": len(starts),
            "screened_on": int(len(ys)),
        }

    # -------------------------------------------------------------- likelihood
    def _require_fit(self):
        if self.ep_ is None or self.X_ is None:
            raise RuntimeError("GPClassifier is not fitted: call fit(X, y) first")

    def log_marginal_likelihood(self) -> float:
        """EP's log Z at the current hyperparameters (R&W eq. 3.65)."""
        self._require_fit()
        return float(self.ep_.log_Z)

    def log_marginal_likelihood_gradient(self) -> np.ndarray:
        """d log Z_EP / d(mean, log ell_1, ..., log ell_D, log signal_std)."""
        self._require_fit()
        X = self.X_
        K = self._K(X, self.lengthscales, self.signal_std)
        diff2 = [(X[:, j, None] - X[None, :, j]) ** 2 for j in range(X.shape[1])]
        return log_Z_gradient(K, self.ep_, diff2, self.lengthscales, self.jitter * self.signal_std**2)

    # --------------------------------------------------------------- predict
    def predict_latent(self, Xs, chunk: int = 4096):
        """Latent predictive mean and variance at Xs: (m, D) -> ((m,), (m,)). R&W Alg. 3.6."""
        self._require_fit()
        Xs = np.asarray(Xs, dtype=float)
        if Xs.ndim != 2 or Xs.shape[1] != self.X_.shape[1]:
            raise ValueError(f"Xs must have shape (m, {self.X_.shape[1]}), got {Xs.shape}")
        ep = self.ep_
        sW = np.sqrt(ep.tau_tilde)
        mu = np.empty(Xs.shape[0])
        var = np.empty(Xs.shape[0])
        kss = self.signal_std**2
        for s in range(0, Xs.shape[0], chunk):
            Ks = self._kernel(self.X_, Xs[s : s + chunk], self.lengthscales, self.signal_std)
            mu[s : s + chunk] = self.mean + Ks.T @ ep.b  # Alg. 3.6 line 4 (+ m)
            v = sla.solve_triangular(ep.L, sW[:, None] * Ks, lower=True, check_finite=False)
            var[s : s + chunk] = kss - np.einsum("ij,ij->j", v, v)  # line 5-6
        return mu, np.maximum(var, 0.0)

    def predict_proba(self, Xs) -> np.ndarray:
        """p(y* = +1 | Xs) = Phi(mu* / sqrt(1 + var*)) (R&W eq. 3.80 / Alg. 3.6 line 7)."""
        mu, var = self.predict_latent(Xs)
        return special.ndtr(mu / np.sqrt(1.0 + var))

    # ------------------------------------------------------------- save/load
    def metadata(self) -> dict:
        meta = {
            "format": DENSE_FORMAT,
            "format_version": DENSE_FORMAT_VERSION,
            "kernel": "se_ard",
            "likelihood": "probit",
            "inference": "ep",
            "hyperparameters": self.hyperparameters,
            "settings": {
                "method": self.method, "damping": self.damping, "max_iter": self.max_iter,
                "tol": self.tol, "jitter": self.jitter, "n_restarts": self.n_restarts,
                "restart_subsample": self.restart_subsample, "random_state": self.random_state,
                "low_rank": self.low_rank, "blas_threads": self.blas_threads,
            },
        }
        if self.ep_ is not None:
            meta["ep"] = {"converged": self.ep_.converged, "n_iter": self.ep_.n_iter,
                          "log_Z": self.ep_.log_Z, "n_train": int(self.X_.shape[0])}
        if self.optimizer_result_ is not None:
            meta["optimizer"] = self.optimizer_result_
        return meta

    def save(self, path, extra_metadata: dict | None = None, arrays: dict | None = None) -> Path:
        """Write an .npz with the training data, EP sites and JSON metadata (no pickle)."""
        self._require_fit()
        return write_model_npz(path, self.metadata(), {"X": self.X_, "y": self.y_, "tau_tilde": self.ep_.tau_tilde,
                                                        "nu_tilde": self.ep_.nu_tilde}, extra_metadata, arrays)

    @classmethod
    def load(cls, path) -> "GPClassifier":
        """Read a model written by :meth:`save`; EP is re-run from the stored sites."""
        clf, _, _ = cls.load_with_extras(path)
        return clf

    @classmethod
    def load_with_extras(cls, path):
        meta, own, arrays = read_model_npz(path, DENSE_FORMAT, "GPC", ("X", "y", "tau_tilde", "nu_tilde"),
                                           max_version=DENSE_FORMAT_VERSION)
        hp, st = meta["hyperparameters"], meta["settings"]
        clf = cls(hp["mean"], hp["lengthscales"], hp["signal_std"],
                  method=st["method"], damping=st["damping"], max_iter=st["max_iter"],
                  tol=st["tol"], jitter=st["jitter"], n_restarts=st["n_restarts"],
                  restart_subsample=st["restart_subsample"], random_state=st["random_state"],
                  low_rank=st.get("low_rank", True), blas_threads=st.get("blas_threads", 1))
        X, y = own["X"], own["y"]
        clf.X_, clf.y_ = X, y
        clf.optimizer_result_ = meta.get("optimizer")
        # rebuild the posterior from the stored sites (no further EP sweeps), so
        # predictions are those of the saved model
        ep_meta = meta.get("ep", {})
        clf.ep_ = ep_from_sites(clf._K(X, clf.lengthscales, clf.signal_std), y, clf.mean, own["tau_tilde"],
                                own["nu_tilde"], bool(ep_meta.get("converged", False)),
                                int(ep_meta.get("n_iter", 0)))
        return clf, meta.get("extra", {}), arrays
