"""`blepos experiment kolakowski`: the paper's filters, their site-aware options and two baselines on real data.

Data: M. Kolakowski, "BLE RSS dataset for fingerprinting radio map
calibration", Zenodo, doi:10.5281/zenodo.5457591, CC BY 4.0 (a furnished flat,
six anchors, a tag at 1.3 m on a LiDAR robot; see
:mod:`blepos.tools.datasets.kolakowski`). Everything is computed from the raw
folder: the calibration set (4,104 robot positions in 4 sessions) trains, the
robot test track (719 rows, 352 s) is only scored.

Pipeline (one function each, called in this order by :func:`run_experiment`):

1. :func:`load_flat`: anchors, walls (layout.csv), both tracks; geometric
   LOS labels (a link is NLOS when the anchor-tag segment crosses a wall).
2. :func:`fit_models`: path loss on all calibration readings (global and per
   anchor, robust soft-L1), the LOS-only fit for reference, and a per-anchor
   multi-wall model (path loss plus an attenuation per wall face crossed).
3. :func:`train_classifier`: the GPC on calibration (RSSI, true distance,
   geometric label), ROC/AUC on a spatially held-out 30 % (whole 1.5 m blocks).
4. :func:`motion_noise_q` (from the calibration trajectories) and
   :func:`tune_temperatures` (leave-one-session-out on the calibration set):
   the only tuned numbers, none from the test track.
5. Baselines (:func:`multilaterate`, :func:`nearest_anchor`) and the filters
   (:func:`run_filter`) on the robot track, ``n_runs`` independent runs each.
6. :func:`write_report`: table.md, results.json, PNG figures.

Spec names: the paper's PFG, PFG-C, PFL, PFL-C (Table I, global path loss,
eqs. 3-4 unchanged), with options appended, each reported on its own:

- ``+per-anchor``: ranges from per-anchor path-loss fits;
- ``+walls``: wall-aware particles (:class:`blepos.core.walls.WallConstraint`:
  a predicted move through a wall is undone) and an initial cloud inside the
  flat's outline;
- ``+tuned``: dt-scaled white-noise-acceleration motion with q from the
  calibration trajectories, 1,000 particles, likelihood spreads from the
  path-loss fit, and the log-likelihood tempered by 1/T (T chosen on the
  calibration sessions) because consecutive readings are strongly correlated;
- ``+wall-loss`` (new measurement model, not the paper's): the expected RSSI
  at each particle includes the fitted attenuation of the walls between it
  and the anchor (log-normal range error = Gaussian in dB);
- ``+radio-map`` (new, fingerprinting-like): the wall-loss mean plus a
  kernel-smoothed map of the calibration residuals;
- ``PFL-M`` (new): per reading, a mixture of the LOS log-normal model and an
  NLOS model in which walls only make RSSI weaker (exponentially distributed
  extra loss), weighted by the classifier's p(LOS | RSSI, particle distance).
"""

from __future__ import annotations

import argparse
import os
import json
import math
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from blepos.engine import fit
from blepos.core import pf
from blepos.core.baselines import multilaterate, nearest_anchor
from blepos.tools.datasets import kolakowski as kol
from blepos.engine import WALKING_Q_M2PS3, Engine, EngineParams, FilterSpec, Geometry, parse_spec
from blepos.engine.fit import CalibTrack, RadioMap, fit_wall_loss
from blepos.engine.fit import WallLoss as WallLossModel
from blepos.engine.learn import WorkerPool, choose, cross_validate, default_workers
from blepos.engine.tracker import Tracker, run_track
from blepos.core.metrics import mean_se, percentiles, roc_auc, roc_curve
from blepos.engine.model import LosModel, train_los_model
from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import D0_M, PathLoss, PathLossFit, fit_pathloss, fit_per_anchor
from blepos.wire.site import Site
from blepos.engine.los_training import spatial_holdout
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = [
    "DEFAULT_TEMPERATURE",
    "Flat",
    "Models",
    "RadioMap",
    "Track",
    "SPECS",
    "WallLossModel",
    "default_data_dir",
    "fit_models",
    "fit_radio_map",
    "fit_wall_loss",
    "load_flat",
    "main",
    "motion_noise_q",
    "multilaterate",
    "nearest_anchor",
    "run_experiment",
    "run_filter",
    "score",
    "train_classifier",
    "tune_temperatures",
]

DATA_ENV = "BLEPOS_KOLAKOWSKI_DIR"
"""The environment variable that names the raw data set's folder (``--data`` overrides it)."""
BOUNDS_SIGMA_M = 0.5  # the localizer's soft floor constraint (blepos.engine.tracker), for every filter
TEMPERATURE_GRID = (2.0, 4.0, 8.0, 16.0)  # the experiment's grid (`blepos train` searches blepos.engine.learn.TEMPERATURE_RANGE)
# The temperature of every tuned spec with --no-tune (otherwise each is chosen by tune_temperatures).
DEFAULT_TEMPERATURE = 16.0
TUNED_PARTICLES = 1000
MOTION_LAG_S = 1.0  # velocity structure function lag for the motion noise q


# --------------------------------------------------------------------------- data


Track = CalibTrack  # rows of one *_df.csv: t_s, xy_m, rssi_dbm (NaN = not heard), session


@dataclass(frozen=True)
class Flat:
    """The flat: site, anchors (K, 3) m, walls (W, 4) m, bounds, tag height, both tracks."""

    site: Site
    anchors_xyz: np.ndarray
    walls: np.ndarray
    bounds_xy: tuple[float, float, float, float]
    height_m: float
    calib: Track
    robot: Track

    def distances(self, xy_m: np.ndarray) -> np.ndarray:
        """3-D anchor-tag distances (M, K), m, for tag positions (M, 2) at the tag height."""
        return anchor_distances(xy_m[:, :1], xy_m[:, 1:], self.height_m, self.anchors_xyz)

    def crossed(self, xy_m: np.ndarray) -> np.ndarray:
        """Wall faces crossed by each anchor-tag link (M, K), int (0 = LOS)."""
        return kol.geometric_labels(self.walls, xy_m, self.anchors_xyz)


def default_data_dir() -> Path | None:
    """The raw data set folder named by BLEPOS_KOLAKOWSKI_DIR, or None when unset or not the data set."""
    env = os.environ.get(DATA_ENV)
    p = Path(env) if env else None
    return p if p is not None and (p / kol.ANCHORS_CSV).is_file() else None


