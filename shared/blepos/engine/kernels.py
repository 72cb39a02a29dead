"""Compiled loops of the dB-domain filter step (numba): the log-distance residuals, the epoch offset with the
outlier density, self-calibration's profile and the white-noise-acceleration move.

Each kernel computes what a chain of numpy array operations would, in one pass over the particles, with
the same float operations in the same order (numba without fastmath: no reassociation, no fused
multiply-add), so a float64 move is bit for bit the numpy expression's. The float32 log and exp are this
module's own (:func:`log32`, :func:`exp32`): plain arithmetic and bit operations that the compiler turns
into SIMD loops, within 2.5 ulp of the exact value (numpy's float32 ones: the same), where libm's scalar calls would not vectorise; float64
uses ``np.log`` and ``np.exp``. Sums over readings run in reading order in the arithmetic's dtype.

Arrays are readings by particles, (T, K, N), and every inner loop runs over the N contiguous particles.
"""

from __future__ import annotations

import math

import numpy as np
from numba import njit
from numba.core import types
from numba.extending import overload

__all__ = ["PHI_A", "PHI_B", "db_loglik", "exp32", "log32", "log_distance_residuals", "profile_loglik", "silence_loglik",
           "wna_move"]

_JIT = {"cache": True, "fastmath": False, "error_model": "numpy", "nogil": True}

_LN2 = math.log(2.0)
_LN2_HI = 0.693145751953125  # ln 2 to 15 bits: n * _LN2_HI is exact in float32 for |n| < 2^8
_LN2_LO = _LN2 - _LN2_HI
_SQRT_HALF_BITS = 0x3F3504F3  # float32 bits of sqrt(1/2)
_EXP_MIN = -87.0  # below this exp32 flushes to 0 (the float32 normal range ends at exp(-87.34))
PHI_A, PHI_B = 1.5976, 0.07056  # Phi(u) ~ 1 / (1 + exp(-(PHI_A u + PHI_B u^3))), within 1.42e-4 for every u
# (Bowling, Khasawneh, Kaewkuekool and Cho, J. Industrial Engineering and Management 2(1), 2009)
_SILENT_U_MAX = 8.0  # |u| is clamped here (Phi is 0 or 1 to 6e-16 beyond it), which keeps exp in range


@njit(inline="always", **_JIT)
def log32(x):
    """ln x of a positive normal float32, within 2.5 ulp (numpy's own float32 log: the same): x = m 2^k with m in [sqrt(1/2), sqrt(2)), and
    ln m = 2 atanh(s), s = (m - 1) / (m + 1), |s| <= 0.172, by its series to s^9 (the next term is below
    2e-9 of the value)."""
    xi = np.float32(x).view(np.int32)
    k = (xi - np.int32(_SQRT_HALF_BITS)) >> np.int32(23)
    m = np.int32(xi - (k << np.int32(23))).view(np.float32)
    s = (m - np.float32(1.0)) / (m + np.float32(1.0))
    s2 = s * s
    p = np.float32(1.0 / 9.0)
    p = p * s2 + np.float32(1.0 / 7.0)
    p = p * s2 + np.float32(1.0 / 5.0)
    p = p * s2 + np.float32(1.0 / 3.0)
    p = p * s2 + np.float32(1.0)
    kf = np.float32(k)
    return kf * np.float32(_LN2_HI) + (kf * np.float32(_LN2_LO) + np.float32(2.0) * s * p)


@njit(inline="always", **_JIT)
def exp32(x):
    """e^x of a float32 x <= 88, within 2 ulp; 0 below -87 (where e^x leaves float32's normal range):
    x = n ln 2 + r, |r| <= ln 2 / 2, e^r by its Taylor series to r^7 (the next term is below 6e-9), times
    2^n built from its exponent bits."""
    xc = max(np.float32(x), np.float32(_EXP_MIN))
    n = np.floor(xc * np.float32(1.0 / _LN2) + np.float32(0.5))
    r = (xc - n * np.float32(_LN2_HI)) - n * np.float32(_LN2_LO)
    p = np.float32(1.0 / 5040.0)
    p = p * r + np.float32(1.0 / 720.0)
    p = p * r + np.float32(1.0 / 120.0)
    p = p * r + np.float32(1.0 / 24.0)
    p = p * r + np.float32(1.0 / 6.0)
    p = p * r + np.float32(0.5)
    p = p * r + np.float32(1.0)
    p = p * r + np.float32(1.0)
    scale = np.int32((np.int32(n) + np.int32(127)) << np.int32(23)).view(np.float32)
    return p * scale if x >= np.float32(_EXP_MIN) else np.float32(0.0)


