"""What `blepos train` learns for the filter engine, and how it chooses a spec: cross-validation on the
calibration recording alone.

1. :func:`calib_track`: the recording's scans through the ingest handler
   (the live windows), each epoch paired with the truth at the mean time of
   its window's readings; sessions split at gaps in time.
2. :func:`learn_params`: path loss (global and per anchor), wall loss, radio
   map, motion noise (from the trajectories; a walker's default when the tag
   stood still), range spread.
3. :func:`cross_validate`: folds that share no positions
   (:func:`blepos.engine.fit.cv_folds`: whole sessions, or for one session
   whole spatial cells with a buffer); for each fold, learn on its training
   epochs, track its held-out epochs with the same
   :class:`blepos.engine.tracker.Tracker` the localizer runs, at the particle
   count the model deploys, and score the RMSE. Every candidate spec is screened at one
   temperature, the finalists tried on a coarse log grid and the best two
   refined to a factor 2 over 1-64, each stage by successive halving over
   the folds: a cell (spec, temperature) is tracked on the smallest folds
   first and on the rest only while it is in the running. The uncalibrated
   default (``default_spec`` on the site file's parameters, nothing learned)
   is scored on every fold. The folds' fits and tracks run in worker
   processes (:class:`WorkerPool`, one per core), each task seeded by its
   fold and run, so the numbers do not depend on the worker count. The
   choice is the one-standard-error rule (:func:`one_se_choice`): the simplest
   candidate, the uncalibrated default first, whose mean held-out RMSE is
   within one standard error of the best. The covariance scale is then set
   from the chosen one's held-out errors so the 2-sigma ellipse holds 86.5 %
   of the truths (its chi-square share) where the tag moved; a calibration
   that stood still may only widen it.
"""

from __future__ import annotations

import dataclasses
import math
import multiprocessing
import os
import time
from dataclasses import dataclass

import numpy as np

from blepos.engine import TWO_SIGMA_COVERAGE, WALKING_Q_M2PS3, Engine, EngineParams, Geometry, parse_spec
from blepos.engine.fit import (CalibTrack, cv_folds, fit_anchor_pathloss, fit_floor_loss, fit_los_nlos,
                               fit_radio_map, fit_wall_loss, motion_noise_q)
from blepos.engine.spec import default_spec
from blepos.core.metrics import mahalanobis2
from blepos.engine.tracker import Tracker, run_track

__all__ = ["WorkerPool", "candidate_specs", "choose", "complexity", "cross_validate", "default_workers", "first_rung",
           "learn_params", "one_se_choice", "score_track"]

TEMPERATURE_RANGE = (1.0, 64.0)
SCREEN_TEMPERATURE = 8.0  # every candidate is screened here (the middle of the range, in factors of 2)
COARSE_TEMPERATURES = (2.0, 8.0, 32.0)  # the finalists' coarse grid, a factor 4 apart; then a factor 2 around the best
SCREEN_SE = 2.0  # specs within this many standard errors of the best screening RMSE go on
MAX_FINALISTS = 3
MAX_REFINED = 2  # of the finalists, the best ones refined to a factor 2
RUNG_SHARE = 0.25  # successive halving: every cell is tracked on the smallest folds holding this share of the epochs
SCREEN_KEEP = MAX_FINALISTS + 1  # screened specs that go past the first rung (and any within SCREEN_SE of its best)
TUNE_KEEP = 2  # with a given temperature grid, each spec's best temperatures on the first rung that go on
CV_CLASSIFIER_POINTS = 600  # GPC training points per fold (the model file's classifier takes 1,000)
CV_RUNS = 1
MIN_MOVING = 200  # held-out moving epochs (x runs) needed to narrow the covariance
_LIMITS = None  # a pool worker's BLAS thread limit (kept for the worker's life)


def params_from_readings(anchor_id: np.ndarray, rssi_dbm: np.ndarray, distance_m: np.ndarray, site,
                         log=None) -> EngineParams:
    """Path loss (global and per anchor, all readings) from labelled readings without positions (calib
    lines with true distances): what the engine can learn without a track; defaults elsewhere."""
    index = site.anchor_index()
    ids = site.anchor_ids()
    R = np.full((len(rssi_dbm), len(ids)), np.nan)
    D = np.ones_like(R)
    rows = np.arange(len(rssi_dbm))
    cols = np.array([index[a] for a in anchor_id], int)
    R[rows, cols] = rssi_dbm
    D[rows, cols] = distance_m
    # fit_anchor_pathloss takes positions; with distances known, place each reading at its distance from
    # an anchor moved to the origin at the tag's height
    A = np.zeros((len(ids), 3))
    A[:, 2] = site.receiver_height_m
    xy = np.column_stack([D[rows, cols], np.zeros(len(rows))])
    track = CalibTrack(np.zeros(len(rows)), xy, R, np.zeros(len(rows), int))
    glob, per, notes = fit_anchor_pathloss(track, A, site.receiver_height_m)
    if log:
        for n in notes:
            log(f"  note: {n}")
    return EngineParams(ids, glob, per, fitted=True, info={"source": "calib lines with distances", "notes": notes})


