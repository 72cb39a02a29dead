"""Wall-aware particles: a predicted move that crosses a wall is rejected or penalised. Pure numpy.

A person or robot does not walk through walls, so a particle whose predicted
move p -> q crosses one of the site's wall segments describes an impossible
motion. :class:`WallConstraint` is the optional motion hook of
:func:`blepos.core.pf.sir_step`: called with the particles before and after the
prediction, it returns the particles to keep and a log-weight to add, so

- ``mode="reject"``: a crossing move is undone (the particle stays where it
  was, its velocity set to zero: it ran into the wall); weights unchanged;
- ``mode="penalty"``: the move is kept and its log-weight gets
  ``log_penalty`` (``-inf`` removes the particle at the next resampling).

Crossing rule: the proper crossing of :mod:`blepos.core.geometry` (both end points
strictly on opposite sides of the wall's line and the wall's ends strictly on
opposite sides of the move's line); touching a wall or sliding along it is not
a crossing. The test here is written for speed (one pass over (P, W) products,
no sign arrays) and agrees with :func:`blepos.core.geometry.segments_cross` except
within floating-point rounding of an end point.

Walls are segments ``(x1, y1, x2, y2)`` in m, shape (W, 4); particles are the
filter state ``X`` (T, N, 4) = [x, vx, y, vy] of :mod:`blepos.core.pf`.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import ArrayLike

from blepos.core.geometry import walls_crossed
from blepos.core.pf_kernels import crossing_any_moves

__all__ = ["WallConstraint", "WallCountMap", "WallIndex", "apply_walls", "crossing_any", "inside_outline", "walls_connect"]


def _walls(walls: ArrayLike) -> np.ndarray:
    w = np.asarray(walls, dtype=float).reshape(-1, 4)
    if not np.all(np.isfinite(w)):
        raise ValueError("wall coordinates must be finite")
    return w


_NO_INDEX = (np.zeros((0, 0, 1, 4)), np.zeros(2), 1.0, 0.0)  # crossing_any without a WallIndex


@dataclass(frozen=True)
class WallIndex:
    """Walls near each cell of a square grid, so short moves are tested against a few walls only.

    Cell (i, j) lists (padded with NaN walls) every wall whose bounding box,
    grown by ``margin_m``, overlaps the cell: a move of length <= margin_m that
    starts in the cell can only cross those. Build with :meth:`build`.
    """

    origin_xy: np.ndarray  # (2,) m, lower-left corner of cell (0, 0)
    cell_m: float
    margin_m: float
    table: np.ndarray  # (nx, ny, Kmax, 4) walls per cell, NaN padded

    @classmethod
    def build(cls, walls: ArrayLike, cell_m: float = 0.25, margin_m: float = 0.5) -> "WallIndex":
        w = _walls(walls)
        if not (cell_m > 0.0 and margin_m > 0.0):
            raise ValueError(f"cell_m and margin_m must be > 0, got {cell_m!r}, {margin_m!r}")
        lo = np.minimum(w[:, :2], w[:, 2:]) - margin_m  # (W, 2) grown bounding boxes
        hi = np.maximum(w[:, :2], w[:, 2:]) + margin_m
        origin = lo.min(axis=0) if len(w) else np.zeros(2)
        n = np.maximum(np.ceil((hi.max(axis=0) - origin) / cell_m).astype(int), 1) if len(w) else np.ones(2, int)
        cx0 = origin[0] + cell_m * np.arange(n[0])
        cy0 = origin[1] + cell_m * np.arange(n[1])
        # (nx, ny, W): the wall's grown box overlaps the cell [x0, x0 + h] x [y0, y0 + h]
        ox = (cx0[:, None] <= hi[None, :, 0]) & (cx0[:, None] + cell_m >= lo[None, :, 0])
        oy = (cy0[:, None] <= hi[None, :, 1]) & (cy0[:, None] + cell_m >= lo[None, :, 1])
        near = ox[:, None, :] & oy[None, :, :]
        k_max = max(1, int(near.sum(axis=2).max())) if len(w) else 1
        table = np.full((n[0], n[1], k_max, 4), np.nan)
        for i, j in zip(*np.nonzero(near.any(axis=2))):
            ids = np.flatnonzero(near[i, j])
            table[i, j, : ids.size] = w[ids]
        return cls(origin, float(cell_m), float(margin_m), table)


def crossing_any(p: ArrayLike, q: ArrayLike, walls: ArrayLike, index: WallIndex | None = None) -> np.ndarray:
    """Whether each move p -> q properly crosses at least one wall: bool (...).

    p, q: (..., 2) of the same shape, m; walls: (W, 4), m. With ``index`` (a
    :class:`WallIndex` of the same walls) moves no longer than its margin
    that start inside its grid are tested against their cell's walls only,
    with the same result; the others against all walls.
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    if p.shape != q.shape or p.shape[-1:] != (2,):
        raise ValueError(f"p and q must both have shape (..., 2), got {p.shape} and {q.shape}")
    w = _walls(walls)
    shape = p.shape[:-1]
    if w.shape[0] == 0 or p.size == 0:
        return np.zeros(shape, dtype=bool)
    p2 = np.ascontiguousarray(p.reshape(-1, 2))
    q2 = np.ascontiguousarray(q.reshape(-1, 2))
    out = np.empty(p2.shape[0], dtype=bool)
    table, origin, cell, margin = _NO_INDEX if index is None else (index.table, index.origin_xy, index.cell_m,
                                                                     index.margin_m)
    crossing_any_moves(p2, q2, w, table, np.asarray(origin, float), float(cell), float(margin), out)
    return out.reshape(shape)


