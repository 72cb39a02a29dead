"""Everything the filter engine learns from a calibration track, as pure functions.

A calibration track (:class:`CalibTrack`) is what `blepos train` builds from
a recording (the ingest handler's epochs paired with the truth) and what the
Kolakowski experiment builds from the raw CSV: epoch times, true positions,
one RSSI column per anchor (NaN = not heard) and a session number.

- :func:`fit_anchor_pathloss`: log-distance path loss per anchor and global,
  robust soft-L1, on all readings (LOS and NLOS: the model then ranges with
  the average attenuation of the building;
  :func:`blepos.core.pathloss.fit_site_pathloss` with ``readings="all"``);
- :func:`fit_wall_loss`: per-anchor multi-wall model (attenuation per wall
  face crossed);
- :func:`fit_radio_map`: a kernel-smoothed map of the wall-loss residuals,
  bandwidth by spatial-block cross-validation;
- :func:`motion_noise_q`: the white-noise-acceleration density q from the
  true trajectories (None when the tag stood still);
- :func:`cv_folds`: the cross-validation's folds, whole sessions or whole
  spatial cells with a buffer, so no fold learns from the positions it scores.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import numpy as np

from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import D0_M, PathLoss, fit_site_pathloss, log_distance

__all__ = ["CalibTrack", "Fold", "LosNlosModel", "RadioMap", "WallLoss", "coverage_gap_m", "cv_folds", "fit_anchor_pathloss",
           "fit_floor_loss", "fit_los_nlos", "fit_radio_map", "fit_wall_loss", "log_emg", "motion_noise_q", "session_folds",
           "spatial_blocks", "spatial_cells"]

MIN_READINGS = 10  # per anchor, for its own fit (fewer: the global fit is used for it)
GAMMA_RANGE = (0.5, 6.0)  # an anchor's own fitted exponent outside this is a fit to too little, not radio
MIN_SPAN_M = 1.0  # an anchor's own fit needs its readings' distances to span this much
RADIO_MAP_BANDWIDTHS_M = (0.15, 0.25, 0.5, 1.0, 2.0)
RADIO_MAP_STEP_M = 0.05
RADIO_MAP_MAX_CELLS = 400_000  # per anchor: the raster step grows on large sites to stay below this
CV_BLOCK_M = 1.0


@dataclass(frozen=True)
class CalibTrack:
    """Epochs with truth: t_s (M,), xy_m (M, 2), rssi_dbm (M, K) (NaN = not heard), session (M,) int;
    floor (M,) int, the floor index of each epoch's truth on a site with floors (None: every epoch on the
    first floor, or a site without floors); truth_gap_s (M,), the time between the two truth poses that
    bracket each epoch (0 at a pose; None: truth at every epoch): where it is long, the truth is a straight
    line drawn between marks, not a path anyone measured."""

    t_s: np.ndarray
    xy_m: np.ndarray
    rssi_dbm: np.ndarray
    session: np.ndarray
    floor: np.ndarray | None = None
    truth_gap_s: np.ndarray | None = None

    def __len__(self) -> int:
        return int(self.t_s.shape[0])

    def rows(self, idx) -> "CalibTrack":
        return CalibTrack(self.t_s[idx], self.xy_m[idx], self.rssi_dbm[idx], self.session[idx],
                          None if self.floor is None else self.floor[idx],
                          None if self.truth_gap_s is None else self.truth_gap_s[idx])

    def with_rssi(self, rssi_dbm: np.ndarray) -> "CalibTrack":
        return dataclasses.replace(self, rssi_dbm=rssi_dbm)

    def tag_heights(self, floor_z, height_m: float):
        """The tag's height at each epoch, (M,) on a site with floors (``floor_z``: the tag height on each
        floor), else the one ``height_m``."""
        if self.floor is None or len(floor_z) < 2:
            return height_m
        return np.asarray(floor_z, float)[self.floor]

    def floors_crossed(self, floor_z, anchor_floor: np.ndarray) -> np.ndarray:
        """Floors between each epoch's tag and each anchor, int (M, K) (zeros without floors)."""
        K = len(anchor_floor)
        if self.floor is None or len(floor_z) < 2:
            return np.zeros((len(self), K), int)
        return np.abs(self.floor[:, None] - np.asarray(anchor_floor)[None, :])

    def distances(self, anchors_xyz: np.ndarray, height_m) -> np.ndarray:
        """3-D anchor-tag distances (M, K), m, of the epochs' true positions at the tag height (a float, or
        one per epoch (M,): :meth:`tag_heights`)."""
        h = height_m if np.ndim(height_m) == 0 else np.asarray(height_m, float)[:, None]
        return anchor_distances(self.xy_m[:, :1], self.xy_m[:, 1:], h, anchors_xyz)