def learn_params(track: CalibTrack, site, *, radio_map: bool = True, temperature: float | None = None,
                 log=None) -> EngineParams:
    """Every parameter the engine's options need, learned from ``track`` (see the module docstring).

    On a site with floors each epoch's distances use its own floor's tag height; with readings across
    floors the path loss is fitted on the same-floor readings, the loss per floor on the others
    (:func:`blepos.engine.fit.fit_floor_loss`), and every later fit sees the readings with that loss
    added back, as the engine's mean subtracts it."""
    g = Geometry.of_site(site)
    A = g.anchors_xyz
    h = track.tag_heights(g.floor_z, g.height_m)
    cross = track.floors_crossed(g.floor_z, g.floor_of(A[:, 2]))
    floor_db = None
    notes = []
    if cross.any():
        same = track.with_rssi(np.where(cross == 0, track.rssi_dbm, np.nan))
        _, per0, _ = fit_anchor_pathloss(same, A, h)
        fl = fit_floor_loss(track.rssi_dbm, per0.mean_dbm(track.distances(A, h)), cross)
        if fl is None:
            floor_db = float(g.floor_db)
            notes.append(f"too few readings across floors: the site's floor loss, {floor_db:g} dB")
        else:
            floor_db, n_cross = fl
            notes.append(f"floor loss {floor_db:.1f} dB per floor from {n_cross} readings across floors")
        track = track.with_rssi(track.rssi_dbm + floor_db * cross)
    glob, per, more = fit_anchor_pathloss(track, A, h)
    notes += more
    d = track.distances(A, h)
    walls = g.walls
    crossed = crossed_walls(site, track)
    wl = fit_wall_loss(track.rssi_dbm, d, crossed, glob.d0_m, fallback=per)
    los_nlos = None
    heard = np.isfinite(track.rssi_dbm)
    if len(walls) and 0 < int((crossed == 0)[heard].sum()) < int(heard.sum()):
        try:
            los_nlos = fit_los_nlos(track.rssi_dbm, d, crossed == 0, glob.d0_m, fallback=per)
        except ValueError as exc:
            notes.append(f"no LOS/NLOS densities: {exc}")
    rm = None
    if radio_map and g.n_floors < 2:  # a radio map is of one floor (the engine refuses it on a site with floors)
        mu = wl.mean_dbm(d, crossed)
        rm = fit_radio_map(track, track.rssi_dbm - mu, g.bounds_xy)
    q = motion_noise_q(track)
    err = glob.range_m(track.rssi_dbm)[heard] - d[heard]
    sigma_n = float(1.482602218505602 * np.median(np.abs(err - np.median(err))))
    info = {"n_epochs": len(track), "n_sessions": int(len(np.unique(track.session))),
            "motion_q_source": "calibration trajectories" if q is not None else
            "walking default (the calibration tag stood still)", "notes": notes}
    if log:
        for n in notes:
            log(f"  note: {n}")
    return EngineParams(g.anchor_ids, glob, per, wl, rm, WALKING_Q_M2PS3 if q is None else float(q),
                        4.0 if temperature is None else temperature, sigma_n_m=max(sigma_n, 0.5), fitted=True,
                        info=info, los_nlos=los_nlos, floor_db=floor_db)


def candidate_specs(site, params: EngineParams) -> list[str]:
    """The specs cross-validation compares: dB-domain filters, with the site's walls when it has them, each
    as learned and with self-calibration on top (which follows an offset, gains or an exponent that
    differ between the calibration and the traffic: another phone, another day)."""
    walls = len(site.walls) > 0
    bases = ["PFL+per-anchor"] + (["PFL+wall-loss+walls"] if walls else [])
    if params.radio_map is not None:
        bases += ["PFL+radio-map"] + (["PFL+radio-map+walls"] if walls else [])
    out = [f"{b}{r}+tuned" for b in bases for r in ("", "+selfcal")]
    default = parse_spec(default_spec(Geometry.of_site(site))).name  # the default spec on the learned parameters
    if default not in [parse_spec(s).name for s in out]:
        out.append(default)
    if params.los_nlos is not None:  # LOS/NLOS densities, without and with the classifier
        out += [f"{b}{w}+tuned" for w in ("", "+walls") for b in ("PFL-N", "PFL-NC")]
    return out


def _labels(track: CalibTrack, site) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classifier inputs of a track's heard readings: X (n, 2) [rssi, true distance], y (+1 LOS), from the
    walls' geometry."""
    g = Geometry.of_site(site)
    d = track.distances(g.anchors_xyz, track.tag_heights(g.floor_z, g.height_m))
    crossed = crossed_walls(site, track)
    heard = np.isfinite(track.rssi_dbm)
    return np.column_stack([track.rssi_dbm[heard], d[heard]]), np.where(crossed[heard] == 0, 1.0, -1.0), heard


