"""What people run today, on the same epochs as the filters: the yardsticks `blepos eval` prints.

- :func:`multilaterate`: weighted least-squares multilateration per epoch,
  as ESPresense-companion does it (weights 1 / range);
- :func:`nadaraya_watson`: the anchors' positions weighted by 1 / range^2
  (the ESPresense companion's default locator);
- :func:`nearest_anchor`: the position of the strongest anchor.

Each takes one target's epochs as matrices (M, K) with NaN where an anchor
was not heard and returns positions (M, 2), m, or (M, 3) in 3-D (sites with
floors: ``z_range_m`` / ``dims=3``).
"""

from __future__ import annotations

import numpy as np
from scipy.optimize import least_squares

__all__ = ["BASELINES", "multilaterate", "nadaraya_watson", "nearest_anchor"]

BASELINES = ("multilateration", "nadaraya-watson", "nearest-anchor")


def multilaterate(z_m: np.ndarray, anchors_xyz: np.ndarray, height_m: float,
                  bounds_xy: tuple[float, float, float, float], x0_xy=None, max_nfev: int = 100,
                  z_range_m: tuple[float, float] | None = None) -> np.ndarray:
    """Weighted least-squares multilateration per epoch.

    z_m: (M, K) ranges from the path-loss inverse (NaN = no reading). Epoch m
    minimises sum_k ((|x - a_k| - z_k) / z_k)^2 over x = (x, y) at the tag
    height, inside the floor bounds (scipy least_squares, trust region
    reflective), started from the previous fix (the first from x0_xy, default
    the anchors' centroid). With ``z_range_m`` (lo, hi) the height is solved
    for too, within it, and the fixes are (x, y, z). An epoch with fewer than
    3 readings keeps the previous fix. Returns (M, 2) or (M, 3), m.
    """
    A = np.asarray(anchors_xyz, float)
    dims = 2 if z_range_m is None else 3
    lo = np.array([bounds_xy[0], bounds_xy[2]] + ([] if z_range_m is None else [z_range_m[0]]))
    hi = np.array([bounds_xy[1], bounds_xy[3]] + ([] if z_range_m is None else [z_range_m[1]]))
    dz2 = (A[:, 2] - height_m) ** 2 if dims == 2 else np.zeros(len(A))
    start = A[:, :dims].mean(0) if x0_xy is None else np.asarray(x0_xy, float)
    x = np.clip(start, lo, hi)
    out = np.empty((z_m.shape[0], dims))
    for m, z in enumerate(np.asarray(z_m, float)):
        ok = np.isfinite(z) & (z > 0)
        if ok.sum() >= 3:
            a, zz, h2 = A[ok, :dims], z[ok], dz2[ok]

            def res(p, a=a, zz=zz, h2=h2):
                return (np.sqrt(((p - a) ** 2).sum(1) + h2) - zz) / zz

            x = least_squares(res, np.clip(x, lo + 1e-9, hi - 1e-9), bounds=(lo, hi), method="trf",
                              max_nfev=max_nfev).x
        out[m] = x
    return out


def nadaraya_watson(z_m: np.ndarray, anchors_xyz: np.ndarray, dims: int = 2) -> np.ndarray:
    """The anchors' positions weighted by 1 / z^2 per epoch: (M, K) -> (M, dims), m (a silent epoch keeps the
    previous estimate; before the first reading, the anchors' centroid)."""
    A = np.asarray(anchors_xyz, float)[:, :dims]
    out = np.empty((z_m.shape[0], dims))
    last = A.mean(0)
    for m, z in enumerate(np.asarray(z_m, float)):
        ok = np.isfinite(z) & (z > 0)
        if ok.any():
            w = 1.0 / np.maximum(z[ok], 0.1) ** 2
            last = (w[:, None] * A[ok]).sum(0) / w.sum()
        out[m] = last
    return out


def nearest_anchor(rssi_dbm: np.ndarray, anchors_xyz: np.ndarray, dims: int = 2) -> np.ndarray:
    """Position of the anchor with the strongest RSSI per epoch: (M, K) -> (M, dims), m (a silent epoch keeps
    the previous one; before the first reading, the anchors' centroid)."""
    A = np.asarray(anchors_xyz, float)[:, :dims]
    out = np.empty((rssi_dbm.shape[0], dims))
    last = A.mean(0)
    for m, r in enumerate(rssi_dbm):
        if np.any(np.isfinite(r)):
            last = A[int(np.nanargmax(r))]
        out[m] = last
    return out
