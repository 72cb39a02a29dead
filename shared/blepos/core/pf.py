"""SIR particle filters of Ghaffari Jadidi et al. (ICRA 2018), Sec. V.

State per particle: [x, vx, y, vy] (m, m/s), constant-velocity motion; on a
site with floors a fifth column holds the particle's height z (m), which
:mod:`blepos.engine` moves between the floors.

Everything is batched over ``T`` independent targets, ``N`` particles per
target and ``K`` readings (one per anchor) per epoch:

- particles ``X``: (T, N, 4) (or (T, N, 5) with z), log-weights ``lw``: (T, N);
- anchors ``anchors_xyz``: (K, 3) shared by all targets, or (T, K, 3);
- ranges ``z_m`` from the path-loss inverse and validity ``mask``: (T, K);
- particle-anchor distances ``distance_m`` and classifier probabilities
  ``p_los_particles`` = p(c | z, x^[i]): (T, N, K).

There is no Python loop over particles, readings or targets; the caller
(:class:`blepos.engine.tracker.Tracker`) loops over time only. Weights live
on the log scale throughout.

Four specs (Sec. V, :data:`SPECS`): PFG / PFL use a Gaussian / log-normal
range likelihood; PFG-C / PFL-C weigh each reading by the GP classifier's LOS
probability and replace readings it rejects by a constant (eqs. 3-4). Those
densities are :mod:`blepos.core.range_likelihood`; this module holds the
rest of the filter: configuration, motion, first clouds, the particles'
distances to the anchors, weights, resampling and the SIR step.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, Union

import numpy as np
from numpy.typing import ArrayLike, DTypeLike

from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import D0_M
from blepos.core.pf_kernels import (WEIGH_BAD_LOGLIK, WEIGH_BAD_WEIGHTS, WEIGH_NO_FINITE, gather_rows, systematic_indices,
                                    weigh)
from blepos.core.range_likelihood import log_likelihood

__all__ = [
    "FilterConfig",
    "LosSpec",
    "MotionHook",
    "PredictFn",
    "SPECS",
    "StepInfo",
    "correct",
    "cv_process_cov",
    "cv_transition",
    "estimate",
    "init_uniform",
    "make_config",
    "make_range_loglik",
    "n_eff",
    "normalise",
    "particle_distances",
    "predict",
    "resample_if_needed",
    "sir_step",
    "step",
    "systematic_resample",
]

# ---------------------------------------------------------------------------
# Motion model (Sec. V): x' = F(t_s) x + u, u ~ N(0, Q)
# ---------------------------------------------------------------------------


def cv_transition(dt_s: float) -> np.ndarray:
    """Constant-velocity transition F(t_s) for the state [x, vx, y, vy]: (4, 4)."""
    F = np.eye(4)
    F[0, 1] = dt_s
    F[2, 3] = dt_s
    return F


def cv_process_cov(sigma_u_m: float = 0.1, sigma_v_mps: float = 0.05) -> np.ndarray:
    """Process-noise covariance Q per prediction step: diag(su^2, sv^2, su^2, sv^2).

    The paper (Table I) gives sigma_u = 0.1 m on position and sigma_v = 0.05 m/s
    on velocity as per-step noise of the constant-velocity model.
    """
    return np.diag([sigma_u_m**2, sigma_v_mps**2, sigma_u_m**2, sigma_v_mps**2])


@functools.lru_cache(maxsize=64)
def _process_sqrt(sigma_u_m: float, sigma_v_mps: float) -> np.ndarray:
    """The factor of Q = cv_process_cov(sigma_u, sigma_v), computed once per pair (read-only)."""
    S = _sqrt_psd(cv_process_cov(sigma_u_m, sigma_v_mps), "Q")
    S.setflags(write=False)
    return S


@functools.lru_cache(maxsize=64)
def _process_columns(sigma_u_m: float, sigma_v_mps: float) -> tuple[np.ndarray, np.ndarray]:
    """Q is diagonal, so its factor S has one non-zero per row: column j(i) and value s(i) of row i,
    with ``u @ S.T == u[:, j] * s`` exactly (each output is one product; the zeros add nothing)."""
    S = _process_sqrt(sigma_u_m, sigma_v_mps)
    nz = S != 0.0
    if not np.all(nz.sum(axis=1) <= 1):
        raise ValueError("the process-noise factor must have one non-zero per row (a diagonal Q)")
    cols = nz.argmax(axis=1)
    return cols, S[np.arange(S.shape[0]), cols]


def _sqrt_psd(C: np.ndarray, name: str) -> np.ndarray:
    """A factor S with S S^T = C for a symmetric PSD C (possibly singular): (..., d, d)."""
    C = np.asarray(C, dtype=float)
    if not np.all(np.isfinite(C)):
        raise ValueError(f"{name} must be finite")
    if not np.allclose(C, np.swapaxes(C, -1, -2)):
        raise ValueError(f"{name} must be symmetric")
    lam, V = np.linalg.eigh(C)
    scale = np.maximum(np.abs(lam).max(axis=-1, keepdims=True), 1.0)
    if np.any(lam < -1e-10 * scale):
        raise ValueError(f"{name} must be positive semi-definite")
    return V * np.sqrt(np.clip(lam, 0.0, None))[..., None, :]


# ---------------------------------------------------------------------------
# Configuration (Table I)
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class FilterConfig:
    """Parameters of one of the paper's filters (Sec. V, Table I), or of a spec built on one.

    ``p_rand`` is the constant weight given to a reading the classifier rejects
    (eq. 4). ``None`` picks a value on the scale of the chosen range density:
    0.1 for the Gaussian, and for the log-normal its peak value at the
    reference distance, 1 / (d0 sigma_ln sqrt(2 pi)). See :attr:`p_rand_value`.

    ``receiver_height_m`` is the fixed height of the target (the phone or tag)
    used in the 3-D particle-anchor distance; the paper does not list it, 1 m is
    our assumption for a hand-held phone, and the site file should override it.

    ``likelihood_dtype`` is the precision of the per-reading arithmetic of the
    range likelihood (the particle-anchor distances, the classifier lookup and
    the log-densities, arrays of T x N x K values). The particles, the weights
    and each particle's summed log-likelihood stay float64 whatever it is (the
    engine's dB-domain models sum a particle's K terms in it, then convert).
    "float32" halves the memory those arrays take and doubles the SIMD lanes;
    the log-likelihood of a particle then differs from float64's by ~1e-6 of
    its value. The localizer uses it; the paper's experiments keep float64.
    """

    n_particles: int = 100  # Table I: n_p
    n_threshold: float = 20.0  # Table I: n_thr, resample when n_eff < n_thr
    sigma_u_m: float = 0.1  # Table I: position process noise per step
    sigma_v_mps: float = 0.05  # Table I: velocity process noise per step
    likelihood: Literal["gaussian", "lognormal"] = "gaussian"  # Sec. V: PFG / PFL
    use_classifier: bool = False  # Sec. V: PFG-C and PFL-C, eqs. 3-4
    sigma_n_m: float = 3.0  # Table I: Gaussian range noise
    sigma_ln: float = 0.4  # Table I: log-normal shape (std of ln z)
    p_los: float = 0.4  # Table I: LOS acceptance threshold on p(c | z, x)
    p_rand: float | None = None  # Table I (see p_rand_value): weight of rejected readings
    d0_m: float = D0_M  # Table I: reference distance d0
    receiver_height_m: float = 1.0  # not in Table I: assumed phone height, site overrides
    likelihood_dtype: Literal["float64", "float32"] = "float64"  # not in the paper: see below

    def __post_init__(self) -> None:
        if isinstance(self.n_particles, bool) or int(self.n_particles) != self.n_particles:
            raise ValueError(f"n_particles must be an integer, got {self.n_particles!r}")
        if self.n_particles < 1:
            raise ValueError(f"n_particles must be >= 1, got {self.n_particles}")
        object.__setattr__(self, "n_particles", int(self.n_particles))
        if self.likelihood not in ("gaussian", "lognormal"):
            raise ValueError(
                f"likelihood must be 'gaussian' or 'lognormal', got {self.likelihood!r}"
            )
        if self.likelihood_dtype not in ("float64", "float32"):
            raise ValueError(
                f"likelihood_dtype must be 'float64' or 'float32', got {self.likelihood_dtype!r}"
            )
        checks = {
            "n_threshold": (self.n_threshold, 0.0, False),
            "sigma_u_m": (self.sigma_u_m, 0.0, False),
            "sigma_v_mps": (self.sigma_v_mps, 0.0, False),
            "sigma_n_m": (self.sigma_n_m, 0.0, True),
            "sigma_ln": (self.sigma_ln, 0.0, True),
            "d0_m": (self.d0_m, 0.0, True),
        }
        for name, (value, lo, strict) in checks.items():
            if not math.isfinite(value) or value < lo or (strict and value == lo):
                rel = ">" if strict else ">="
                raise ValueError(f"{name} must be finite and {rel} {lo}, got {value!r}")
        if not (0.0 <= self.p_los <= 1.0):
            raise ValueError(f"p_los must be in [0, 1], got {self.p_los!r}")
        if self.p_rand is not None and not (math.isfinite(self.p_rand) and self.p_rand > 0.0):
            raise ValueError(f"p_rand must be finite and > 0 (or None), got {self.p_rand!r}")
        if not math.isfinite(self.receiver_height_m):
            raise ValueError(f"receiver_height_m must be finite, got {self.receiver_height_m!r}")

    @property
    def p_rand_value(self) -> float:
        """The weight of a rejected reading (eq. 4), with the default resolved."""
        if self.p_rand is not None:
            return float(self.p_rand)
        if self.likelihood == "gaussian":
            return 0.1
        # Peak of the log-normal density of z when z = d = d0.
        return 1.0 / (self.d0_m * self.sigma_ln * math.sqrt(2.0 * math.pi))

    @property
    def process_cov(self) -> np.ndarray:
        """Q per prediction step, (4, 4), from :func:`cv_process_cov`."""
        return cv_process_cov(self.sigma_u_m, self.sigma_v_mps)


# The paper's four filters (Sec. V): range likelihood x classifier on/off.
SPECS: dict[str, FilterConfig] = {
    "PFG": FilterConfig(likelihood="gaussian", use_classifier=False),
    "PFG-C": FilterConfig(likelihood="gaussian", use_classifier=True),
    "PFL": FilterConfig(likelihood="lognormal", use_classifier=False),
    "PFL-C": FilterConfig(likelihood="lognormal", use_classifier=True),
}


def make_config(spec: str, **overrides) -> FilterConfig:
    """The Table I configuration of ``spec`` ("PFG", "PFG-C", "PFL", "PFL-C"),
    with ``overrides`` (field names of :class:`FilterConfig`) applied.

    The name is case-insensitive. Raises ValueError for an unknown spec and
    TypeError for an unknown field.
    """
    key = str(spec).strip().upper()
    if key not in SPECS:
        raise ValueError(f"unknown filter spec {spec!r}; the paper's specs: {', '.join(SPECS)}")
    return dataclasses.replace(SPECS[key], **overrides)


# ---------------------------------------------------------------------------
# Initialisation
# ---------------------------------------------------------------------------


def init_uniform(
    T: int,
    N: int,
    bounds_xy: tuple[float, float, float, float],
    rng: np.random.Generator,
    speed_std_mps: float = 0.0,
) -> tuple[np.ndarray, np.ndarray]:
    """Global localisation prior: positions uniform over the floor rectangle.

    bounds_xy = (xmin, xmax, ymin, ymax) in m; velocities ~ N(0, speed_std^2)
    per axis (zero when speed_std_mps = 0). Returns X (T, N, 4) and uniform
    log-weights lw (T, N) = -log N.
    """
    xmin, xmax, ymin, ymax = (float(b) for b in bounds_xy)
    if not (xmin < xmax and ymin < ymax) or not all(
        math.isfinite(b) for b in (xmin, xmax, ymin, ymax)
    ):
        raise ValueError(f"bounds_xy must be finite (xmin < xmax, ymin < ymax), got {bounds_xy}")
    if not (math.isfinite(speed_std_mps) and speed_std_mps >= 0.0):
        raise ValueError(f"speed_std_mps must be finite and >= 0, got {speed_std_mps!r}")
    T, N = _check_sizes(T, N)
    lo = np.array([xmin, ymin])
    hi = np.array([xmax, ymax])
    pos = rng.uniform(lo, hi, size=(T, N, 2))
    vel = speed_std_mps * rng.standard_normal((T, N, 2))
    X = np.stack([pos[..., 0], vel[..., 0], pos[..., 1], vel[..., 1]], axis=-1)
    return X, np.full((T, N), -math.log(N))


def _check_sizes(T: int, N: int) -> tuple[int, int]:
    if int(T) != T or int(N) != N or T < 1 or N < 1:
        raise ValueError(f"T and N must be positive integers, got T={T!r}, N={N!r}")
    return int(T), int(N)


# ---------------------------------------------------------------------------
# Prediction
# ---------------------------------------------------------------------------


def _dt_per_target(dt_s: ArrayLike, T: int) -> np.ndarray:
    dt = np.asarray(dt_s, dtype=float)
    if dt.ndim == 0:
        dt = np.full(T, float(dt))
    if dt.shape != (T,):
        raise ValueError(f"dt_s must be a scalar or have shape ({T},), got {dt.shape}")
    if not np.all(np.isfinite(dt)) or np.any(dt < 0.0):
        raise ValueError("dt_s must be finite and >= 0 (clamp out-of-order timestamps first)")
    return dt


def predict(
    X: np.ndarray, dt_s: ArrayLike, cfg: FilterConfig, rng: np.random.Generator
) -> np.ndarray:
    """Propagate particles through the CV model: x' = F(t_s) x + u, u ~ N(0, Q).

    X: (T, N, 4); dt_s: scalar or (T,) s, >= 0, the time since each target's last
    update (irregular timestamps). Q = cv_process_cov(sigma_u, sigma_v) is the
    per-step noise of Table I, added once per call whatever dt_s is (as in the
    paper). Returns a new (T, N, 4) array; draws T*N*4 standard normals.
    """
    X = _check_particles(X)
    T, N, _ = X.shape
    dt = _dt_per_target(dt_s, T)
    # X F(dt)^T + u written out for the CV F of cv_transition (x += dt vx, y += dt vy). Q is diagonal,
    # so u is one column pick and one multiply per value, bit for bit the batched matmuls' numbers:
    # no BLAS call per step, cheaper for the small matrices of one step (BENCHMARKS.md, bench core)
    cols, scale = _process_columns(cfg.sigma_u_m, cfg.sigma_v_mps)
    out = np.take(rng.standard_normal((T * N, 4)), cols, axis=1)
    out *= scale
    out = out.reshape(T, N, 4)
    out += X[..., :4]
    out[..., 0] += dt[:, None] * X[..., 1]
    out[..., 2] += dt[:, None] * X[..., 3]
    if X.shape[-1] == 5:  # the height column is the engine's to move (floor changes)
        out = np.concatenate([out, X[..., 4:]], axis=-1)
    return out


def _check_particles(X: np.ndarray) -> np.ndarray:
    X = np.asarray(X, dtype=float)
    if X.ndim != 3 or X.shape[-1] not in (4, 5):
        raise ValueError(f"X must have shape (T, N, 4), or (T, N, 5) with the target's height z, got {X.shape}")
    return X


# ---------------------------------------------------------------------------
# Measurement of one epoch: distances, then the range likelihood (Sec. V, eqs. 3-4)
# ---------------------------------------------------------------------------


def particle_distances(
    X: np.ndarray, anchors_xyz: ArrayLike, receiver_height_m: float, dtype: DTypeLike = np.float64
) -> np.ndarray:
    """3-D particle-anchor distances d = sqrt((x-ax)^2 + (y-ay)^2 + (h-az)^2).

    X: (T, N, 4), or (T, N, 5) whose last column is each particle's height h
    (sites with floors); anchors_xyz: (K, 3) or (T, K, 3) in m;
    receiver_height_m: h of 4-column particles; dtype: of the arithmetic and the result
    (float64 or float32, :attr:`FilterConfig.likelihood_dtype`). Returns
    distance_m: (T, N, K).
    """
    X = _check_particles(X)
    z = X[:, :, 4, None] if X.shape[-1] == 5 else receiver_height_m
    return anchor_distances(X[:, :, 0, None], X[:, :, 2, None], z, _anchors(anchors_xyz, X.shape[0])[:, None], dtype)


def _anchors(anchors_xyz: ArrayLike, T: int) -> np.ndarray:
    A = np.asarray(anchors_xyz, dtype=float)
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[-1] != 3 or A.shape[0] not in (1, T):
        raise ValueError(f"anchors_xyz must have shape (K, 3) or ({T}, K, 3), got {A.shape}")
    return A


# Optional motion parts of sir_step: a hook (X_prev, X_pred) -> (X, lw_add (T, N))
# applied after the prediction, and a replacement prediction (X, dt_s, rng) -> X.
MotionHook = Callable[[np.ndarray, np.ndarray], tuple[np.ndarray, np.ndarray]]
PredictFn = Callable[[np.ndarray, ArrayLike, np.random.Generator], np.ndarray]

# A classifier input: None, probabilities broadcastable to (T, N, K), or a
# function of the predicted particles' distances (T, N, K) -> (T, N, K).
LosSpec = Union[None, np.ndarray, Callable[[np.ndarray], np.ndarray]]


def make_range_loglik(
    anchors_xyz: ArrayLike,
    z_m: ArrayLike,
    mask: ArrayLike,
    cfg: FilterConfig,
    p_los_particles: LosSpec = None,
) -> Callable[[np.ndarray], np.ndarray]:
    """The range measurement model of one epoch as a function X (T, N, 4) -> (T, N).

    Distances are computed from the particles it is given (the predicted ones in
    :func:`sir_step`); a callable ``p_los_particles`` is then evaluated on those
    distances, because the classifier's p(c | z, x^[i]) depends on each
    particle's distance to the anchor. It is not called without the classifier.
    """

    def loglik_fn(X: np.ndarray) -> np.ndarray:
        distance_m = particle_distances(X, anchors_xyz, cfg.receiver_height_m, cfg.likelihood_dtype)
        p_los = None
        if cfg.use_classifier:
            p_los = p_los_particles(distance_m) if callable(p_los_particles) else p_los_particles
        return log_likelihood(cfg, distance_m, z_m, mask, p_los)

    return loglik_fn


# ---------------------------------------------------------------------------
# Weights and resampling
# ---------------------------------------------------------------------------


def normalise(lw: ArrayLike) -> np.ndarray:
    """Normalise log-weights per target so that logsumexp(lw[t]) = 0: (T, N).

    The max is subtracted first (inside logsumexp), so the weights never
    underflow. -inf entries (zero weight) are allowed; a row without any finite
    entry, or with NaN/+inf, raises ValueError.
    """
    lw = np.asarray(lw, dtype=float)
    if lw.ndim != 2:
        raise ValueError(f"lw must have shape (T, N), got {lw.shape}")
    if np.isnan(lw).any() or np.isposinf(lw).any():
        raise ValueError("log-weights must not be NaN or +inf")
    m = lw.max(axis=1, keepdims=True)
    if not np.isfinite(m).all():
        raise ValueError("every target needs at least one particle with finite log-weight")
    # logsumexp by hand (scipy's costs more in checks than in arithmetic here)
    out = lw - m
    out -= np.log(np.exp(out).sum(axis=1, keepdims=True))
    return out


def n_eff(lw: ArrayLike) -> np.ndarray:
    """Effective sample size 1 / sum_i w_i^2 of the normalised weights: (T,).

    The paper prints N_eff = 1 / sum_i w_i, which is 1 for normalised weights;
    the square (Kong-Liu ESS) is clearly meant. Always in [1, N]: N for uniform
    weights, 1 when one particle holds all the weight.
    """
    lw = np.asarray(lw, dtype=float)
    return _weigh(np.zeros(lw.shape + (4,)), lw, np.zeros_like(lw))[4]


def systematic_resample(lw: ArrayLike, rng: np.random.Generator) -> np.ndarray:
    """Systematic resampling, one uniform draw per target: idx (T, N), sorted per row.

    lw: (T, N) log-weights (need not be normalised). With cumulative weights
    c_0 = 0 <= c_1 <= ... <= c_N = 1 and points (U + j) / N, j = 0..N-1,
    U ~ U[0, 1), particle i is picked ceil(N c_i - U) - ceil(N c_{i-1} - U)
    times, which is floor(N w_i) or ceil(N w_i), and the counts of a row sum to
    exactly N. This is searchsorted(c, (U + j) / N, side="right") done for all
    rows at once without a sort.
    """
    return _systematic_of(np.exp(normalise(lw)), rng)


def _systematic_of(w: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """:func:`systematic_resample` of normalised weights w (T, N)."""
    T, N = w.shape
    u = rng.random(T)
    idx = np.empty((T, N), np.intp)
    systematic_indices(np.ascontiguousarray(w, float), u, idx)
    return idx


def resample_if_needed(
    X: np.ndarray, lw: np.ndarray, n_threshold: float, rng: np.random.Generator
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Resample the targets whose n_eff < n_threshold (Sec. V, Table I n_thr).

    X: (T, N, 4), lw: (T, N). Resampled targets get uniform weights -log N; the
    others are returned unchanged. Draws one uniform per resampled target.
    Returns (X, lw, resampled (T,) bool).
    """
    X = _check_particles(X)
    lw = np.asarray(lw, dtype=float)
    _, w, _, _, ess, _ = _weigh(X, lw, np.zeros_like(lw))
    return _resample_where(X, lw, w, ess < n_threshold, rng)