def apply_walls(
    X_prev: np.ndarray,
    X_new: np.ndarray,
    walls: ArrayLike,
    mode: Literal["reject", "penalty"] = "reject",
    log_penalty: float = -math.inf,
    index: WallIndex | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """Undo or penalise predicted moves that cross a wall.

    X_prev, X_new: (T, N, 4) particles [x, vx, y, vy] before and after the
    prediction (same particle order); walls: (W, 4), m. Returns (X, lw_add):
    X (T, N, 4) a new array, lw_add (T, N) the log-weight to add (0 for a move
    that crosses nothing). ``mode="reject"``: crossing particles get their
    previous position and zero velocity, lw_add = 0; ``mode="penalty"``: X =
    X_new and lw_add = ``log_penalty`` (<= 0) for crossing particles.
    index: optional :class:`WallIndex` of the walls (same result, faster).
    """
    X_prev = np.asarray(X_prev, dtype=float)
    X_new = np.asarray(X_new, dtype=float)
    if X_prev.shape != X_new.shape or X_new.ndim != 3 or X_new.shape[-1] != 4:
        raise ValueError(f"X_prev and X_new must both be (T, N, 4), got {X_prev.shape} and {X_new.shape}")
    if mode not in ("reject", "penalty"):
        raise ValueError(f"mode must be 'reject' or 'penalty', got {mode!r}")
    if not (log_penalty <= 0.0):
        raise ValueError(f"log_penalty must be <= 0 (a log-weight penalty), got {log_penalty!r}")
    cross = crossing_any(X_prev[..., [0, 2]], X_new[..., [0, 2]], walls, index)
    lw_add = np.zeros(X_new.shape[:2])
    X = X_new.copy()
    if mode == "reject":
        X[cross] = X_prev[cross]
        X[..., 1][cross] = 0.0
        X[..., 3][cross] = 0.0
    else:
        lw_add[cross] = log_penalty
    return X, lw_add


@dataclass(frozen=True)
class WallConstraint:
    """The motion hook of :func:`blepos.core.pf.sir_step`: ``hook(X_prev, X_new) -> (X, lw_add)``.

    walls: (W, 4) segments, m; mode and log_penalty: see :func:`apply_walls`;
    cell_m, margin_m: the :class:`WallIndex` built once for these walls (moves
    longer than margin_m are tested against every wall, so any value is exact).
    """

    walls: np.ndarray
    mode: Literal["reject", "penalty"] = "reject"
    log_penalty: float = -math.inf
    cell_m: float = 0.25
    margin_m: float = 0.5

    def __post_init__(self) -> None:
        object.__setattr__(self, "walls", _walls(self.walls))
        if self.mode not in ("reject", "penalty"):
            raise ValueError(f"mode must be 'reject' or 'penalty', got {self.mode!r}")
        if not (self.log_penalty <= 0.0):
            raise ValueError(f"log_penalty must be <= 0, got {self.log_penalty!r}")
        object.__setattr__(self, "_index", WallIndex.build(self.walls, self.cell_m, self.margin_m))

    def __call__(self, X_prev: np.ndarray, X_new: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        return apply_walls(X_prev, X_new, self.walls, self.mode, self.log_penalty, self._index)


def walls_connect(walls: ArrayLike, bounds_xy, step_m: float = 0.25, share: float = 0.8) -> bool:
    """Whether one can walk between the places the walls leave open: on a raster of the bounds (cells of
    ``step_m``), neighbouring cells join when the segment between their centres crosses no wall; the walls
    connect when the largest region holds at least ``share`` of the cells, not counting the regions outside
    the building (those that reach beyond the walls' bounding box, but the largest). A closed-off shaft or
    store room leaves the rest connected; rooms drawn as closed polygons without doors do not connect."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    w = _walls(walls)
    if not len(w):
        return True
    xmin, xmax, ymin, ymax = bounds_xy
    xs = np.arange(xmin + step_m / 2, xmax, step_m)
    ys = np.arange(ymin + step_m / 2, ymax, step_m)
    nx, ny = len(xs), len(ys)
    if nx == 0 or ny == 0:
        return True
    gx, gy = np.meshgrid(xs, ys, indexing="ij")
    P = np.stack([gx, gy], -1)  # (nx, ny, 2)
    idx = np.arange(nx * ny).reshape(nx, ny)
    a, b = [], []
    for p, q, ia, ib in ((P[:-1], P[1:], idx[:-1], idx[1:]), (P[:, :-1], P[:, 1:], idx[:, :-1], idx[:, 1:])):
        open_ = walls_crossed(p.reshape(-1, 2), q.reshape(-1, 2), w) == 0
        a.append(ia.ravel()[open_])
        b.append(ib.ravel()[open_])
    a, b = np.concatenate(a), np.concatenate(b)
    n = nx * ny
    _, label = connected_components(coo_matrix((np.ones(len(a)), (a, b)), shape=(n, n)), directed=False)
    size = np.bincount(label)
    largest = int(np.argmax(size))
    lo = np.minimum(w[:, :2], w[:, 2:]).min(axis=0)
    hi = np.maximum(w[:, :2], w[:, 2:]).max(axis=0)
    flat = P.reshape(-1, 2)
    beyond = np.any((flat < lo) | (flat > hi), axis=1)
    outside = np.unique(label[beyond])
    outside = outside[outside != largest]
    counted = n - int(size[outside].sum())
    return bool(size[largest] >= share * counted)


def inside_outline(xy: ArrayLike, walls: ArrayLike, far_xy: ArrayLike | None = None) -> np.ndarray:
    """Even-odd rule: whether each point is inside the closed outline(s) the walls draw: bool (...).

    xy: (..., 2), m. Counts the walls crossed by the segment from the point to
    ``far_xy`` (default: a point well outside the walls' bounding box, placed
    at an irrational-looking offset so the ray avoids wall corners); an odd
    count is inside. Meaningful only when the walls form closed outlines, as
    the Kolakowski layout does (one closed polygon of the free space).
    """
    w = _walls(walls)
    xy = np.asarray(xy, dtype=float)
    if far_xy is None:
        lo = np.minimum(w[:, :2], w[:, 2:]).min(axis=0)
        hi = np.maximum(w[:, :2], w[:, 2:]).max(axis=0)
        span = float(np.max(hi - lo)) + 1.0
        far_xy = lo - span * np.array([1.0, 0.6180339887])
    far = np.broadcast_to(np.asarray(far_xy, dtype=float), xy.shape)
    return walls_crossed(xy, far, w) % 2 == 1


@dataclass(frozen=True)
class WallCountMap:
    """Walls crossed by the link from each raster cell to each anchor, for per-particle lookups.

    counts: int (nx, ny, K), the :func:`blepos.core.geometry.walls_crossed` count
    from cell centre (origin + (i, j) step) to anchor k. :meth:`lookup` takes
    the nearest cell (clamped at the edges), so a particle within step/2 of a
    wall may get the count of the other side: an error on a strip of width
    step along each wall. Build with :meth:`build`.
    """

    origin_xy: np.ndarray  # (2,) m, centre of cell (0, 0)
    step_m: float
    counts: np.ndarray  # (nx, ny, K) int

    @classmethod
    def build(cls, anchors_xy: ArrayLike, walls: ArrayLike, bounds_xy: tuple[float, float, float, float],
              step_m: float = 0.05) -> "WallCountMap":
        """anchors_xy: (K, 2) (or (K, 3), z ignored), m; bounds_xy: (xmin, xmax, ymin, ymax), m."""
        A = np.asarray(anchors_xy, dtype=float)[:, :2]
        w = _walls(walls)
        xmin, xmax, ymin, ymax = (float(b) for b in bounds_xy)
        if not (step_m > 0.0 and xmin < xmax and ymin < ymax):
            raise ValueError(f"need step_m > 0 and non-empty bounds, got {step_m!r}, {bounds_xy!r}")
        gx = np.arange(xmin, xmax + 0.5 * step_m, step_m)
        gy = np.arange(ymin, ymax + 0.5 * step_m, step_m)
        P = np.stack(np.meshgrid(gx, gy, indexing="ij"), axis=-1)  # (nx, ny, 2)
        counts = np.stack([walls_crossed(P, a, w) for a in A], axis=-1).astype(np.int16)
        return cls(np.array([xmin, ymin]), float(step_m), counts)

    def cells(self, x_m: ArrayLike, y_m: ArrayLike) -> tuple[np.ndarray, np.ndarray]:
        """The raster cell (i, j) nearest each point, clamped to the raster: two int arrays of x_m's shape."""
        nx, ny = self.counts.shape[:2]
        i = np.clip(np.rint((np.asarray(x_m, float) - self.origin_xy[0]) / self.step_m), 0, nx - 1).astype(np.intp)
        j = np.clip(np.rint((np.asarray(y_m, float) - self.origin_xy[1]) / self.step_m), 0, ny - 1).astype(np.intp)
        return i, j

    def lookup(self, x_m: ArrayLike, y_m: ArrayLike) -> np.ndarray:
        """Wall counts at points (x_m, y_m) of the same shape (...): int (..., K)."""
        i, j = self.cells(x_m, y_m)
        return self.counts[i, j]
