"""Log-distance path loss: the one model type, its formulas and its fits (Ghaffari Jadidi et al., ICRA 2018,
Sec. IV-B).

RSSI (dBm) of a line-of-sight reading at 3-D distance ``z`` (m) from an anchor::

    rssi_dbm = a_dbm - 10 * gamma * log10(z / d0_m) + eps,   eps ~ N(0, sigma_db^2)

``a_dbm`` is the RSSI at the reference distance ``d0_m`` and ``gamma`` the
path-loss exponent. The paper prints ``+ 10 gamma log10(z / d0)`` together with
a positive gamma (Table I: 1.72), which would make RSSI grow with distance; we
implement the physical sign (RSSI falls with distance), with the same Table I
numbers.

:class:`PathLoss` is that model for one anchor (float fields: a site file's
model, a classifier's LOS fit) or for K anchors ((K,) arrays: the engine's
per-anchor tables). Every mean RSSI is :func:`log_distance_dbm` and every range
:func:`log_distance_range_m`; :func:`fit_pathloss`, :func:`fit_per_anchor` and
:func:`fit_site_pathloss` fit them.

The range likelihoods the particle filters weigh particles with (Gaussian and
log-normal in range, Table I) and the eq. 4 constant p_rand are in
:mod:`blepos.core.pf` (``FilterConfig.p_rand_value``).
"""

from __future__ import annotations

from collections.abc import Hashable, Mapping, Sequence
import math
from dataclasses import dataclass, fields, replace
from typing import Any, Literal

import numpy as np
from scipy.optimize import least_squares

__all__ = [
    "D0_M",
    "MIN_DISTANCE_M",
    "RANGE_MAX_M",
    "RANGE_MIN_M",
    "PathLoss",
    "PathLossFit",
    "fit_pathloss",
    "fit_per_anchor",
    "fit_site_pathloss",
    "log_distance",
    "log_distance_dbm",
    "log_distance_range_m",
]

D0_M = 1.78
"""Table I's reference distance d0 (m), where a_dbm is defined; every fit keeps it fixed (see fit_pathloss)."""
MIN_DISTANCE_M = 1e-3
"""Distances are floored here before the log: a particle on an anchor gets a finite mean RSSI."""
RANGE_MIN_M = 0.05
RANGE_MAX_M = 1000.0
"""The ranges the filters use are clipped to [RANGE_MIN_M, RANGE_MAX_M] (``PathLoss.range_m(clipped=True)``)."""

_LOSSES = ("linear", "soft_l1", "huber")
# Huber's tuning constant: 95 % asymptotic efficiency at the Gaussian.
_HUBER_K = 1.345
# 1 / Phi^-1(3/4): makes the median absolute deviation a consistent sigma.
_MAD_TO_SIGMA = 1.482602218505602


def log_distance(distance_m, d0_m: float):
    """log10(d / d0) with d floored at MIN_DISTANCE_M: the regressor of the model (broadcasting)."""
    return np.log10(np.maximum(distance_m, MIN_DISTANCE_M) / d0_m)


def log_distance_dbm(a_dbm, gamma, d0_m: float, distance_m):
    """The mean RSSI a - 10 gamma log10(d / d0), dBm, d floored at MIN_DISTANCE_M (broadcasting)."""
    return a_dbm - 10.0 * gamma * log_distance(distance_m, d0_m)


def log_distance_range_m(a_dbm, gamma, d0_m: float, rssi_dbm):
    """The distance whose mean RSSI is ``rssi_dbm``, d0 10 ** ((a - rssi) / (10 gamma)), m: the inverse of
    :func:`log_distance_dbm` (broadcasting; Python floats in, a Python float out)."""
    return d0_m * 10.0 ** ((a_dbm - rssi_dbm) / (10.0 * gamma))


