"""Geometry of sites: 3-D distances to anchors, which walls a straight path crosses. Pure numpy.

Walls are segments ``(x1, y1, x2, y2)`` in metres, as an array ``(W, 4)``.

Crossing rule (``segments_cross``): the path p -> q crosses a wall only when
the two segments cross *properly*: p and q lie strictly on opposite sides of
the wall's line, and the wall's two ends lie strictly on opposite sides of the
path's line. Hence

- a path that ends on a wall, or only touches a wall's end point, does not
  cross it;
- a path collinear with a wall (overlapping or not) does not cross it;
- a path through the exact point where two walls meet crosses neither
  (a measure-zero case: simulated or particle positions never hit it);
- zero-length paths and zero-length walls cross nothing.

Sides are the signs of exact floating-point orientation determinants, so a
path that passes within rounding error of an end point may go either way.
"""

from __future__ import annotations

import numpy as np

__all__ = ["anchor_distances", "attenuation_db", "floor_index", "segments_cross", "walls_crossed"]


def anchor_distances(x_m, y_m, z_m, anchors_xyz, dtype=np.float64) -> np.ndarray:
    """3-D distances sqrt((x - ax)^2 + (y - ay)^2 + (z - az)^2), m, from points to anchors.

    x_m, y_m: the points' coordinates, broadcastable against the anchors'
    columns ``anchors_xyz[..., 0]`` and ``[..., 1]`` (e.g. (M, 1) against
    anchors (K, 3) gives (M, K)); they set the result's shape. z_m: the points'
    height, a float or broadcastable the same way. dtype: of the arithmetic and
    the result (the particle filter's float32 option). The squares are summed
    x, y, z in that order, in place.
    """
    A = np.asarray(anchors_xyz, dtype=float).astype(dtype, copy=False)
    d = np.subtract(np.array(x_m, dtype), A[..., 0])  # np.array: contiguous operands
    d *= d
    dy = np.subtract(np.array(y_m, dtype), A[..., 1])
    dy *= dy
    d += dy
    dz = np.subtract(np.array(z_m, dtype), A[..., 2])
    dz *= dz
    d += dz
    return np.sqrt(d, out=d)


def _orient(ax, ay, bx, by, cx, cy):
    """Sign of the z-component of (b - a) x (c - a): +1 left, -1 right, 0 collinear."""
    return np.sign((bx - ax) * (cy - ay) - (by - ay) * (cx - ax))


def segments_cross(p, q, walls) -> np.ndarray:
    """Whether each path p -> q properly crosses each wall.

    p, q: (..., 2) broadcastable against each other, m; walls: (W, 4), m.
    Returns bool (..., W), ``...`` the broadcast shape of p and q.
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    w = np.asarray(walls, dtype=float).reshape(-1, 4)
    if p.shape[-1] != 2 or q.shape[-1] != 2:
        raise ValueError(f"p and q must have a last axis of length 2, got {p.shape} and {q.shape}")
    px, py = p[..., 0, None], p[..., 1, None]
    qx, qy = q[..., 0, None], q[..., 1, None]
    ax, ay, bx, by = w[:, 0], w[:, 1], w[:, 2], w[:, 3]
    d1 = _orient(ax, ay, bx, by, px, py)
    d2 = _orient(ax, ay, bx, by, qx, qy)
    d3 = _orient(px, py, qx, qy, ax, ay)
    d4 = _orient(px, py, qx, qy, bx, by)
    # Signs (not products of raw determinants) cannot overflow.
    return (d1 * d2 < 0) & (d3 * d4 < 0)


def walls_crossed(p, q, walls) -> np.ndarray:
    """Number of walls the path p -> q crosses: int (...) for p, q (..., 2), walls (W, 4)."""
    return segments_cross(p, q, walls).sum(axis=-1)


def attenuation_db(p, q, walls, wall_attenuation_db) -> np.ndarray:
    """Total attenuation of the walls crossed by p -> q, dB: (...).

    wall_attenuation_db: (W,), dB per wall.
    """
    att = np.asarray(wall_attenuation_db, dtype=float).reshape(-1)
    cross = segments_cross(p, q, walls)
    if cross.shape[-1] != att.shape[0]:
        raise ValueError(f"{cross.shape[-1]} walls but {att.shape[0]} attenuations")
    return cross.astype(float) @ att

def floor_index(floor_starts_m, z_m) -> np.ndarray:
    """The index of the floor holding each height, given where floors 1.. start (sorted): the lowest floor
    below the first start, the highest above the last: (...) -> int (...)."""
    return np.searchsorted(np.asarray(floor_starts_m, float), np.asarray(z_m, float), side="right")