def _log(x):  # the dtype's log: log32 in float32, np.log in float64
    raise NotImplementedError


def _exp(x):
    raise NotImplementedError


@overload(_log, jit_options=_JIT)
def _log_impl(x):
    if x == types.float32:
        return lambda x: log32(x)
    return lambda x: np.log(x)


@overload(_exp, jit_options=_JIT)
def _exp_impl(x):
    if x == types.float32:
        return lambda x: exp32(x)
    return lambda x: np.exp(x)


@njit(**_JIT)
def log_distance_residuals(X, ax, ay, az, hz2, y0, slope, d2_min, clamp, use_z, e, L, half_log10e, log10_d0):
    """Into e (T, K, N): y0 + slope ln d^2 of each particle of X (T, N, D, float64) and reading k, in e's
    dtype; d^2 = (x - ax)^2 + (y - ay)^2 + (z - az)^2 with use_z (X's fifth column), else + hz2, raised to
    d2_min with clamp. With L of shape (T, K, N) also L = ln d^2 half_log10e - log10_d0 (L of size 0: not).
    Per-reading constants (T, K) in e's dtype; the operations and their order are those of
    :meth:`blepos.engine.measurement.BoundMean.residuals`."""
    T, K, N = e.shape
    ft = e.dtype
    with_L = L.size > 0
    px = np.empty(N, ft)
    py = np.empty(N, ft)
    pz = np.empty(N, ft)
    d2 = np.empty(N, ft)
    for t in range(T):
        for n in range(N):
            px[n] = X[t, n, 0]
            py[n] = X[t, n, 2]
        if use_z:
            for n in range(N):
                pz[n] = X[t, n, 4]
        for k in range(K):
            a_x, a_y, a_z, h2 = ax[t, k], ay[t, k], az[t, k], hz2[t, k]
            b, s = y0[t, k], slope[t, k]
            for n in range(N):
                dx = px[n] - a_x
                dy = py[n] - a_y
                d2[n] = dx * dx + dy * dy
            if use_z:
                for n in range(N):
                    dz = pz[n] - a_z
                    d2[n] = d2[n] + dz * dz
            else:
                for n in range(N):
                    d2[n] = d2[n] + h2
            if clamp:
                for n in range(N):
                    d2[n] = max(d2[n], d2_min)
            if with_L:
                for n in range(N):
                    lg = _log(d2[n])
                    L[t, k, n] = lg * half_log10e - log10_d0
                    e[t, k, n] = lg * s + b
            else:
                for n in range(N):
                    e[t, k, n] = _log(d2[n]) * s + b


@njit(**_JIT)
def db_loglik(e, v, prec, g, p, q, outliers, ll):
    """Into ll (T, N) float64: the summed log-density of the dB residuals e (T, K, N) after an epoch offset.

    c = sum_k v_k e_k per particle (v (T, K) in e's dtype; zeros: no offset), u_k = (e_k - c) g_k and per
    reading log(p_k exp(-u_k^2) + q_k) with outliers, else -u_k^2 (the caller adds the Gaussian's
    constant), summed in e's dtype; plus -prec c^2 / 2 in float64 (prec (T,); 0: none). A masked-out
    reading has v = g = p = 0 and q = 1, so it adds nothing. The constants come from
    :func:`blepos.engine.measurement.db_constants` and :func:`blepos.engine.measurement.common_offset`."""
    T, K, N = e.shape
    ft = e.dtype
    c = np.empty(N, ft)
    acc = np.empty(N, ft)
    buf = np.empty(N, ft)
    for t in range(T):
        c[:] = 0.0
        for k in range(K):
            vk = v[t, k]
            for n in range(N):
                c[n] += vk * e[t, k, n]
        acc[:] = 0.0
        for k in range(K):
            gk, pk, qk = g[t, k], p[t, k], q[t, k]
            if outliers:
                for n in range(N):
                    u = (e[t, k, n] - c[n]) * gk
                    buf[n] = _exp(-(u * u)) * pk + qk
                for n in range(N):
                    acc[n] += _log(buf[n])
            else:
                for n in range(N):
                    u = (e[t, k, n] - c[n]) * gk
                    acc[n] -= u * u
        pt = prec[t]
        for n in range(N):
            cn = np.float64(c[n])
            ll[t, n] = np.float64(acc[n]) + (-0.5 * pt) * cn * cn