@dataclass(frozen=True, eq=False)
class PathLoss:
    """Log-distance path loss, Sec. IV-B: one anchor's (float fields) or K anchors' ((K,) arrays, one row each).

    Defaults from Table I; ``sigma_db`` (shadowing spread, dB) is not in
    Table I: 4.0 dB is a typical indoor BLE value, fitted by
    :func:`fit_pathloss`. The field names are the site file's. ``d0_m`` is one
    float for all rows.
    """

    a_dbm: float | np.ndarray = -64.53  # Table I (A_X): RSSI at d0_m
    gamma: float | np.ndarray = 1.72  # Table I: path-loss exponent
    sigma_db: float | np.ndarray = 4.0  # not in Table I: typical indoor shadowing spread
    d0_m: float = D0_M  # Table I: reference distance

    def __post_init__(self) -> None:
        table = np.ndim(self.a_dbm) > 0
        for name in ("a_dbm", "gamma", "sigma_db"):
            value = getattr(self, name)
            if (np.ndim(value) > 0) != table or (table and np.shape(value) != np.shape(self.a_dbm)):
                raise ValueError(f"PathLoss.{name} must have the shape of a_dbm {np.shape(self.a_dbm)}, got "
                                 f"{np.shape(value)}")
            value = np.asarray(value, dtype=float) if table else float(value)
            if not np.all(np.isfinite(value)):
                raise ValueError(f"PathLoss.{name} must be finite, got {value!r}")
            object.__setattr__(self, name, value)
        object.__setattr__(self, "d0_m", float(self.d0_m))
        if not (np.isfinite(self.d0_m) and self.d0_m > 0.0):
            raise ValueError(f"PathLoss.d0_m must be finite and > 0, got {self.d0_m!r}")
        if np.any(self.sigma_db < 0.0):
            raise ValueError(f"PathLoss.sigma_db must be >= 0, got {self.sigma_db!r}")

    @property
    def is_table(self) -> bool:
        """Whether the fields are per-anchor arrays (else floats)."""
        return np.ndim(self.a_dbm) > 0

    # ---- the model
    def mean_dbm(self, distance_m: Any) -> np.ndarray:
        """Mean RSSI (dBm) at ``distance_m`` (m), broadcasting against the rows (:func:`log_distance_dbm`);
        float32 distances keep their precision in the log (the filter's likelihood_dtype)."""
        return log_distance_dbm(self.a_dbm, self.gamma, self.d0_m, np.asarray(distance_m))

    def range_m(self, rssi_dbm: Any, *, clipped: bool = False) -> np.ndarray:
        """The distance (m) whose mean RSSI is ``rssi_dbm`` (:func:`log_distance_range_m`), broadcasting;
        ``clipped``: to [RANGE_MIN_M, RANGE_MAX_M], the ranges the filters use. NaN stays NaN."""
        if np.any(self.gamma == 0.0):
            raise ValueError("range_m is undefined for gamma == 0 (RSSI does not depend on distance)")
        z = log_distance_range_m(self.a_dbm, self.gamma, self.d0_m, np.asarray(rssi_dbm, dtype=float))
        return np.clip(z, RANGE_MIN_M, RANGE_MAX_M) if clipped else z

    def range_sigma_ln(self):
        """The log-normal shape of the range error that the spread implies: sigma_db ln(10) / (10 gamma)."""
        return self.sigma_db * math.log(10.0) / (10.0 * self.gamma)

    def with_d0(self, d0_m: float) -> PathLoss:
        """The same curve expressed at another reference distance: a' is the mean RSSI at d0'.

        ``mean_dbm`` and ``range_m`` are unchanged, which is why d0 cannot be
        fitted together with a.
        """
        return replace(self, a_dbm=self.mean_dbm(float(d0_m)), d0_m=float(d0_m))

    # ---- rows
    def rows(self, n: int) -> PathLoss:
        """One anchor's model as a table of ``n`` equal rows."""
        return PathLoss(np.full(n, self.a_dbm), np.full(n, self.gamma), np.full(n, self.sigma_db), self.d0_m)

    def row(self, k: int) -> PathLoss:
        """Row ``k`` of a table as one anchor's model."""
        return PathLoss(float(self.a_dbm[k]), float(self.gamma[k]), float(self.sigma_db[k]), self.d0_m)

    def take(self, idx: Any) -> PathLoss:
        """The rows at anchor indices ``idx`` (any shape), e.g. (T, 1, K) to broadcast against (T, N, K)."""
        return self.checked_rows(self.a_dbm[idx], self.gamma[idx], self.sigma_db[idx], self.d0_m)

    @classmethod
    def checked_rows(cls, a_dbm: np.ndarray, gamma: np.ndarray, sigma_db: np.ndarray, d0_m: float) -> PathLoss:
        """A table of rows whose values come from tables already checked (:meth:`take`, a learned line made
        of finite parts), without checking them again: the filter step makes several a batch."""
        out = object.__new__(cls)
        for name, value in (("a_dbm", a_dbm), ("gamma", gamma), ("sigma_db", sigma_db), ("d0_m", d0_m)):
            object.__setattr__(out, name, value)
        return out

    @classmethod
    def stack(cls, models: Sequence[PathLoss], d0_m: float) -> PathLoss:
        """A table of one-anchor models, one row each, every row expressed at ``d0_m`` (:meth:`with_d0`)."""
        at = [m.with_d0(d0_m) for m in models]
        return cls(np.array([m.a_dbm for m in at]), np.array([m.gamma for m in at]),
                   np.array([m.sigma_db for m in at]), d0_m)

    # ---- file form
    def to_dict(self) -> dict[str, Any]:
        """The site file's ``{a_dbm, gamma, d0_m, sigma_db}`` floats; a table (a model file's engine part) as
        ``{a_dbm, gamma, sigma_db, d0_m}`` lists rounded to 4 decimals (5 for gamma)."""
        if not self.is_table:
            return {"a_dbm": self.a_dbm, "gamma": self.gamma, "d0_m": self.d0_m, "sigma_db": self.sigma_db}
        return {"a_dbm": np.round(self.a_dbm, 4).tolist(), "gamma": np.round(self.gamma, 5).tolist(),
                "sigma_db": np.round(self.sigma_db, 4).tolist(), "d0_m": self.d0_m}

    @classmethod
    def from_dict(cls, data: Mapping[str, Any]) -> PathLoss:
        """Inverse of :meth:`to_dict` (lists give a table). Unknown keys are an error; missing keys take the
        defaults."""
        names = {f.name for f in fields(cls)}
        unknown = set(data) - names
        if unknown:
            raise ValueError(f"unknown path-loss fields {sorted(unknown)}; expected a subset of {sorted(names)}")
        return cls(**{k: np.asarray(v, dtype=float) if isinstance(v, (list, tuple, np.ndarray)) else float(v)
                      for k, v in data.items()})

    def __eq__(self, other: object) -> bool:
        if not isinstance(other, PathLoss):
            return NotImplemented
        return all(np.array_equal(getattr(self, f.name), getattr(other, f.name)) for f in fields(self))

    def __hash__(self) -> int:
        if self.is_table:
            raise TypeError("a PathLoss table (array fields) is unhashable")
        return hash((self.a_dbm, self.gamma, self.sigma_db, self.d0_m))


