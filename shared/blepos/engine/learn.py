"""What `blepos train` learns for the filter engine, and how it chooses a spec: cross-validation on the
calibration recording alone.

1. :func:`calib_track`: the recording's scans through the ingest handler
   (the live windows), each epoch paired with the truth at its time;
   sessions split at gaps in time.
2. :func:`learn_params`: path loss (global and per anchor), wall loss, radio
   map, motion noise (from the trajectories; a walker's default when the tag
   stood still), range spread.
3. :func:`cross_validate`: for each candidate spec and temperature, leave
   one fold (a session, or a run of them) out: learn on the rest, track the
   held-out fold with the same :class:`blepos.engine.tracker.Tracker` the localizer
   runs, score the RMSE. The lowest mean RMSE wins; the covariance scale is
   then set from its held-out errors so the 2-sigma ellipse holds 86.5 % of
   the truths (its chi-square share) where the tag moved; a calibration
   that stood still may only widen it.
"""

from __future__ import annotations

import math
import time

import numpy as np

from blepos.engine import TWO_SIGMA_COVERAGE, WALKING_Q_M2PS3, Engine, EngineParams, Geometry, parse_spec
from blepos.engine.fit import (CalibTrack, fit_anchor_pathloss, fit_los_nlos, fit_radio_map, fit_wall_loss,
                               motion_noise_q, session_folds)
from blepos.core.metrics import mahalanobis2
from blepos.engine.tracker import Tracker, run_track

__all__ = ["candidate_specs", "cross_validate", "learn_params", "score_track"]

TEMPERATURES = (4.0, 8.0, 16.0)
CV_CLASSIFIER_POINTS = 600  # GPC training points per fold (the model file's classifier takes 1,000)
CV_PARTICLES = 300
CV_RUNS = 2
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
    """Every parameter the engine's options need, learned from ``track`` (see the module docstring)."""
    g = Geometry.of_site(site)
    A, h = g.anchors_xyz, g.height_m
    glob, per, notes = fit_anchor_pathloss(track, A, h)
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
    if radio_map:
        mu = wl.mean_dbm(d, crossed)
        rm = fit_radio_map(track, track.rssi_dbm - mu, g.bounds_xy)
    q = motion_noise_q(track)
    heard = np.isfinite(track.rssi_dbm)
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
                        info=info, los_nlos=los_nlos)


def candidate_specs(site, params: EngineParams) -> list[str]:
    """The specs cross-validation compares: dB-domain filters, with the site's walls when it has them."""
    walls = len(site.walls) > 0
    bases = ["PFL+per-anchor"] + (["PFL+wall-loss+walls"] if walls else [])
    if params.radio_map is not None:
        bases += ["PFL+radio-map"] + (["PFL+radio-map+walls"] if walls else [])
    out = [f"{b}{r}+tuned" for b in bases for r in ("", "+relative")]
    if params.los_nlos is not None:  # LOS/NLOS densities, without and with the classifier
        out += [f"{b}{w}+tuned" for w in ("", "+walls") for b in ("PFL-N", "PFL-NC")]
    return out


def _labels(track: CalibTrack, site) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Classifier inputs of a track's heard readings: X (n, 2) [rssi, true distance], y (+1 LOS), from the
    walls' geometry."""
    g = Geometry.of_site(site)
    d = track.distances(g.anchors_xyz, g.height_m)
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
    """Walls crossed by each anchor-tag link of the track's epochs: int (M, K) (zeros without walls)."""
    A = site.anchor_positions()
    xy = track.xy_m
    if not site.walls:
        return np.zeros((len(xy), len(A)), int)
    return np.stack([site.walls_crossed(xy, np.broadcast_to(A[k, :2], xy.shape)) for k in range(len(A))], -1)