def load_flat(data_dir: str | Path) -> Flat:
    """Read the raw data set folder. Raises kol.DatasetError naming any missing file."""
    data_dir = Path(data_dir)
    missing = kol.missing_files(data_dir)
    if missing:
        raise kol.DatasetError(f"{data_dir} does not look like the Kolakowski data set: missing {missing}")
    site = kol.build_site(data_dir)
    b = site.bounds
    calib_csv = data_dir / kol.CALIBRATION_CSV
    t, xy, rssi = kol.load_track(calib_csv)
    starts = kol._session_starts(calib_csv)
    session = np.searchsorted(starts, np.arange(len(t)), side="right") - 1
    calib = Track(t, xy, rssi, session.astype(int))
    t, xy, rssi = kol.load_track(data_dir / kol.ROBOT_CSV)
    robot = Track(t, xy, rssi, np.zeros(len(t), int))
    return Flat(site, site.anchor_positions(), site.walls_array(), (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m),
                float(site.receiver_height_m), calib, robot)


# --------------------------------------------------------------------------- measurement models
# (the models live in the library: blepos.engine.fit fits them, blepos.engine filters with them)


def fit_radio_map(flat: Flat, wall_loss: WallLossModel, **kw) -> RadioMap:
    """:func:`blepos.engine.fit.fit_radio_map` on the calibration set's residuals from the wall-loss mean."""
    c = flat.calib
    mu = wall_loss.mean_dbm(flat.distances(c.xy_m), flat.crossed(c.xy_m))
    return fit.fit_radio_map(c, c.rssi_dbm - mu, flat.bounds_xy, **kw)


@dataclass
class Models:
    """Everything fitted on the calibration set (see :func:`fit_models`, :func:`train_classifier`)."""

    flat: Flat
    pl_global: PathLossFit  # all calibration readings
    pl_global_los: PathLossFit  # LOS readings only (reference: what the paper's LOS fit gives here)
    pl_anchor: list[PathLossFit]  # per anchor, all readings
    wall_loss: WallLossModel
    sigma_n_m: float  # robust spread of range - true distance (global fit), for the tuned Gaussian likelihood
    motion_q: float  # m^2/s^3
    temperature: float = DEFAULT_TEMPERATURE
    los_model: LosModel | None = None
    radio_map: RadioMap | None = None
    los_nlos: fit.LosNlosModel | None = None
    info: dict = field(default_factory=dict)

    def ranges(self, rssi_dbm: np.ndarray, per_anchor: bool) -> np.ndarray:
        """Path-loss inverse of rssi (M, K) -> ranges (M, K), m (NaN stays NaN)."""
        if per_anchor:
            return np.stack([f.model.range_m(rssi_dbm[:, k]) for k, f in enumerate(self.pl_anchor)], axis=1)
        return self.pl_global.model.range_m(rssi_dbm)

    def sigma_ln(self, per_anchor: bool) -> np.ndarray:
        """Log-normal shape of the range error implied by the fit: sigma_db ln(10) / (10 gamma), (K,)."""
        fits = self.pl_anchor if per_anchor else [self.pl_global] * len(self.pl_anchor)
        return np.array([f.sigma_db * math.log(10.0) / (10.0 * f.model.gamma) for f in fits])


def _pl_dict(f: PathLossFit) -> dict:
    return {"a_dbm": round(f.model.a_dbm, 3), "gamma": round(f.model.gamma, 4), "sigma_db": round(f.sigma_db, 3),
            "a_dbm_se": round(f.a_dbm_se, 3), "gamma_se": round(f.gamma_se, 4), "n": f.n, "d0_m": f.model.d0_m}


def fit_models(flat: Flat, calib: Track | None = None) -> Models:
    """Path loss (global, global LOS-only, per anchor; robust soft-L1 on RSSI vs true 3-D distance), the
    wall-loss model and the motion noise, all from ``calib`` (default: the whole calibration set)."""
    c = flat.calib if calib is None else calib
    d = flat.distances(c.xy_m)
    n = flat.crossed(c.xy_m)
    heard = np.isfinite(c.rssi_dbm)
    ids = np.broadcast_to(np.arange(d.shape[1]), d.shape)
    glob = fit_pathloss(c.rssi_dbm[heard], d[heard], d0_m=D0_M, loss="soft_l1")
    los = heard & (n == 0)
    glob_los = fit_pathloss(c.rssi_dbm[los], d[los], d0_m=D0_M, loss="soft_l1")
    per = fit_per_anchor(ids[heard], c.rssi_dbm[heard], d[heard], d0_m=D0_M, loss="soft_l1", fallback=glob)
    wl = fit_wall_loss(c.rssi_dbm, d, n)
    z = glob.model.range_m(c.rssi_dbm[heard])
    err = z - d[heard]
    sigma_n = float(1.482602218505602 * np.median(np.abs(err - np.median(err))))
    pl = PathLoss(np.array([p.model.a_dbm for p in per.values()]), np.array([p.model.gamma for p in per.values()]),
                  np.array([p.sigma_db for p in per.values()]), D0_M)
    ln = fit.fit_los_nlos(c.rssi_dbm, d, n == 0, D0_M, fallback=pl)
    return Models(flat, glob, glob_los, [per[k] for k in range(d.shape[1])], wl, sigma_n, motion_noise_q(c),
                  los_nlos=ln)


def motion_noise_q(track: Track, lag_s: float = MOTION_LAG_S) -> float:
    """:func:`blepos.engine.fit.motion_noise_q`; a still tag gives the engine's walking default."""
    q = fit.motion_noise_q(track, lag_s)
    return WALKING_Q_M2PS3 if q is None else q


# --------------------------------------------------------------------------- classifier


def train_classifier(flat: Flat, models: Models, *, seed: int = 0, max_train: int = 1000,
                     holdout: float = 0.3) -> tuple[LosModel, dict]:
    """GPC on calibration readings [rssi_dbm, true 3-D distance] -> geometric label (+1 LOS).

    ROC/AUC and p_los (max Youden J) on a held-out ``holdout`` share of whole
    1.5 m blocks of the floor (:func:`blepos.engine.los_training.spatial_holdout`). Also
    reports the AUC on the robot track's readings (geometric labels), for
    information only. Returns (model, info with the ROC curve).
    """
    c = flat.calib
    d = flat.distances(c.xy_m)
    n = flat.crossed(c.xy_m)
    heard = np.isfinite(c.rssi_dbm)
    rows, cols = np.nonzero(heard)
    X = np.column_stack([c.rssi_dbm[rows, cols], d[rows, cols]])
    y = np.where(n[rows, cols] == 0, 1.0, -1.0)
    rng = np.random.default_rng(seed)
    val = spatial_holdout(c.xy_m[rows], rng, holdout)
    t0 = time.perf_counter()
    model = train_los_model(X[~val], y[~val], models.pl_global.model, X_val=X[val], y_val=y[val],
                            max_train=max_train, rng=rng, anchor_pathloss=None,
                            # the published results (docs/results/kolakowski) were made on the full grid;
                            # the training domain (the library's default) is not measured on the flat yet
                            surface_domain="full")
    fit_s = time.perf_counter() - t0
    score_val = model.los_probability(X[val, 0], X[val, 1])
    fpr, tpr, _ = roc_curve(y[val], score_val)
    r = flat.robot
    dr, nr = flat.distances(r.xy_m), flat.crossed(r.xy_m)
    hr = np.isfinite(r.rssi_dbm)
    yr = np.where(nr[hr] == 0, 1.0, -1.0)
    auc_robot = roc_auc(yr, model.los_probability(r.rssi_dbm[hr], dr[hr]))
    info = {
        "n_readings": int(len(y)), "los_share": round(float(np.mean(y > 0)), 4),
        "n_train_pool": int((~val).sum()), "n_held_out": int(val.sum()), "n_train": model.summary["n_train"],
        "auc_held_out": round(float(model.summary["auc"]), 4), "auc_robot_track": round(float(auc_robot), 4),
        "p_los": round(float(model.p_los), 4), "hyperparameters": model.classifier.hyperparameters,
        "ep_converged": bool(model.classifier.converged), "fit_s": round(fit_s, 2),
        # the ROC curve thinned to <= 201 points for the report (the AUC uses all of it)
        "roc_fpr": fpr[_thin(len(fpr))].round(5).tolist(), "roc_tpr": tpr[_thin(len(tpr))].round(5).tolist(),
    }
    return model, info