@dataclass(frozen=True)
class PathLossFit:
    """Result of :func:`fit_pathloss`.

    model: fitted model (``sigma_db`` = fitted residual spread, ``d0_m`` as given).
    a_dbm_se, gamma_se: standard errors (dB, 1) of a_dbm and gamma.
    sigma_db: residual spread (dB); equals ``model.sigma_db``.
    n: number of points used. converged: least_squares met a tolerance.
    message: the optimiser's message. rmse_db: root mean square residual over all points.
    is_fallback: True when :func:`fit_per_anchor` substituted this fit for an anchor
    with too little data (the numbers then describe the fallback data, not the anchor).
    """

    model: PathLoss
    a_dbm_se: float
    gamma_se: float
    sigma_db: float
    n: int
    converged: bool
    message: str
    rmse_db: float
    is_fallback: bool = False


def _check_data(rssi_dbm: Any, distance_m: Any) -> tuple[np.ndarray, np.ndarray]:
    rssi_dbm = np.asarray(rssi_dbm, dtype=float)
    distance_m = np.asarray(distance_m, dtype=float)
    if rssi_dbm.ndim != 1 or rssi_dbm.shape != distance_m.shape:
        raise ValueError(
            f"rssi_dbm and distance_m must be 1-D of the same length, got {rssi_dbm.shape} and {distance_m.shape}"
        )
    if not np.all(np.isfinite(rssi_dbm)):
        raise ValueError(f"rssi_dbm has {int(np.sum(~np.isfinite(rssi_dbm)))} non-finite value(s)")
    bad = ~np.isfinite(distance_m) | (distance_m <= 0.0)
    if np.any(bad):
        raise ValueError(
            f"distance_m must be finite and > 0 (log-distance model); {int(np.sum(bad))} value(s) are not, "
            f"e.g. {distance_m[bad][:3].tolist()}"
        )
    return rssi_dbm, distance_m


def _psi(r: np.ndarray, loss: str, f: float) -> tuple[np.ndarray, np.ndarray]:
    """Influence function psi(r) = dL/dr and its derivative for scipy's robust losses.

    scipy's per-residual loss is L(r) = 0.5 f^2 rho((r/f)^2), so with z = (r/f)^2:
    psi = rho'(z) r and psi' = rho'(z) + 2 z rho''(z).
    """
    z = (r / f) ** 2
    if loss == "linear":
        return r, np.ones_like(r)
    if loss == "soft_l1":  # rho = 2 (sqrt(1 + z) - 1)
        return r / np.sqrt(1.0 + z), (1.0 + z) ** -1.5
    # huber: rho = z for z <= 1, else 2 sqrt(z) - 1
    inside = z <= 1.0
    return np.where(inside, r, f * np.sign(r)), inside.astype(float)