def _fold_classifier(train: CalibTrack, site, params: EngineParams, seed: int):
    """The GP classifier of one fold, trained on its training rows only (geometric labels)."""
    from blepos.core.pathloss import PathLoss
    from blepos.engine.model import train_los_model

    X, y, _ = _labels(train, site)
    if len(np.unique(y)) < 2:
        return None
    pl = PathLoss(params.global_pl.a_dbm[0], params.global_pl.gamma[0], d0_m=params.global_pl.d0_m)
    return train_los_model(X, y, pl, max_train=CV_CLASSIFIER_POINTS, rng=np.random.default_rng(seed))


MOVING_MPS = 0.1  # a held-out epoch whose truth moves faster than this calibrates the covariance scale


def moving(track: CalibTrack) -> np.ndarray:
    """Epochs (M,) whose true speed (central differences within a session) exceeds MOVING_MPS."""
    out = np.zeros(len(track), bool)
    for s in np.unique(track.session):
        i = np.flatnonzero(track.session == s)
        if len(i) < 3:
            continue
        t, xy = track.t_s[i], track.xy_m[i]
        v = np.linalg.norm(xy[2:] - xy[:-2], axis=1) / np.maximum(t[2:] - t[:-2], 1e-9)
        out[i[1:-1]] = v > MOVING_MPS
    return out


def score_track(est: np.ndarray, cov: np.ndarray, truth_xy: np.ndarray, moving_mask: np.ndarray | None = None) -> dict:
    """RMSE per run (mean, s.e.), median, p90 and the 2-sigma coverage of est (R, M, 2) against truth (M, 2);
    ``_d2`` the squared Mahalanobis errors (of the ``moving_mask`` epochs in ``_d2_moving``)."""
    e = est - truth_xy[None]
    ok = np.all(np.isfinite(e), axis=-1)
    err = np.sqrt((e**2).sum(-1))
    rm = np.array([math.sqrt(float(np.mean(err[r, ok[r]] ** 2))) for r in range(est.shape[0]) if ok[r].any()])
    d2 = mahalanobis2(e[ok], cov[ok])
    return {"rmse_m_mean": float(rm.mean()), "rmse_m_se": float(rm.std(ddof=1) / math.sqrt(len(rm))) if len(rm) > 1
            else 0.0, "median_m": float(np.median(err[ok])), "p90_m": float(np.percentile(err[ok], 90)),
            "coverage_2sigma": float(np.mean(d2 <= 4.0)), "_d2": d2,
            "_d2_moving": mahalanobis2(e[ok & moving_mask[None]], cov[ok & moving_mask[None]])
            if moving_mask is not None else d2[:0]}


def crossed_walls(site, track: CalibTrack) -> np.ndarray:
    """Walls crossed by each anchor-tag link of the track's epochs: int (M, K) (zeros without walls). On a
    site with floors a link crosses the walls of its tag's floor (and the walls that name no floor); a link
    to another floor also crosses the floors between (:meth:`CalibTrack.floors_crossed`), not counted here."""
    from blepos.core.geometry import walls_crossed

    A = site.anchor_positions()
    xy = track.xy_m
    out = np.zeros((len(xy), len(A)), int)
    if not site.walls:
        return out
    W = site.walls_array()
    on = np.array([w.floor for w in site.walls], object)
    if track.floor is None or len(site.floors) < 2:
        parts = [(np.ones(len(xy), bool), W)]
    else:
        parts = [(track.floor == i, W[np.array([w in (None, f.id) for w in on], bool)])
                 for i, f in enumerate(site.floors)]
    for rows, walls in parts:
        if rows.any() and len(walls):
            p = xy[rows]
            out[rows] = np.stack([walls_crossed(p, np.broadcast_to(A[k, :2], p.shape), walls)
                                  for k in range(len(A))], -1)
    return out


LEARNED_PIECES = {"per-anchor": 1, "wall-loss": 2, "radio-map": 3}
"""What each mean option learns from a calibration beyond the global line, for :func:`complexity`: a line
per anchor; those and a loss per wall; those and a map of the residuals."""


def complexity(spec: str) -> int:
    """How much a calibrated spec learns beyond the plain tuned filter, for the one-standard-error rule: its
    mean's pieces (:data:`LEARNED_PIECES`), one for a base with its own LOS/NLOS fits, one more for the
    classifier. Options that learn nothing from the calibration (``walls``: the site's geometry;
    ``relative``, ``selfcal``: the live traffic's offset) add nothing."""
    v = parse_spec(spec)
    return (sum(LEARNED_PIECES.get(o, 0) for o in v.options) + int(v.base not in ("PFL", "PFG"))
            + int(v.uses_classifier))