def fit_floor_loss(rssi_dbm: np.ndarray, mean_dbm: np.ndarray, crossed: np.ndarray) -> tuple[float, int] | None:
    """The loss per floor, dB, of the readings that cross floors: the median of (mean - rssi) / floors over
    them, against ``mean_dbm`` (M, K) fitted on the same-floor readings; clipped to [0, 40]. Returns (loss,
    readings), or None with fewer than MIN_READINGS such readings."""
    use = np.isfinite(rssi_dbm) & (crossed > 0)
    n = int(use.sum())
    if n < MIN_READINGS:
        return None
    return float(np.clip(np.median((mean_dbm[use] - rssi_dbm[use]) / crossed[use]), 0.0, 40.0)), n


def fit_anchor_pathloss(track: CalibTrack, anchors_xyz: np.ndarray, height_m: float,
                        d0_m: float = D0_M) -> tuple[PathLoss, PathLoss, list[str]]:
    """Global and per-anchor path loss on all heard readings (robust soft-L1 on RSSI vs true distance).

    Returns (global as a table of K equal rows, per anchor, notes). An anchor
    with fewer than MIN_READINGS readings, or whose own fit gives gamma outside
    [0.5, 6], gets the global fit, named in the notes.
    """
    d = track.distances(anchors_xyz, height_m)
    R = track.rssi_dbm
    heard = np.isfinite(R)
    if heard.sum() < MIN_READINGS:
        raise ValueError(f"{int(heard.sum())} readings with truth: need at least {MIN_READINGS} for a path-loss fit")
    K = R.shape[1]
    ids = np.broadcast_to(np.arange(K), R.shape)
    g, fits = fit_site_pathloss(ids[heard], R[heard], d[heard], readings="all", d0_m=d0_m, loss="soft_l1",
                                min_points=MIN_READINGS)
    glob = g.model.rows(K)
    a, gam, s = glob.a_dbm.copy(), glob.gamma.copy(), glob.sigma_db.copy()
    notes = []
    for k in range(K):
        f, span = fits.get(k), float(np.ptp(d[heard[:, k], k])) if heard[:, k].any() else 0.0
        if f is None or f.is_fallback:
            notes.append(f"anchor {k}: {int(heard[:, k].sum())} readings, uses the global path loss")
        elif not GAMMA_RANGE[0] <= f.model.gamma <= GAMMA_RANGE[1] or span < MIN_SPAN_M:
            notes.append(f"anchor {k}: own fit gamma {f.model.gamma:.2f} over {span:.1f} m of distances, uses the "
                         "global path loss")
        else:
            a[k], gam[k], s[k] = f.model.a_dbm, f.model.gamma, f.sigma_db
    return glob, PathLoss(a, gam, s, d0_m), notes


_PATHLOSS_KEYS = ("a_dbm", "gamma", "sigma_db", "d0_m")


