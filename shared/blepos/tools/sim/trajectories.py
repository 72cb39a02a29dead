"""Ground-truth motion through a site: the paper's robot and random walkers.

- :func:`robot_trajectory`: a robot at constant speed (0.2 m/s by default)
  over a given path length (70 m), from goal to goal through corridors and
  doors. Shortest paths on a grid roadmap that keeps a clearance from every
  wall, shortened by line-of-sight "string pulling", then every corner rounded
  by a circular arc (a smooth turn; radius cut where space is short), and
  resampled at ``rate_hz``. The result never crosses a wall.
- :func:`random_walk` / :func:`random_walks`: correlated random walks (heading
  diffusion at constant speed) that turn away from walls; used for people
  shadowing links and for targets other than the robot.

Pure numpy/scipy; randomness only through ``rng``. Walls are a site's
segments (:mod:`blepos.core.geometry` decides crossings).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.sparse import coo_matrix
from scipy.sparse.csgraph import connected_components, dijkstra

from blepos.core import geometry
from blepos.wire.site import Site

__all__ = [
    "Roadmap",
    "clearance_m",
    "path_length_m",
    "patrol",
    "random_walk",
    "random_walks",
    "roadmap",
    "robot_trajectory",
    "segment_clearance_m",
    "survey_route",
]


# --------------------------------------------------------------------------- distances to walls


def _point_wall_distance(P: np.ndarray, walls: np.ndarray) -> np.ndarray:
    """Distance from points to wall segments: P (..., 2), walls (W, 4) -> (..., W), m."""
    P = np.asarray(P, dtype=float)[..., None, :]
    a = walls[:, :2]
    ab = walls[:, 2:] - a
    t = np.clip(((P - a) * ab).sum(-1) / (ab * ab).sum(-1), 0.0, 1.0)
    return np.linalg.norm(a + t[..., None] * ab - P, axis=-1)


def clearance_m(walls: np.ndarray, xy) -> np.ndarray:
    """Distance from each point to the nearest wall: xy (..., 2) -> (...), m (inf without walls)."""
    xy = np.asarray(xy, dtype=float)
    walls = np.asarray(walls, dtype=float).reshape(-1, 4)
    if len(walls) == 0:
        return np.full(xy.shape[:-1], np.inf)
    return _point_wall_distance(xy, walls).min(-1)


def segment_clearance_m(walls: np.ndarray, p, q) -> np.ndarray:
    """Distance from each segment p -> q to the nearest wall (0 if it crosses one): (..., 2) -> (...), m.

    Two segments that do not cross are closest at an end point of one of them,
    so the distance is the least of the four end-point-to-segment distances.
    """
    p = np.asarray(p, dtype=float)
    q = np.asarray(q, dtype=float)
    walls = np.asarray(walls, dtype=float).reshape(-1, 4)
    shape = np.broadcast_shapes(p.shape, q.shape)[:-1]
    if len(walls) == 0:
        return np.full(shape, np.inf)
    p, q = np.broadcast_to(p, shape + (2,)), np.broadcast_to(q, shape + (2,))
    d = np.minimum(_point_wall_distance(p, walls), _point_wall_distance(q, walls))
    # wall ends to the path segment
    pq = q - p
    L2 = np.maximum((pq * pq).sum(-1), 1e-300)[..., None]
    for end in (walls[:, :2], walls[:, 2:]):
        t = np.clip(((end - p[..., None, :]) * pq[..., None, :]).sum(-1) / L2, 0.0, 1.0)
        d = np.minimum(d, np.linalg.norm(p[..., None, :] + t[..., None] * pq[..., None, :] - end, axis=-1))
    d = np.where(geometry.segments_cross(p, q, walls), 0.0, d)
    return d.min(-1)


def path_length_m(xy) -> float:
    """Length of the polyline xy (n, 2), m."""
    xy = np.asarray(xy, dtype=float)
    return float(np.linalg.norm(np.diff(xy, axis=0), axis=1).sum())


# --------------------------------------------------------------------------- roadmap


@dataclass(frozen=True)
class Roadmap:
    """Grid nodes at least ``clearance_m`` from every wall, joined to their 8 neighbours.

    nodes: (N, 2) m; graph: sparse (N, N) edge lengths, m; component: (N,) label
    of each node's connected component; walls: (W, 4).
    """

    nodes: np.ndarray
    graph: object
    component: np.ndarray
    walls: np.ndarray
    clearance_m: float

    def largest_component(self) -> np.ndarray:
        """Indices of the nodes in the largest connected component."""
        labels, counts = np.unique(self.component, return_counts=True)
        return np.flatnonzero(self.component == labels[np.argmax(counts)])

    def nearest(self, xy) -> int:
        """Index of the node nearest to xy (2,)."""
        return int(np.argmin(np.linalg.norm(self.nodes - np.asarray(xy, dtype=float), axis=1)))


def roadmap(site: Site, grid_m: float = 0.2, clearance: float = 0.35) -> Roadmap:
    """Build the free-space grid roadmap of a site (see :class:`Roadmap`).

    grid_m: node spacing, m; clearance: minimum node-to-wall distance, m. A
    1 m door keeps a node at >= 0.4 m from both jambs when grid_m <= 0.2, so
    clearance up to 0.4 m passes every such door.
    """
    b = site.bounds
    walls = site.walls_array()
    xs = np.arange(b.xmin_m + clearance, b.xmax_m - clearance + 1e-9, grid_m)
    ys = np.arange(b.ymin_m + clearance, b.ymax_m - clearance + 1e-9, grid_m)
    if len(xs) == 0 or len(ys) == 0:
        raise ValueError(f"site bounds too small for clearance {clearance} m")
    X, Y = np.meshgrid(xs, ys, indexing="ij")  # (nx, ny)
    P = np.stack([X, Y], axis=-1)
    free = clearance_m(walls, P) >= clearance
    index = -np.ones(free.shape, dtype=int)
    index[free] = np.arange(int(free.sum()))
    nodes = P[free]
    rows, cols = [], []
    nx, ny = free.shape
    for dx, dy in ((1, 0), (0, 1), (1, 1), (1, -1)):
        i0, i1 = max(0, -dx), nx - max(0, dx)
        j0, j1 = max(0, -dy), ny - max(0, dy)
        a = index[i0:i1, j0:j1]
        c = index[i0 + dx : i1 + dx, j0 + dy : j1 + dy]
        ok = (a >= 0) & (c >= 0)
        rows.append(a[ok])
        cols.append(c[ok])
    r, c = np.concatenate(rows), np.concatenate(cols)
    if len(walls):
        keep = ~geometry.segments_cross(nodes[r], nodes[c], walls).any(-1)
        r, c = r[keep], c[keep]
    w = np.linalg.norm(nodes[r] - nodes[c], axis=1)
    n = len(nodes)
    G = coo_matrix((np.r_[w, w], (np.r_[r, c], np.r_[c, r])), shape=(n, n)).tocsr()
    _, comp = connected_components(G, directed=False)
    return Roadmap(nodes=nodes, graph=G, component=comp, walls=walls, clearance_m=clearance)


def _shortest_path(
    rm: Roadmap, start: int, rng: np.random.Generator, min_leg_m: float, goal_ok: np.ndarray | None = None
) -> tuple[np.ndarray, int]:
    """A shortest path from node ``start`` to a random node at least ``min_leg_m`` away along the graph.

    goal_ok: (N,) bool, nodes allowed as goals (all if None or none qualifies).
    """
    dist, pred = dijkstra(rm.graph, directed=False, indices=start, return_predecessors=True)
    far = np.flatnonzero(np.isfinite(dist) & (dist >= min_leg_m))
    if goal_ok is not None and goal_ok[far].any():
        far = far[goal_ok[far]]
    if len(far) == 0:
        far = np.flatnonzero(np.isfinite(dist) & (dist > 0))
    if len(far) == 0:
        raise ValueError("the roadmap has no node reachable from the start")
    goal = int(rng.choice(far))
    path = [goal]
    while path[-1] != start:
        path.append(int(pred[path[-1]]))
    return rm.nodes[path[::-1]], goal


def _string_pull(P: np.ndarray, walls: np.ndarray, clearance: float) -> np.ndarray:
    """Shorten a polyline: from each kept vertex go straight to the last vertex of the run in clear sight.

    From vertex i the next kept vertex is j - 1, where j is the first later
    vertex whose segment from i comes closer than ``clearance`` to a wall (the
    next vertex is always allowed: the input polyline is already free). Apply
    per shortest-path leg, so goals are kept.
    """
    out = [0]
    i = 0
    n = len(P)
    while i < n - 1:
        j = np.arange(i + 2, n)
        ok = segment_clearance_m(walls, P[i], P[j]) >= clearance if len(j) else np.zeros(0, bool)
        i = n - 1 if ok.all() else i + 1 + int(np.argmin(ok))
        out.append(i)
    return P[out]


def _ease_reversals(V: np.ndarray, walls: np.ndarray, clearance: float, width_m: float) -> np.ndarray:
    """Turn each reversal (turn > 135 degrees, e.g. leaving a dead-end room) into two smaller turns.

    A vertex b is followed by b + w * n, n the unit normal to the incoming
    direction, w = width_m (then 2/3 and 1/3 of it), on whichever side is
    free (left first), so the robot swings round instead of turning on the
    spot; kept as is when nothing is free.
    """
    out = [V[0]]
    for i in range(1, len(V) - 1):
        a, b, c = V[i - 1], V[i], V[i + 1]
        u1, u2 = (b - a) / np.linalg.norm(b - a), (c - b) / np.linalg.norm(c - b)
        out.append(b)
        if u1 @ u2 > np.cos(np.deg2rad(135.0)):
            continue
        left, right = np.array([-u1[1], u1[0]]), np.array([u1[1], -u1[0]])
        for w, nrm in ((w, n) for w in (width_m, 0.66 * width_m, 0.33 * width_m) for n in (left, right)):
            b2 = b + w * nrm
            if len(walls) == 0 or min(segment_clearance_m(walls, b, b2), segment_clearance_m(walls, b2, c)) >= clearance:
                out.append(b2)
                break
    out.append(V[-1])
    return np.array(out)


def _round_corners(V: np.ndarray, radii: np.ndarray, ds_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Replace each interior vertex of V (n, 2) by a tangent circular arc of radius radii[i-1].

    The arc's tangent points are at most half of either adjacent segment from
    the vertex (so arcs never overlap), which caps the radius in tight turns.
    Returns the dense polyline (m, 2) and, per point, the corner it belongs to
    (-1 on straight parts).
    """
    pts = [V[:1]]
    owner = [np.array([-1])]
    for i in range(1, len(V) - 1):
        a, b, c = V[i - 1], V[i], V[i + 1]
        u1, u2 = b - a, c - b
        l1, l2 = np.linalg.norm(u1), np.linalg.norm(u2)
        u1, u2 = u1 / l1, u2 / l2
        theta = float(np.arccos(np.clip(u1 @ u2, -1.0, 1.0)))  # turn angle
        r = float(radii[i - 1])
        if theta < 1e-6 or r <= 0.0:
            pts.append(b[None])
            owner.append(np.array([i]))
            continue
        t = min(r * np.tan(theta / 2.0), 0.5 * min(l1, l2))
        r = t / np.tan(theta / 2.0)
        p1 = b - u1 * t
        left = u1[0] * u2[1] - u1[1] * u2[0] > 0.0
        nrm = np.array([-u1[1], u1[0]]) if left else np.array([u1[1], -u1[0]])
        o = p1 + nrm * r
        phi0 = np.arctan2(p1[1] - o[1], p1[0] - o[0])
        k = max(2, int(np.ceil(r * theta / ds_m)) + 1)
        phi = phi0 + (theta if left else -theta) * np.linspace(0.0, 1.0, k)
        arc = o + r * np.column_stack([np.cos(phi), np.sin(phi)])
        pts.append(arc)
        owner.append(np.full(k, i))
    pts.append(V[-1:])
    owner.append(np.array([-1]))
    return np.concatenate(pts), np.concatenate(owner)