def cross_validate(track: CalibTrack, site, specs: list[str], *, temperatures=TEMPERATURES,
                   n_particles: int = CV_PARTICLES, n_runs: int = CV_RUNS, seed: int = 0, log=print) -> dict:
    """Leave-one-fold-out RMSE of each spec and temperature (see the module docstring).

    Returns {"folds": n, "table": [{spec, temperature, rmse_m per fold, mean}], "chosen": {...},
    "cov_scale": float}.
    """
    folds = session_folds(track)
    nf = int(folds.max()) + 1
    g = Geometry.of_site(site)
    t0 = time.perf_counter()
    fitted = []
    need_c = any(parse_spec(s).uses_classifier for s in specs)
    for f in range(nf):
        train = track.rows(folds != f)
        params = learn_params(train, site, radio_map=any("radio-map" in s for s in specs))
        clf = _fold_classifier(train, site, params, seed + f) if need_c else None
        fitted.append((params, track.rows(folds == f), clf))
        if need_c:
            log(f"  fold {f + 1}/{nf}: classifier trained on {len(train)} epochs"
                + ("" if clf is None else f", AUC {clf.summary['auc']:.3f} on its training points"))
    table = []
    held: dict[tuple, np.ndarray] = {}
    for spec in specs:
        for T in temperatures:
            rm, d2, d2m = [], [], []
            for f, (params, test, clf) in enumerate(fitted):
                params.temperature = T
                uses_c = parse_spec(spec).uses_classifier and clf is not None
                eng = Engine(spec, params, g, n_particles=n_particles, p_los=clf.p_los if uses_c else None)
                tr = Tracker.from_engine(eng, np.random.default_rng(seed + f))
                curves = None
                if uses_c:
                    def curves(m, ok, clf=clf, rssi=test.rssi_dbm):
                        return clf.curves(rssi[m, ok]), clf.surface.distance_grid
                est, cov = run_track(tr, test.t_s, test.rssi_dbm, n_runs, test.session, curves_fn=curves)
                s = score_track(est, cov, test.xy_m, moving(test))
                rm.append(s["rmse_m_mean"])
                d2.append(s["_d2"])
                d2m.append(s["_d2_moving"])
            row = {"spec": spec, "temperature": T, "rmse_m_per_fold": [round(x, 3) for x in rm],
                   "rmse_m_mean": round(float(np.mean(rm)), 4)}
            held[(spec, T)] = (np.concatenate(d2), np.concatenate(d2m))
            table.append(row)
            log(f"  {spec:36s} T={T:<4g} held-out RMSE {row['rmse_m_mean']:.3f} m  (per fold {row['rmse_m_per_fold']})")
    best = min(table, key=lambda r: r["rmse_m_mean"])
    d2, d2m = held[(best["spec"], best["temperature"])]
    # scale the cloud's covariance until the held-out truths fill its 2-sigma ellipse as a Gaussian's
    # would, measured where the tag moved; a calibration that stood still (static points, where the
    # cloud is tighter than in motion) may only widen it
    if len(d2m) >= MIN_MOVING:
        cov_scale = float(np.clip(np.quantile(d2m, TWO_SIGMA_COVERAGE) / 4.0, 0.1, 400.0))
    else:
        cov_scale = float(np.clip(np.quantile(d2, TWO_SIGMA_COVERAGE) / 4.0, 1.0, 400.0)) if len(d2) else 1.0
    with_c = [r for r in table if parse_spec(r["spec"]).uses_classifier]
    without = [r for r in table if not parse_spec(r["spec"]).uses_classifier]
    pays = None
    if with_c and without:
        bc, bw = min(with_c, key=lambda r: r["rmse_m_mean"]), min(without, key=lambda r: r["rmse_m_mean"])
        pays = {"best_with": bc["spec"], "rmse_with_m": bc["rmse_m_mean"], "best_without": bw["spec"],
                "rmse_without_m": bw["rmse_m_mean"], "pays": bool(bc["rmse_m_mean"] < bw["rmse_m_mean"])}
    return {"folds": nf, "fold_of": "session" if 2 <= len(np.unique(track.session)) <= 4 else "time block",
            "n_particles": n_particles, "n_runs": n_runs, "table": table, "chosen": best, "classifier": pays,
            "cov_scale": round(cov_scale, 4), "time_s": round(time.perf_counter() - t0, 1)}


def choose(track: CalibTrack, site, *, specs: list[str] | None = None, seed: int = 0, classifier: bool = True,
           log=print) -> tuple[str, EngineParams, dict]:
    """Learn everything on the whole track, cross-validate the candidates (those with the classifier only
    when ``classifier``: the model file will hold one), return (spec, params, cv)."""
    params = learn_params(track, site, log=log)
    specs = candidate_specs(site, params) if specs is None else [parse_spec(s).name for s in specs]
    specs = [s for s in specs if classifier or not parse_spec(s).uses_classifier]
    if not specs:
        raise ValueError("no candidate spec left (the ones given need the classifier, which is not trained)")
    cv = cross_validate(track, site, specs, seed=seed, log=log)
    params.temperature = float(cv["chosen"]["temperature"])
    params.cov_scale = float(cv["cov_scale"])
    return cv["chosen"]["spec"], params, cv
