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
   count the model deploys, and score the RMSE. Every candidate spec is
   screened at a coarse log grid of temperatures, the close ones refined to a
   factor 2 over 1-64; the uncalibrated default (``default_spec`` on the site
   file's parameters, nothing learned) is scored on the same folds. The
   choice is the one-standard-error rule (:func:`one_se_choice`): the simplest
   candidate, the uncalibrated default first, whose mean held-out RMSE is
   within one standard error of the best. The covariance scale is then set
   from the chosen one's held-out errors so the 2-sigma ellipse holds 86.5 %
   of the truths (its chi-square share) where the tag moved; a calibration
   that stood still may only widen it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from blepos.engine import TWO_SIGMA_COVERAGE, WALKING_Q_M2PS3, Engine, EngineParams, Geometry, parse_spec
from blepos.engine.fit import (CalibTrack, cv_folds, fit_anchor_pathloss, fit_floor_loss, fit_los_nlos,
                               fit_radio_map, fit_wall_loss, motion_noise_q)
from blepos.engine.spec import default_spec
from blepos.core.metrics import mahalanobis2
from blepos.engine.tracker import Tracker, run_track

__all__ = ["candidate_specs", "choose", "complexity", "cross_validate", "learn_params", "one_se_choice", "score_track"]

TEMPERATURE_RANGE = (1.0, 64.0)
SCREEN_TEMPERATURE = 8.0  # every candidate is screened here (the middle of the range, in factors of 2)
COARSE_TEMPERATURES = (2.0, 8.0, 32.0)  # the finalists' coarse grid, a factor 4 apart; then a factor 2 around the best
SCREEN_SE = 2.0  # specs within this many standard errors of the best screening RMSE go on
MAX_FINALISTS = 3
MAX_REFINED = 2  # of the finalists, the best ones refined to a factor 2
CV_CLASSIFIER_POINTS = 600  # GPC training points per fold (the model file's classifier takes 1,000)
CV_RUNS = 1
MIN_MOVING = 200  # held-out moving epochs (x runs) needed to narrow the covariance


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
    """The specs cross-validation compares: dB-domain filters, with the site's walls when it has them."""
    walls = len(site.walls) > 0
    bases = ["PFL+per-anchor"] + (["PFL+wall-loss+walls"] if walls else [])
    if params.radio_map is not None:
        bases += ["PFL+radio-map"] + (["PFL+radio-map+walls"] if walls else [])
    out = [f"{b}{r}+tuned" for b in bases for r in ("", "+relative")]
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


def complexity(spec: str) -> int:
    """How much a calibrated spec adds to the plain tuned filter, for the one-standard-error rule: one per
    option (``tuned`` aside), one for a base with its own LOS/NLOS fits, one more for the classifier."""
    v = parse_spec(spec)
    return (len(v.options) - int(v.tuned) + int(v.base not in ("PFL", "PFG"))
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


class _FoldRunner:
    """Tracks each fold's held-out epochs with one spec, temperature and parameters, one run at a time,
    and keeps each candidate's per-fold RMSE and squared Mahalanobis errors over its runs."""

    def __init__(self, track: CalibTrack, site, folds, fitted, n_particles: int | None, seed: int):
        self.track, self.g, self.folds, self.fitted = track, Geometry.of_site(site), folds, fitted
        self.n_particles, self.seed = n_particles, seed
        self.runs: dict[tuple, list] = {}  # (spec, T, calibrated) -> [per run: [(rmse, d2, d2m) per fold]]
        self.tracked = [track.rows(f.tracked) for f in folds]
        # each run of consecutive tracked epochs is one filter (a new session)
        self.segments = []
        for f in folds:
            i = np.flatnonzero(f.tracked)
            brk = (np.diff(i) > 1) | (np.diff(track.session[i]) != 0)
            self.segments.append(np.concatenate([[0], np.cumsum(brk)]).astype(int))
        self.scored = [f.test[f.tracked] for f in folds]
        self.moving = [moving(t)[m] for t, m in zip(self.tracked, self.scored)]

    def n_runs(self, key) -> int:
        return len(self.runs.get(key, ()))

    def run(self, spec: str, T: float, calibrated: bool, default_params: EngineParams | None = None) -> None:
        key = (spec, float(T), calibrated)
        r = self.n_runs(key)
        per_fold = []
        for f, (params, clf) in enumerate(self.fitted):
            params = params if calibrated else default_params
            params.temperature = float(T)
            uses_c = parse_spec(spec).uses_classifier and clf is not None and calibrated
            eng = Engine(spec, params, self.g, n_particles=self.n_particles, p_los=clf.p_los if uses_c else None)
            tr = Tracker.from_engine(eng, np.random.default_rng([self.seed, f, r]))
            test = self.tracked[f]
            curves = None
            if uses_c:
                def curves(m, ok, clf=clf, rssi=test.rssi_dbm):
                    return clf.curves(rssi[m, ok]), clf.surface.distance_grid
            est, cov = run_track(tr, test.t_s, test.rssi_dbm, 1, self.segments[f], curves_fn=curves)
            sc = self.scored[f]
            s = score_track(est[:, sc], cov[:, sc], test.xy_m[sc], self.moving[f])
            per_fold.append((s["rmse_m_mean"], s["_d2"], s["_d2_moving"]))
        self.runs.setdefault(key, []).append(per_fold)

    def row(self, key) -> dict:
        spec, T, calibrated = key
        rm = np.array([[x[0] for x in run] for run in self.runs[key]]).mean(0)  # per fold, over runs
        se = float(rm.std(ddof=1) / math.sqrt(len(rm))) if len(rm) > 1 else 0.0
        return {"spec": spec, "temperature": T, "calibrated": calibrated, "runs": self.n_runs(key),
                "rmse_m_per_fold": [round(float(x), 3) for x in rm], "rmse_m_mean": round(float(rm.mean()), 4),
                "rmse_m_se": round(se, 4)}

    def held(self, key) -> tuple[np.ndarray, np.ndarray]:
        runs = self.runs[key]
        return (np.concatenate([x[1] for run in runs for x in run]),
                np.concatenate([x[2] for run in runs for x in run]))


def cross_validate(track: CalibTrack, site, specs: list[str], *, temperatures=None, n_particles: int | None = None,
                   n_runs: int = CV_RUNS, seed: int = 0, uncalibrated: bool = True, log=print) -> dict:
    """Held-out RMSE of each spec and temperature on folds that share no positions (see the module
    docstring), the uncalibrated default among the candidates, and the one-standard-error choice.

    ``temperatures`` None screens every spec at :data:`SCREEN_TEMPERATURE`; the specs within
    :data:`SCREEN_SE` standard errors of the best (at most :data:`MAX_FINALISTS`) run over
    :data:`COARSE_TEMPERATURES`, and the best :data:`MAX_REFINED` of them a factor 2 either side of
    their best (so 1-64 in factors of 2), each finalist ``n_runs`` runs at its best; a tuple runs every
    spec at each of those temperatures, ``n_runs`` runs each. ``n_particles`` None: the
    count the model deploys (``EngineParams.n_particles``).

    Returns {"folds", "fold_of", "n_particles", "table": [row per spec and temperature, and the
    uncalibrated default], "candidates", "chosen", "best", "uncalibrated", "calibration_pays",
    "classifier", "cov_scale", "time_s"}; a row is {spec, temperature, calibrated, runs,
    rmse_m_per_fold, rmse_m_mean, rmse_m_se}.
    """
    t0 = time.perf_counter()
    folds, kind = cv_folds(track, bounds_xy=Geometry.of_site(site).bounds_xy)
    need_c = any(parse_spec(s).uses_classifier for s in specs)
    radio = any("radio-map" in s for s in specs)
    fitted, kept = [], []
    for f, fold in enumerate(folds):
        train = track.rows(fold.train)
        try:
            params = learn_params(train, site, radio_map=radio)
        except ValueError as exc:
            log(f"  fold {f + 1}/{len(folds)} left out: {exc}")
            continue
        clf = _fold_classifier(train, site, params, seed + f) if need_c else None
        fitted.append((params, clf))
        kept.append(fold)
        if need_c:
            log(f"  fold {f + 1}/{len(folds)}: classifier trained on {len(train)} epochs"
                + ("" if clf is None else f", AUC {clf.summary['auc']:.3f} on its training points"))
    note = None
    if len(kept) < 2:  # nothing calibrated can be validated: only the default is scored, on every fold
        note = (f"{len(kept)} of {len(folds)} folds left enough calibration to learn from: record more (another "
                "session, or a walk over more of the site)")
        log(f"  {note}")
        kept, fitted, specs = folds, [(None, None)] * len(folds), []
    runner = _FoldRunner(track, site, kept, fitted, n_particles, seed)
    n_part = n_particles or (fitted[0][0] or EngineParams.from_site(site)).n_particles
    log(f"  {len(kept)} folds by {kind}, {n_part} particles; held-out RMSE (mean +/- s.e. over folds):")

    def show(key, note=""):
        r = runner.row(key)
        name = r["spec"] if r["calibrated"] else f"{r['spec']} (uncalibrated)"
        log(f"  {name:44s} T={r['temperature']:<4g} {r['rmse_m_mean']:.3f} +/- {r['rmse_m_se']:.3f} m "
            f"(per fold {r['rmse_m_per_fold']}, {r['runs']} run{'s' if r['runs'] > 1 else ''}){note}")

    def best_key(spec):
        keys = [k for k in runner.runs if k[0] == spec and k[2]]
        return min(keys, key=lambda k: runner.row(k)["rmse_m_mean"])

    if temperatures is not None:
        for spec in specs:
            for T in temperatures:
                for _ in range(n_runs):
                    runner.run(spec, T, True)
                show((spec, float(T), True))
        finalists = list(specs)
    else:
        for spec in specs:  # screen every spec at one temperature
            runner.run(spec, SCREEN_TEMPERATURE, True)
            show((spec, SCREEN_TEMPERATURE, True))
        rows = sorted((runner.row(best_key(s)) for s in specs), key=lambda r: r["rmse_m_mean"])
        limit = rows[0]["rmse_m_mean"] + SCREEN_SE * rows[0]["rmse_m_se"] if rows else 0.0
        finalists = [r["spec"] for r in rows if r["rmse_m_mean"] <= limit][:MAX_FINALISTS]
        lo, hi = TEMPERATURE_RANGE
        for spec in finalists:  # the finalists over the coarse grid
            for T in COARSE_TEMPERATURES:
                if (spec, T, True) not in runner.runs:
                    runner.run(spec, T, True)
                    show((spec, T, True))
        ranked = sorted(finalists, key=lambda s: runner.row(best_key(s))["rmse_m_mean"])
        for spec in ranked[:MAX_REFINED]:  # and the best of them to a factor 2
            T = best_key(spec)[1]
            for T2 in (T / 2.0, T * 2.0):
                if lo <= T2 <= hi and (spec, T2, True) not in runner.runs:
                    runner.run(spec, T2, True)
                    show((spec, T2, True), "  (refined)")
        for spec in finalists:
            key = best_key(spec)
            while runner.n_runs(key) < n_runs:
                runner.run(spec, key[1], True)
    default_key = None
    if uncalibrated or not finalists:
        dp = EngineParams.from_site(site)
        default_key = (parse_spec(default_spec(Geometry.of_site(site))).name, float(dp.temperature), False)
        for _ in range(n_runs):
            runner.run(default_key[0], default_key[1], False, dp)
        show(default_key)
    table = [runner.row(k) for k in runner.runs]
    candidates = [runner.row(best_key(s)) for s in finalists] + ([runner.row(default_key)] if default_key else [])
    chosen, best = one_se_choice(candidates)
    ckey = (chosen["spec"], chosen["temperature"], chosen["calibrated"])
    d2, d2m = runner.held(ckey)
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
    cal = [r for r in table if r["calibrated"]]
    with_c = [r for r in cal if parse_spec(r["spec"]).uses_classifier]
    without = [r for r in cal if not parse_spec(r["spec"]).uses_classifier]
    pays = None
    if with_c and without:
        bc, bw = min(with_c, key=lambda r: r["rmse_m_mean"]), min(without, key=lambda r: r["rmse_m_mean"])
        pays = {"best_with": bc["spec"], "rmse_with_m": bc["rmse_m_mean"], "best_without": bw["spec"],
                "rmse_without_m": bw["rmse_m_mean"], "pays": bool(bc["rmse_m_mean"] < bw["rmse_m_mean"])}
    return {"folds": len(kept), "fold_of": kind, "n_particles": n_part, "n_runs": n_runs,
            "rule": "one standard error: the simplest candidate within one s.e. of the best mean",
            "table": table, "candidates": candidates, "chosen": chosen, "best": best,
            "uncalibrated": runner.row(default_key) if default_key else None,
            "calibration_pays": bool(chosen["calibrated"]), "classifier": pays, "note": note,
            "cov_scale": round(cov_scale, 4), "time_s": round(time.perf_counter() - t0, 1)}


def choose(track: CalibTrack, site, *, specs: list[str] | None = None, seed: int = 0, classifier: bool = True,
           log=print) -> tuple[str, EngineParams, dict]:
    """Learn everything on the whole track, cross-validate the candidates (those with the classifier only
    when ``classifier``: the model file will hold one) and the uncalibrated default, return (spec, params,
    cv): the learned parameters and the chosen spec, or, when calibration does not pay, the default spec
    with the site file's parameters, nothing learned."""
    params = learn_params(track, site, log=log)
    specs = candidate_specs(site, params) if specs is None else [parse_spec(s).name for s in specs]
    specs = [s for s in specs if classifier or not parse_spec(s).uses_classifier]
    if not specs:
        raise ValueError("no candidate spec left (the ones given need the classifier, which is not trained)")
    cv = cross_validate(track, site, specs, seed=seed, log=log)
    if not cv["chosen"]["calibrated"]:
        default = EngineParams.from_site(site)
        default.info = {**default.info, "calibration": "did not pay in cross-validation: the default kept"}
        return cv["chosen"]["spec"], default, cv
    params.temperature = float(cv["chosen"]["temperature"])
    params.cov_scale = float(cv["cov_scale"])
    return cv["chosen"]["spec"], params, cv