@dataclass(frozen=True)
class WallLoss:
    """Per-anchor multi-wall path loss: rssi = a_k - 10 gamma_k log10(d / d0) - wall_db_k n_k + e, e ~ N(0, sigma_k^2).

    los: the log-distance part (K,) (a, gamma, sigma, d0); n_k: wall faces
    crossed by the link; wall_db >= 0 per face; nlos_extra_db: mean extra loss
    of the NLOS calibration links (the NLOS scale of PFL-M).
    """

    los: PathLoss
    wall_db: np.ndarray
    nlos_extra_db: np.ndarray

    def mean_dbm(self, distance_m: np.ndarray, crossed: np.ndarray) -> np.ndarray:
        return self.los.mean_dbm(distance_m) - self.wall_db * crossed

    def to_dict(self) -> dict:
        pl = self.los.to_dict()
        return {"a_dbm": pl["a_dbm"], "gamma": pl["gamma"], "wall_db_per_face": np.round(self.wall_db, 4).tolist(),
                "sigma_db": pl["sigma_db"], "nlos_extra_db": np.round(self.nlos_extra_db, 4).tolist(),
                "d0_m": pl["d0_m"]}

    @classmethod
    def from_dict(cls, d: dict) -> "WallLoss":
        return cls(PathLoss.from_dict({k: d[k] for k in _PATHLOSS_KEYS}), np.asarray(d["wall_db_per_face"], float),
                   np.asarray(d["nlos_extra_db"], float))


def fit_wall_loss(rssi_dbm: np.ndarray, distance_m: np.ndarray, crossed: np.ndarray, d0_m: float = D0_M,
                  fallback: PathLoss | None = None) -> WallLoss:
    """Least-squares fit of :class:`WallLoss` per anchor (one lstsq each; wall_db clipped at 0, then refitted).

    rssi_dbm, distance_m, crossed: (M, K); NaN RSSI = not heard. An anchor with
    fewer than MIN_READINGS readings, or whose own exponent is not positive or above GAMMA_RANGE's top
    (a low one is fine: its walls carry part of the distance) or whose distances span less than
    MIN_SPAN_M, takes ``fallback``'s row and no wall term.
    """
    K = rssi_dbm.shape[1]
    out = {k: np.zeros(K) for k in ("a", "g", "w", "s", "x")}
    for k in range(K):
        ok = np.isfinite(rssi_dbm[:, k])
        if ok.sum() < MIN_READINGS:
            if fallback is None:
                raise ValueError(f"anchor {k}: {int(ok.sum())} readings, need >= {MIN_READINGS} for the wall-loss fit")
            out["a"][k], out["g"][k], out["s"][k] = fallback.a_dbm[k], fallback.gamma[k], fallback.sigma_db[k]
            continue
        y, n = rssi_dbm[ok, k], crossed[ok, k].astype(float)
        u = -10.0 * log_distance(distance_m[ok, k], d0_m)
        X = np.column_stack([np.ones_like(u), u, -n])
        th, *_ = np.linalg.lstsq(X, y, rcond=None)
        if th[2] < 0.0 or not np.any(n > 0):
            th = np.r_[np.linalg.lstsq(X[:, :2], y, rcond=None)[0], 0.0]
        if fallback is not None and (not 0.0 < th[1] <= GAMMA_RANGE[1]
                                     or float(np.ptp(distance_m[ok, k])) < MIN_SPAN_M):
            out["a"][k], out["g"][k], out["s"][k] = fallback.a_dbm[k], fallback.gamma[k], fallback.sigma_db[k]
            continue  # an exponent the readings cannot tell: the fallback's line, no wall term
        r = y - X @ th
        out["a"][k], out["g"][k], out["w"][k] = th
        out["s"][k] = math.sqrt(float(np.sum(r**2)) / max(len(r) - 3, 1))
        out["x"][k] = th[2] * (n[n > 0].mean() if np.any(n > 0) else 0.0)
    return WallLoss(PathLoss(out["a"], out["g"], out["s"], d0_m), out["w"], out["x"])