def one_se_choice(rows: list[dict]) -> tuple[dict, dict]:
    """(chosen, best) of the candidates ``rows`` (one per spec: its best temperature; the uncalibrated
    default with ``calibrated`` False): the best has the lowest mean held-out RMSE; the chosen is the
    simplest row whose mean is within one standard error of the best's: the uncalibrated default first,
    then the fewest options (:func:`complexity`), then the lowest mean."""
    best = min(rows, key=lambda r: r["rmse_m_mean"])
    limit = best["rmse_m_mean"] + best["rmse_m_se"]
    near = [r for r in rows if r["rmse_m_mean"] <= limit]
    chosen = min(near, key=lambda r: (r["calibrated"], complexity(r["spec"]) if r["calibrated"] else -1,
                                      r["rmse_m_mean"]))
    return chosen, best


def _fit_fold(track: CalibTrack, site, radio: bool, need_c: bool, seed: int):
    """One fold's learned parameters and classifier (None without the classifier specs), or the
    ValueError text when its training epochs are too few to learn from."""
    try:
        params = learn_params(track, site, radio_map=radio)
    except ValueError as exc:
        return None, None, str(exc)
    return params, _fold_classifier(track, site, params, seed) if need_c else None, None


@dataclass(frozen=True)
class _Held:
    """What tracking one fold needs: its tracked epochs, a segment number per epoch (each run of
    consecutive epochs is one filter), and which epochs are scored (the held-out ones) and moving."""

    track: CalibTrack
    segments: np.ndarray
    scored: np.ndarray
    moving: np.ndarray


def _segments(track: CalibTrack, rows: np.ndarray) -> np.ndarray:
    """A segment number per epoch of ``rows`` (indices into ``track``, in time order): a new segment at
    each gap in the rows and each new session."""
    brk = (np.diff(rows) > 1) | (np.diff(track.session[rows]) != 0)
    return np.concatenate([[0], np.cumsum(brk)]).astype(int)


def _track_fold(spec: str, T: float, params: EngineParams, clf, held: _Held, g: Geometry,
                n_particles: int | None, seed) -> tuple[float, np.ndarray, np.ndarray]:
    """One run of one spec at one temperature through one fold's held-out epochs: (RMSE, squared
    Mahalanobis errors, those of the moving epochs). The fold's segments go through one Tracker one after
    the other, each a new target (a +selfcal spec carries what it learned from one to the next); the seed
    alone decides the run. A +selfcal spec starts cold, as ``blepos eval`` and a fresh localizer run it
    (the model file carries nothing it learned)."""
    params = dataclasses.replace(params, temperature=float(T))
    v = parse_spec(spec)
    uses_c = v.uses_classifier and clf is not None
    eng = Engine(spec, params, g, n_particles=n_particles, p_los=clf.p_los if uses_c else None)
    tr = Tracker.from_engine(eng, np.random.default_rng(seed))
    test = held.track
    curves = None
    if uses_c:
        def curves(m, ok, rssi=test.rssi_dbm):
            return clf.curves(rssi[m, ok]), clf.surface.distance_grid
    est, cov = run_track(tr, test.t_s, test.rssi_dbm, 1, held.segments, curves_fn=curves)
    sc = held.scored
    s = score_track(est[:, sc], cov[:, sc], test.xy_m[sc], held.moving)
    return s["rmse_m_mean"], s["_d2"], s["_d2_moving"]


def _worker_init() -> None:
    """A pool worker computes with one BLAS thread: the pool's processes are the parallelism."""
    from threadpoolctl import threadpool_limits

    global _LIMITS
    _LIMITS = threadpool_limits(1)


def default_workers() -> int:
    """Worker processes cross-validation uses by default: the cores this process may run on."""
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


class WorkerPool:
    """The worker processes (``workers`` > 1, spawned, one BLAS thread each) or, with one worker, this
    process; either way a task's result depends on its arguments alone, so the numbers do not depend on
    the worker count."""

    def __init__(self, workers: int):
        self.workers = max(1, int(workers))
        self.ex = None
        if self.workers > 1:
            from concurrent.futures import ProcessPoolExecutor

            self.ex = ProcessPoolExecutor(self.workers, mp_context=multiprocessing.get_context("spawn"),
                                          initializer=_worker_init)

    def map(self, fn, args: list[tuple], done=None) -> list:
        """fn(*a) for each a of args, results in order; done(i) as each finishes."""
        if self.ex is None:
            out = []
            for i, a in enumerate(args):
                out.append(fn(*a))
                if done:
                    done(i)
            return out
        from concurrent.futures import as_completed

        futs = {self.ex.submit(fn, *a): i for i, a in enumerate(args)}
        out = [None] * len(args)
        for fut in as_completed(futs):
            out[futs[fut]] = fut.result()
            if done:
                done(futs[fut])
        return out

    def close(self) -> None:
        if self.ex is not None:
            self.ex.shutdown(cancel_futures=True)


