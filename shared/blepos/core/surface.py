"""The classifier's decision surface: p(LOS | rssi, distance) on a regular grid.

Ghaffari Jadidi et al. (ICRA 2018), Sec. IV-C, store the trained classifier's
output in a kd-tree for fast online queries. Here the surface is sampled on a
regular (RSSI, distance) grid once at training time and looked up by
vectorised bilinear interpolation: O(1) per query with no tree, exact at the
grid nodes, clamped outside the grid.

The localizer needs p(c | z, x^[i]) for every particle i: the raw RSSI z is
fixed per reading and only the particle-anchor distance varies. So the
classifier sends, per reading, the *slice* of the surface at that RSSI (a
vector over the distance grid, :meth:`DecisionSurface.slice_at`) and the
filter interpolates it at each particle's distance (:func:`interp_curves`).
An offline run can slice all its readings' curves at once into a table and
let each epoch pick its rows (:func:`interp_rows`).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass
from typing import Any

import numpy as np

__all__ = ["DecisionSurface", "Grid", "interp_curves", "interp_regular", "interp_rows", "training_domain"]

# Defaults cover BLE: receivers report down to about -105 dBm; indoor links are < 30 m.
DEFAULT_RSSI_RANGE_DBM = (-110.0, -30.0)
DEFAULT_DISTANCE_RANGE_M = (0.0, 30.0)
DEFAULT_RSSI_STEP_DB = 0.5
DEFAULT_DISTANCE_STEP_M = 0.1


@dataclass(frozen=True)
class Grid:
    """Regular 1-D grid: n points from start to stop inclusive."""

    start: float
    stop: float
    n: int

    def __post_init__(self):
        if self.n < 2 or not self.stop > self.start:
            raise ValueError(f"grid needs n >= 2 and stop > start, got {self}")

    @classmethod
    def by_step(cls, start: float, stop: float, step: float) -> "Grid":
        n = int(round((stop - start) / step)) + 1
        return cls(float(start), float(start + (n - 1) * step), n)

    @property
    def step(self) -> float:
        return (self.stop - self.start) / (self.n - 1)

    @property
    def values(self) -> np.ndarray:
        return np.linspace(self.start, self.stop, self.n)

    def fractional_index(self, v) -> tuple[np.ndarray, np.ndarray]:
        """Lower cell index i0 in [0, n-2] and weight t in [0, 1] of v (clamped)."""
        u = (np.asarray(v, dtype=float) - self.start) / self.step
        u = np.clip(u, 0.0, self.n - 1)
        i0 = np.minimum(u.astype(np.intp), self.n - 2)
        return i0, u - i0


def interp_regular(values: np.ndarray, grid: Grid, x) -> np.ndarray:
    """Linear interpolation of values: (..., n) sampled on grid at x (broadcast to values[..., 0])."""
    i0, t = grid.fractional_index(x)
    v0 = np.take_along_axis(values, i0[..., None], axis=-1)[..., 0]
    v1 = np.take_along_axis(values, i0[..., None] + 1, axis=-1)[..., 0]
    return v0 + t * (v1 - v0)


@functools.lru_cache(maxsize=64)
def _below(ftype: type, n: int) -> float:
    """A value of ``ftype`` just below ``n``: n (1 - 1e-12) in float64, the next float32 below n in
    float32 (where n (1 - 1e-12) rounds to n)."""
    if ftype is np.float64:
        return n * (1.0 - 1e-12)
    return float(np.nextafter(ftype(n), ftype(0)))


def interp_curves(curves: np.ndarray, grid: Grid, distance_m: np.ndarray) -> np.ndarray:
    """p(LOS) per particle from per-reading curves.

    curves: (T, K, G) LOS curves on ``grid`` (one per target and reading);
    distance_m: (T, N, K) particle-anchor distances -> (T, N, K), linear in
    distance, clamped at the grid ends. :func:`interp_rows` with curve (t, k)
    as row t K + k of the table.
    """
    T, K, G = curves.shape
    return interp_rows(curves.reshape(T * K, G), grid, _row_index(T, K), distance_m)


@functools.lru_cache(maxsize=64)
def _row_index(T: int, K: int) -> np.ndarray:
    """Row t K + k of (T, K) curves stacked as a (T K, G) table: (T, K), read-only."""
    rows = np.arange(T * K).reshape(T, K)
    rows.setflags(write=False)
    return rows


def interp_rows(table: np.ndarray, grid: Grid, rows: np.ndarray, distance_m: np.ndarray) -> np.ndarray:
    """p(LOS) per particle from rows of a table of LOS curves.

    table: (R, G) LOS curves on ``grid``; rows: (T, K) integer row of the
    curve of target t's reading k; distance_m: (T, N, K) particle-anchor
    distances -> (T, N, K), row rows[t, k] linear in distance at
    distance_m[t, n, k], clamped at the grid ends. The table of a whole
    offline run can be sliced off the surface at once and each epoch only
    picks its rows (no per-epoch slice). Pass the table in the distances'
    dtype: another one is converted on every call.
    """
    _, G = table.shape
    if G != grid.n:
        raise ValueError(f"curves have {G} points but the grid has {grid.n}")
    # hot path of the -C filters (T * N * K values per step): in-place arithmetic, in float32 when
    # the distances are float32 (FilterConfig.likelihood_dtype), else in float64
    ftype = np.float32 if getattr(distance_m, "dtype", None) == np.float32 else np.float64
    u = np.subtract(distance_m, grid.start, dtype=ftype)
    u *= 1.0 / grid.step
    # clamp just below the last node so i0 <= G - 2 without another pass
    np.clip(u, 0.0, _below(ftype, G - 1), out=u)
    # u >= 0: floor is the cell; u - floor(u) in u's own type (u -= i0 would cast u to float64 and
    # back, far slower in float32), the same numbers
    cell = np.floor(u)
    i0 = cell.astype(np.intp)
    u -= cell
    # flat index of the lower node: row offset (broadcast over the particles) plus the cell
    i0 += (np.asarray(rows, dtype=np.intp) * G)[:, None, :]
    flat = table.reshape(-1).astype(ftype, copy=False)
    # take: the same gather as flat[i0] without the indexing machinery's overhead
    v0 = flat.take(i0)
    i0 += 1
    v1 = flat.take(i0)
    v1 -= v0
    v1 *= u
    v1 += v0
    return v1


def training_domain(X: np.ndarray, rssi_step_db: float = DEFAULT_RSSI_STEP_DB,
                    distance_step_m: float = DEFAULT_DISTANCE_STEP_M) -> dict[str, Any]:
    """Decision-surface grid covering the training inputs X (n, 2) [rssi_dbm, distance_m], rounded out to the steps.

    Returns keyword arguments of :meth:`DecisionSurface.from_classifier`.
    Lookups outside are clamped to the edge (the nearest stored point, as the
    paper's kd-tree answers), not extrapolated by the GP.
    """
    lo, hi = X.min(axis=0), X.max(axis=0)
    r0 = math.floor(lo[0] / rssi_step_db) * rssi_step_db
    r1 = math.ceil(hi[0] / rssi_step_db) * rssi_step_db
    d0 = max(0.0, math.floor(lo[1] / distance_step_m) * distance_step_m)
    d1 = math.ceil(hi[1] / distance_step_m) * distance_step_m
    r1 = max(r1, r0 + rssi_step_db)
    d1 = max(d1, d0 + distance_step_m)
    return {"rssi_range_dbm": (r0, r1), "distance_range_m": (d0, d1), "rssi_step_db": rssi_step_db,
            "distance_step_m": distance_step_m}


class DecisionSurface:
    """p(LOS) sampled on an (RSSI, distance) grid.

    P: (n_rssi, n_distance) probabilities in [0, 1]; rssi_grid in dBm,
    distance_grid in m.
    """

    def __init__(self, P: np.ndarray, rssi_grid: Grid, distance_grid: Grid):
        P = np.asarray(P, dtype=float)
        if P.shape != (rssi_grid.n, distance_grid.n):
            raise ValueError(f"P has shape {P.shape}, grids need {(rssi_grid.n, distance_grid.n)}")
        if not np.all((P >= 0.0) & (P <= 1.0)):
            raise ValueError("surface values must be probabilities in [0, 1]")
        self.P = P
        self.rssi_grid = rssi_grid
        self.distance_grid = distance_grid
        self._flat = np.ascontiguousarray(P).reshape(-1)

    @classmethod
    def from_classifier(
        cls,
        clf,
        rssi_range_dbm=DEFAULT_RSSI_RANGE_DBM,
        distance_range_m=DEFAULT_DISTANCE_RANGE_M,
        rssi_step_db: float = DEFAULT_RSSI_STEP_DB,
        distance_step_m: float = DEFAULT_DISTANCE_STEP_M,
    ) -> "DecisionSurface":
        """Evaluate ``clf.predict_proba`` ([rssi_dbm, distance_m] columns) on the grid."""
        rg = Grid.by_step(*rssi_range_dbm, rssi_step_db)
        dg = Grid.by_step(*distance_range_m, distance_step_m)
        R, D = np.meshgrid(rg.values, dg.values, indexing="ij")
        P = clf.predict_proba(np.column_stack([R.ravel(), D.ravel()])).reshape(R.shape)
        return cls(np.clip(P, 0.0, 1.0), rg, dg)

    def lookup(self, rssi_dbm, distance_m) -> np.ndarray:
        """Bilinear p(LOS) at (rssi_dbm, distance_m), broadcast together, clamped outside the grid."""
        r, d = np.broadcast_arrays(np.asarray(rssi_dbm, float), np.asarray(distance_m, float))
        i0, ti = self.rssi_grid.fractional_index(r)
        j0, tj = self.distance_grid.fractional_index(d)
        nd = self.distance_grid.n
        k = i0 * nd + j0
        f = self._flat
        p00, p01, p10, p11 = f[k], f[k + 1], f[k + nd], f[k + nd + 1]
        top = p00 + tj * (p01 - p00)
        bot = p10 + tj * (p11 - p10)
        return top + ti * (bot - top)

    def slice_at(self, rssi_dbm) -> np.ndarray:
        """LOS curve over the distance grid at each RSSI: (K,) -> (K, n_distance)."""
        i0, t = self.rssi_grid.fractional_index(np.atleast_1d(np.asarray(rssi_dbm, float)))
        lo = self.P[i0]
        return lo + t[:, None] * (self.P[i0 + 1] - lo)

    def to_arrays(self) -> dict:
        return {
            "surface_P": self.P,
            "surface_rssi_grid": np.array([self.rssi_grid.start, self.rssi_grid.stop, self.rssi_grid.n]),
            "surface_distance_grid": np.array(
                [self.distance_grid.start, self.distance_grid.stop, self.distance_grid.n]
            ),
        }

    @classmethod
    def from_arrays(cls, arrays: dict) -> "DecisionSurface":
        r, d = arrays["surface_rssi_grid"], arrays["surface_distance_grid"]
        return cls(
            arrays["surface_P"],
            Grid(float(r[0]), float(r[1]), int(r[2])),
            Grid(float(d[0]), float(d[1]), int(d[2])),
        )