def _resample(D: np.ndarray, length_m: float, n: int) -> np.ndarray:
    """n + 1 points equally spaced in arc length over the first ``length_m`` of polyline D."""
    s = np.r_[0.0, np.cumsum(np.linalg.norm(np.diff(D, axis=0), axis=1))]
    keep = np.r_[True, np.diff(s) > 0]
    s, D = s[keep], D[keep]
    q = np.linspace(0.0, length_m, n + 1)
    return np.column_stack([np.interp(q, s, D[:, 0]), np.interp(q, s, D[:, 1])])


def robot_trajectory(
    site: Site,
    rng: np.random.Generator | None = None,
    speed_mps: float = 0.2,
    length_m: float = 70.0,
    rate_hz: float = 10.0,
    *,
    start_xy=None,
    clearance: float = 0.35,
    turn_radius_m: float = 0.75,
    min_leg_m: float = 8.0,
    grid_m: float = 0.2,
    max_legs: int = 200,
    max_iter: int = 8,
) -> tuple[np.ndarray, np.ndarray]:
    """A robot's path through the site at constant speed: (t_s (n+1,), xy (n+1, 2)).

    rng: chooses the start (unless ``start_xy``) and the goals; None uses
      ``default_rng(0)``, so the default route is always the same.
    speed_mps, length_m: the path is exactly ``length_m`` long and walked at
      ``speed_mps``: t_s runs from 0 to length_m / speed_mps.
    rate_hz: truth sampling rate; n = round(duration * rate_hz) steps.
    clearance: minimum distance to walls of roadmap nodes and shortcuts, m.
    turn_radius_m: radius of the arcs replacing corners (smaller where the
      corner's segments are short, halved where an arc would pass closer than
      clearance / 2 to a wall, up to ``max_iter`` times, then a sharp corner).
    min_leg_m: each goal is at least this far (along the roadmap) from the last,
      and at least clearance + 1.5 turn_radius_m from every wall where possible.
    At a goal the robot often has to come back the way it came (a dead-end
    cabin): such reversals become a swing to one side (two turns of about
    90 degrees) where there is room.
    Goals are drawn until the path is long enough (at most ``max_legs``).
    """
    if not (speed_mps > 0 and length_m > 0 and rate_hz > 0):
        raise ValueError("speed_mps, length_m and rate_hz must be > 0")
    rng = np.random.default_rng(0) if rng is None else rng
    rm = roadmap(site, grid_m=grid_m, clearance=clearance)
    main = rm.largest_component()
    if start_xy is None:
        start = int(rng.choice(main))
    else:
        start = rm.nearest(start_xy)
        main = np.flatnonzero(rm.component == rm.component[start])
    # goals where the robot has room to swing round (see _ease_reversals)
    goal_ok = clearance_m(rm.walls, rm.nodes) >= clearance + 1.5 * turn_radius_m
    legs = []
    node = start
    raw_len = 0.0
    walls = rm.walls
    for _ in range(max_legs):
        P, node = _shortest_path(rm, node, rng, min_leg_m, goal_ok)
        legs.append(_string_pull(P, walls, clearance))
        raw_len += path_length_m(legs[-1])
        if raw_len < length_m + 1.0:
            continue
        V = np.concatenate([legs[0]] + [leg[1:] for leg in legs[1:]])
        V = _ease_reversals(V, walls, clearance, 1.5 * turn_radius_m)
        radii = np.full(max(len(V) - 2, 0), float(turn_radius_m))
        for it in range(max_iter + 1):
            D, owner = _round_corners(V, radii, ds_m=0.05)
            if len(walls) == 0:
                break
            clear = segment_clearance_m(walls, D[:-1], D[1:])
            bad = np.unique(np.r_[owner[:-1][clear < 0.5 * clearance], owner[1:][clear < 0.5 * clearance]])
            bad = bad[bad > 0]
            if len(bad) == 0:
                break
            radii[bad - 1] = 0.0 if it == max_iter - 1 else radii[bad - 1] / 2.0
        if path_length_m(D) >= length_m:
            break
    else:
        raise ValueError(f"could not plan a {length_m} m route in {max_legs} legs")
    duration = length_m / speed_mps
    n = max(1, int(round(duration * rate_hz)))
    xy = _resample(D, length_m, n)
    t_s = np.linspace(0.0, duration, n + 1)
    return t_s, xy