def fit_pathloss(
    rssi_dbm: Any,
    distance_m: Any,
    *,
    d0_m: float = D0_M,
    loss: str = "linear",
    f_scale_db: float | None = None,
    fit_d0: bool = False,
    max_nfev: int = 200,
    tol: float = 1e-10,
) -> PathLossFit:
    """Fit a_dbm and gamma of the log-distance model to (RSSI, distance) pairs.

    rssi_dbm: (n,) dBm; distance_m: (n,) m, finite and > 0; n >= 3.
    d0_m: reference distance (m) at which a_dbm is defined; held fixed (Table I: 1.78).
    loss: "linear" (least squares) or a robust loss, "soft_l1" or "huber", for
      data with NLOS outliers (scipy.optimize.least_squares).
    f_scale_db: residual scale (dB) where the robust loss turns from quadratic to
      linear. None: 1.345 x a MAD estimate of sigma from a least-squares start
      (Huber's 95 %-efficiency constant). Ignored for "linear".
    fit_d0: must stay False. a_dbm and d0_m are not separately identifiable:
      a - 10 g log10(z/d0) = (a + 10 g log10 d0) - 10 g log10 z, so any d0 fits
      equally well once a absorbs it (:meth:`PathLoss.with_d0`). Choose d0
      (near the geometric mean of the distances gives the smallest a_dbm_se).
    max_nfev, tol: least_squares evaluation budget and ftol/xtol/gtol.

    Standard errors: cov = s^2 (J^T J)^-1 with s^2 = sum r^2 / (n - 2) for
    "linear"; for robust losses Huber's (1981, Sec. 7.6) sandwich
    cov = n/(n-2) mean(psi^2) / mean(psi')^2 (J^T J)^-1, which reduces to the
    former for psi(r) = r. sigma_db: s for "linear", 1.4826 MAD of the
    residuals for robust losses (the inlier spread, not inflated by outliers).
    """
    if fit_d0:
        raise ValueError(
            "fit_d0=True is not supported: a_dbm and d0_m are not separately identifiable "
            "(a - 10*gamma*log10(z/d0) = (a + 10*gamma*log10(d0)) - 10*gamma*log10(z); any change of d0 "
            "is absorbed by a_dbm). Fix d0_m and fit a_dbm; use PathLoss.with_d0 to re-express."
        )
    if loss not in _LOSSES:
        raise ValueError(f"loss must be one of {_LOSSES}, got {loss!r}")
    if not (np.isfinite(d0_m) and d0_m > 0.0):
        raise ValueError(f"d0_m must be finite and > 0, got {d0_m!r}")
    rssi_dbm, distance_m = _check_data(rssi_dbm, distance_m)
    n = rssi_dbm.size
    if n < 3:
        raise ValueError(f"need at least 3 points to fit a_dbm, gamma and sigma_db, got {n}")

    # Design: rssi = a - 10 g u with u = log10(z / d0); residual r = rssi - (a - 10 g u).
    u = log_distance(distance_m, d0_m)
    if np.ptp(u) == 0.0:
        raise ValueError("all distances are equal: gamma is not identifiable from a single distance")
    X = np.column_stack([np.ones(n), -10.0 * u])  # d(model)/d(a, g); the residual Jacobian is -X

    def residuals(theta: np.ndarray) -> np.ndarray:
        return rssi_dbm - X @ theta

    def jacobian(theta: np.ndarray) -> np.ndarray:
        return -X

    # Least-squares start in closed form (the model is linear in a and gamma).
    theta0, *_ = np.linalg.lstsq(X, rssi_dbm, rcond=None)
    if loss == "linear":
        f = 1.0
    elif f_scale_db is None:
        r0 = residuals(theta0)
        f = _HUBER_K * _MAD_TO_SIGMA * float(np.median(np.abs(r0 - np.median(r0))))
        if f <= 0.0:  # more than half the points on the line: any small scale works
            f = 1e-3 * max(float(np.max(np.abs(r0))), 1e-12)
    else:
        f = float(f_scale_db)
        if not (np.isfinite(f) and f > 0.0):
            raise ValueError(f"f_scale_db must be finite and > 0, got {f_scale_db!r}")

    res = least_squares(
        residuals, theta0, jac=jacobian, loss=loss, f_scale=f, method="trf",
        max_nfev=max_nfev, ftol=tol, xtol=tol, gtol=tol,
    )
    a_dbm, gamma = (float(v) for v in res.x)
    r = residuals(res.x)

    # Covariance of (a, gamma); see the docstring.
    psi, dpsi = _psi(r, loss, f)
    mean_dpsi = float(np.mean(dpsi))
    XtX_inv = np.linalg.inv(X.T @ X)
    if mean_dpsi > 0.0:
        scale2 = n / (n - 2) * float(np.mean(psi**2)) / mean_dpsi**2
    else:  # every residual in the linear part of the loss: no curvature, no SE
        scale2 = np.inf
    cov = scale2 * XtX_inv

    if loss == "linear":
        sigma_db = float(np.sqrt(np.sum(r**2) / (n - 2)))
    else:
        sigma_db = float(_MAD_TO_SIGMA * np.median(np.abs(r - np.median(r))))
    model = PathLoss(a_dbm, gamma, sigma_db, d0_m)
    return PathLossFit(
        model=model,
        a_dbm_se=float(np.sqrt(cov[0, 0])),
        gamma_se=float(np.sqrt(cov[1, 1])),
        sigma_db=sigma_db,
        n=int(n),
        converged=bool(res.status > 0),
        message=str(res.message),
        rmse_db=float(np.sqrt(np.mean(r**2))),
    )