class _FoldRunner:
    """Tracks folds' held-out epochs with one spec, temperature and parameters per cell, in the pool, and
    keeps each cell's per-fold RMSE and squared Mahalanobis errors over its runs."""

    def __init__(self, track: CalibTrack, site, folds, fitted, n_particles: int | None, seed: int, pool: WorkerPool,
                 progress=None):
        self.g, self.fitted, self.n_particles, self.seed, self.pool = Geometry.of_site(site), fitted, n_particles, seed, pool
        self.progress = progress
        self.runs: dict[tuple, dict[int, list]] = {}  # (spec, T, calibrated) -> {fold: [(rmse, d2, d2m) per run]}
        self.held = []
        for f in folds:
            test = track.rows(f.tracked)
            scored = f.test[f.tracked]
            self.held.append(_Held(test, _segments(track, np.flatnonzero(f.tracked)), scored, moving(test)[scored]))
        self.size = np.array([len(h.track) for h in self.held])  # a fold's work: its tracked epochs
        self.F = len(folds)
        self.done_work = 0

    def n_runs(self, key) -> int:
        return min((len(v) for v in self.runs.get(key, {}).values()), default=0) if self.has(key) else 0

    def has(self, key, folds=None) -> bool:
        v = self.runs.get(key, {})
        return all(f in v for f in (range(self.F) if folds is None else folds))

    def run(self, cells, folds=None, n_runs: int = 1, default_params: EngineParams | None = None) -> None:
        """Each cell (spec, T, calibrated) on each of ``folds`` (default: all) up to ``n_runs`` runs."""
        folds = list(range(self.F)) if folds is None else list(folds)
        tasks, args = [], []
        for key in cells:
            spec, T, calibrated = key
            have = self.runs.setdefault(key, {})
            for f in folds:
                params, clf = self.fitted[f]
                if not calibrated:
                    params, clf = default_params, None
                for r in range(len(have.get(f, ())), n_runs):
                    tasks.append((key, f))
                    args.append((spec, T, params, clf, self.held[f], self.g, self.n_particles, [self.seed, f, r]))

        def done(i):
            self.done_work += int(self.size[tasks[i][1]])
            if self.progress:
                self.progress(self.done_work)

        for (key, f), res in zip(tasks, self.pool.map(_track_fold, args, done)):
            self.runs[key].setdefault(f, []).append(res)

    def mean_on(self, key, folds) -> float:
        """Mean RMSE over runs and the given folds (a cell's standing in a rung)."""
        return float(np.mean([np.mean([x[0] for x in self.runs[key][f]]) for f in folds]))

    def se_on(self, key, folds) -> float:
        rm = np.array([np.mean([x[0] for x in self.runs[key][f]]) for f in folds])
        return float(rm.std(ddof=1) / math.sqrt(len(rm))) if len(rm) > 1 else 0.0

    def row(self, key) -> dict:
        spec, T, calibrated = key
        rm = np.array([np.mean([x[0] for x in self.runs[key][f]]) for f in range(self.F)])  # per fold, over runs
        se = float(rm.std(ddof=1) / math.sqrt(len(rm))) if len(rm) > 1 else 0.0
        return {"spec": spec, "temperature": T, "calibrated": calibrated, "runs": self.n_runs(key),
                "rmse_m_per_fold": [round(float(x), 3) for x in rm], "rmse_m_mean": round(float(rm.mean()), 4),
                "rmse_m_se": round(se, 4)}

    def partial_row(self, key) -> dict:
        """A cell dropped before its last folds: its folds and their RMSE only."""
        spec, T, calibrated = key
        folds = sorted(self.runs[key])
        return {"spec": spec, "temperature": T, "calibrated": calibrated, "folds": folds,
                "rmse_m_per_fold": [round(float(np.mean([x[0] for x in self.runs[key][f]])), 3) for f in folds],
                "rmse_m_mean": round(self.mean_on(key, folds), 4)}

    def held_errors(self, key) -> tuple[np.ndarray, np.ndarray]:
        runs = [x for f in range(self.F) for x in self.runs[key][f]]
        return np.concatenate([x[1] for x in runs]), np.concatenate([x[2] for x in runs])


def first_rung(size: np.ndarray) -> list[int]:
    """The folds every cell is tracked on before the hopeless ones are dropped: the smallest folds, at
    least two and at least :data:`RUNG_SHARE` of the tracked epochs; every fold when there are at most
    two (nothing to halve)."""
    if len(size) <= 2:
        return list(range(len(size)))
    order = [int(i) for i in np.argsort(size, kind="stable")]
    out, total = [], float(size.sum())
    for f in order:
        out.append(f)
        if len(out) >= 2 and size[out].sum() >= RUNG_SHARE * total:
            break
    return sorted(out)