def patrol(t_s, xy, laps: int) -> tuple[np.ndarray, np.ndarray]:
    """A route walked ``laps`` times, turning back at each end (there, back, there, ...).

    t_s (n+1,), xy (n+1, 2) as :func:`robot_trajectory` returns them (constant
    time step); the result keeps the step: (laps n + 1,) and (laps n + 1, 2).
    A patrol revisits every place of the route, at other times and from the
    other direction, which is what like-with-like beacon health needs.
    """
    t = np.asarray(t_s, float)
    P = np.asarray(xy, float)
    if laps < 1 or len(t) < 2:
        raise ValueError(f"need laps >= 1 and at least 2 points, got laps={laps}, {len(t)} points")
    parts = [P] + [(P[::-1] if k % 2 else P)[1:] for k in range(1, laps)]
    out = np.concatenate(parts)
    return t[0] + np.arange(len(out)) * (t[1] - t[0]), out


# --------------------------------------------------------------------------- random walks


def _free_points(site: Site, rng: np.random.Generator, n: int, clearance: float, max_iter: int = 1000) -> np.ndarray:
    """n points uniform over the free floor (at least ``clearance`` from walls)."""
    b = site.bounds
    walls = site.walls_array()
    out = np.empty((0, 2))
    for _ in range(max_iter):
        P = np.column_stack(
            [rng.uniform(b.xmin_m + clearance, b.xmax_m - clearance, 4 * n),
             rng.uniform(b.ymin_m + clearance, b.ymax_m - clearance, 4 * n)]
        )
        out = np.concatenate([out, P[clearance_m(walls, P) >= clearance]])
        if len(out) >= n:
            return out[:n]
    raise ValueError(f"found no free point with clearance {clearance} m in {max_iter} tries")


