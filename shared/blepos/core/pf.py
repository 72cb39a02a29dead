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

There is no Python loop over particles, readings or targets; the offline
drivers loop over time only. Weights live on the log scale throughout.

Four variants (Sec. V): PFG / PFL use a Gaussian / log-normal range
likelihood; the "-C" variants weigh each reading by the GP classifier's LOS
probability and replace readings it rejects by a constant (eqs. 3-4).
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

__all__ = [
    "FilterConfig",
    "FilterRun",
    "LosSpec",
    "MotionHook",
    "ParticleFilter",
    "PredictFn",
    "StepInfo",
    "VARIANTS",
    "correct",
    "cv_process_cov",
    "cv_transition",
    "estimate",
    "init_gaussian",
    "init_uniform",
    "log_likelihood",
    "make_config",
    "make_range_loglik",
    "n_eff",
    "normalise",
    "particle_distances",
    "predict",
    "resample_if_needed",
    "run_filter",
    "run_filter_batch",
    "sir_step",
    "step",
    "systematic_resample",
]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# Floor on particle-anchor distances for log d in the log-normal likelihood:
# a particle exactly at an anchor (only possible when h == az) would give -inf.
_MIN_DISTANCE_M = 1e-9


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


def _cv_transition_batch(dt_s: np.ndarray) -> np.ndarray:
    """F(t_s) of :func:`cv_transition` for each target: dt_s (T,) -> (T, 4, 4)."""
    F = np.repeat(np.eye(4)[None], dt_s.shape[0], axis=0)
    F[:, 0, 1] = dt_s
    F[:, 2, 3] = dt_s
    return F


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
    """Parameters of one particle-filter variant (paper Sec. V, Table I).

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
    and each particle's summed log-likelihood stay float64 whatever it is.
    "float32" halves the memory those arrays take and doubles the SIMD lanes;
    the log-likelihood of a particle then differs from float64's by ~1e-6 of
    its value. The localizer uses it; the paper's experiments keep float64.
    """

    n_particles: int = 100  # Table I: n_p
    n_threshold: float = 20.0  # Table I: n_thr, resample when n_eff < n_thr
    sigma_u_m: float = 0.1  # Table I: position process noise per step
    sigma_v_mps: float = 0.05  # Table I: velocity process noise per step
    likelihood: Literal["gaussian", "lognormal"] = "gaussian"  # Sec. V: PFG / PFL
    use_classifier: bool = False  # Sec. V: the "-C" variants, eqs. 3-4
    sigma_n_m: float = 3.0  # Table I: Gaussian range noise
    sigma_ln: float = 0.4  # Table I: log-normal shape (std of ln z)
    p_los: float = 0.4  # Table I: LOS acceptance threshold on p(c | z, x)
    p_rand: float | None = None  # Table I (see p_rand_value): weight of rejected readings
    d0_m: float = 1.78  # Table I: reference distance d0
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
VARIANTS: dict[str, FilterConfig] = {
    "PFG": FilterConfig(likelihood="gaussian", use_classifier=False),
    "PFG-C": FilterConfig(likelihood="gaussian", use_classifier=True),
    "PFL": FilterConfig(likelihood="lognormal", use_classifier=False),
    "PFL-C": FilterConfig(likelihood="lognormal", use_classifier=True),
}


def make_config(variant: str, **overrides) -> FilterConfig:
    """The Table I configuration of ``variant`` ("PFG", "PFG-C", "PFL", "PFL-C"),
    with ``overrides`` (field names of :class:`FilterConfig`) applied.

    The name is case-insensitive. Raises ValueError for an unknown variant and
    TypeError for an unknown field.
    """
    key = str(variant).strip().upper()
    if key not in VARIANTS:
        raise ValueError(
            f"unknown filter variant {variant!r}; valid variants: {', '.join(VARIANTS)}"
        )
    return dataclasses.replace(VARIANTS[key], **overrides)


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