def _thin(n: int, k: int = 201) -> np.ndarray:
    """Indices of at most k evenly spaced points of n, first and last included."""
    return np.unique(np.linspace(0, n - 1, min(n, k)).round().astype(int))


# --------------------------------------------------------------------------- baselines


# --------------------------------------------------------------------------- filters


def _default_specs() -> list[FilterSpec]:
    paper = ("PFG", "PFG-C", "PFL", "PFL-C")
    out = [parse_spec(b) for b in paper]
    for opt in ("per-anchor", "walls", "tuned"):
        out += [parse_spec(f"{b}+{opt}") for b in paper]
    out += [parse_spec(f"{b}+per-anchor+walls+tuned") for b in paper]
    out += [parse_spec(s) for s in (
        "PFL+wall-loss", "PFL+wall-loss+tuned", "PFL+wall-loss+walls+tuned", "PFL-M+walls+tuned",
        "PFL+per-anchor+relative+tuned", "PFL+wall-loss+walls+relative+tuned", "PFL+radio-map+tuned",
        "PFL+radio-map+walls+tuned", "PFL+radio-map+walls+relative+tuned", "PFL-N+tuned", "PFL-NC+tuned",
        "PFL-N+walls+tuned", "PFL-NC+walls+tuned")]
    return out


SPECS: tuple[FilterSpec, ...] = tuple(_default_specs())
BASELINES = ("multilateration", "multilateration+per-anchor", "nearest-anchor")


def engine_params(models: Models, temperature: float | None = None) -> EngineParams:
    """The library engine's parameters from everything fitted on the calibration set."""
    f = models.flat
    ids = f.site.anchor_ids()
    K = len(ids)
    g = models.pl_global
    glob = PathLoss(np.full(K, g.model.a_dbm), np.full(K, g.model.gamma), np.full(K, g.sigma_db), D0_M)
    per = PathLoss(np.array([p.model.a_dbm for p in models.pl_anchor]),
                   np.array([p.model.gamma for p in models.pl_anchor]),
                   np.array([p.sigma_db for p in models.pl_anchor]), D0_M)
    return EngineParams(ids, glob, per, models.wall_loss, models.radio_map, models.motion_q,
                        models.temperature if temperature is None else temperature, TUNED_PARTICLES,
                        models.sigma_n_m, 1.0, fitted=True, los_nlos=models.los_nlos)


def make_engine(v: FilterSpec, models: Models, n_particles: int | None = None,
                temperature: float | None = None) -> Engine:
    """The library engine for one spec with the experiment's fitted parameters."""
    p_los = float(models.los_model.p_los) if v.uses_classifier and models.los_model is not None else None
    if v.uses_classifier and models.los_model is None:
        raise ValueError(f"{v.name} needs the classifier (train_classifier)")
    return Engine(v, engine_params(models, temperature), Geometry.of_site(models.flat.site),
                  n_particles=n_particles, p_los=p_los)


def _curves_fn(models: Models, rssi: np.ndarray):
    """Epoch m's LOS curves on the surface's distance grid, as the classifier service sends them."""
    lm = models.los_model
    grid = lm.surface.distance_grid

    def curves(m, ok):
        return lm.curves(rssi[m, ok]), grid
    return curves


def run_filter(v: FilterSpec, models: Models, track: Track, n_runs: int, seed: int = 0,
               n_particles: int | None = None, temperature: float | None = None) -> np.ndarray:
    """``n_runs`` independent runs of one spec over a track through the library's Tracker: (R, M, 2) m.

    Estimates are the weighted particle means after each update (before
    resampling). Every epoch is predicted, the first with dt = 0.
    """
    v = parse_spec(v)
    eng = make_engine(v, models, n_particles, temperature)
    tr = Tracker.from_engine(eng, np.random.default_rng(seed))
    curves = _curves_fn(models, track.rssi_dbm) if v.uses_classifier else None
    est, _ = run_track(tr, track.t_s, track.rssi_dbm, n_runs, curves_fn=curves)
    return est


def _spec_runs(v: FilterSpec, models: Models, robot: Track, walk: Track, n_runs: int, seed: int,
               n_particles: int | None, T: float | None) -> tuple[np.ndarray, np.ndarray, float]:
    """One spec's runs on the robot track and on the walk (a pool task): estimates of each, and the robot
    track's seconds."""
    t0 = time.perf_counter()
    est = run_filter(v, models, robot, n_runs, seed, n_particles, T)
    dt = time.perf_counter() - t0
    return est, run_filter(v, models, walk, n_runs, seed, n_particles, T), dt


# --------------------------------------------------------------------------- scores


def score(est: np.ndarray, truth_xy: np.ndarray) -> dict:
    """est (R, M, 2) or (M, 2) vs truth (M, 2): RMSE per run -> mean, s.e.; median and p90 of all errors."""
    est = np.asarray(est, float)
    if est.ndim == 2:
        est = est[None]
    e = np.sqrt(((est - truth_xy[None]) ** 2).sum(-1))  # (R, M)
    rm = np.sqrt((e**2).mean(axis=1))
    m, se = mean_se(rm) if len(rm) > 1 else (float(rm[0]), 0.0)
    pc = percentiles(e.ravel(), (50, 90))
    return {"rmse_m_mean": round(m, 4), "rmse_m_se": round(se, 4), "median_m": round(pc[50], 4),
            "p90_m": round(pc[90], 4), "n_runs": int(e.shape[0]), "n_epochs": int(e.shape[1])}