def cross_validate(track: CalibTrack, site, specs: list[str], *, temperatures=None, n_particles: int | None = None,
                   n_runs: int = CV_RUNS, seed: int = 0, uncalibrated: bool = True, workers: int | None = None,
                   log=print, progress=None) -> dict:
    """Held-out RMSE of each spec and temperature on folds that share no positions (see the module
    docstring), the uncalibrated default among the candidates, and the one-standard-error choice.

    The cells (spec, temperature) go by successive halving over the folds: every cell of a stage is
    tracked on the first rung (:func:`first_rung`: the smallest folds), and only the ones still in the
    running on the rest. ``temperatures`` None screens every spec at :data:`SCREEN_TEMPERATURE`: the
    best :data:`SCREEN_KEEP` on the first rung, and any within :data:`SCREEN_SE` of its best, go on to
    every fold, and the specs within :data:`SCREEN_SE` standard errors of the best there (at most
    :data:`MAX_FINALISTS`) are the finalists. Each finalist then tries :data:`COARSE_TEMPERATURES`,
    and the best :data:`MAX_REFINED` a factor 2 either side of their best (so 1-64 in factors of 2): a
    new temperature goes on past the first rung only when it beats the spec's best there; each
    finalist ``n_runs`` runs at its best. A tuple of ``temperatures`` runs every spec at each of them
    on the first rung, and each spec's best :data:`TUNE_KEEP` on every fold, ``n_runs`` runs each.
    ``n_particles`` None: the count the model deploys (``EngineParams.n_particles``). ``workers``: the
    processes that fit the folds and track them (None: :func:`default_workers`; the numbers do not
    depend on it). ``progress(stage, done, total)``, if given, is told the work done and the work
    planned (tracked epochs, an estimate until the last stage) as it goes.

    Returns {"folds", "fold_of", "n_particles", "table": [row per spec and temperature tracked on every
    fold, and the uncalibrated default], "dropped": [the cells left after the first rung, with their
    folds], "candidates", "chosen", "best", "uncalibrated", "calibration_pays", "classifier",
    "cov_scale", "workers", "time_s"}; a row is {spec, temperature, calibrated, runs, rmse_m_per_fold,
    rmse_m_mean, rmse_m_se}.
    """
    t0 = time.perf_counter()
    folds, kind = cv_folds(track, bounds_xy=Geometry.of_site(site).bounds_xy)
    need_c = any(parse_spec(s).uses_classifier for s in specs)
    radio = any("radio-map" in s for s in specs)
    workers = default_workers() if workers is None else workers
    pool = WorkerPool(min(workers, max(len(folds), 1)) if workers > 1 else 1)
    try:
        report = progress or (lambda stage, done, total: None)
        report("fitting the folds", 0, len(folds))
        n_fit = [0]

        def fitted_one(i):
            n_fit[0] += 1
            report("fitting the folds", n_fit[0], len(folds))

        fits = pool.map(_fit_fold, [(track.rows(fold.train), site, radio, need_c, seed + f)
                                    for f, fold in enumerate(folds)], fitted_one)
        fitted, kept = [], []
        for f, (fold, (params, clf, err)) in enumerate(zip(folds, fits)):
            if err is not None:
                log(f"  fold {f + 1}/{len(folds)} left out: {err}")
                continue
            fitted.append((params, clf))
            kept.append(fold)
            if need_c:
                log(f"  fold {f + 1}/{len(folds)}: classifier trained on {int(fold.train.sum())} epochs"
                    + ("" if clf is None else f", AUC {clf.summary['auc']:.3f} on its training points"))
        note = None
        if len(kept) < 2:  # nothing calibrated can be validated: only the default is scored, on every fold
            note = (f"{len(kept)} of {len(folds)} folds left enough calibration to learn from: record more "
                    "(another session, or a walk over more of the site)")
            log(f"  {note}")
            kept, fitted, specs = folds, [(None, None)] * len(folds), []
        return _validate(track, site, specs, kept, kind, fitted, note, temperatures, n_particles, n_runs, seed,
                         uncalibrated, pool, log, report, t0)
    finally:
        pool.close()