def init_gaussian(
    mean: ArrayLike,
    cov: ArrayLike,
    T: int,
    N: int,
    rng: np.random.Generator,
) -> tuple[np.ndarray, np.ndarray]:
    """Tracking prior: particles ~ N(mean, cov) around a known state.

    mean: (4,) or (T, 4) in [x, vx, y, vy]; cov: (4, 4) or (T, 4, 4), symmetric
    PSD (singular allowed, e.g. zero velocity variance). Returns X (T, N, 4) and
    uniform log-weights lw (T, N).
    """
    T, N = _check_sizes(T, N)
    mean = np.asarray(mean, dtype=float)
    cov = np.asarray(cov, dtype=float)
    if mean.shape not in ((4,), (T, 4)):
        raise ValueError(f"mean must have shape (4,) or ({T}, 4), got {mean.shape}")
    if cov.shape not in ((4, 4), (T, 4, 4)):
        raise ValueError(f"cov must have shape (4, 4) or ({T}, 4, 4), got {cov.shape}")
    if not np.all(np.isfinite(mean)):
        raise ValueError("mean must be finite")
    S = np.broadcast_to(_sqrt_psd(cov, "cov"), (T, 4, 4))
    mean = np.broadcast_to(mean, (T, 4))
    e = rng.standard_normal((T, N, 4))
    X = mean[:, None, :] + e @ np.swapaxes(S, -1, -2)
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
# Measurement model (Sec. V, eqs. 3-4)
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
    A = _anchors(anchors_xyz, X.shape[0]).astype(dtype, copy=False)
    # hot path (T * N * K values per step): contiguous operands, in-place arithmetic
    d = np.subtract(X[:, :, 0].astype(dtype)[:, :, None], A[:, None, :, 0])
    d *= d
    dy = np.subtract(X[:, :, 2].astype(dtype)[:, :, None], A[:, None, :, 1])
    dy *= dy
    d += dy
    if X.shape[-1] == 5:
        dz = np.subtract(X[:, :, 4].astype(dtype)[:, :, None], A[:, None, :, 2])
        dz *= dz
        d += dz
    else:
        d += (A.dtype.type(receiver_height_m) - A[:, None, :, 2]) ** 2
    return np.sqrt(d, out=d)


def _anchors(anchors_xyz: ArrayLike, T: int) -> np.ndarray:
    A = np.asarray(anchors_xyz, dtype=float)
    if A.ndim == 2:
        A = A[None]
    if A.ndim != 3 or A.shape[-1] != 3 or A.shape[0] not in (1, T):
        raise ValueError(f"anchors_xyz must have shape (K, 3) or ({T}, K, 3), got {A.shape}")
    return A


def _loglik_gaussian(z_m: np.ndarray, distance_m: np.ndarray, sigma_n_m: float) -> np.ndarray:
    """log N(z; d, sigma_n^2), elementwise (Sec. V, PFG)."""
    r = np.subtract(z_m, distance_m)
    r *= r
    r *= -0.5 / sigma_n_m**2
    r -= math.log(sigma_n_m) + _LOG_SQRT_2PI
    return r


def _loglik_lognormal(z_m: np.ndarray, distance_m: np.ndarray, sigma_ln: float) -> np.ndarray:
    """Log-normal range density with median d, elementwise (Sec. V, PFL):

    log p(z | d) = -log(z sigma sqrt(2 pi)) - (ln z - ln d)^2 / (2 sigma^2).
    """
    log_z = np.log(z_m)
    # in place, in the order of -0.5 r r - ln z - ln sigma - ln sqrt(2 pi), r = (ln z - ln d) / sigma
    # (the same numbers as that expression written out, without its four temporaries)
    r = np.log(np.maximum(distance_m, _MIN_DISTANCE_M))
    np.subtract(log_z, r, out=r)
    r /= sigma_ln
    out = np.multiply(r, -0.5)
    out *= r
    out -= log_z
    out -= math.log(sigma_ln)
    out -= _LOG_SQRT_2PI
    return out