def tune_temperatures(flat: Flat, specs: list[FilterSpec], *, grid=TEMPERATURE_GRID, seed: int = 0,
                      workers: int = 1, log=print) -> dict:
    """Each tuned spec's likelihood temperature by leave-one-session-out on the calibration set.

    One :func:`blepos.engine.learn.cross_validate` over every tuned spec (what `blepos train` runs): for each
    calibration session, everything is refitted on the other sessions (the classifier too, for the specs
    that use it) and each spec tracks the held-out session with the library's Tracker. The test track is
    not used. Each spec tracks every temperature of ``grid`` on the smallest sessions first and its best
    two on every session (successive halving, :func:`blepos.engine.learn.cross_validate`); the others
    are in ``dropped_temperatures``.
    """
    names = list(dict.fromkeys(v.name for v in specs if v.tuned))
    cv = cross_validate(flat.calib, flat.site, names, temperatures=grid, seed=seed, workers=workers, log=log)
    out: dict[str, dict] = {}
    for name in names:
        rows = [r for r in cv["table"] if r["spec"] == name]
        best = min(rows, key=lambda r: r["rmse_m_mean"])
        out[name] = {"chosen": float(best["temperature"]), "cv_rmse_m": best["rmse_m_mean"],
                     "rmse_m_per_temperature": {f"{r['temperature']:g}": r["rmse_m_mean"] for r in rows},
                     "dropped_temperatures": [r["temperature"] for r in cv["dropped"] if r["spec"] == name]}
    return out


def point_to_path_m(xy: np.ndarray, segments: np.ndarray) -> np.ndarray:
    """Distance of each point (M, 2) to the nearest of the segments (S, 4) = (x0, y0, x1, y1): (M,), m."""
    p0, p1 = segments[:, :2], segments[:, 2:]
    d = p1 - p0
    L2 = np.maximum((d**2).sum(1), 1e-12)
    u = np.clip(((xy[:, None, :] - p0[None]) * d[None]).sum(-1) / L2[None], 0.0, 1.0)
    near = p0[None] + u[..., None] * d[None]
    return np.sqrt(((xy[:, None, :] - near) ** 2).sum(-1)).min(1)


def score_path(est: np.ndarray, segments: np.ndarray) -> dict:
    """The walk: est (R, M, 2) against the reference path; RMSE per run of the distance to the path."""
    est = np.asarray(est, float)
    est = est[None] if est.ndim == 2 else est
    e = np.stack([point_to_path_m(r, segments) for r in est])
    rm = np.sqrt(np.nanmean(e**2, axis=1))
    m, se = mean_se(rm) if len(rm) > 1 else (float(rm[0]), 0.0)
    pc = percentiles(e[np.isfinite(e)], (50, 90))
    return {"path_rmse_m_mean": round(m, 4), "path_rmse_m_se": round(se, 4), "median_m": round(pc[50], 4),
            "p90_m": round(pc[90], 4), "n_runs": int(e.shape[0]), "n_epochs": int(e.shape[1])}


def classifier_generalisation(flat: Flat, *, max_train: int = 1000, n_distance_groups: int = 4,
                              seed: int = 0) -> dict:
    """Leave-one-group-out AUC of the GP classifier on the calibration readings (geometric labels):
    groups are the calibration sessions, then distance bands (quantiles of the true distance). Each band
    is also scored by RSSI alone (higher = LOS), the yardstick at a distance never trained on."""
    c = flat.calib
    d = flat.distances(c.xy_m)
    heard = np.isfinite(c.rssi_dbm)
    rows, cols = np.nonzero(heard)
    X = np.column_stack([c.rssi_dbm[rows, cols], d[rows, cols]])
    y = np.where(flat.crossed(c.xy_m)[rows, cols] == 0, 1.0, -1.0)
    edges = np.quantile(X[:, 1], np.linspace(0, 1, n_distance_groups + 1)[1:-1])
    groups = {"session": c.session[rows], "distance": np.searchsorted(edges, X[:, 1])}
    out: dict = {}
    rng = np.random.default_rng(seed)
    for name, g in groups.items():
        aucs, rssi_aucs = [], []
        for k in np.unique(g):
            tr, te = g != k, g == k
            model = train_los_model(X[tr], y[tr], PathLoss(), max_train=max_train, rng=rng)
            aucs.append(round(float(roc_auc(y[te], model.los_probability(X[te, 0], X[te, 1]))), 4))
            rssi_aucs.append(round(float(roc_auc(y[te], X[te, 0])), 4))
        out[name] = {"auc_per_group": aucs, "auc_mean": round(float(np.mean(aucs)), 4),
                     "rssi_alone_auc_per_group": rssi_aucs, "rssi_alone_auc_mean": round(float(np.mean(rssi_aucs)), 4)}
    out["distance"]["band_edges_m"] = [round(float(e), 3) for e in edges]
    return out


def classifier_pays(methods: dict) -> dict:
    """Best filter with and without the classifier, among those that use no map at run time (the paper's
    setting) and overall: {setting: {best_with, rmse_with_m, best_without, rmse_without_m, reduction_pct}}."""
    out = {}
    for setting, keep in (("no_map", lambda m: not m["uses_map"]), ("overall", lambda m: True)):
        filt = {n: m for n, m in methods.items() if n not in BASELINES and keep(m)}
        w = {n: m for n, m in filt.items() if m["uses_classifier"]}
        wo = {n: m for n, m in filt.items() if not m["uses_classifier"]}
        if w and wo:
            bw = min(w, key=lambda n: w[n]["rmse_m_mean"])
            bo = min(wo, key=lambda n: wo[n]["rmse_m_mean"])
            a, b = w[bw]["rmse_m_mean"], wo[bo]["rmse_m_mean"]
            out[setting] = {"best_with": bw, "rmse_with_m": a, "best_without": bo, "rmse_without_m": b,
                            "reduction_pct": round(100 * (1 - a / b), 1)}
    return out


def calibration_effort(flat: Flat, robot: Track, n_runs: int, seed: int = 0, log=print, workers: int = 1) -> dict:
    """Accuracy against calibration effort, each row the user's flow (`blepos train`'s choice by
    cross-validation on the calibration rows it is given, then the engine's filter on the robot track):
    no calibration (the site file's path loss, the engine's default spec), one session, all four."""
    from blepos.engine import Geometry, default_spec

    rows = {}
    site = flat.site
    cases = [("none: site file's path loss", None), ("1 session (calibration session 1)", flat.calib.session == 0),
             ("all 4 sessions", np.ones(len(flat.calib), bool))]
    for label, keep in cases:
        t0 = time.perf_counter()
        if keep is None:
            spec, params = default_spec(Geometry.of_site(site)), EngineParams.from_site(site)
            n_rows = 0
        else:
            calib = flat.calib.rows(keep)
            spec, params, _ = choose(calib, site, seed=seed, workers=workers, log=lambda s: None)
            n_rows = int(keep.sum())
        params.n_particles = TUNED_PARTICLES
        eng = Engine(spec, params, Geometry.of_site(site))
        est, _ = run_track(Tracker.from_engine(eng, np.random.default_rng(seed)), robot.t_s, robot.rssi_dbm, n_runs)
        rows[label] = {"calibration_rows": n_rows, "spec": spec, **score(est, robot.xy_m),
                       "time_s": round(time.perf_counter() - t0, 1)}
        log(f"calibration effort: {label:36s} {spec:36s} RMSE {rows[label]['rmse_m_mean']:.3f} m")
    return rows