@njit(**_JIT)
def silence_loglik(e, c, inv_s, hear, ll):
    """Into ll (T, N) float64, added: the silent anchors' sum of log(1 - hear_j Phi(u)), u = (c - e_j) inv_s_j,
    in e's dtype: e (T, J, N) the floor less each anchor's mean at each particle, c (T, N) the epoch
    offset, inv_s and hear (T, J) (hear 0: no anchor). Phi is the logistic approximation of PHI_A and
    PHI_B: with E = exp(-(PHI_A u + PHI_B u^3)), 1 - hear Phi = 1 - hear / (1 + E), one exp and one log a
    value (:func:`blepos.engine.measurement._silence_loglik`)."""
    T, J, N = e.shape
    ft = e.dtype
    acc = np.empty(N, ft)
    a, b = ft.type(PHI_A), ft.type(PHI_B)
    lo, hi, one = ft.type(-_SILENT_U_MAX), ft.type(_SILENT_U_MAX), ft.type(1.0)
    for t in range(T):
        acc[:] = 0.0
        for j in range(J):
            h = hear[t, j]
            if h == 0.0:
                continue
            s = inv_s[t, j]
            for n in range(N):
                u = min(max((c[t, n] - e[t, j, n]) * s, lo), hi)
                E = _exp(-(u * (a + b * (u * u))))
                acc[n] += _log(one - h / (one + E))
        for n in range(N):
            ll[t, n] += np.float64(acc[n])


@njit(**_JIT)
def profile_loglik(base, Lp, pred, c, dg10, h, a, b, outliers, out):
    """Into out (T, G, M): self-calibration's profile sum over the readings of the log-density of
    u = (dg10_g Lp + base - pred_g - c_g) h, log(a exp(-u^2) + b) with outliers, else -u^2, in the dtype of
    the arguments: base, Lp (T, K, M); pred (T, G, K); c (T, G, M); dg10 (G,); h, a, b (T, K). The
    operations and their order are those of :meth:`blepos.engine.selfcal.SelfCalibration.update`."""
    T, K, M = base.shape
    G = pred.shape[1]
    acc = np.empty(M, base.dtype)
    buf = np.empty(M, base.dtype)
    for t in range(T):
        for j in range(G):
            acc[:] = 0.0
            d = dg10[j]
            for k in range(K):
                pk, hk, ak, bk = pred[t, j, k], h[t, k], a[t, k], b[t, k]
                if outliers:
                    for m in range(M):
                        u = d * Lp[t, k, m] + base[t, k, m]
                        u = ((u - pk) - c[t, j, m]) * hk
                        buf[m] = _exp(-(u * u)) * ak + bk
                    for m in range(M):
                        acc[m] += _log(buf[m])
                else:
                    for m in range(M):
                        u = d * Lp[t, k, m] + base[t, k, m]
                        u = ((u - pk) - c[t, j, m]) * hk
                        acc[m] -= u * u
            for m in range(M):
                out[t, j, m] = acc[m]


@njit(**_JIT)
def wna_move(X, dt, l11, l21, l22, e, bounds, out):
    """Into out (T, N, D): X (T, N, D) moved by white-noise acceleration with the standard normals e
    (T, N, 4) and per-target dt, l11, l21, l22 (T,): x += dt vx + l11 e0, vx += l21 e0 + l22 e1, the same
    for y with e2, e3; other columns copied. Then a position outside bounds (xmin, xmax, ymin, ymax) is
    mirrored at the bound it crossed and its velocity across it set to 0. Returns how many x and y are
    still outside (for the caller to redraw), the numbers of
    :meth:`blepos.engine.motion.WhiteNoiseAcceleration.plane_predict`'s numpy form, bit for bit."""
    T, N, D = X.shape
    xmin, xmax, ymin, ymax = bounds[0], bounds[1], bounds[2], bounds[3]
    far_x = 0
    far_y = 0
    for t in range(T):
        d, a, b, c = dt[t], l11[t], l21[t], l22[t]
        for n in range(N):
            x, vx, y, vy = X[t, n, 0], X[t, n, 1], X[t, n, 2], X[t, n, 3]
            e0, e1, e2, e3 = e[t, n, 0], e[t, n, 1], e[t, n, 2], e[t, n, 3]
            x = x + (d * vx + a * e0)
            vx = vx + (b * e0 + c * e1)
            y = y + (d * vy + a * e2)
            vy = vy + (b * e2 + c * e3)
            if x < xmin:
                x, vx = 2.0 * xmin - x, 0.0
            elif x > xmax:
                x, vx = 2.0 * xmax - x, 0.0
            if y < ymin:
                y, vy = 2.0 * ymin - y, 0.0
            elif y > ymax:
                y, vy = 2.0 * ymax - y, 0.0
            far_x += (x < xmin) or (x > xmax)
            far_y += (y < ymin) or (y > ymax)
            out[t, n, 0], out[t, n, 1], out[t, n, 2], out[t, n, 3] = x, vx, y, vy
            for j in range(4, D):
                out[t, n, j] = X[t, n, j]
    return far_x, far_y