_DETOURS = np.array([0.25, -0.25, 0.5, -0.5, 0.75, -0.75, 1.0]) * np.pi


def random_walks(
    site: Site,
    rng: np.random.Generator,
    n_walkers: int,
    duration_s: float,
    *,
    speed_mps: float = 1.0,
    rate_hz: float = 4.0,
    turn_sd_rad: float = 0.8,
    clearance: float = 0.3,
    start_xy=None,
) -> tuple[np.ndarray, np.ndarray]:
    """Correlated random walks of ``n_walkers``: (t_s (T,), xy (n_walkers, T, 2)), T = round(duration * rate) + 1.

    Each walker moves at ``speed_mps``; its heading diffuses by
    N(0, turn_sd_rad^2 dt) per step (dt = 1 / rate_hz). A step that would cross
    a wall, leave the bounds or come closer than ``clearance`` to a wall is
    turned by +-45, +-90, +-135 then 180 degrees (sign order random); if none
    is free the walker stays and turns around. Walkers start uniformly on the
    free floor unless ``start_xy`` (n_walkers, 2) is given.
    """
    if n_walkers < 0 or duration_s < 0 or rate_hz <= 0:
        raise ValueError("need n_walkers >= 0, duration_s >= 0, rate_hz > 0")
    T = int(round(duration_s * rate_hz)) + 1
    t_s = np.arange(T) / rate_hz
    if n_walkers == 0:
        return t_s, np.zeros((0, T, 2))
    walls = site.walls_array()
    b = site.bounds
    dt = 1.0 / rate_hz
    xy = np.empty((n_walkers, T, 2))
    p = _free_points(site, rng, n_walkers, clearance) if start_xy is None else np.array(start_xy, dtype=float).reshape(n_walkers, 2)
    h = rng.uniform(-np.pi, np.pi, n_walkers)
    xy[:, 0] = p
    step = speed_mps * dt
    for k in range(1, T):
        h = h + turn_sd_rad * np.sqrt(dt) * rng.standard_normal(n_walkers)
        sign = np.where(rng.random(n_walkers) < 0.5, 1.0, -1.0)
        todo = np.ones(n_walkers, dtype=bool)
        new = p.copy()
        for j in range(len(_DETOURS) + 1):
            idx = np.flatnonzero(todo)
            if len(idx) == 0:
                break
            hh = h[idx] + (0.0 if j == 0 else sign[idx] * _DETOURS[j - 1])
            q = p[idx] + step * np.column_stack([np.cos(hh), np.sin(hh)])
            ok = b.contains(q, margin_m=-clearance)
            if len(walls):
                ok &= segment_clearance_m(walls, p[idx], q) >= clearance
            new[idx[ok]] = q[ok]
            h[idx[ok]] = hh[ok]
            todo[idx[ok]] = False
        h[todo] += np.pi  # boxed in: stay, turn around
        p = new
        xy[:, k] = p
    return t_s, xy