def _validate(track, site, specs, kept, kind, fitted, note, temperatures, n_particles, n_runs, seed, uncalibrated,
              pool, log, report, t0) -> dict:
    stage = ["screening"]
    runner = _FoldRunner(track, site, kept, fitted, n_particles, seed, pool,
                         progress=lambda done: report(stage[0], done, max(done, plan[0])))
    F, size = runner.F, runner.size
    rung = first_rung(size)
    rest = [f for f in range(F) if f not in rung]
    w_all, w_rung = int(size.sum()), int(size[rung].sum())
    n_part = n_particles or (fitted[0][0] or EngineParams.from_site(site)).n_particles
    log(f"  {len(kept)} folds by {kind}, {n_part} particles, {pool.workers} worker"
        f"{'s' if pool.workers > 1 else ''}; held-out RMSE (mean +/- s.e. over folds):")
    if rest and specs:
        log(f"  every cell is tracked on fold{'s' if len(rung) > 1 else ''} {', '.join(str(f + 1) for f in rung)} "
            f"first ({w_rung} of {w_all} epochs), the rest only for the cells still in the running")
    dropped: list[dict] = []
    # the work planned, in tracked epochs: an estimate (the cells that go past the first rung are not yet
    # known) that becomes exact at the last stage
    n_fin = min(MAX_FINALISTS, len(specs))
    # (a new temperature is taken to go past the first rung half the time)
    w_temp = w_rung + (w_all - w_rung) // 2
    if temperatures is None:
        plan = [len(specs) * w_rung + min(SCREEN_KEEP, len(specs)) * (w_all - w_rung)
                + n_fin * 2 * w_temp + min(MAX_REFINED, n_fin) * 2 * w_temp
                + (max(n_runs - 1, 0) * n_fin + int(uncalibrated)) * w_all]
    else:
        plan = [len(specs) * (len(temperatures) * w_rung + min(TUNE_KEEP, len(temperatures)) * (w_all - w_rung)
                              + max(n_runs - 1, 0) * w_all) + int(uncalibrated) * w_all]

    def show(key, note=""):
        r = runner.row(key)
        name = r["spec"] if r["calibrated"] else f"{r['spec']} (uncalibrated)"
        log(f"  {name:44s} T={r['temperature']:<4g} {r['rmse_m_mean']:.3f} +/- {r['rmse_m_se']:.3f} m "
            f"(per fold {r['rmse_m_per_fold']}, {r['runs']} run{'s' if r['runs'] > 1 else ''}){note}")

    def drop(key, why):
        r = runner.partial_row(key)
        dropped.append({**r, "why": why})
        log(f"  {key[0]:44s} T={key[1]:<4g} {r['rmse_m_mean']:.3f} m on fold{'s' if len(rung) > 1 else ''} "
            f"{', '.join(str(f + 1) for f in rung)}: dropped ({why})")

    def best_key(spec):
        keys = [k for k in runner.runs if k[0] == spec and k[2] and runner.has(k)]
        return min(keys, key=lambda k: runner.row(k)["rmse_m_mean"])

    def replan(later: int) -> None:  # the work done, this stage's, and ``later`` epochs still to come
        plan[0] = runner.done_work + later

    def halve_temperatures(cells, note=""):
        """New temperatures of specs already tracked on every fold: on the first rung, then on the rest
        only when better there than the spec's best so far."""
        cells = [k for k in cells if k not in runner.runs]
        runner.run(cells, rung)
        go = []
        for key in cells:
            inc = best_key(key[0])
            if not rest or runner.mean_on(key, rung) < runner.mean_on(inc, rung):
                go.append(key)
            else:
                drop(key, f"worse there than T={inc[1]:g}")
        runner.run(go)
        for key in go:
            show(key, note)

    if temperatures is not None:
        stage[0] = "temperatures"
        cells = [(s, float(T), True) for s in specs for T in temperatures]
        runner.run(cells, rung)
        go = []
        for s in specs:
            mine = sorted((k for k in cells if k[0] == s), key=lambda k: runner.mean_on(k, rung))
            go += mine[:TUNE_KEEP] if rest else mine
            for k in (mine[TUNE_KEEP:] if rest else []):
                drop(k, f"not among the spec's best {TUNE_KEEP} there")
        replan(len(go) * (w_all - w_rung) + (max(n_runs - 1, 0) * len(go) + int(uncalibrated)) * w_all)
        runner.run(go, n_runs=n_runs)
        for key in go:
            show(key)
        finalists = list(specs)
    else:
        cells = [(s, SCREEN_TEMPERATURE, True) for s in specs]
        runner.run(cells, rung)  # screen every spec at one temperature, on the first rung
        if rest and cells:
            ranked = sorted(cells, key=lambda k: runner.mean_on(k, rung))
            limit = runner.mean_on(ranked[0], rung) + SCREEN_SE * runner.se_on(ranked[0], rung)
            go = [k for i, k in enumerate(ranked) if i < SCREEN_KEEP or runner.mean_on(k, rung) <= limit]
            for k in ranked:
                if k not in go:
                    drop(k, f"not among the best {SCREEN_KEEP} there, nor within {SCREEN_SE:g} s.e. of the best")
        else:
            go = cells
        replan(len(go) * (w_all - w_rung) + n_fin * 2 * w_temp + min(MAX_REFINED, n_fin) * 2 * w_temp
               + (max(n_runs - 1, 0) * n_fin + int(uncalibrated)) * w_all)
        runner.run(go)
        for key in go:
            show(key)
        rows = sorted((runner.row(k) for k in go), key=lambda r: r["rmse_m_mean"])
        limit = rows[0]["rmse_m_mean"] + SCREEN_SE * rows[0]["rmse_m_se"] if rows else 0.0
        finalists = [r["spec"] for r in rows if r["rmse_m_mean"] <= limit][:MAX_FINALISTS]
        lo, hi = TEMPERATURE_RANGE
        stage[0] = "temperatures"
        replan(len(finalists) * 2 * w_temp + min(MAX_REFINED, len(finalists)) * 2 * w_temp
               + (max(n_runs - 1, 0) * len(finalists) + int(uncalibrated)) * w_all)
        halve_temperatures([(s, T, True) for s in finalists for T in COARSE_TEMPERATURES])  # the coarse grid
        ranked = sorted(finalists, key=lambda s: runner.row(best_key(s))["rmse_m_mean"])
        refine = []
        for spec in ranked[:MAX_REFINED]:  # and the best of them to a factor 2
            T = best_key(spec)[1]
            refine += [(spec, T2, True) for T2 in (T / 2.0, T * 2.0) if lo <= T2 <= hi]
        replan(len(refine) * w_temp + (max(n_runs - 1, 0) * len(finalists) + int(uncalibrated)) * w_all)
        halve_temperatures(refine, "  (refined)")
        runner.run([best_key(s) for s in finalists], n_runs=n_runs)
    default_key = None
    stage[0] = "uncalibrated default"
    if uncalibrated or not finalists:
        dp = EngineParams.from_site(site)
        default_key = (parse_spec(default_spec(runner.g)).name, float(dp.temperature), False)
        replan(w_all * n_runs)
        runner.run([default_key], n_runs=n_runs, default_params=dp)
        show(default_key)
    table = [runner.row(k) for k in runner.runs if runner.has(k)]
    candidates = [runner.row(best_key(s)) for s in finalists] + ([runner.row(default_key)] if default_key else [])
    chosen, best = one_se_choice(candidates)
    ckey = (chosen["spec"], chosen["temperature"], chosen["calibrated"])
    d2, d2m = runner.held_errors(ckey)
    # scale the cloud's covariance until the held-out truths fill its 2-sigma ellipse as a Gaussian's
    # would, measured where the tag moved; a calibration that stood still (static points, where the
    # cloud is tighter than in motion) may only widen it; the uncalibrated default keeps its own
    if not chosen["calibrated"]:
        cov_scale = 1.0
    elif len(d2m) >= MIN_MOVING:
        cov_scale = float(np.clip(np.quantile(d2m, TWO_SIGMA_COVERAGE) / 4.0, 0.1, 400.0))
    else:
        cov_scale = float(np.clip(np.quantile(d2, TWO_SIGMA_COVERAGE) / 4.0, 1.0, 400.0)) if len(d2) else 1.0
    chosen = {**chosen, "coverage_2sigma_held_out": round(float(np.mean(d2 <= 4.0 * cov_scale)), 4)
              if len(d2) else None}
    # whether the classifier pays: the best cell with it against the best without, on the folds every
    # calibrated cell was tracked on (the first rung), so a dropped cell counts as well
    cal = [k for k in runner.runs if k[2] and runner.has(k, rung)]
    with_c = [k for k in cal if parse_spec(k[0]).uses_classifier]
    without = [k for k in cal if not parse_spec(k[0]).uses_classifier]
    pays = None
    if with_c and without:
        on = list(range(F)) if not rest else rung
        bc = min(with_c, key=lambda k: runner.mean_on(k, on))
        bw = min(without, key=lambda k: runner.mean_on(k, on))
        a, b = runner.mean_on(bc, on), runner.mean_on(bw, on)
        pays = {"best_with": bc[0], "rmse_with_m": round(a, 4), "best_without": bw[0], "rmse_without_m": round(b, 4),
                "pays": bool(a < b), "folds": [f + 1 for f in on]}
    return {"folds": len(kept), "fold_of": kind, "n_particles": n_part, "n_runs": n_runs,
            "rule": "one standard error: the simplest candidate within one s.e. of the best mean",
            "first_rung": [f + 1 for f in rung], "table": table, "dropped": dropped, "candidates": candidates,
            "chosen": chosen, "best": best, "uncalibrated": runner.row(default_key) if default_key else None,
            "calibration_pays": bool(chosen["calibrated"]), "classifier": pays, "note": note,
            "cov_scale": round(cov_scale, 4), "workers": pool.workers,
            "time_s": round(time.perf_counter() - t0, 1)}


