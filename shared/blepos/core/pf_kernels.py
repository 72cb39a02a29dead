"""Compiled loops of the SIR step's weighting and resampling and of its wall test (numba): one pass per target
over its particles where numpy needs a dozen array operations on small arrays.

numba without fastmath (no reassociation, no fused multiply-add); sums run in particle order.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit

__all__ = ["WEIGH_BAD_LOGLIK", "WEIGH_BAD_WEIGHTS", "WEIGH_NO_FINITE", "crossing_any_moves", "gather_rows",
           "systematic_indices", "weigh"]

_JIT = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}

WEIGH_BAD_LOGLIK = 1  # a log-likelihood is NaN or +inf
WEIGH_BAD_WEIGHTS = 2  # a log-weight is NaN or +inf
WEIGH_NO_FINITE = 3  # a target without any finite log-weight


@njit(**_JIT)
def weigh(lw, ll, X, lw_post, w, mean, cov, ess, skipped):
    """The measurement update's weights and estimate (:func:`blepos.core.pf.correct`), per target t:
    a = lw + ll, or lw where a has no finite entry (skipped_t, the epoch ignored); lw_post =
    (a - max a) - log sum exp(a - max a); w = exp(a - max a) / sum exp(a - max a); mean (T, D) = sum w X;
    cov (T, 2, 2) the weighted second central moment of the columns 0 and 2; ess = 1 / sum w^2 clipped
    to [1, N]. lw, ll (T, N); X (T, N, D); outputs of the same shapes. Returns 0, or WEIGH_BAD_LOGLIK,
    WEIGH_BAD_WEIGHTS, WEIGH_NO_FINITE for the caller to raise."""
    T, N = lw.shape
    D = X.shape[2]
    a = np.empty(N)
    for t in range(T):
        for n in range(N):
            if np.isnan(ll[t, n]) or ll[t, n] == np.inf:
                return WEIGH_BAD_LOGLIK
    for t in range(T):
        m = -np.inf
        for n in range(N):
            v = lw[t, n] + ll[t, n]
            a[n] = v
            m = max(m, v)
        skipped[t] = not np.isfinite(m)
        if skipped[t]:
            m = -np.inf
            for n in range(N):
                a[n] = lw[t, n]
                m = max(m, a[n])
        for n in range(N):
            if np.isnan(a[n]) or a[n] == np.inf:
                return WEIGH_BAD_WEIGHTS
        if not np.isfinite(m):
            return WEIGH_NO_FINITE
        s = 0.0
        for n in range(N):
            a[n] = a[n] - m
            e = np.exp(a[n])
            w[t, n] = e
            s += e
        ls = math.log(s)
        r = 1.0 / s
        for d in range(D):
            mean[t, d] = 0.0
        q = 0.0
        for n in range(N):
            lw_post[t, n] = a[n] - ls
            wn = w[t, n] * r
            w[t, n] = wn
            q += wn * wn
            for d in range(D):
                mean[t, d] += wn * X[t, n, d]
        ess[t] = min(max(1.0 / q, 1.0), N)
        mx, my = mean[t, 0], mean[t, 2]
        cxx = 0.0
        cxy = 0.0
        cyy = 0.0
        for n in range(N):
            dx = X[t, n, 0] - mx
            dy = X[t, n, 2] - my
            wn = w[t, n]
            cxx += wn * dx * dx
            cxy += wn * dx * dy
            cyy += wn * dy * dy
        cov[t, 0, 0], cov[t, 0, 1], cov[t, 1, 0], cov[t, 1, 1] = cxx, cxy, cxy, cyy
    return 0


@njit(**_JIT)
def systematic_indices(w, u, idx):
    """Into idx (T, N): systematic resampling of the normalised weights w (T, N) with one uniform u_t per
    row (:func:`blepos.core.pf.systematic_resample`): c the cumulative weights divided by their total,
    the last set to 1, particle i picked ceil(N c_i - u) - ceil(N c_{i-1} - u) times, rows sorted."""
    T, N = w.shape
    c = np.empty(N)
    for t in range(T):
        s = 0.0
        for n in range(N):
            s += w[t, n]
            c[n] = s
        for n in range(N):
            c[n] = c[n] / s
        c[N - 1] = 1.0
        j = 0
        prev = 0.0
        for n in range(N):
            edge = np.ceil(N * c[n] - u[t])
            for _ in range(int(edge - prev)):
                idx[t, j] = n
                j += 1
            prev = edge


@njit(**_JIT)
def gather_rows(X, rows, idx):
    """In place: X[rows[r]] = X[rows[r], idx[r]] for each r (X (T, N, D), idx (R, N) particle indices)."""
    N, D = X.shape[1], X.shape[2]
    tmp = np.empty((N, D))
    for r in range(rows.shape[0]):
        t = rows[r]
        for n in range(N):
            i = idx[r, n]
            for d in range(D):
                tmp[n, d] = X[t, i, d]
        for n in range(N):
            for d in range(D):
                X[t, n, d] = tmp[n, d]


@njit(inline="always", **_JIT)
def _crosses(px, py, qx, qy, ax, ay, bx, by) -> bool:
    """Whether the move p -> q properly crosses the wall a -> b: p and q on either side of the wall's line,
    and a and b on either side of the move's (a NaN wall never crosses)."""
    ex, ey = bx - ax, by - ay
    c_w = ex * ay - ey * ax
    if not ((ex * py - ey * px - c_w) * (ex * qy - ey * qx - c_w) < 0.0):
        return False
    ux, uy = qx - px, qy - py
    c_m = ux * py - uy * px
    return (ux * ay - uy * ax - c_m) * (ux * by - uy * bx - c_m) < 0.0


@njit(**_JIT)
def crossing_any_moves(p, q, walls, table, origin, cell_m, margin_m, out):
    """Into out (M,) bool: whether each move p -> q (M, 2) properly crosses one of walls (W, 4). A move no
    longer than margin_m that starts inside the index's grid (table (nx, ny, Kmax, 4), NaN-padded, cell
    (i, j) at origin + cell_m (i, j)) is tested against its cell's walls only, the others against all
    walls: :func:`blepos.core.walls.crossing_any` with a :class:`blepos.core.walls.WallIndex` (an empty
    table: every move against all walls)."""
    M = p.shape[0]
    nx, ny, kmax = table.shape[0], table.shape[1], table.shape[2]
    W = walls.shape[0]
    m2 = margin_m * margin_m
    for i in range(M):
        px, py, qx, qy = p[i, 0], p[i, 1], q[i, 0], q[i, 1]
        dx, dy = qx - px, qy - py
        ci, cj, cell = 0, 0, False
        if nx > 0 and dx * dx + dy * dy <= m2:
            fi = math.floor((px - origin[0]) / cell_m)
            fj = math.floor((py - origin[1]) / cell_m)
            if 0.0 <= fi < nx and 0.0 <= fj < ny:
                ci, cj, cell = int(fi), int(fj), True
        hit = False
        if cell:
            for k in range(kmax):
                w = table[ci, cj, k]
                if _crosses(px, py, qx, qy, w[0], w[1], w[2], w[3]):
                    hit = True
                    break
        else:
            for k in range(W):
                if _crosses(px, py, qx, qy, walls[k, 0], walls[k, 1], walls[k, 2], walls[k, 3]):
                    hit = True
                    break
        out[i] = hit