def log_likelihood(
    cfg: FilterConfig,
    distance_m: np.ndarray,
    z_m: ArrayLike,
    mask: ArrayLike,
    p_los_particles: ArrayLike | None = None,
) -> np.ndarray:
    """Log-likelihood of each particle given one epoch's readings: (T, N).

    distance_m: (T, N, K) particle-anchor distances (with float32 ones the
    arithmetic is float32, the sum over readings float64); z_m: (T, K) ranges from the
    path-loss inverse; mask: (T, K) bool, True where a reading exists (z_m is
    ignored elsewhere, NaN allowed there); p_los_particles: p(c | z, x^[i]) for
    each particle and reading, broadcastable to (T, N, K) (e.g. (T, 1, K) when
    it does not depend on the particle). Required if cfg.use_classifier,
    ignored otherwise.

    Readings are independent given the state, so the log-likelihood is the sum
    over valid readings of (eqs. 3-4, "-C" variants)

        log w_k = log p(c | z_k, x) + log p(z_k | x)   if p(c | z_k, x) > p_los
                = log p_rand                            otherwise,

    and of log p(z_k | x) alone without the classifier. A target with no valid
    reading gets 0 (its weights are unchanged).
    """
    distance_m = np.asarray(distance_m)
    if distance_m.dtype != np.float32:  # float32 distances keep their precision (likelihood_dtype)
        distance_m = distance_m.astype(float, copy=False)
    dtype = distance_m.dtype
    if distance_m.ndim != 3:
        raise ValueError(f"distance_m must have shape (T, N, K), got {distance_m.shape}")
    T, N, K = distance_m.shape
    z_m = np.asarray(z_m, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if z_m.shape != (T, K) or mask.shape != (T, K):
        raise ValueError(
            f"z_m and mask must have shape ({T}, {K}), got {z_m.shape} and {mask.shape}"
        )
    z_valid = z_m[mask]
    if not np.all(np.isfinite(z_valid)):
        raise ValueError("z_m must be finite where mask is True")
    if cfg.likelihood == "lognormal" and np.any(z_valid <= 0.0):
        raise ValueError("z_m must be > 0 where mask is True for the log-normal likelihood")

    # Masked-out slots get a harmless placeholder so no NaN/inf is computed there.
    z = np.where(mask, z_m, 1.0).astype(dtype, copy=False)[:, None, :]
    if cfg.likelihood == "gaussian":
        ll = _loglik_gaussian(z, distance_m, cfg.sigma_n_m)
    else:
        ll = _loglik_lognormal(z, distance_m, cfg.sigma_ln)

    if cfg.use_classifier:
        if p_los_particles is None:
            raise ValueError(
                "cfg.use_classifier is True: p_los_particles (T, N, K) is required"
            )
        p_c = np.asarray(p_los_particles, dtype=dtype)
        if p_c.shape != (T, N, K):  # only when needed: broadcast_to's overhead is that of two ufunc passes
            p_c = np.broadcast_to(p_c, (T, N, K))
        # eq. 4: accept the reading only if the classifier finds it LOS enough
        # (NaN probabilities compare False, i.e. are treated as rejected).
        rejected = np.greater(p_c, cfg.p_los)
        np.logical_not(rejected, out=rejected)
        # eq. 3: joint weight p(c | z, x) p(z | x) of an accepted reading
        # (log of p_c where accepted, in place; rejected slots get log p_rand).
        with np.errstate(divide="ignore", invalid="ignore"):
            ll += np.log(p_c)  # -inf / NaN only where rejected, overwritten next
        # putmask rather than copyto(where=): the same values, in a third of the time
        np.putmask(ll, rejected, math.log(cfg.p_rand_value))

    if not mask.all():
        # every slot is finite here (placeholder z, rejected slots set), so x 0 gives 0 where no
        # reading is and x 1 leaves the rest exact: cheaper than copyto(where=) broadcast
        ll *= mask[:, None, :]
    return ll.sum(axis=-1, dtype=float)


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
    return _n_eff_of(np.exp(normalise(lw)))


def _n_eff_of(w: np.ndarray) -> np.ndarray:
    # normalised weights: every one is <= 1 and the largest >= 1/N, so the plain sum neither over-
    # nor underflows (no logsumexp needed, whose input checks cost more than the sum)
    value = 1.0 / (w * w).sum(axis=1)
    return np.clip(value, 1.0, w.shape[1])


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
    c = np.cumsum(w, axis=1)
    c /= c[:, -1:]
    c[:, -1] = 1.0  # exact, so that every row's counts telescope to N
    u = rng.random(T)[:, None]
    edges = np.ceil(N * c - u)
    edges = np.concatenate([np.zeros((T, 1)), edges], axis=1)  # ceil(0 - U) = 0
    counts = np.diff(edges, axis=1).astype(np.intp)
    flat = np.repeat(np.tile(np.arange(N), T), counts.ravel())
    return flat.reshape(T, N)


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
    w = np.exp(normalise(lw))
    return _resample_where(X, lw, w, _n_eff_of(w) < n_threshold, rng)


def _resample_where(X: np.ndarray, lw: np.ndarray, w: np.ndarray, resampled: np.ndarray,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """:func:`resample_if_needed` with the normalised weights w and the targets to resample given."""
    if not np.any(resampled):
        return X, lw, resampled
    X = X.copy()
    lw = lw.copy()
    idx = _systematic_of(w[resampled], rng)
    X[resampled] = np.take_along_axis(X[resampled], idx[:, :, None], axis=1)
    lw[resampled] = -math.log(lw.shape[1])
    return X, lw, resampled


def estimate(X: np.ndarray, lw: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """Weighted mean of the state and weighted covariance of (x, y).

    X: (T, N, 4), lw: (T, N). Returns mean (T, 4) and cov_xy (T, 2, 2), the
    weighted second central moment sum_i w_i (p_i - mu)(p_i - mu)^T (no
    small-sample correction).
    """
    return _estimate_of(_check_particles(X), np.exp(normalise(lw)))


def _estimate_of(X: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """:func:`estimate` with the normalised weights w (T, N)."""
    mean = np.einsum("tn,tnd->td", w, X)
    r = X[:, :, [0, 2]] - mean[:, None, [0, 2]]
    cov_xy = np.einsum("tn,tni,tnj->tij", w, r, r)
    return mean, cov_xy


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
    if np.any(np.isnan(ll)) or np.any(np.isposinf(ll)):
        raise ValueError("log-likelihood must not be NaN or +inf")
    lw_post = lw + ll
    skipped = ~np.isfinite(lw_post.max(axis=1))
    lw_post[skipped] = lw[skipped]
    lw_post = normalise(lw_post)
    # the weights exponentiated once, shared by the estimate, n_eff and the resampling
    w = np.exp(lw_post)
    mean, cov_xy = _estimate_of(X, w)
    ess = _n_eff_of(w)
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


# ---------------------------------------------------------------------------
# Stateful wrapper and offline drivers
# ---------------------------------------------------------------------------


class ParticleFilter:
    """A batch of T independent filters that remembers particles and time.

    A thin wrapper around the pure functions: the first :meth:`update`
    initialises the particles (uniform over ``bounds_xy``, or Gaussian around
    ``prior = (mean, cov)``) from the ``rng`` it is given and applies the first
    readings without prediction (the prior describes the state at the first
    timestamp); later updates call :func:`step` with dt = t_s - last t_s per
    target. A non-positive dt (repeated or out-of-order timestamp) is clamped to
    0: the particles do not move but still receive the per-step noise Q, and
    the stored last time stays the latest one seen.
    """

    def __init__(
        self,
        cfg: FilterConfig,
        n_targets: int = 1,
        *,
        bounds_xy: tuple[float, float, float, float] | None = None,
        prior: tuple[ArrayLike, ArrayLike] | None = None,
        speed_std_mps: float = 0.0,
    ) -> None:
        if (bounds_xy is None) == (prior is None):
            raise ValueError("give exactly one of bounds_xy (global) or prior=(mean, cov)")
        self.cfg = cfg
        self.n_targets, _ = _check_sizes(n_targets, cfg.n_particles)
        self.bounds_xy = bounds_xy
        self.prior = prior
        self.speed_std_mps = speed_std_mps
        self.X: np.ndarray | None = None  # (T, N, 4)
        self.lw: np.ndarray | None = None  # (T, N)
        self.t_s: np.ndarray | None = None  # (T,) latest timestamp seen
        self.last_info: StepInfo | None = None

    @property
    def initialised(self) -> bool:
        return self.X is not None

    def _init(self, rng: np.random.Generator) -> None:
        T, N = self.n_targets, self.cfg.n_particles
        if self.bounds_xy is not None:
            self.X, self.lw = init_uniform(T, N, self.bounds_xy, rng, self.speed_std_mps)
        else:
            mean, cov = self.prior
            self.X, self.lw = init_gaussian(mean, cov, T, N, rng)

    def update(
        self,
        t_s: ArrayLike,
        anchors_xyz: ArrayLike,
        z_m: ArrayLike,
        mask: ArrayLike,
        rng: np.random.Generator,
        los_fn: LosSpec = None,
    ) -> StepInfo:
        """Process one epoch of readings.

        t_s: scalar or (T,) s; anchors_xyz: (K, 3) or (T, K, 3); z_m, mask:
        (T, K) (or (K,) when T = 1); los_fn: see :func:`step`. Returns StepInfo.
        """
        T = self.n_targets
        t = np.asarray(t_s, dtype=float)
        t = np.full(T, float(t)) if t.ndim == 0 else t
        if t.shape != (T,) or not np.all(np.isfinite(t)):
            raise ValueError(f"t_s must be finite, a scalar or shape ({T},), got {t.shape}")
        z_m = np.asarray(z_m, dtype=float)
        mask = np.asarray(mask, dtype=bool)
        if T == 1 and z_m.ndim == 1:
            z_m, mask = z_m[None], mask[None]
        if not self.initialised:
            self._init(rng)
            loglik_fn = make_range_loglik(anchors_xyz, z_m, mask, self.cfg, los_fn)
            self.X, self.lw, info = correct(self.X, self.lw, loglik_fn, self.cfg, rng)
            self.t_s = t
        else:
            dt = np.maximum(t - self.t_s, 0.0)
            self.X, self.lw, info = step(
                self.X, self.lw, dt, anchors_xyz, z_m, mask, self.cfg, rng, los_fn
            )
            self.t_s = np.maximum(self.t_s, t)
        self.last_info = info
        return info

    def estimate(self) -> tuple[np.ndarray, np.ndarray]:
        """Current weighted mean (T, 4) and cov_xy (T, 2, 2); see :func:`estimate`.

        After a resampling step this is the estimate of the resampled cloud,
        which differs (by Monte-Carlo noise) from StepInfo.mean of that step.
        """
        if not self.initialised:
            raise RuntimeError("ParticleFilter.estimate() called before the first update")
        return estimate(self.X, self.lw)


@dataclass(frozen=True)
class FilterRun:
    """Result of an offline run: per-epoch estimates (see :class:`StepInfo`).

    run_filter: mean (M, 4), cov_xy (M, 2, 2), n_eff (M,), resampled_count int.
    run_filter_batch: mean (T, M, 4), cov_xy (T, M, 2, 2), n_eff (T, M),
    resampled_count (T,).
    """

    mean: np.ndarray
    cov_xy: np.ndarray
    n_eff: np.ndarray
    resampled_count: np.ndarray | int


def run_filter_batch(
    cfg: FilterConfig,
    t_s: ArrayLike,
    anchors_xyz: ArrayLike,
    z_m: ArrayLike,
    mask: ArrayLike,
    rng: np.random.Generator,
    *,
    bounds_xy: tuple[float, float, float, float] | None = None,
    prior: tuple[ArrayLike, ArrayLike] | None = None,
    los_fn_factory: Callable[[int], LosSpec] | None = None,
    speed_std_mps: float = 0.0,
) -> FilterRun:
    """Filter T independent trajectories of M epochs at once (loop over time only).

    t_s: (M,) shared or (T, M); anchors_xyz: (K, 3) or (T, K, 3); z_m, mask:
    (T, M, K); prior = (mean (4,) or (T, 4), cov (4, 4)) or bounds_xy, exactly
    one; los_fn_factory(m) returns epoch m's ``los_fn`` (see :func:`step`),
    e.g. binding that epoch's RSSI. Gives the same numbers as driving a
    :class:`ParticleFilter` epoch by epoch with the same rng.
    """
    z_m = np.asarray(z_m, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if z_m.ndim != 3 or mask.shape != z_m.shape:
        raise ValueError(
            f"z_m and mask must have the same shape (T, M, K), got {z_m.shape}, {mask.shape}"
        )
    T, M, _ = z_m.shape
    t = np.asarray(t_s, dtype=float)
    t = np.broadcast_to(t, (T, M)) if t.shape == (M,) else t
    if t.shape != (T, M):
        raise ValueError(f"t_s must have shape ({M},) or ({T}, {M}), got {t.shape}")
    pf = ParticleFilter(
        cfg, T, bounds_xy=bounds_xy, prior=prior, speed_std_mps=speed_std_mps
    )
    mean = np.empty((T, M, 4))
    cov_xy = np.empty((T, M, 2, 2))
    ess = np.empty((T, M))
    resampled_count = np.zeros(T, dtype=int)
    for m in range(M):
        los_fn = los_fn_factory(m) if los_fn_factory is not None else None
        info = pf.update(t[:, m], anchors_xyz, z_m[:, m], mask[:, m], rng, los_fn)
        mean[:, m] = info.mean
        cov_xy[:, m] = info.cov_xy
        ess[:, m] = info.n_eff
        resampled_count += info.resampled
    return FilterRun(mean, cov_xy, ess, resampled_count)


def run_filter(
    cfg: FilterConfig,
    t_s: ArrayLike,
    anchors_xyz: ArrayLike,
    z_m: ArrayLike,
    mask: ArrayLike,
    rng: np.random.Generator,
    *,
    bounds_xy: tuple[float, float, float, float] | None = None,
    prior: tuple[ArrayLike, ArrayLike] | None = None,
    los_fn_factory: Callable[[int], LosSpec] | None = None,
    speed_std_mps: float = 0.0,
) -> FilterRun:
    """Filter one trajectory offline: t_s (M,), anchors_xyz (K, 3), z_m and mask (M, K).

    Exactly one of bounds_xy (global localisation) or prior = (mean (4,),
    cov (4, 4)). los_fn_factory(m) returns the los_fn for epoch m, called on the
    predicted particles' distances (1, N, K) -> (1, N, K). Returns FilterRun with
    mean (M, 4), cov_xy (M, 2, 2), n_eff (M,) and the number of resampling steps.
    """
    z_m = np.asarray(z_m, dtype=float)
    mask = np.asarray(mask, dtype=bool)
    if z_m.ndim != 2:
        raise ValueError(f"z_m must have shape (M, K), got {z_m.shape}")
    if prior is not None:
        mean0, cov0 = prior
        prior = (np.asarray(mean0, dtype=float).reshape(4), cov0)
    run = run_filter_batch(
        cfg,
        np.asarray(t_s, dtype=float),
        anchors_xyz,
        z_m[None],
        mask[None],
        rng,
        bounds_xy=bounds_xy,
        prior=prior,
        los_fn_factory=los_fn_factory,
        speed_std_mps=speed_std_mps,
    )
    return FilterRun(run.mean[0], run.cov_xy[0], run.n_eff[0], int(run.resampled_count[0]))