def random_walk(
    site: Site,
    rng: np.random.Generator,
    duration_s: float,
    *,
    speed_mps: float = 1.0,
    rate_hz: float = 10.0,
    turn_sd_rad: float = 0.8,
    clearance: float = 0.3,
    start_xy=None,
) -> tuple[np.ndarray, np.ndarray]:
    """One correlated random walk (a person walking about): (t_s (T,), xy (T, 2)); see :func:`random_walks`."""
    start = None if start_xy is None else np.asarray(start_xy, dtype=float).reshape(1, 2)
    t_s, xy = random_walks(
        site, rng, 1, duration_s, speed_mps=speed_mps, rate_hz=rate_hz, turn_sd_rad=turn_sd_rad,
        clearance=clearance, start_xy=start,
    )
    return t_s, xy[0]


def survey_route(site: Site, *, spacing_m: float = 5.0, hold_s: float = 20.0, speed_mps: float = 0.7,
                 rate_hz: float = 1.0, clearance: float = 0.5) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A static survey, as `blepos mark --hold-s` records one: the points of a square grid of ``spacing_m``,
    each moved to the nearest place at least ``clearance`` from the walls (within half a spacing), in rows (each row the other way round), a stand of ``hold_s`` at
    each, walked between along the roadmap's shortest paths at ``speed_mps``. Returns t_s (T,), xy (T, 2)
    sampled at ``rate_hz``, and point (T,): the index of the point stood at, -1 while walking."""
    b = site.bounds
    xs = np.arange(b.xmin_m + spacing_m / 2, b.xmax_m, spacing_m)
    ys = np.arange(b.ymin_m + spacing_m / 2, b.ymax_m, spacing_m)
    grid = np.array([(x, y) for j, y in enumerate(ys) for x in (xs if j % 2 == 0 else xs[::-1])])
    rm = roadmap(site, clearance=min(clearance, 0.35))
    ok = rm.largest_component()
    ok = ok[clearance_m(site.walls_array(), rm.nodes[ok]) >= clearance]
    nodes = []
    for p in grid:  # each grid point moved to the nearest free place within half a spacing
        d = np.linalg.norm(rm.nodes[ok] - p, axis=1)
        j = int(ok[np.argmin(d)]) if len(ok) else -1
        if j >= 0 and d.min() <= spacing_m / 2 and j not in nodes:
            nodes.append(j)
    if not nodes:
        raise ValueError(f"no survey point {clearance} m from the walls on a {spacing_m} m grid")
    dt = 1.0 / rate_hz
    xy, point = [rm.nodes[nodes[0]]] * int(round(hold_s * rate_hz)), [0] * int(round(hold_s * rate_hz))
    for i in range(1, len(nodes)):
        _, pred = dijkstra(rm.graph, directed=False, indices=nodes[i], return_predecessors=True)
        path = [nodes[i - 1]]
        while path[-1] != nodes[i]:
            path.append(int(pred[path[-1]]))
        P = rm.nodes[path]
        length = float(np.linalg.norm(np.diff(P, axis=0), axis=1).sum())
        n = max(1, int(round(length / (speed_mps * dt))))
        walk = _resample(P, length, n)[1:-1]
        xy += list(walk) + [rm.nodes[nodes[i]]] * int(round(hold_s * rate_hz))
        point += [-1] * len(walk) + [i] * int(round(hold_s * rate_hz))
    xy = np.array(xy, float)
    return np.arange(len(xy)) * dt, xy, np.array(point)
