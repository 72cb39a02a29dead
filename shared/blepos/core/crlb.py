"""Posterior Cramer-Rao lower bound along a trajectory (Ghaffari Jadidi et al., ICRA 2018, Sec. VI-A).

Tichavsky, Muravchik and Nehorai (1998), "Posterior Cramer-Rao bounds for
discrete-time nonlinear filtering", IEEE Trans. Signal Process. 46(5).

State [x, vx, y, vy] with the constant-velocity model of the particle filters
(:func:`blepos.core.pf.cv_transition`, :func:`blepos.core.pf.cv_process_cov`). With
additive Gaussian process noise, the information recursion (eq. 21 with
D11 = F^T Q^-1 F, D12 = -F^T Q^-1, D22 = Q^-1 + J_z, by the matrix inversion
lemma) is

    J_{k+1} = (Q + F_k J_k^-1 F_k^T)^-1 + J_z(x_{k+1}),

where J_z(x) = sum over heard anchors j of w_j h_j h_j^T is the measurement
information of independent range readings at the true state x, with
h_j = d||p - a_j|| / dx = ((x - a_jx)/d_j, 0, (y - a_jy)/d_j, 0), p = (x, y, h_r)
and d_j the 3-D distance. The weight w_j is the Fisher information of the
range d_j in one reading:

- Gaussian range model z ~ N(d, sigma_n^2): w = 1 / sigma_n^2;
- log-normal model ln z ~ N(ln d, sigma_ln^2): w = 1 / (sigma_ln^2 d^2).

The expectation over z is exact (both weights are the Fisher information of
one reading). The expectation over the state that the PCRLB also takes is
replaced, as in the paper's Table II, by evaluating J_z along the one given
true trajectory; F is linear, so that is the only approximation.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Any

import numpy as np
from scipy.linalg import cho_factor, cho_solve

from blepos.core.pf import cv_process_cov, cv_transition

__all__ = ["CRLBResult", "range_jacobian", "measurement_information", "pcrlb", "efficiency_pct"]

_LIKELIHOODS = ("gaussian", "lognormal")


@dataclass(frozen=True)
class CRLBResult:
    """Posterior CRLB along a trajectory.

    P: (M, 4, 4) lower bounds on the MSE matrix of [x, vx, y, vy] at each step (J^-1).
    J: (M, 4, 4) posterior Fisher information at each step.
    pos_var_m2: (M,) P[0, 0] + P[2, 2], bound on E||p_hat - p||^2 (m^2).
    sqrt_crlb_m: sqrt(mean over steps of pos_var_m2), comparable to an RMSE (Table II).
    n_heard: (M,) anchors contributing at each step.
    likelihood: "gaussian" or "lognormal".
    """

    P: np.ndarray
    J: np.ndarray
    pos_var_m2: np.ndarray
    sqrt_crlb_m: float
    n_heard: np.ndarray
    likelihood: str


def _sym_inv(A: np.ndarray, what: str = "matrix") -> np.ndarray:
    """Inverse of a symmetric positive-definite matrix, symmetrised."""
    try:
        c = cho_factor(A, lower=True)
    except np.linalg.LinAlgError as exc:
        raise ValueError(f"{what} is not positive definite (singular information: give J0 full rank)") from exc
    inv = cho_solve(c, np.eye(A.shape[0]))
    return 0.5 * (inv + inv.T)


def range_jacobian(
    xy: Any, anchors_xyz: Any, receiver_height_m: float = 0.0
) -> tuple[np.ndarray, np.ndarray]:
    """Gradient of the 3-D ranges w.r.t. the state [x, vx, y, vy].

    xy: (2,) position (m); anchors_xyz: (K, 3) (m); receiver at height receiver_height_m.
    Returns H (K, 4) with rows ((x-ax)/d, 0, (y-ay)/d, 0) and d (K,) in m.
    """
    xy = np.asarray(xy, dtype=float)
    anchors_xyz = np.asarray(anchors_xyz, dtype=float)
    diff = np.column_stack(
        [xy[0] - anchors_xyz[:, 0], xy[1] - anchors_xyz[:, 1], receiver_height_m - anchors_xyz[:, 2]]
    )
    d = np.sqrt(np.sum(diff**2, axis=1))
    if np.any(d <= 0.0):
        raise ValueError("target coincides with an anchor: the range is not differentiable there")
    H = np.zeros((anchors_xyz.shape[0], 4))
    H[:, 0] = diff[:, 0] / d
    H[:, 2] = diff[:, 1] / d
    return H, d


def measurement_information(
    xy: Any,
    anchors_xyz: Any,
    *,
    heard: Any = None,
    receiver_height_m: float = 0.0,
    likelihood: str = "gaussian",
    sigma_n_m: float = 3.0,
    sigma_ln: float = 0.4,
) -> np.ndarray:
    """J_z(x) (4, 4): Fisher information of one scan of independent range readings at xy.

    heard: (K,) bool, anchors read in this scan (None: all).
    likelihood: "gaussian" (w = 1/sigma_n^2, Table I sigma_n = 3 m) or
    "lognormal" (w = 1/(sigma_ln^2 d^2), Table I sigma_ln = 0.4).
    """
    if likelihood not in _LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {_LIKELIHOODS}, got {likelihood!r}")
    H, d = range_jacobian(xy, anchors_xyz, receiver_height_m)
    if heard is not None:
        heard = np.asarray(heard, dtype=bool)
        H, d = H[heard], d[heard]
    if likelihood == "gaussian":
        w = np.full(d.shape, 1.0 / sigma_n_m**2)
    else:
        w = 1.0 / (sigma_ln**2 * d**2)
    return (H * w[:, None]).T @ H


def _step_lengths(dt_s: Any, M: int) -> np.ndarray:
    dt = np.asarray(dt_s, dtype=float)
    if dt.ndim == 0:
        dt = np.full(M - 1, float(dt))
    elif dt.shape == (M,):  # timestamps t_s
        dt = np.diff(dt)
    elif dt.shape != (M - 1,):
        raise ValueError(f"dt_s must be a scalar, (M-1,) step lengths or (M,) timestamps with M={M}, got {dt.shape}")
    if not np.all(np.isfinite(dt)) or np.any(dt <= 0.0):
        raise ValueError("step lengths must be finite and > 0 (timestamps strictly increasing)")
    return dt


def _default_prior_var(true_xy: np.ndarray, anchors_xyz: np.ndarray, bounds_xy: Any,
                       prior_sigma_v_mps: float) -> np.ndarray:
    """The variances (4,) of [x, vx, y, vy] of the default prior (see :func:`pcrlb`)."""
    if bounds_xy is None:
        pts = np.vstack([true_xy, anchors_xyz[:, :2]])
        lo, hi = pts.min(axis=0), pts.max(axis=0)
    else:
        (x0, x1), (y0, y1) = bounds_xy
        lo, hi = np.array([x0, y0], dtype=float), np.array([x1, y1], dtype=float)
    width = np.maximum(hi - lo, 1e-3)
    # Uniform prior over the box: var = w^2 / 12 (its Fisher information does not
    # exist; we use the information of the Gaussian with the same covariance).
    var = width**2 / 12.0
    return np.array([var[0], prior_sigma_v_mps**2, var[1], prior_sigma_v_mps**2])


def pcrlb(
    true_xy: Any,
    dt_s: Any,
    anchors_xyz: Any,
    *,
    heard: Any = None,
    receiver_height_m: float = 0.0,
    likelihood: str = "gaussian",
    sigma_n_m: float = 3.0,
    sigma_ln: float = 0.4,
    sigma_u_m: float = 0.1,
    sigma_v_mps: float = 0.05,
    J0: Any = None,
    bounds_xy: Any = None,
    prior_sigma_v_mps: float = 1.0,
    predict_first: bool = False,
) -> CRLBResult:
    """Posterior CRLB of the CV range-only tracker along the true trajectory.

    true_xy: (M, 2) true positions (m) at the scan times.
    dt_s: scalar step (s), (M-1,) step lengths (s), or (M,) timestamps t_s (told apart by length).
    anchors_xyz: (K, 3) anchor positions (m).
    heard: (M, K) bool, which anchors were read at each step (None: all, every step).
    receiver_height_m: height of the target's radio (m), in the anchors' frame.
    likelihood, sigma_n_m, sigma_ln: range model (Table I: 3 m, 0.4), see module doc.
    sigma_u_m, sigma_v_mps: per-step process noise (Table I: 0.1 m, 0.05 m/s).
    J0: (4, 4) prior information before the first scan. None: the information
      of a Gaussian with the covariance of a uniform prior over bounds_xy
      ((xmin, xmax), (ymin, ymax); None: the bounding box of anchors and
      trajectory), velocity std prior_sigma_v_mps (0 allowed with predict_first).
    predict_first: whether the first scan follows a prediction too, with dt = 0
      (F = I, Q added to the prior), as in :class:`blepos.engine.tracker.Tracker`,
      which predicts on every step, a new target's first included.

    Without predict_first the first scan (step 0) updates J0; each later step
    predicts with F(dt_k), Q then adds J_z (Tichavsky et al. 1998, eq. 21).
    """
    if likelihood not in _LIKELIHOODS:
        raise ValueError(f"likelihood must be one of {_LIKELIHOODS}, got {likelihood!r}")
    true_xy = np.asarray(true_xy, dtype=float)
    anchors_xyz = np.asarray(anchors_xyz, dtype=float)
    if true_xy.ndim != 2 or true_xy.shape[1] != 2 or true_xy.shape[0] < 1:
        raise ValueError(f"true_xy must be (M, 2) with M >= 1, got {true_xy.shape}")
    if anchors_xyz.ndim != 2 or anchors_xyz.shape[1] != 3:
        raise ValueError(f"anchors_xyz must be (K, 3), got {anchors_xyz.shape}")
    M, K = true_xy.shape[0], anchors_xyz.shape[0]
    dt = _step_lengths(dt_s, M) if M > 1 else np.zeros(0)
    if heard is None:
        heard = np.ones((M, K), dtype=bool)
    else:
        heard = np.asarray(heard, dtype=bool)
        if heard.shape != (M, K):
            raise ValueError(f"heard must be (M, K) = {(M, K)}, got {heard.shape}")
    Q = cv_process_cov(sigma_u_m, sigma_v_mps)
    if J0 is None:
        # a velocity known exactly (0) has infinite information, unless the first prediction adds Q to it
        ok = prior_sigma_v_mps >= 0.0 if predict_first else prior_sigma_v_mps > 0.0
        if not (np.isfinite(prior_sigma_v_mps) and ok):
            raise ValueError(f"prior_sigma_v_mps must be finite and > 0 (>= 0 with predict_first), got "
                             f"{prior_sigma_v_mps!r}")
        var0 = _default_prior_var(true_xy, anchors_xyz, bounds_xy, prior_sigma_v_mps)
        J0 = _sym_inv(Q + np.diag(var0), "the predicted prior") if predict_first else np.diag(1.0 / var0)
    else:
        J0 = np.asarray(J0, dtype=float)
        if J0.shape != (4, 4):
            raise ValueError(f"J0 must be (4, 4), got {J0.shape}")
        if predict_first:
            J0 = _sym_inv(Q + _sym_inv(J0, "J0"), "the predicted prior")

    kw = dict(receiver_height_m=receiver_height_m, likelihood=likelihood, sigma_n_m=sigma_n_m, sigma_ln=sigma_ln)
    J_all = np.empty((M, 4, 4))
    P_all = np.empty((M, 4, 4))

    J = J0 + measurement_information(true_xy[0], anchors_xyz, heard=heard[0], **kw)
    for k in range(M):
        if k > 0:
            F = cv_transition(float(dt[k - 1]))
            # Tichavsky et al. (1998) eq. 21, additive Gaussian noise:
            # J_{k} = (Q + F J_{k-1}^-1 F^T)^-1 + J_z(x_k)
            P_pred = Q + F @ P_all[k - 1] @ F.T
            J = _sym_inv(P_pred) + measurement_information(true_xy[k], anchors_xyz, heard=heard[k], **kw)
        J = 0.5 * (J + J.T)
        J_all[k] = J
        P_all[k] = _sym_inv(J, f"information matrix at step {k}")

    pos_var = P_all[:, 0, 0] + P_all[:, 2, 2]
    return CRLBResult(
        P=P_all,
        J=J_all,
        pos_var_m2=pos_var,
        sqrt_crlb_m=float(np.sqrt(np.mean(pos_var))),
        n_heard=heard.sum(axis=1),
        likelihood=likelihood,
    )


def efficiency_pct(sqrt_crlb_m: float, rmse_m: float) -> float:
    """Estimator efficiency eta = 100 sqrt(CRLB) / RMSE (%), the paper's Table II."""
    if not rmse_m > 0.0:
        raise ValueError(f"rmse_m must be > 0, got {rmse_m!r}")
    return float(100.0 * sqrt_crlb_m / rmse_m)