def classifier_diagnostics(models: Models, track: Track, n_random: int = 2000, seed: int = 0) -> dict:
    """Why PFG-C can lose to PFG: eq. 4 versus the Gaussian's peak, evaluated at the true positions.

    Per reading at the truth: the share rejected (p(c | z, x) <= p_los); the
    share whose accepted weight p_c N(z; d, sigma_n) is below p_rand (so the
    reading favours positions where it would be rejected); the peak of
    N(.; d, sigma_n) against p_rand. Per epoch: the share of random floor
    positions that get a higher log-likelihood than the truth (0 = the truth
    wins), for PFG and PFG-C with Table I parameters.
    """
    flat, lm = models.flat, models.los_model
    rng = np.random.default_rng(seed)
    d_true = flat.distances(track.xy_m)
    z = models.ranges(track.rssi_dbm, per_anchor=False)
    out: dict = {}
    for name in ("PFG-C", "PFL-C"):
        cfg = pf.make_config(name, receiver_height_m=flat.height_m, p_los=float(lm.p_los))
        pc = lm.los_probability(track.rssi_dbm, d_true)
        if cfg.likelihood == "gaussian":
            dens = np.exp(-0.5 * ((z - d_true) / cfg.sigma_n_m) ** 2) / (cfg.sigma_n_m * math.sqrt(2 * math.pi))
            peak = 1.0 / (cfg.sigma_n_m * math.sqrt(2 * math.pi))
        else:
            dens = np.exp(-0.5 * ((np.log(z) - np.log(d_true)) / cfg.sigma_ln) ** 2) / (
                z * cfg.sigma_ln * math.sqrt(2 * math.pi))
            peak = float("nan")
        ok = np.isfinite(z)
        out[name] = {
            "p_rand": round(cfg.p_rand_value, 4), "p_los": round(cfg.p_los, 4),
            "share_rejected_at_truth": round(float(np.mean((pc <= cfg.p_los)[ok])), 4),
            "share_accepted_weight_below_p_rand_at_truth": round(float(np.mean((pc * dens < cfg.p_rand_value)[ok])), 4),
        }
        if cfg.likelihood == "gaussian":
            out[name]["gaussian_peak_density"] = round(peak, 4)
    # rank of the truth among random positions, PFG vs PFG-C
    P = rng.uniform([flat.bounds_xy[0], flat.bounds_xy[2]], [flat.bounds_xy[1], flat.bounds_xy[3]], (n_random, 2))
    for name in ("PFG", "PFG-C", "PFL", "PFL-C"):
        eng = make_engine(parse_spec(name), models)
        worse = []
        for m in range(0, len(track), 3):
            ok = np.flatnonzero(np.isfinite(track.rssi_dbm[m]))
            if ok.size == 0:
                continue
            Xq = np.zeros((1, n_random + 1, 4))
            Xq[0, :n_random, 0], Xq[0, :n_random, 2] = P[:, 0], P[:, 1]
            Xq[0, -1, 0], Xq[0, -1, 2] = track.xy_m[m]
            r = track.rssi_dbm[m, ok][None]
            los = None
            if eng.spec.uses_classifier:
                def los(dist, r=r):
                    return lm.los_probability(r[:, None, :], dist)
            ll = eng.loglik(ok[None], np.ones((1, ok.size)), r, np.ones((1, ok.size), bool), los)(Xq)[0]
            worse.append(np.mean(ll[:-1] > ll[-1]))
        out.setdefault("share_of_random_positions_beating_truth", {})[name] = round(float(np.mean(worse)), 4)
    return out


# --------------------------------------------------------------------------- experiment


