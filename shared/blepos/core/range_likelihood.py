"""The paper's range measurement model (Ghaffari Jadidi et al., ICRA 2018, Sec. V, eqs. 3-4).

Per reading, the density of the range z (from the path-loss inverse) at a
particle's distance d to the anchor: Gaussian N(z; d, sigma_n^2) for PFG,
log-normal with median d for PFL. PFG-C and PFL-C weigh each reading by the
GP classifier's LOS probability p(c | z, x) and replace the readings it
rejects by the constant p_rand. :func:`log_likelihood` sums these over an
epoch's readings for T targets x N particles x K readings at once;
:func:`blepos.core.pf.make_range_loglik` makes it a function of the particles
for the SIR step.
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np
from numpy.typing import ArrayLike

if TYPE_CHECKING:
    from blepos.core.pf import FilterConfig

__all__ = ["log_likelihood"]

_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)
# Floor on particle-anchor distances for log d in the log-normal likelihood:
# a particle exactly at an anchor (only possible when h == az) would give -inf.
_MIN_DISTANCE_M = 1e-9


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
    over valid readings of (eqs. 3-4, PFG-C and PFL-C)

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