def fit_per_anchor(
    anchor_ids: Any,
    rssi_dbm: Any,
    distance_m: Any,
    *,
    min_points: int = 10,
    fallback: PathLossFit | None = None,
    **kw: Any,
) -> dict[Hashable, PathLossFit]:
    """One path-loss fit per anchor.

    anchor_ids: (n,) hashable ids; rssi_dbm, distance_m: (n,).
    min_points: anchors with fewer points, or all at one distance, get ``fallback``
      (default: a fit pooled over all anchors), returned with ``is_fallback=True``.
    kw: passed to :func:`fit_pathloss` (d0_m, loss, f_scale_db, ...).
    Returns {anchor_id: PathLossFit} for every id present.
    """
    if min_points < 3:
        raise ValueError(f"min_points must be >= 3, got {min_points}")
    rssi_dbm, distance_m = _check_data(rssi_dbm, distance_m)
    ids = np.asarray(anchor_ids, dtype=object)
    if ids.shape != rssi_dbm.shape:
        raise ValueError(f"anchor_ids must have shape {rssi_dbm.shape}, got {ids.shape}")

    out: dict[Hashable, PathLossFit] = {}
    pooled = fallback
    for anchor in dict.fromkeys(ids.tolist()):  # first-seen order
        mask = ids == anchor
        enough = int(mask.sum()) >= min_points and np.ptp(distance_m[mask]) > 0.0
        if enough:
            out[anchor] = fit_pathloss(rssi_dbm[mask], distance_m[mask], **kw)
            continue
        if pooled is None:
            pooled = fit_pathloss(rssi_dbm, distance_m, **kw)
        out[anchor] = replace(pooled, is_fallback=True)
    return out



def fit_site_pathloss(
    anchor_ids: Any,
    rssi_dbm: Any,
    distance_m: Any,
    *,
    readings: Literal["all", "los"],
    los: Any = None,
    d0_m: float = D0_M,
    loss: str = "soft_l1",
    min_points: int = 10,
) -> tuple[PathLossFit, dict[Hashable, PathLossFit]]:
    """Global and per-anchor path loss of a site's readings, robust (``loss``), on an explicit choice of readings.

    anchor_ids, rssi_dbm, distance_m: (n,) one row per reading.
    readings: "all": every reading, LOS and NLOS: the mean RSSI the filter
      engine ranges and scores with, the building's average attenuation
      included (:func:`blepos.engine.fit.fit_anchor_pathloss`); "los": the
      readings ``los`` (n,) marks line-of-sight (all of them when fewer than
      ``min_points`` are): the LOS curve of the classifier's model
      (:mod:`blepos.engine.los_training`).
    Each anchor with at least ``min_points`` chosen readings gets its own fit,
    the others the global one (``is_fallback``, :func:`fit_per_anchor`).
    Returns (global fit, {anchor id: fit}).
    """
    if readings == "los":
        if los is None:
            raise ValueError('readings="los" needs the readings\' LOS labels (los)')
        los = np.asarray(los, dtype=bool)
        if los.sum() >= min_points:
            anchor_ids, rssi_dbm, distance_m = (np.asarray(x)[los] for x in (anchor_ids, rssi_dbm, distance_m))
    elif readings != "all":
        raise ValueError(f'readings must be "all" or "los", got {readings!r}')
    glob = fit_pathloss(rssi_dbm, distance_m, d0_m=d0_m, loss=loss)
    per = fit_per_anchor(anchor_ids, rssi_dbm, distance_m, min_points=min_points, fallback=glob, d0_m=d0_m,
                         loss=loss)
    return glob, per