def run_experiment(data_dir: str | Path, *, n_runs: int = 20, n_epochs: int | None = None,
                   specs: list[FilterSpec] | None = None, tune: bool = True, seed: int = 0,
                   n_particles: int | None = None, effort: bool = True, workers: int | None = None,
                   log=print) -> dict:
    """The whole experiment; returns the results dict (see :func:`write_report`) with estimates in ``_est``.
    ``workers``: processes for the cross-validations and the specs' runs (None: the cores; the numbers do not
    depend on it)."""
    workers = default_workers() if workers is None else max(1, workers)
    t_start = time.perf_counter()
    flat = load_flat(data_dir)
    robot = flat.robot if n_epochs is None else flat.robot.rows(slice(0, n_epochs))
    specs = list(SPECS) if specs is None else specs
    log(f"data: {len(flat.calib)} calibration rows in {len(np.unique(flat.calib.session))} sessions, "
        f"robot track {len(robot)} rows ({robot.t_s[-1] - robot.t_s[0]:.0f} s)")
    models = fit_models(flat)
    c = flat.calib
    crossed_c = flat.crossed(c.xy_m)
    heard_c = np.isfinite(c.rssi_dbm)
    res: dict = {"dataset": {"attribution": kol.ATTRIBUTION, "doi": kol.DOI, "license": "CC BY 4.0"}}
    res["geometry"] = {
        "los_share_calibration": [round(float(x), 4) for x in kol.los_share_per_anchor(crossed_c, heard_c)],
        "los_share_robot": [round(float(x), 4) for x in kol.los_share_per_anchor(flat.crossed(robot.xy_m))],
    }
    res["pathloss"] = {"global_all_readings": _pl_dict(models.pl_global),
                       "global_los_readings": _pl_dict(models.pl_global_los),
                       "per_anchor_all_readings": {a: _pl_dict(f) for a, f in zip(kol.ANCHOR_IDS, models.pl_anchor)},
                       "wall_loss": models.wall_loss.to_dict(), "sigma_n_m_tuned": round(models.sigma_n_m, 3)}
    log(f"path loss (all readings, soft-L1): a = {models.pl_global.model.a_dbm:.2f} dBm, "
        f"gamma = {models.pl_global.model.gamma:.3f}, sigma = {models.pl_global.sigma_db:.2f} dB; "
        f"LOS readings only: gamma = {models.pl_global_los.model.gamma:.3f}")
    need_c = any(v.uses_classifier for v in specs)
    if need_c:
        models.los_model, cinfo = train_classifier(flat, models, seed=seed)
        res["classifier"] = cinfo
        log(f"GPC: {cinfo['n_train']} training points, AUC {cinfo['auc_held_out']:.3f} on {cinfo['n_held_out']} "
            f"spatially held-out readings (robot track: {cinfo['auc_robot_track']:.3f}), p_los {cinfo['p_los']:.3f}")
    if any("radio-map" in v.options for v in specs):
        models.radio_map = fit_radio_map(flat, models.wall_loss)
        log(f"radio map: bandwidth {models.radio_map.bandwidth_m} m (spatial-block CV), "
            f"sigma {np.round(models.radio_map.sigma_db, 2).tolist()} dB")
        res["radio_map"] = {"bandwidth_m": models.radio_map.bandwidth_m,
                            "cv_rmse_db_per_bandwidth": models.radio_map.cv_rmse_db,
                            "sigma_db": [round(float(x), 3) for x in models.radio_map.sigma_db]}
    res["motion"] = {"q_m2ps3": round(models.motion_q, 5), "lag_s": MOTION_LAG_S,
                     "source": "velocity structure function of the calibration trajectories"}
    if tune and any(v.tuned for v in specs):
        log("tuning each spec's likelihood temperature (leave-one-session-out on the calibration set):")
        res["tuning"] = tune_temperatures(flat, specs, seed=seed, workers=workers, log=log)
    else:
        res["tuning"] = {v.name: {"chosen": models.temperature, "from": "DEFAULT_TEMPERATURE (--no-tune)"}
                         for v in specs if v.tuned}
    log(f"motion q {models.motion_q:.4f} m^2/s^3")
    if need_c:
        res["classifier_diagnostics"] = classifier_diagnostics(models, robot)
        if tune:
            res["classifier_generalisation"] = g = classifier_generalisation(flat, seed=seed)
            log(f"GPC leave-one-session-out AUC {g['session']['auc_mean']:.3f}; leave-one-distance-band-out "
                f"{g['distance']['auc_mean']:.3f} (RSSI alone {g['distance']['rssi_alone_auc_mean']:.3f})")

    methods: dict[str, dict] = {}
    est_all: dict[str, np.ndarray] = {}
    A = flat.anchors_xyz
    for name in BASELINES:
        t0 = time.perf_counter()
        if name == "nearest-anchor":
            est = nearest_anchor(robot.rssi_dbm, A)
        else:
            est = multilaterate(models.ranges(robot.rssi_dbm, name.endswith("per-anchor")), A, flat.height_m,
                                flat.bounds_xy)
        methods[name] = {**score(est, robot.xy_m), "time_s": round(time.perf_counter() - t0, 2)}
        est_all[name] = est[None]
        log(f"{name:34s} RMSE {methods[name]['rmse_m_mean']:.3f} m (deterministic)")
    for name in methods:
        methods[name].update(uses_classifier=False, uses_map=False)
    walk_t, _, walk_rssi = kol.load_track(Path(data_dir) / kol.WALK_CSV)
    path = kol.load_reference_path(Path(data_dir))
    walk: dict[str, dict] = {}
    for name in BASELINES:
        est = (nearest_anchor(walk_rssi, A) if name == "nearest-anchor" else
               multilaterate(models.ranges(walk_rssi, name.endswith("per-anchor")), A, flat.height_m, flat.bounds_xy))
        walk[name] = score_path(est, path)
    walk_track = Track(walk_t, np.zeros((len(walk_t), 2)), walk_rssi, np.zeros(len(walk_t), int))
    temps = [res["tuning"].get(v.name, {}).get("chosen") if v.tuned else None for v in specs]
    pool = WorkerPool(min(workers, len(specs)) if workers > 1 else 1)
    try:  # each spec's runs on the robot track and the walk, the specs in parallel (one task each)
        runs = pool.map(_spec_runs, [(v, models, robot, walk_track, n_runs, seed, n_particles, T)
                                     for v, T in zip(specs, temps)])
    finally:
        pool.close()
    for v, T, (est, est_walk, dt) in zip(specs, temps, runs):
        methods[v.name] = {**score(est, robot.xy_m), "time_s": round(dt, 2),
                           "uses_classifier": v.uses_classifier, "uses_map": v.uses_map,
                           **({"temperature": T} if T is not None else {})}
        est_all[v.name] = est
        walk[v.name] = score_path(est_walk, path)
        s = methods[v.name]
        log(f"{v.name:34s} RMSE {s['rmse_m_mean']:.3f} +/- {s['rmse_m_se']:.3f} m, median {s['median_m']:.2f}, "
            f"p90 {s['p90_m']:.2f} ({s['time_s']:.1f} s)")
    filt = [v.name for v in specs]
    best = min(filt, key=lambda k: methods[k]["rmse_m_mean"]) if filt else None
    ml = min(("multilateration", "multilateration+per-anchor"), key=lambda k: methods[k]["rmse_m_mean"])
    if best is not None:
        b, mlr = methods[best]["rmse_m_mean"], methods[ml]["rmse_m_mean"]
        res["target"] = {"best_spec": best, "best_rmse_m": b, "multilateration_baseline": ml,
                         "multilateration_rmse_m": mlr, "reduction_pct": round(100 * (1 - b / mlr), 1),
                         "met": bool(b <= 1.3 and b <= 0.7 * mlr),
                         "rule": "best RMSE <= 1.3 m and >= 30% below the better multilateration"}
    res["methods"] = methods
    res["classifier_pays"] = classifier_pays(methods)
    res["walk"] = walk
    if effort:
        res["calibration_effort"] = calibration_effort(flat, robot, n_runs, seed, log, workers=workers)
    res["settings"] = {"n_runs": n_runs, "n_epochs": len(robot), "seed": seed,
                       "temperature": models.temperature, "tuned_particles": n_particles or TUNED_PARTICLES}
    res["run_time_s"] = round(time.perf_counter() - t_start, 1)
    res["_est"] = est_all
    res["_flat"] = flat
    res["_robot"] = robot
    return res


# --------------------------------------------------------------------------- report

DESCRIPTIONS = {
    "multilateration": "weighted LS per epoch (ESPresense-style), global path loss",
    "multilateration+per-anchor": "the same with per-anchor path loss",
    "nearest-anchor": "position of the strongest anchor",
}


def _describe(name: str) -> str:
    if name in DESCRIPTIONS:
        return DESCRIPTIONS[name]
    v = parse_spec(name)
    if v.base == "PFL-M":
        return "new: LOS/NLOS mixture weighted by the classifier"
    if "wall-loss" in v.options:
        return "new: wall attenuation in the expected RSSI"
    if "radio-map" in v.options:
        return "new: radio map of the calibration set (fingerprinting-like)"
    if v.base == "PFL-N":
        return "new: LOS/NLOS mixture densities, the anchor's LOS share"
    if v.base == "PFL-NC":
        return "new: LOS/NLOS mixture weighted by the classifier over the cloud (docs/classifier.md)"
    return "paper, Table I" if not v.options else ""