@njit(**_JIT)
def selfcal_information(e0, Lq, w_post, dg, s2, pred, tau2, var0, m, huber_k, jb, col, inv, tau_stats, slots,
                        outer, wsum, vsum):
    """Self-calibration's conjugate update of one batch (float64), as
    :meth:`blepos.engine.selfcal.SelfCalibration.update` describes it: per epoch t the weighted moments of
    e0 and Lq (T, M, K) over the posterior subset (weights w_post (T, M)), the pseudo-observations y and
    their variances D (floored at 1e-6) under each grid value dg (G,), the Huber-weighted precisions, the
    epoch's common residual under the grid value jb_t added to tau_stats[slots_t] (sum c^2, 1 / sum prec, 1),
    and the information vectors w and v (Q columns: offset, 1 + anchor; col (T, K) each reading's column):
    outer[inv_t] += ws ws', ws = w / sqrt(1 / tau2 + sum prec); wsum[inv_t] += w; vsum[inv_t] += v.
    s2, m (T, K): the mean's variance and the mask (0/1); pred (T, G, K); var0 (T, G)."""
    T, M, K = e0.shape
    G = dg.shape[0]
    Q = outer.shape[-1]
    me = np.empty(K)
    mL = np.empty(K)
    ve = np.empty(K)
    vL = np.empty(K)
    cv = np.empty(K)
    y = np.empty((G, K))
    prec = np.empty((G, K))
    w = np.empty(Q)
    v = np.empty(Q)
    for t in range(T):
        for k in range(K):
            a = 0.0
            b = 0.0
            for i in range(M):
                a += w_post[t, i] * e0[t, i, k]
                b += w_post[t, i] * Lq[t, i, k]
            me[k], mL[k] = a, b
        for k in range(K):
            a = 0.0
            b = 0.0
            c = 0.0
            for i in range(M):
                de = e0[t, i, k] - me[k]
                dl = Lq[t, i, k] - mL[k]
                a += w_post[t, i] * (de * de)
                b += w_post[t, i] * (dl * dl)
                c += w_post[t, i] * (de * dl)
            ve[k], vL[k], cv[k] = a, b, c
        u = inv[t]
        for j in range(G):
            g10, g20, g100 = 10.0 * dg[j], 20.0 * dg[j], 100.0 * dg[j] ** 2
            tot = 0.0
            py = 0.0
            for k in range(K):
                yk = me[k] + g10 * mL[k]
                D = max(((s2[t, k] + ve[k]) + g20 * cv[k]) + g100 * vL[k], 1e-6)
                z = abs(yk - pred[t, j, k]) / np.sqrt((D + tau2[t]) + var0[t, j])
                pk = (m[t, k] * min(1.0, huber_k / max(z, 1e-12))) / D
                y[j, k], prec[j, k] = yk, pk
                tot += pk
                py += pk * yk
            if j == jb[t]:  # the epoch's common residual under the grid value in use: what tau^2 is learned from
                s = 0.0
                for k in range(K):
                    s += prec[j, k] * (y[j, k] - pred[t, j, k])
                tb = max(tot, 1e-12)
                r = s / tb
                tau_stats[slots[t], 0] += r * r
                tau_stats[slots[t], 1] += 1.0 / tb
                tau_stats[slots[t], 2] += 1.0
            sc = 1.0 / tau2[t] + tot
            w[:] = 0.0
            v[:] = 0.0
            w[0] = tot
            v[0] = py
            for k in range(K):
                w[col[t, k]] = prec[j, k]
                v[col[t, k]] = prec[j, k] * y[j, k]
            rs = 1.0 / np.sqrt(sc)
            f = py / sc
            for q in range(Q):
                v[q] -= w[q] * f
                wsum[u, j, q] += w[q]
                vsum[u, j, q] += v[q]
            for q in range(Q):
                wq = w[q] * rs
                for p in range(Q):
                    outer[u, j, q, p] += wq * (w[p] * rs)