def _resample_where(X: np.ndarray, lw: np.ndarray, w: np.ndarray, resampled: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`resample_if_needed` with the normalised weights w and the targets to resample given."""
    if not np.any(resampled):
        return X, lw, resampled
    X = np.array(X, float, order="C")
    lw = lw.copy()
    rows = np.flatnonzero(resampled)
    gather_rows(X, rows, _systematic_of(w[rows], rng))
    lw[resampled] = -math.log(lw.shape[1])
    return X, lw, resampled


def estimate(X: np.ndarray, lw: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of the state and weighted covariance of (x, y).

    X: (T, N, 4), lw: (T, N). Returns mean (T, 4) and cov_xy (T, 2, 2), the
    weighted second central moment sum_i w_i (p_i - mu)(p_i - mu)^T (no
    small-sample correction).
    """
    X = _check_particles(X)
    lw = np.asarray(lw, dtype=float)
    if lw.shape != X.shape[:2]:
        raise ValueError(f"lw must have shape {X.shape[:2]}, got {lw.shape}")
    _, _, mean, cov_xy, _, _ = _weigh(X, lw, np.zeros_like(lw))
    return mean, cov_xy


def _weigh(X: np.ndarray, lw: np.ndarray, ll: np.ndarray):
    """lw + ll weighed (:func:`blepos.core.pf_kernels.weigh`): (lw_post, w, mean, cov_xy, n_eff, skipped),
    raising ValueError for NaN or +inf values and for a target without a finite log-weight."""
    X, lw, ll = (np.ascontiguousarray(a, float) for a in (X, lw, ll))
    if lw.ndim != 2:
        raise ValueError(f"lw must have shape (T, N), got {lw.shape}")
    T, N = lw.shape
    lw_post, w = np.empty((T, N)), np.empty((T, N))
    mean, cov_xy, ess = np.empty((T, X.shape[-1])), np.empty((T, 2, 2)), np.empty(T)
    skipped = np.empty(T, bool)
    status = weigh(lw, ll, X, lw_post, w, mean, cov_xy, ess, skipped)
    if status == WEIGH_BAD_LOGLIK:
        raise ValueError("log-likelihood must not be NaN or +inf")
    if status == WEIGH_BAD_WEIGHTS:
        raise ValueError("log-weights must not be NaN or +inf")
    if status == WEIGH_NO_FINITE:
        raise ValueError("every target needs at least one particle with finite log-weight")
    return lw_post, w, mean, cov_xy, ess, skipped


# ---------------------------------------------------------------------------
# One SIR step
# ---------------------------------------------------------------------------


@dataclass(frozen=True)
class StepInfo:
    """What one filter step reports, per target.

    mean: (T, 4) and cov_xy: (T, 2, 2), estimated after weighting and before
    resampling; n_eff: (T,) after weighting, before resampling; resampled: (T,)
    bool; update_skipped: (T,) bool, True where every particle got zero
    likelihood, so that epoch's readings were ignored and the prior weights kept.
    """

    mean: np.ndarray
    cov_xy: np.ndarray
    n_eff: np.ndarray
    resampled: np.ndarray
    update_skipped: np.ndarray


def correct(
    X: np.ndarray,
    lw: np.ndarray,
    loglik_fn: Callable[[np.ndarray], np.ndarray],
    cfg: FilterConfig,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray, StepInfo]:
    """Measurement update of SIR without prediction (Sec. V).

    1. lw <- normalise(lw + loglik_fn(X)); loglik_fn: (T, N, 4) -> (T, N).
       A target whose particles all get -inf keeps its previous weights
       (update_skipped) instead of losing the whole cloud.
    2. Estimate mean / cov_xy and n_eff from the weighted particles, before
       resampling: resampling only adds Monte-Carlo noise to the estimate.
    3. Resample the targets with n_eff < cfg.n_threshold.
    Returns (X, lw, StepInfo).
    """
    X = _check_particles(X)
    lw = np.asarray(lw, dtype=float)
    ll = np.asarray(loglik_fn(X), dtype=float)
    if ll.shape != lw.shape:
        raise ValueError(f"loglik_fn must return shape {lw.shape}, got {ll.shape}")
    # the weights, the estimate and n_eff in one compiled pass per target, before resampling
    lw_post, w, mean, cov_xy, ess, skipped = _weigh(X, lw, ll)
    X, lw_post, resampled = _resample_where(X, lw_post, w, ess < cfg.n_threshold, rng)
    return X, lw_post, StepInfo(mean, cov_xy, ess, resampled, skipped)


def sir_step(
    X: np.ndarray,
    lw: np.ndarray,
    dt_s: ArrayLike,
    loglik_fn: Callable[[np.ndarray], np.ndarray],
    cfg: FilterConfig,
    rng: np.random.Generator,
    *,
    motion_hook: MotionHook | None = None,
    predict_fn: PredictFn | None = None,
) -> tuple[np.ndarray, np.ndarray, StepInfo]:
    """One SIR step with any measurement model: :func:`predict`, then :func:`correct`.

    loglik_fn maps the *predicted* particles (T, N, 4) to log-likelihoods (T, N).
    Optional, both None by default (the paper's filter):
    predict_fn(X, dt_s, rng) -> X replaces :func:`predict` (another motion
    model); motion_hook(X_prev, X_pred) -> (X, lw_add) runs after the
    prediction and may correct the predicted particles and add log-weights
    (T, N), e.g. :class:`blepos.core.walls.WallConstraint` for moves through walls.
    """
    X_pred = predict(X, dt_s, cfg, rng) if predict_fn is None else predict_fn(X, dt_s, rng)
    if motion_hook is not None:
        X_pred, lw_add = motion_hook(X, X_pred)
        lw = np.asarray(lw, dtype=float) + lw_add
    return correct(X_pred, lw, loglik_fn, cfg, rng)


def step(
    X: np.ndarray,
    lw: np.ndarray,
    dt_s: ArrayLike,
    anchors_xyz: ArrayLike,
    z_m: ArrayLike,
    mask: ArrayLike,
    cfg: FilterConfig,
    rng: np.random.Generator,
    p_los_particles: LosSpec = None,
    *,
    motion_hook: MotionHook | None = None,
) -> tuple[np.ndarray, np.ndarray, StepInfo]:
    """One step of PFG / PFL / PFG-C / PFL-C (Sec. V) for T targets.

    Order: predict with F(dt_s) and Q; distances of the predicted particles to
    the anchors; p(c | z, x^[i]) (a callable ``p_los_particles`` is called on
    those distances (T, N, K) -> (T, N, K); an array must be broadcastable to
    (T, N, K) and refer to the predicted particles); lw += log-likelihood and
    normalise; estimate; resample if n_eff < n_threshold.

    X: (T, N, 4); lw: (T, N); dt_s: scalar or (T,) >= 0; anchors_xyz: (K, 3) or
    (T, K, 3); z_m, mask: (T, K); motion_hook: see :func:`sir_step`.
    Returns (X, lw, StepInfo).
    """
    loglik_fn = make_range_loglik(anchors_xyz, z_m, mask, cfg, p_los_particles)
    return sir_step(X, lw, dt_s, loglik_fn, cfg, rng, motion_hook=motion_hook)