def table_markdown(res: dict) -> str:
    """The results as Markdown: a methods table plus the fitted numbers behind it."""
    lines = ["# Kolakowski flat: robot test track", "",
             f"Data: {res['dataset']['attribution']}", "",
             f"Command: `{res.get('command', 'blepos experiment kolakowski')}`; run time {res['run_time_s']} s; "
             f"{res['settings']['n_runs']} independent runs per filter over {res['settings']['n_epochs']} epochs.", "",
             "| method | RMSE mean ± s.e. (m) | median (m) | p90 (m) | note |",
             "|---|---|---|---|---|"]
    for name, s in res["methods"].items():
        se = f" ± {s['rmse_m_se']:.3f}" if s["n_runs"] > 1 else ""
        lines.append(f"| {name} | {s['rmse_m_mean']:.3f}{se} | {s['median_m']:.2f} | {s['p90_m']:.2f} | "
                     f"{_describe(name)} |")
    t = res.get("target")
    if t:
        lines += ["", f"Target (best <= 1.3 m and >= 30 % below multilateration): best {t['best_spec']} "
                      f"{t['best_rmse_m']:.3f} m vs {t['multilateration_baseline']} "
                      f"{t['multilateration_rmse_m']:.3f} m ({t['reduction_pct']:.1f} % lower): "
                      f"**{'met' if t['met'] else 'not met'}**."]
    cg = res.get("classifier_generalisation")
    if cg:
        lines += ["", f"GPC leave-one-group-out AUC on the calibration readings: sessions {cg['session']['auc_per_group']} "
                      f"(mean {cg['session']['auc_mean']:.3f}); distance bands split at {cg['distance']['band_edges_m']} m "
                      f"{cg['distance']['auc_per_group']} against RSSI alone {cg['distance']['rssi_alone_auc_per_group']}."]
    for setting, c in res.get("classifier_pays", {}).items():
        label = "without a map at run time" if setting == "no_map" else "overall"
        lines += ["", f"Classifier, {label}: best with it {c['best_with']} {c['rmse_with_m']:.3f} m, best without "
                      f"{c['best_without']} {c['rmse_without_m']:.3f} m ({c['reduction_pct']:+.1f} % with it)."]
    pl = res["pathloss"]
    g, gl = pl["global_all_readings"], pl["global_los_readings"]
    lines += ["", "Path loss (d0 = 1.78 m, robust soft-L1): all readings a = "
              f"{g['a_dbm']:.2f} dBm, gamma = {g['gamma']:.3f}, sigma = {g['sigma_db']:.2f} dB; LOS readings only "
              f"gamma = {gl['gamma']:.3f} (too flat to range with). Wall loss per face: "
              f"{', '.join(f'{x:.1f}' for x in pl['wall_loss']['wall_db_per_face'])} dB (a1..a6)."]
    if "classifier" in res:
        c = res["classifier"]
        lines += [f"GPC: AUC {c['auc_held_out']:.3f} on {c['n_held_out']} spatially held-out calibration readings "
                  f"(robot track {c['auc_robot_track']:.3f}); p_los = {c['p_los']:.3f}."]
    tu = res["tuning"]
    temps = ", ".join(f"{k} T={v['chosen']:g}" for k, v in tu.items())
    lines += [f"Tuned filters: motion q = {res['motion']['q_m2ps3']:.4f} m²/s³ (calibration trajectories); "
              f"likelihood temperature per spec by leave-one-session-out on the calibration set (the classifier "
              f"retrained per fold for the specs that use it): {temps}."]
    if res.get("walk"):
        lines += ["", "## The walk (tests/test_walk_df.csv)", "",
                  "A person walking, scored as the distance of each estimate to the reference path "
                  "(tests/path_reference.csv): a lower bound of the error, since the truth along the path is "
                  "not known.", "", "| method | path distance RMSE ± s.e. (m) | median (m) | p90 (m) |",
                  "|---|---|---|---|"]
        for name, w in res["walk"].items():
            se = f" ± {w['path_rmse_m_se']:.3f}" if w["n_runs"] > 1 else ""
            lines.append(f"| {name} | {w['path_rmse_m_mean']:.3f}{se} | {w['median_m']:.2f} | {w['p90_m']:.2f} |")
    if res.get("calibration_effort"):
        lines += ["", "## Accuracy against calibration effort (robot track)", "",
                  "Each row is the user's flow: `blepos train` on the calibration rows given (its cross-validation "
                  "chooses the spec and temperature), then that filter.", "",
                  "| calibration | rows | spec chosen | RMSE ± s.e. (m) | median (m) | p90 (m) |", "|---|---|---|---|---|---|"]
        for label, r in res["calibration_effort"].items():
            lines.append(f"| {label} | {r['calibration_rows']} | {r['spec']} | {r['rmse_m_mean']:.3f} ± "
                         f"{r['rmse_m_se']:.3f} | {r['median_m']:.2f} | {r['p90_m']:.2f} |")
    dg = res.get("classifier_diagnostics")
    if dg:
        g, b = dg["PFG-C"], dg["share_of_random_positions_beating_truth"]
        rejected = 100 * g["share_rejected_at_truth"]
        below = 100 * g["share_accepted_weight_below_p_rand_at_truth"]
        lines += ["", f"Why -C loses here (eq. 4 at the true positions of the track): {rejected:.0f} % of readings are "
                  f"rejected (p(c|z,x) <= p_los); for {below:.0f} % the accepted weight p_c N(z; d, 3 m) is below "
                  f"p_rand = {g['p_rand']:g} (the Gaussian's peak is {g['gaussian_peak_density']:.3f}; PFL-C's "
                  f"p_rand {dg['PFL-C']['p_rand']:.3f}), so particles where a reading looks NLOS outscore the "
                  "truth. Random floor positions beating the truth: "
                  + ", ".join(f"{k} {100 * v:.0f} %" for k, v in b.items()) + "."]
    return "\n".join(lines) + "\n"


def _json_ready(res: dict) -> dict:
    return {k: v for k, v in res.items() if not k.startswith("_")}