def choose(track: CalibTrack, site, *, specs: list[str] | None = None, seed: int = 0, classifier: bool = True,
           workers: int | None = None, log=print, progress=None) -> tuple[str, EngineParams, dict]:
    """Learn everything on the whole track, cross-validate the candidates (those with the classifier only
    when ``classifier``: the model file will hold one) and the uncalibrated default, return (spec, params,
    cv): the learned parameters and the chosen spec, or, when calibration does not pay, the default spec
    with the site file's parameters, nothing learned. ``workers`` and ``progress``: as
    :func:`cross_validate`'s."""
    params = learn_params(track, site, log=log)
    specs = candidate_specs(site, params) if specs is None else [parse_spec(s).name for s in specs]
    specs = [s for s in specs if classifier or not parse_spec(s).uses_classifier]
    if not specs:
        raise ValueError("no candidate spec left (the ones given need the classifier, which is not trained)")
    cv = cross_validate(track, site, specs, seed=seed, workers=workers, log=log, progress=progress)
    if not cv["chosen"]["calibrated"]:
        default = EngineParams.from_site(site)
        default.info = {**default.info, "calibration": "did not pay in cross-validation: the default kept"}
        return cv["chosen"]["spec"], default, cv
    params.temperature = float(cv["chosen"]["temperature"])
    params.cov_scale = float(cv["cov_scale"])
    return cv["chosen"]["spec"], params, cv