@dataclass(frozen=True)
class RadioMap:
    """A smoothed residual map (nx, ny, K) dB on a raster (origin = centre of cell (0, 0), step_m), added to
    the wall-loss mean; sigma_db (K,): the held-out residual spread at the chosen bandwidth."""

    origin_xy: np.ndarray
    step_m: float
    residual_dbm: np.ndarray
    sigma_db: np.ndarray
    bandwidth_m: float
    cv_rmse_db: dict

    def cells(self, x_m: np.ndarray, y_m: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The raster cell (i, j) nearest each point, clamped to the raster: two int arrays of x_m's shape."""
        nx, ny = self.residual_dbm.shape[:2]
        i = np.clip(np.rint((x_m - self.origin_xy[0]) / self.step_m), 0, nx - 1).astype(np.intp)
        j = np.clip(np.rint((y_m - self.origin_xy[1]) / self.step_m), 0, ny - 1).astype(np.intp)
        return i, j


def raster(bounds_xy, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Cell centres of a raster over the bounds: gx (nx,), gy (ny,), m."""
    xmin, xmax, ymin, ymax = bounds_xy
    return np.arange(xmin, xmax + 0.5 * step_m, step_m), np.arange(ymin, ymax + 0.5 * step_m, step_m)


def _cells(xy_m: np.ndarray, gx: np.ndarray, gy: np.ndarray, step_m: float) -> tuple[np.ndarray, np.ndarray]:
    i = np.clip(np.rint((xy_m[:, 0] - gx[0]) / step_m), 0, len(gx) - 1).astype(np.intp)
    j = np.clip(np.rint((xy_m[:, 1] - gy[0]) / step_m), 0, len(gy) - 1).astype(np.intp)
    return i, j


def _kernel_smooth_grid(xy_m, r, gx, gy, step_m: float, bandwidth_m: float, shrink: float = 1.0) -> np.ndarray:
    """Nadaraya-Watson residual map shrunk towards 0: sum_i w_i r_i / (sum_i w_i + shrink), (nx, ny).

    Gaussian kernel of width bandwidth_m on points binned to the nearest cell;
    ``shrink`` acts as that many pseudo-readings of residual 0 at the cell, so
    far from every calibration point the map falls back to 0.
    """
    from scipy.ndimage import gaussian_filter

    i, j = _cells(xy_m, gx, gy, step_m)
    S = np.zeros((len(gx), len(gy)))
    C = np.zeros_like(S)
    np.add.at(S, (i, j), r)
    np.add.at(C, (i, j), 1.0)
    sig = bandwidth_m / step_m
    Sf = gaussian_filter(S, sig, mode="constant", truncate=4.0)
    Cf = gaussian_filter(C, sig, mode="constant", truncate=4.0)
    return Sf / (Cf + shrink / (2.0 * math.pi * sig**2))


def spatial_blocks(xy_m: np.ndarray, block_m: float, n_folds: int, seed: int = 0) -> np.ndarray:
    """A fold number (M,) per row: whole block_m squares of the floor go to one of n_folds folds at random."""
    blocks = np.floor(xy_m / block_m).astype(np.int64)
    _, inv = np.unique(blocks, axis=0, return_inverse=True)
    inv = inv.ravel()
    return (np.random.default_rng(seed).permutation(inv.max() + 1) % n_folds)[inv]


RADIO_MAP_SIGMA_PRIOR_DB = 6.0  # spread of a map no reading could be held out from: indoor shadowing, 4-8 dB
# (Rappaport, Wireless Communications, Sec. 4.9.2)


def fit_radio_map(track: CalibTrack, residual_dbm: np.ndarray, bounds_xy, *,
                  bandwidths_m=RADIO_MAP_BANDWIDTHS_M, step_m: float = RADIO_MAP_STEP_M,
                  block_m: float = CV_BLOCK_M, n_folds: int = 5, seed: int = 0) -> RadioMap:
    """Residual radio map; bandwidth and sigma by spatial-block cross-validation.

    residual_dbm: (M, K) rssi minus the wall-loss mean at the calibration
    points. The bandwidth minimises the held-out RMS residual pooled over
    anchors; sigma_db per anchor is that held-out RMS at the chosen width.
    """
    xmin, xmax, ymin, ymax = bounds_xy
    while ((xmax - xmin) / step_m + 1) * ((ymax - ymin) / step_m + 1) > RADIO_MAP_MAX_CELLS:
        step_m *= 2.0
    R = residual_dbm
    gx, gy = raster(bounds_xy, step_m)
    ci, cj = _cells(track.xy_m, gx, gy, step_m)
    fold = spatial_blocks(track.xy_m, block_m, n_folds, seed)
    K = R.shape[1]
    cv: dict[float, np.ndarray] = {}
    for bw in bandwidths_m:
        if bw < step_m:
            continue
        sq, cnt = np.zeros(K), np.zeros(K)
        for f in range(n_folds):
            for k in range(K):
                tr = (fold != f) & np.isfinite(R[:, k])
                te = (fold == f) & np.isfinite(R[:, k])
                if not te.any() or not tr.any():
                    continue
                grid = _kernel_smooth_grid(track.xy_m[tr], R[tr, k], gx, gy, step_m, bw)
                sq[k] += np.sum((R[te, k] - grid[ci[te], cj[te]]) ** 2)
                cnt[k] += te.sum()
        cv[bw] = np.sqrt(sq / np.maximum(cnt, 1))
    best = min(cv, key=lambda b: float(np.sqrt(np.mean(cv[b] ** 2))))
    res = np.stack([_kernel_smooth_grid(track.xy_m[np.isfinite(R[:, k])], R[np.isfinite(R[:, k]), k], gx, gy,
                                        step_m, best) if np.isfinite(R[:, k]).any() else np.zeros((len(gx), len(gy)))
                    for k in range(K)], -1)
    # an anchor too rarely heard to be held out takes the pooled held-out RMS of the others (its map is flat)
    valid = cv[best] > 0
    pooled = float(np.sqrt(np.mean(cv[best][valid] ** 2))) if valid.any() else RADIO_MAP_SIGMA_PRIOR_DB
    sig = np.where(valid, cv[best], pooled)
    return RadioMap(np.array([gx[0], gy[0]]), float(step_m), res.astype(np.float32), sig, float(best),
                    {f"{b:g}": [round(float(v), 3) for v in cv[b]] for b in cv})


MOTION_LAG_S = 1.0
MOTION_MAX_TRUTH_GAP_S = 2.0  # motion noise is learned where truth poses are at most this far apart: between
# the marks of a survey or a waypoint walk the truth is a straight line, which has no acceleration
STILL_SPEED_MPS = 0.05  # a calibration whose median speed is below this stood still: no motion noise from it


def motion_noise_q(track: CalibTrack, lag_s: float = MOTION_LAG_S) -> float | None:
    """Spectral density q (m^2/s^3) of the white-noise-acceleration model from the true trajectories.

    The velocity of that model is a Wiener process of intensity q. Velocities
    are position differences over tau = ``lag_s`` (longer than the jitter of
    consecutive rows); the difference of two adjacent such means has variance
    (2/3) q tau per axis, so q = 1.5 mean(dv^2) / tau, pooled over both axes
    and all sessions; windows that contain a time gap are skipped. None when
    no segment is long enough or the tag stood still (static calibration
    points say nothing about how people move). Only epochs whose truth poses
    are at most MOTION_MAX_TRUTH_GAP_S apart count; a gap in them splits a
    segment.
    """
    sum_sq, count, speeds = 0.0, 0, []
    measured = (np.ones(len(track), bool) if track.truth_gap_s is None
                else track.truth_gap_s <= MOTION_MAX_TRUTH_GAP_S)
    for s in np.unique(track.session):
        idx = np.flatnonzero((track.session == s) & measured)
        t, xy = track.t_s[idx], track.xy_m[idx]
        if len(t) < 4:
            continue
        dt = float(np.median(np.diff(t)))
        if not dt > 0:
            continue
        L = max(1, int(round(lag_s / dt)))
        if len(t) < 2 * L + 1:
            continue
        v = (xy[L:] - xy[:-L]) / np.maximum(t[L:] - t[:-L], 1e-9)[:, None]
        dv = v[L:] - v[:-L]
        ok = np.abs((t[2 * L:] - t[:-2 * L]) - 2 * L * dt) < 0.1 * dt
        sum_sq += 1.5 * float((dv[ok] ** 2).sum()) / (L * dt)
        count += 2 * int(ok.sum())
        speeds.append(np.linalg.norm(v, axis=1))
    if count == 0 or float(np.median(np.concatenate(speeds))) < STILL_SPEED_MPS:
        return None
    return sum_sq / count


CV_CELLS = 4  # spatial cells of a single-session calibration, one fold each
CV_BUFFER_M = 1.0  # training epochs within this distance of a held-out cell's epochs are left out of that fold
CV_LEAD_IN_S = 10.0  # the filter starts this long before each visit of a held-out cell (not scored)
CV_COVERAGE_Q = 0.75  # the buffer grows to this quantile of the site's distances to the calibration positions


@dataclass(frozen=True)
class Fold:
    """One fold of the cross-validation, as masks over a track's epochs (M,) bool: ``train`` what is learned
    from, ``test`` the epochs scored, ``tracked`` the epochs the filter runs through in time order (the
    test epochs, and for a spatial cell the lead-in before each visit, so the filter enters the cell as it
    would live, with the motion it had; each run of consecutive tracked epochs starts a new filter)."""

    train: np.ndarray
    test: np.ndarray
    tracked: np.ndarray


def session_folds(track: CalibTrack, max_folds: int = 4) -> np.ndarray | None:
    """A fold number (M,) per row when the track has several sessions: the sessions themselves when there
    are 2..max_folds, else contiguous runs of whole sessions in max_folds groups; None for one session
    (its epochs revisit the same places, so time blocks of it would share positions: see
    :func:`spatial_cells`)."""
    sessions = np.unique(track.session)
    if len(sessions) < 2:
        return None
    rank = np.searchsorted(sessions, track.session)
    if len(sessions) <= max_folds:
        return rank
    return (rank * max_folds) // len(sessions)


def spatial_cells(xy_m: np.ndarray, n_cells: int = CV_CELLS, n_iter: int = 30) -> np.ndarray:
    """A cell number (M,) per position: k-means (Lloyd) of the positions into ``n_cells`` compact spatial
    cells, started from farthest points (deterministic). Fewer cells when there are fewer distinct points."""
    xy = np.asarray(xy_m, float)
    pts = np.unique(xy, axis=0)
    k = int(min(n_cells, len(pts)))
    if k < 1:
        return np.zeros(len(xy), int)
    c = [pts[np.argmin(np.linalg.norm(pts - pts.mean(0), axis=1))]]
    for _ in range(1, k):
        d = np.min(np.linalg.norm(pts[:, None] - np.asarray(c)[None], axis=-1), axis=1)
        c.append(pts[np.argmax(d)])
    c = np.asarray(c)
    for _ in range(n_iter):
        lab = np.argmin(((xy[:, None] - c[None]) ** 2).sum(-1), axis=1)
        new = np.array([xy[lab == j].mean(0) if np.any(lab == j) else c[j] for j in range(k)])
        if np.allclose(new, c):
            break
        c = new
    lab = np.argmin(((xy[:, None] - c[None]) ** 2).sum(-1), axis=1)
    # number the cells in the order of their first epoch
    _, first = np.unique(lab, return_index=True)
    order = np.argsort(first)
    remap = np.empty(k, int)
    remap[np.unique(lab)[order]] = np.arange(len(order))
    return remap[lab]


def coverage_gap_m(track: CalibTrack, bounds_xy, q: float = CV_COVERAGE_Q, step_m: float = 0.25) -> float:
    """How far the site is from its calibration: the ``q`` quantile, over a raster of the site's bounds,
    of the distance to the nearest calibration position, m."""
    from scipy.spatial import cKDTree

    gx, gy = raster(bounds_xy, step_m)
    g = np.stack(np.meshgrid(gx, gy, indexing="ij"), -1).reshape(-1, 2)
    d, _ = cKDTree(track.xy_m).query(g)
    return float(np.quantile(d, q))


def cv_folds(track: CalibTrack, *, max_folds: int = 4, n_cells: int = CV_CELLS, buffer_m: float = CV_BUFFER_M,
             lead_in_s: float = CV_LEAD_IN_S, bounds_xy=None) -> tuple[list[Fold], str]:
    """The folds of leave-one-out cross-validation, none of which shares positions between what it learns
    from and what it scores, and their kind ("session", or "spatial cell" with its buffer).

    Several sessions (recorded on different days or runs): leave whole sessions out
    (:func:`session_folds`). One session, a walk that revisits places or a static survey: leave one
    spatial cell out (:func:`spatial_cells`), and learn only from the epochs farther than ``buffer_m``
    from every epoch of that cell; the filter starts ``lead_in_s`` before each visit of the cell and is
    scored in the cell. With the site's ``bounds_xy`` the buffer grows to :func:`coverage_gap_m`: a
    calibration that covers part of the site is scored as far from its training positions as the rest
    of the site is from the calibration.
    """
    M = len(track)
    by_session = session_folds(track, max_folds)
    if by_session is not None:
        folds = [Fold(by_session != f, by_session == f, by_session == f) for f in range(int(by_session.max()) + 1)]
        return folds, "session"
    from scipy.spatial import cKDTree

    cell = spatial_cells(track.xy_m, n_cells)
    if bounds_xy is not None:
        buffer_m = max(buffer_m, coverage_gap_m(track, bounds_xy))
    folds = []
    for f in range(int(cell.max()) + 1):
        test = cell == f
        dist, _ = cKDTree(track.xy_m[test]).query(track.xy_m, distance_upper_bound=buffer_m + 1e-9)
        # an epoch is tracked when a test epoch of its session follows within lead_in_s
        t_next = np.full(M, np.inf)
        nxt = np.inf
        for i in range(M - 1, -1, -1):
            if i < M - 1 and track.session[i + 1] != track.session[i]:
                nxt = np.inf
            if test[i]:
                nxt = track.t_s[i]
            t_next[i] = nxt
        folds.append(Fold(~test & ~(dist <= buffer_m), test, test | (t_next - track.t_s <= lead_in_s)))
    return folds, f"spatial cell ({buffer_m:.1f} m buffer)"


@dataclass(frozen=True)
class LosNlosModel:
    """Per-anchor RSSI densities of the two classes (the filter engine's PFL-N and PFL-NC).

    LOS (``los``): rssi = a_k - 10 gamma_k log10(d / d0) + e, e ~ N(0, sigma_k^2).
    NLOS: the same minus an extra loss L ~ Exp(mean nlos_db_k) (walls and
    bodies only weaken the signal): an exponentially modified Gaussian.
    los_share_k: the LOS share of the calibration readings. (K,) each.
    """

    los: PathLoss
    nlos_db: np.ndarray
    los_share: np.ndarray

    def to_dict(self) -> dict:
        pl = self.los
        cols = {"a_dbm": pl.a_dbm, "gamma": pl.gamma, "sigma_db": pl.sigma_db, "nlos_db": self.nlos_db,
                "los_share": self.los_share}
        return {k: np.round(v, 5).tolist() for k, v in cols.items()} | {"d0_m": pl.d0_m}

    @classmethod
    def from_dict(cls, d: dict) -> "LosNlosModel":
        return cls(PathLoss.from_dict({k: d[k] for k in _PATHLOSS_KEYS}), np.asarray(d["nlos_db"], float),
                   np.asarray(d["los_share"], float))


def log_emg(r, mu, sigma, lam):
    """log density of r = mu - L + e, e ~ N(0, sigma^2), L ~ Exp(mean lam) >= 0 (elementwise):
    -log lam + (r - mu) / lam + sigma^2 / (2 lam^2) + log Phi((mu - r) / sigma - sigma / lam)."""
    from scipy.special import log_ndtr

    return (-np.log(lam) + (r - mu) / lam + sigma**2 / (2.0 * lam**2)
            + log_ndtr((mu - r) / sigma - sigma / lam))


def fit_los_nlos(rssi_dbm: np.ndarray, distance_m: np.ndarray, los: np.ndarray, d0_m: float = D0_M,
                 fallback: PathLoss | None = None) -> LosNlosModel:
    """Maximum likelihood of :class:`LosNlosModel` per anchor, the labels known (walls' geometry or the
    calibration's own): LOS readings score the Gaussian, NLOS ones the exponentially modified Gaussian.

    rssi_dbm, distance_m, los: (M, K); NaN RSSI = not heard. An anchor with
    fewer than MIN_READINGS readings of either class takes ``fallback`` with a
    6 dB NLOS loss.
    """
    from scipy.optimize import minimize

    K = rssi_dbm.shape[1]
    out = {k: np.zeros(K) for k in ("a", "g", "s", "l", "p")}
    for k in range(K):
        ok = np.isfinite(rssi_dbm[:, k])
        r, u, c = rssi_dbm[ok, k], -10.0 * log_distance(distance_m[ok, k], d0_m), los[ok, k]
        out["p"][k] = float(np.mean(c)) if ok.any() else 0.5
        if c.sum() < MIN_READINGS or (~c).sum() < MIN_READINGS:
            if fallback is None:
                raise ValueError(f"anchor {k}: {int(c.sum())} LOS and {int((~c).sum())} NLOS readings, need "
                                 f">= {MIN_READINGS} of each for the LOS/NLOS fit")
            out["a"][k], out["g"][k], out["s"][k], out["l"][k] = (fallback.a_dbm[k], fallback.gamma[k],
                                                                   fallback.sigma_db[k], 6.0)
            continue
        A = np.column_stack([np.ones_like(u), u])
        th0, *_ = np.linalg.lstsq(A[c], r[c], rcond=None)
        s0 = max(float(np.std(r[c] - A[c] @ th0)), 1.0)
        l0 = max(float(np.mean(A[~c] @ th0 - r[~c])), 1.0)

        def nll(x):
            a, g, ls, ll = x
            mu = a + g * u
            s, lam = math.exp(ls), math.exp(ll)
            lp = np.where(c, -0.5 * ((r - mu) / s) ** 2 - ls - 0.5 * math.log(2 * math.pi),
                          log_emg(r, mu, s, lam))
            return -float(lp.sum())

        res = minimize(nll, [th0[0], th0[1], math.log(s0), math.log(l0)], method="L-BFGS-B",
                       bounds=[(-120, 0), (0.1, 8.0), (math.log(0.5), math.log(30.0)), (math.log(0.5), math.log(40.0))])
        a, g, ls, ll = res.x
        out["a"][k], out["g"][k], out["s"][k], out["l"][k] = a, g, math.exp(ls), math.exp(ll)
    return LosNlosModel(PathLoss(out["a"], out["g"], out["s"], d0_m), out["l"], out["p"])