def write_report(res: dict, out_dir: str | Path, plots: bool = True, log=print) -> list[Path]:
    """DIR/table.md, DIR/results.json and (with matplotlib) cdf.png, trajectory.png, roc.png."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    written = [out / "table.md", out / "results.json"]
    written[0].write_text(table_markdown(res))
    written[1].write_text(json.dumps(_json_ready(res), indent=1) + "\n")
    if plots:
        try:
            import matplotlib

            matplotlib.use("Agg")
        except ImportError:
            log("matplotlib not installed (pip install 'blepos[plots]'): no figures")
            return written
        written += _plots(res, out)
    return written


def _best_of(res: dict, keep) -> str | None:
    """The filter spec with the lowest mean RMSE among those ``keep(name)`` accepts."""
    names = [n for n, s in res["methods"].items() if n not in BASELINES and keep(n)]
    return min(names, key=lambda n: res["methods"][n]["rmse_m_mean"]) if names else None


def _plot_methods(res: dict) -> list[str]:
    m = res["methods"]
    best = res.get("target", {}).get("best_spec")
    names = ["multilateration", "nearest-anchor", "PFG", "PFG-C", "PFL", "PFL-C",
             _best_of(res, lambda n: "radio-map" not in n), best]
    return [n for n in dict.fromkeys(names) if n in m and n in res["_est"]]


def _plots(res: dict, out: Path) -> list[Path]:
    import matplotlib.pyplot as plt

    flat, robot, est = res["_flat"], res["_robot"], res["_est"]
    files = []
    names = _plot_methods(res)
    fig, ax = plt.subplots(figsize=(6.0, 4.0), dpi=100)
    for n in names:
        e = np.sort(np.sqrt(((est[n] - robot.xy_m[None]) ** 2).sum(-1)).ravel())
        ax.plot(e, np.arange(1, e.size + 1) / e.size, label=f"{n} ({res['methods'][n]['rmse_m_mean']:.2f} m)",
                lw=2.0 if n == res.get("target", {}).get("best_spec") else 1.2)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("CDF over epochs and runs")
    ax.set_xlim(0, 6)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="lower right")
    ax.set_title("Kolakowski flat, robot test track (legend: RMSE)", fontsize=9)
    fig.tight_layout()
    files.append(out / "cdf.png")
    fig.savefig(files[-1])
    plt.close(fig)

    best = res.get("target", {}).get("best_spec")
    physical = _best_of(res, lambda n: "radio-map" not in n)
    show = [n for n in dict.fromkeys(["multilateration", physical, best]) if n in est]
    fig, axes = plt.subplots(1, len(show), figsize=(3.6 * len(show), 3.6), dpi=100, sharey=True, squeeze=False)
    A = flat.anchors_xyz
    for ax, n in zip(axes[0], show):
        for w in flat.walls:
            ax.plot([w[0], w[2]], [w[1], w[3]], color="0.35", lw=1.0)
        ax.scatter(A[:, 0], A[:, 1], marker="^", s=30, color="k", zorder=5)
        for k, a in enumerate(A):
            ax.annotate(kol.ANCHOR_IDS[k], (a[0], a[1]), xytext=(3, 3), textcoords="offset points", fontsize=7)
        ax.plot(robot.xy_m[:, 0], robot.xy_m[:, 1], color="k", lw=1.6, label="truth (LiDAR SLAM)")
        e = est[n][0]
        if n.startswith("multilateration"):
            ax.plot(e[:, 0], e[:, 1], ".", color="tab:orange", ms=2.0, alpha=0.7, label="estimate")
        else:
            ax.plot(e[:, 0], e[:, 1], color="tab:blue", lw=0.9, alpha=0.9, label="estimate (run 0)")
        ax.set_title(f"{n}\nRMSE {res['methods'][n]['rmse_m_mean']:.2f} m", fontsize=8)
        ax.set_aspect("equal")
        ax.set_xlim(flat.bounds_xy[0], flat.bounds_xy[1])
        ax.set_ylim(flat.bounds_xy[2], flat.bounds_xy[3])
        ax.set_xlabel("x (m)", fontsize=8)
        ax.tick_params(labelsize=7)
    axes[0][0].set_ylabel("y (m)", fontsize=8)
    axes[0][0].legend(fontsize=6, loc="lower right")
    fig.tight_layout()
    files.append(out / "trajectory.png")
    fig.savefig(files[-1])
    plt.close(fig)

    if "classifier" in res:
        c = res["classifier"]
        fig, ax = plt.subplots(figsize=(4.0, 4.0), dpi=100)
        ax.plot(c["roc_fpr"], c["roc_tpr"], label=f"AUC {c['auc_held_out']:.3f}")
        ax.plot([0, 1], [0, 1], color="0.6", ls="--", lw=0.8)
        ax.set_xlabel("false positive rate")
        ax.set_ylabel("true positive rate")
        ax.set_title("GPC, spatially held-out 30 %", fontsize=9)
        ax.legend(loc="lower right")
        fig.tight_layout()
        files.append(out / "roc.png")
        fig.savefig(files[-1])
        plt.close(fig)
    return files


# --------------------------------------------------------------------------- CLI


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos experiment kolakowski",
        description="The Kolakowski 2021 flat (real BLE data, CC BY 4.0): fit path loss and the GP classifier on "
                    "the calibration set, then run the four filters, their site-aware options, weighted "
                    "least-squares multilateration and nearest-anchor on the robot test track. Writes "
                    "table.md, results.json and PNG figures.",
    )
    p.add_argument("--data", type=Path, default=None,
                   help=f"the raw data set's folder (default: ${DATA_ENV})")
    p.add_argument("--out", type=Path, default=Path("reports/kolakowski"), help="report folder")
    p.add_argument("--seeds", type=int, default=20, help="independent runs per filter")
    p.add_argument("--epochs", type=int, default=None, help="score only the first N rows of the robot track")
    p.add_argument("--specs", default=None,
                   help="comma-separated filter specs (default: all), e.g. PFL,PFL+wall-loss+walls+tuned")
    p.add_argument("--particles", type=int, default=None, help=f"particles of the tuned filters ({TUNED_PARTICLES})")
    p.add_argument("--no-tune", action="store_true",
                   help=f"skip the leave-one-session-out temperature search, use {DEFAULT_TEMPERATURE:g}")
    p.add_argument("--no-plots", action="store_true")
    p.add_argument("--no-effort", action="store_true",
                   help="skip the calibration-effort table (it runs `blepos train`'s cross-validation twice)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--workers", type=int, default=default_workers(),
                   help="processes for the cross-validations and the filters' runs (the numbers do not depend on it)")
    args = p.parse_args(argv)
    data = args.data if args.data is not None else default_data_dir()
    if data is None:
        print(f"blepos experiment kolakowski: error: no data set: download doi:10.5281/zenodo.5457591 "
              f"(github.com/marckolak/ble-rss-fingerprints-calib2021) and pass --data DIR or set {DATA_ENV}",
              file=sys.stderr)
        return 2
    if args.seeds < 1 or (args.epochs is not None and args.epochs < 2):
        print("blepos experiment kolakowski: error: --seeds must be >= 1 and --epochs >= 2", file=sys.stderr)
        return 2
    try:
        specs = None if args.specs is None else [parse_spec(v) for v in args.specs.split(",") if v]
        res = run_experiment(data, n_runs=args.seeds, n_epochs=args.epochs, specs=specs,
                             tune=not args.no_tune, seed=args.seed, n_particles=args.particles,
                             effort=not args.no_effort, workers=args.workers)
    except (kol.DatasetError, ValueError, OSError) as exc:
        print(f"blepos experiment kolakowski: error: {exc}", file=sys.stderr)
        return 2
    res["command"] = "blepos experiment kolakowski " + " ".join(argv if argv is not None else sys.argv[1:])
    files = write_report(res, args.out, plots=not args.no_plots)
    print(table_markdown(_json_ready(res)))
    print("wrote " + ", ".join(str(f) for f in files))
    return 0
