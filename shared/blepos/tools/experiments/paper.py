"""`blepos experiment paper`: the ICRA 2018 experiment end to end on simulated data.

Ghaffari Jadidi, Patel and Valls Miro (ICRA 2018) calibrate a path-loss model
and a GP LOS/NLOS classifier on calibration rounds (Sec. IV-A), then track a
robot through an office of cabins with four SIR filters (Sec. V) and report
Table II. Their data are not public; :mod:`blepos.tools.sim` simulates the set-up
(docs/simulator.md). This module runs the whole pipeline:

1. calibration rounds (seeded) -> least-squares path-loss fit on the LOS
   rounds -> GPC training set: Round I NLOS and Round II LOS, the median of
   each scan's co-timestamped readings (the six co-located beacons), at most
   ``max_train`` points -> EP hyperparameters by marginal likelihood
   (:func:`blepos.engine.model.train_los_model`);
2. ROC and AUC on (a) the raw Round I NLOS + Round II LOS readings and
   (b) all raw readings of both rounds; p_los = the Youden point of (a);
3. ``runs`` independent runs on the office route: each a new simulated day
   (shadowing, fading, people, receiver drops) and new filter seeds; PFG,
   PFG-C, PFL, PFL-C with Table I parameters, each through the localizer's
   :class:`blepos.engine.tracker.Tracker` (the engine the services build, so
   the experiment measures what the live localizer runs): particles uniform
   over the floor at rest at the first scan (global localisation), a
   prediction on every scan (the first with dt = 0), the soft floor
   constraint;
4. Table II: sqrt(CRLB) (:func:`blepos.core.crlb.pcrlb` along the true track with
   the anchors heard in each scan and the filters' prior), RMSE, efficiency
   eta and time per run, mean +/- standard error over the runs;
5. the report folder: table.md, results.csv, results.json and, with the
   `plots` extra, Figs. 1-6 as PNG.

``scenario`` picks the radio (:func:`blepos.tools.sim.scenario_radio`): "harsh"
(the default, the simulator's defaults) or "realistic" (calibrated to the
NLOS statistics of the real Kolakowski flat). Either way a calibration walk
(the whole office route on a day of its own, with its own seed stream, so the
runs' numbers do not change) is measured like the flat's calibration set:
LOS share, residual sigma by class, NLOS extra loss, a GPC's held-out AUC
(:mod:`blepos.tools.sim.statistics`), reported next to the flat's values.

The decision surface is sampled only over the classifier's training domain
(the calibration rounds' RSSI and distance span, 0.5-10.5 m) and is clamped
outside it, which is what the paper's kd-tree of classifier outputs does for
a query outside the stored points (the nearest stored point answers). A
surface evaluated out to 30 m instead extrapolates the GP where it has no
data: there p(LOS) drifts back towards 0.5-0.8 for any RSSI, so weak office
readings (ranges of 40-200 m) were accepted for every particle 15-30 m from
the beacon and their Gaussian likelihood wiped those particles out. With
that surface PFG-C ended 28-280 m off; docs/paper_experiment.md has the
numbers.
"""

from __future__ import annotations

import argparse
import csv
import json
import math
import os
import shlex
import sys
import time
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import asdict, dataclass
from multiprocessing import get_context
from pathlib import Path
from typing import Any

import numpy as np

from blepos.core import pf
from blepos.core.crlb import pcrlb
from blepos.engine import Engine, EngineParams, Geometry
from blepos.engine.tracker import Tracker, run_track
from blepos.core.metrics import mean_se, percentiles, roc_auc, roc_curve
from blepos.engine.model import LosModel, train_los_model
from blepos.core.pathloss import D0_M, PathLoss, PathLossFit, fit_pathloss
from blepos.wire.schemas import ScanReport
from blepos.core.surface import DecisionSurface, training_domain
from blepos.tools.sim import DEFAULT_FAILURES, CalibRound, calibration_rounds, office_site, robot_trajectory
from blepos.tools.sim import SCENARIOS, scenario_radio, simulate_scans
from blepos.tools.sim.statistics import FLAT_TARGETS, TARGET_RANGES, classifier_auc, reading_statistics, survey_readings
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = [
    "PAPER_RMSE_M",
    "SPECS",
    "ExperimentConfig",
    "calibration_survey",
    "co_timestamped_medians",
    "fit_calibration_pathloss",
    "main",
    "one_run",
    "paper_tracker",
    "roc_sets",
    "run_experiment",
    "scan_matrix",
    "summarise",
    "train_classifier",
    "training_domain",
    "training_set",
]

SPECS = tuple(pf.SPECS)  # the paper's four filters, the rows of Table II
# Table II of the paper: RMSE (m) of each filter on the real office run (the shape to meet)
PAPER_RMSE_M = {"PFG": 8.08, "PFG-C": 1.99, "PFL": 4.11, "PFL-C": 3.06}
_THREAD_VARS = ("OPENBLAS_NUM_THREADS", "OMP_NUM_THREADS", "MKL_NUM_THREADS")
FIGURES = {
    "fig1": "fig1_decision_surface.png",
    "fig2": "fig2_trajectories.png",
    "fig3": "fig3_calibration.png",
    "fig4": "fig4_roc.png",
    "fig5": "fig5_error_cdf.png",
    "fig6": "fig6_error_box.png",
}


@dataclass(frozen=True)
class ExperimentConfig:
    """What one experiment runs. ``pathloss``: "fit" (ranges from the calibration fit) or "table1"."""

    runs: int = 100
    seed: int = 0
    length_m: float = 70.0  # the paper's route: about 70 m at 0.2 m/s
    max_train: int = 1000  # the paper: about 1,000 GPC training points
    n_beacons: int = 20
    pathloss: str = "fit"
    surface: str = "training"  # "training": the training domain, clamped outside; "wide": 0-30 m (ablation)
    jobs: int = 2
    figures: bool = True
    scenario: str = "harsh"  # the radio: "harsh" (the simulator's defaults) or "realistic" (the flat's statistics)

    def __post_init__(self) -> None:
        if self.runs < 1:
            raise ValueError(f"runs must be >= 1, got {self.runs}")
        if self.jobs < 1:
            raise ValueError(f"jobs must be >= 1, got {self.jobs}")
        if not self.length_m > 0:
            raise ValueError(f"length_m must be > 0, got {self.length_m}")
        if self.max_train < 10:
            raise ValueError(f"max_train must be >= 10, got {self.max_train}")
        if self.pathloss not in ("fit", "table1"):
            raise ValueError(f"pathloss must be 'fit' or 'table1', got {self.pathloss!r}")
        if self.surface not in ("training", "wide"):
            raise ValueError(f"surface must be 'training' or 'wide', got {self.surface!r}")
        if self.scenario not in SCENARIOS:
            raise ValueError(f"scenario must be one of {SCENARIOS}, got {self.scenario!r}")


# --------------------------------------------------------------------------- calibration -> classifier


def co_timestamped_medians(rnd: CalibRound) -> tuple[np.ndarray, np.ndarray]:
    """One point per scan of a calibration round: the median RSSI (dBm) of the readings sharing
    that time stamp (the co-located beacons) and their mean true distance (m). Both (n_scans,)."""
    t, inv = np.unique(rnd.t_s, return_inverse=True)
    inv = inv.ravel()
    order = np.argsort(inv, kind="stable")
    starts = np.searchsorted(inv[order], np.arange(len(t)))
    rssi = np.array([np.median(g) for g in np.split(rnd.rssi_dbm[order], starts[1:])])
    dist = np.bincount(inv, weights=rnd.distance_m, minlength=len(t)) / np.bincount(inv, minlength=len(t))
    return rssi, dist


def _xy(rssi: np.ndarray, dist: np.ndarray, los: bool) -> tuple[np.ndarray, np.ndarray]:
    return np.column_stack([rssi, dist]), np.full(len(rssi), 1.0 if los else -1.0)


def training_set(rounds: dict[str, CalibRound]) -> tuple[np.ndarray, np.ndarray]:
    """The GPC training set (Sec. IV-A): NLOS from Round I, LOS from Round II, per-scan medians.

    Returns X (n, 2) [rssi_dbm, distance_m] and y (n,) in {-1, +1} (+1 LOS).
    """
    Xn, yn = _xy(*co_timestamped_medians(rounds["round1_nlos"]), los=False)
    Xl, yl = _xy(*co_timestamped_medians(rounds["round2_los"]), los=True)
    return np.vstack([Xn, Xl]), np.concatenate([yn, yl])


def roc_sets(rounds: dict[str, CalibRound]) -> dict[str, tuple[np.ndarray, np.ndarray]]:
    """Raw readings for the ROC: "round1_nlos_round2_los" (a) and "all_rounds" (b), each (X (n, 2), y (n,)).

    Labels are the rounds' geometric LOS labels.
    """

    def raw(names):
        X = np.vstack([np.column_stack([rounds[n].rssi_dbm, rounds[n].distance_m]) for n in names])
        y = np.concatenate([np.where(rounds[n].los, 1.0, -1.0) for n in names])
        return X, y

    return {"round1_nlos_round2_los": raw(["round1_nlos", "round2_los"]),
            "all_rounds": raw(["round1_los", "round1_nlos", "round2_los"])}


def fit_calibration_pathloss(rounds: dict[str, CalibRound], d0_m: float = D0_M) -> PathLossFit:
    """Least-squares log-distance fit (a_dbm, gamma, sigma_db) to the LOS rounds' raw readings, d0 fixed (Table I)."""
    los = [r for r in rounds.values() if np.all(r.los)]
    return fit_pathloss(np.concatenate([r.rssi_dbm for r in los]), np.concatenate([r.distance_m for r in los]),
                        d0_m=d0_m)


@dataclass
class Classifier:
    """The trained model and what the report needs about it."""

    model: LosModel
    X_train: np.ndarray
    y_train: np.ndarray
    roc: dict[str, dict[str, Any]]  # name -> {fpr, tpr, auc, n}
    train_s: float


def train_classifier(rounds: dict[str, CalibRound], pathloss: PathLoss, *, max_train: int,
                     rng: np.random.Generator, surface: str = "training", progress=None) -> Classifier:
    """GPC on :func:`training_set` (EP, marginal-likelihood hyperparameters), ROC (a) and (b) from surface
    lookups, p_los = Youden point of (a).

    surface: "training" samples the decision surface on :func:`training_domain`
    (clamped outside); "wide" on blepos' default grid (-110..-30 dBm, 0-30 m),
    where beyond the calibration distances the GP extrapolates (the ablation
    that shows why the first is needed).
    """
    X, y = training_set(rounds)
    sets = roc_sets(rounds)
    Xa, ya = sets["round1_nlos_round2_los"]
    t0 = time.perf_counter()
    model = train_los_model(X, y, pathloss, X_val=Xa, y_val=ya, threshold="youden", max_train=max_train, rng=rng,
                            surface_kw=training_domain(X) if surface == "training" else {}, progress=progress)
    train_s = time.perf_counter() - t0
    roc = {}
    for name, (Xr, yr) in sets.items():
        score = model.surface.lookup(Xr[:, 0], Xr[:, 1])
        fpr, tpr, _ = roc_curve(yr, score)
        roc[name] = {"fpr": fpr, "tpr": tpr, "auc": roc_auc(yr, score), "n": int(len(yr))}
    clf = model.classifier
    return Classifier(model, clf.X_, clf.y_, roc, train_s)


# --------------------------------------------------------------------------- one run


def scan_matrix(scans: list[ScanReport], anchor_ids: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray]:
    """Scans as arrays: t_s (M,) and rssi_dbm (M, K), NaN where anchor k was not heard in scan m."""
    index = {a: k for k, a in enumerate(anchor_ids)}
    t = np.array([s.t_s for s in scans], dtype=float)
    rssi = np.full((len(scans), len(anchor_ids)), np.nan)
    for m, s in enumerate(scans):
        for r in s.readings:
            rssi[m, index[r.id]] = r.rssi_dbm
    return t, rssi


def paper_tracker(spec: str, site, pathloss: PathLoss, p_los: float, rng: np.random.Generator) -> Tracker:
    """The Tracker the localizer builds for one of the paper's specs on ``site``: Table I parameters, ranges
    from ``pathloss``, the classifier's threshold ``p_los``."""
    ids = site.anchor_ids()
    row = pathloss.rows(len(ids))
    return Tracker.from_engine(Engine(spec, EngineParams(ids, row, row), Geometry.of_site(site), p_los=p_los), rng)


def run_curves(surface: DecisionSurface, rssi_dbm: np.ndarray):
    """Epoch m's LOS curves for :func:`blepos.engine.tracker.run_track`, as the classifier service computes
    them (the surface's slice at each reading's RSSI, on its distance grid): ``curves(m, anchor_idx) ->
    (curves (K, G), grid)``.

    The whole run is sliced off the surface at once, one row per distinct RSSI (BLE reports whole dBm: a
    few dozen rows), and each epoch picks its rows: the same curves as one slice per scan, for less time.
    """
    heard = np.isfinite(rssi_dbm)
    levels, level_of = np.unique(rssi_dbm[heard], return_inverse=True)
    table = surface.slice_at(levels)
    rows = np.zeros(heard.shape, np.intp)
    rows[heard] = level_of.ravel()
    grid = surface.distance_grid

    def curves(m: int, anchor_idx: np.ndarray):
        return table[rows[m, anchor_idx]], grid

    return curves


def filter_run(spec: str, t_s: np.ndarray, rssi_dbm: np.ndarray, site, pathloss: PathLoss,
               surface: DecisionSurface, p_los: float, rng: np.random.Generator) -> tuple[np.ndarray, float]:
    """One filter over one run's scans through :func:`paper_tracker`: estimates (M, 2) m and the time it
    took (s).

    Each scan is one epoch with its raw readings; ranges from ``pathloss``
    (:func:`blepos.engine.tracker.run_track`, clipped to 0.05-1000 m as the
    ingest clips them); PFG-C and PFL-C get each reading's LOS curve
    (:func:`run_curves`), which the Tracker evaluates at every particle's
    distance (eqs. 3-4). The time covers the range conversion, the
    classifier lookups and the filter.
    """
    t0 = time.perf_counter()
    tracker = paper_tracker(spec, site, pathloss, p_los, rng)
    curves = run_curves(surface, rssi_dbm) if tracker.cfg.use_classifier else None
    est, _ = run_track(tracker, t_s, rssi_dbm, curves_fn=curves)
    return est[0], time.perf_counter() - t0


_WORKER: dict[str, Any] = {}


def _init_worker(shared: dict[str, Any], single_thread: bool = True) -> None:
    """Per-process state for :func:`one_run` (site, route, radio, surface, ...). BLAS on one thread."""
    if single_thread:
        for v in _THREAD_VARS:
            os.environ[v] = "1"
        try:
            from threadpoolctl import threadpool_limits

            _WORKER["limits"] = threadpool_limits(1)
        except ImportError:  # pragma: no cover - threadpoolctl is a core dependency
            pass
    _WORKER.update(shared)


def one_run(index: int, seed_seq: np.random.SeedSequence, keep_tracks: bool = False) -> dict[str, Any]:
    """Run ``index``: simulate a new day's scans along the route, run the four filters, score them.

    Uses the state set by :func:`_init_worker`. Random streams: seed_seq.spawn(5)
    -> scans, then one per spec. Returns JSON-able numbers plus per-epoch
    errors (float32) and, with keep_tracks, the true and estimated tracks.
    The bound's prior is the filters': positions uniform over the floor, at
    rest, and the first scan predicted like every other (the per-step Q).
    """
    W = _WORKER
    site = W["site"]
    streams = seed_seq.spawn(1 + len(SPECS))
    scans, truth = simulate_scans(site, W["traj_t_s"], W["traj_xy"], W["radio"], np.random.default_rng(streams[0]))
    t, rssi = scan_matrix(scans, site.anchor_ids())
    true_xy = np.column_stack([np.interp(t, W["traj_t_s"], W["traj_xy"][:, 0]),
                               np.interp(t, W["traj_t_s"], W["traj_xy"][:, 1])])
    b = site.bounds
    heard = np.isfinite(rssi)
    crlb = {lik: pcrlb(true_xy, t, site.anchor_positions(), heard=heard, receiver_height_m=site.receiver_height_m,
                       likelihood=lik, bounds_xy=((b.xmin_m, b.xmax_m), (b.ymin_m, b.ymax_m)),
                       prior_sigma_v_mps=0.0, predict_first=True).sqrt_crlb_m
            for lik in ("gaussian", "lognormal")}
    out: dict[str, Any] = {"index": index, "rmse_m": {}, "time_s": {}, "errors": {}, "sqrt_crlb_m": crlb,
                           "n_scans": int(len(t)), "readings_per_scan": float(heard.sum() / max(len(t), 1)),
                           "los_share": truth.los_share(), "duration_s": float(t[-1] - t[0])}
    tracks = {}
    for v, ss in zip(SPECS, streams[1:]):
        est, dt = filter_run(v, t, rssi, site, W["pathloss"], W["surface"], W["p_los"], np.random.default_rng(ss))
        err = np.linalg.norm(est - true_xy, axis=1)
        out["rmse_m"][v] = float(np.sqrt(np.mean(err**2)))
        out["time_s"][v] = float(dt)
        out["errors"][v] = err.astype(np.float32)
        tracks[v] = est
    if keep_tracks:
        out["tracks"] = {"truth": true_xy, **tracks}
    return out


def _one_run_task(args) -> dict[str, Any]:
    return one_run(*args)


# --------------------------------------------------------------------------- all runs


class RunProgress:
    """A plain-text progress bar over runs on ``stream`` (stderr): rewritten in place on a terminal,
    one line per 10 % otherwise."""

    def __init__(self, total: int, stream=None, width: int = 30):
        self.total = total
        self.stream = stream if stream is not None else sys.stderr
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.width = width
        self.t0 = time.monotonic()
        self.last_decile = -1

    def update(self, done: int) -> None:
        el = time.monotonic() - self.t0
        left = el / done * (self.total - done) if done else float("nan")
        fill = int(round(self.width * done / self.total))
        line = (f"  runs {done:>{len(str(self.total))}}/{self.total} [{'#' * fill}{'.' * (self.width - fill)}] "
                f"{_mmss(el)} elapsed" + (f", ~{_mmss(left)} left" if done < self.total and done else ""))
        if self.tty:
            self.stream.write("\r" + line.ljust(78) + ("\n" if done == self.total else ""))
        else:
            decile = int(10 * done / self.total)
            if decile == self.last_decile:
                return
            self.last_decile = decile
            self.stream.write(line + "\n")
        self.stream.flush()


def _mmss(s: float) -> str:
    if not math.isfinite(s):
        return "--:--"
    return f"{int(s // 60):02d}:{int(s % 60):02d}"


def run_all(shared: dict[str, Any], seeds: list[np.random.SeedSequence], jobs: int,
            progress: RunProgress | None = None) -> list[dict[str, Any]]:
    """Every run (index i with seeds[i]); run 0 keeps its tracks. jobs > 1: a spawn-started process pool,
    one BLAS thread per worker. Results in run order."""
    tasks = [(i, ss, i == 0) for i, ss in enumerate(seeds)]
    results: list[dict[str, Any]] = []
    if jobs == 1 or len(tasks) == 1:
        _init_worker(shared, single_thread=False)
        for k, task in enumerate(tasks):
            results.append(_one_run_task(task))
            if progress:
                progress.update(k + 1)
        return results
    saved = {v: os.environ.get(v) for v in _THREAD_VARS}
    for v in _THREAD_VARS:
        os.environ[v] = "1"  # spawned workers load numpy with one BLAS thread
    try:
        with ProcessPoolExecutor(max_workers=min(jobs, len(tasks)), mp_context=get_context("spawn"),
                                 initializer=_init_worker, initargs=(shared,)) as ex:
            futures = [ex.submit(_one_run_task, task) for task in tasks]
            for k, fut in enumerate(as_completed(futures)):
                results.append(fut.result())
                if progress:
                    progress.update(k + 1)
    finally:
        for v, old in saved.items():
            if old is None:
                os.environ.pop(v, None)
            else:
                os.environ[v] = old
    return sorted(results, key=lambda r: r["index"])


def summarise(runs: list[dict[str, Any]]) -> dict[str, dict[str, float]]:
    """Table II per spec: sqrt_crlb_m (mean over runs), rmse_m/eta_pct/time_s mean and s.e., error percentiles."""
    out = {}
    for v in SPECS:
        lik = pf.SPECS[v].likelihood
        rmse = np.array([r["rmse_m"][v] for r in runs])
        crlb = np.array([r["sqrt_crlb_m"][lik] for r in runs])
        eta = 100.0 * crlb / rmse
        tm = np.array([r["time_s"][v] for r in runs])
        err = np.concatenate([r["errors"][v] for r in runs]).astype(float)
        pc = percentiles(err, (50, 90))
        row = {"sqrt_crlb_m": float(crlb.mean())}
        for key, vals in (("rmse_m", rmse), ("eta_pct", eta), ("time_s", tm)):
            m, se = mean_se(vals)
            row[f"{key}_mean"], row[f"{key}_se"] = m, se
        row.update({"median_error_m": pc[50], "p90_error_m": pc[90], "paper_rmse_m": PAPER_RMSE_M[v]})
        out[v] = row
    return out


# --------------------------------------------------------------------------- the experiment


def _shared_state(cfg: ExperimentConfig, clf: Classifier, pathloss: PathLoss) -> dict[str, Any]:
    site = office_site(n_beacons=cfg.n_beacons)
    ids = set(site.anchor_ids())
    radio = scenario_radio(cfg.scenario, tuple(f for f in DEFAULT_FAILURES if f.beacon_id in ids))
    t_s, xy = robot_trajectory(site, None, length_m=cfg.length_m, rate_hz=10.0)
    return {"site": site, "radio": radio, "traj_t_s": t_s, "traj_xy": xy, "pathloss": pathloss,
            "surface": clf.model.surface, "p_los": float(clf.model.p_los)}


def calibration_survey(cfg: ExperimentConfig, shared: dict[str, Any], clf: Classifier, pathloss: PathLoss,
                       seed_seq: np.random.SeedSequence) -> dict[str, Any]:
    """The scenario's calibration walk measured like the real flat's calibration set (:data:`FLAT_TARGETS`).

    The whole default office route (70 m, whatever ``cfg.length_m``) on a
    simulated day of its own, with the scenario's radio; all readings heard,
    geometric labels. Returns {"simulated": :func:`reading_statistics` plus
    "auc_held_out" (a GPC trained on the walk, scored on spatially held-out
    readings, at most min(cfg.max_train, 1000) points), "paper_classifier":
    the experiment's classifier (trained on the rounds) on the walk's readings
    (AUC and the shares accepted at p_los), "targets", "target_ranges"}.
    """
    site = shared["site"]
    sim_ss, gpc_ss = seed_seq.spawn(2)
    t_s, xy = robot_trajectory(site, None, rate_hz=10.0)
    _, truth = simulate_scans(site, t_s, xy, shared["radio"], np.random.default_rng(sim_ss))
    links = truth.links
    stats = reading_statistics(links)
    auc = classifier_auc(links, pathloss, np.random.default_rng(gpc_ss), max_train=min(cfg.max_train, 1000))
    stats["auc_held_out"] = auc["auc_held_out"]
    stats["auc_n_train"] = auc["n_train"]
    stats["auc_n_held_out"] = auc["n_held_out"]
    r = survey_readings(links)
    y = np.where(r["los"], 1.0, -1.0)
    score = clf.model.surface.lookup(r["rssi_dbm"], r["distance_m"])
    acc = score >= clf.model.p_los
    paper_clf = {"auc": float(roc_auc(y, score)), "accepted_los": float(acc[y > 0].mean()),
                 "accepted_nlos": float(acc[y < 0].mean()), "p_los": float(clf.model.p_los)}
    return {"walk": "the default 70 m office route, a day of its own", "simulated": stats,
            "paper_classifier": paper_clf, "targets": dict(FLAT_TARGETS),
            "target_ranges": {k: list(v) for k, v in TARGET_RANGES.items()}}


def run_experiment(cfg: ExperimentConfig, *, log=print, progress_stream=None) -> dict[str, Any]:
    """The whole experiment (no files written): calibration, classifier, calibration walk, runs, Table II.

    Returns {"config", "rounds", "fit", "pathloss", "classifier", "shared", "survey", "runs", "table", "wall_s"}.
    Streams from SeedSequence(cfg.seed): calibration, classifier training, runs (one child per run), calibration
    walk (the fourth child, so adding it left the first three, and the runs' numbers, as they were).
    """
    wall0 = time.perf_counter()
    calib_ss, train_ss, runs_ss, survey_ss = np.random.SeedSequence(cfg.seed).spawn(4)
    radio = scenario_radio(cfg.scenario, DEFAULT_FAILURES)
    log(f"scenario: {cfg.scenario}")
    rounds = calibration_rounds(np.random.default_rng(calib_ss), radio)
    log("calibration rounds (Sec. IV-A): " + ", ".join(f"{k} {len(r)} readings" for k, r in rounds.items()))
    fit = fit_calibration_pathloss(rounds)
    m = fit.model
    log(f"path loss (LOS rounds, least squares): a = {m.a_dbm:.2f} dBm, gamma = {m.gamma:.3f}, "
        f"sigma = {m.sigma_db:.2f} dB at d0 = {m.d0_m} m (Table I: -64.53 dBm, 1.72)")
    pathloss = m if cfg.pathloss == "fit" else PathLoss()
    n_avail = len(training_set(rounds)[1])
    log(f"training the GP classifier on {min(n_avail, cfg.max_train)} of {n_avail} per-scan medians "
        f"(Round I NLOS + Round II LOS) ...")
    clf = train_classifier(rounds, pathloss, max_train=cfg.max_train, rng=np.random.default_rng(train_ss),
                           surface=cfg.surface)
    s = clf.model.summary
    log(f"GPC: hyperparameters {json.dumps(s['hyperparameters'])}, EP converged {s['ep_converged']}, "
        f"{clf.train_s:.1f} s")
    for name, r in clf.roc.items():
        log(f"ROC AUC on {r['n']} raw readings, {name}: {r['auc']:.3f}")
    log(f"p_los (max Youden J on {list(clf.roc)[0]}): {clf.model.p_los:.3f}")
    shared = _shared_state(cfg, clf, pathloss)
    survey = calibration_survey(cfg, shared, clf, pathloss, survey_ss)
    sv = survey["simulated"]
    log(f"calibration walk ({survey['walk']}): LOS share {sv['los_share']:.3f} (flat 0.409), LOS sigma "
        f"{sv['los_sigma_db']:.2f} dB (4.82), NLOS extra loss {sv['nlos_extra_db_mean']:.2f} dB per anchor (5.76), "
        f"GPC AUC {sv['auc_held_out']:.3f} (0.896); the rounds' classifier on it: AUC "
        f"{survey['paper_classifier']['auc']:.3f}")
    seeds = runs_ss.spawn(cfg.runs)
    log(f"{cfg.runs} runs x {len(SPECS)} filters on the {cfg.length_m:g} m route, {cfg.jobs} process(es) ...")
    runs = run_all(shared, seeds, cfg.jobs, RunProgress(cfg.runs, progress_stream))
    table = summarise(runs)
    return {"config": cfg, "rounds": rounds, "fit": fit, "pathloss": pathloss, "classifier": clf, "shared": shared,
            "survey": survey, "runs": runs, "table": table, "t0": wall0, "wall_s": time.perf_counter() - wall0}


def _pm(m: float, se: float, nd: int = 2) -> str:
    return f"{m:.{nd}f} ± {se:.{nd}f}" if math.isfinite(se) else f"{m:.{nd}f}"


def table_markdown(table: dict[str, dict[str, float]]) -> str:
    """Table II as a markdown table (sqrt(CRLB), RMSE, eta, time per run; the paper's RMSE for reference)."""
    lines = ["| filter | sqrt(CRLB) (m) | RMSE (m) | eta (%) | time per run (s) | median error (m) | paper RMSE (m) |",
             "|---|---|---|---|---|---|---|"]
    for v, r in table.items():
        lines.append(f"| {v} | {r['sqrt_crlb_m']:.2f} | {_pm(r['rmse_m_mean'], r['rmse_m_se'])} | "
                     f"{_pm(r['eta_pct_mean'], r['eta_pct_se'], 1)} | {_pm(r['time_s_mean'], r['time_s_se'], 3)} | "
                     f"{r['median_error_m']:.2f} | {r['paper_rmse_m']:.2f} |")
    return "\n".join(lines)


def _jsonable(x):
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, (np.floating, float)):
        return float(x) if math.isfinite(x) else None
    if isinstance(x, np.integer):
        return int(x)
    if isinstance(x, np.bool_):
        return bool(x)
    return x


def results_dict(res: dict[str, Any], command: str, figures: list[str], figures_note: str | None) -> dict[str, Any]:
    """What results.json holds (see the module docstring)."""
    cfg, clf, runs, fit = res["config"], res["classifier"], res["runs"], res["fit"]
    table = res["table"]
    auc = {name: r["auc"] for name, r in clf.roc.items()}
    s = clf.model.summary
    return _jsonable({
        "experiment": "paper",
        "paper": "Ghaffari Jadidi, Patel, Valls Miro, ICRA 2018 (set-up simulated with blepos.tools.sim)",
        "command": command,
        "config": asdict(cfg),
        "specs": table,
        "auc": auc,
        "auc_round1_nlos_round2_los": auc["round1_nlos_round2_los"],
        "auc_all_rounds": auc["all_rounds"],
        "p_los": clf.model.p_los,
        "p_los_method": "max Youden J on the ROC of Round I NLOS + Round II LOS raw readings",
        "time_ratio": {"PFG-C/PFG": table["PFG-C"]["time_s_mean"] / table["PFG"]["time_s_mean"],
                       "PFL-C/PFL": table["PFL-C"]["time_s_mean"] / table["PFL"]["time_s_mean"]},
        "pathloss": {"used": cfg.pathloss, "ranges_from": res["pathloss"].to_dict(),
                     "fit": {**fit.model.to_dict(), "a_dbm_se_iid": fit.a_dbm_se, "gamma_se_iid": fit.gamma_se,
                             "n": fit.n},
                     "table1": PathLoss().to_dict()},
        "classifier": {"n_train": s["n_train"], "n_available": s["n_available"],
                       "hyperparameters": s["hyperparameters"], "ep_converged": s["ep_converged"],
                       "optimizer": s["optimizer"],
                       "train_s": clf.train_s,
                       "surface_rssi_dbm": [clf.model.surface.rssi_grid.start, clf.model.surface.rssi_grid.stop],
                       "surface_distance_m": [clf.model.surface.distance_grid.start,
                                              clf.model.surface.distance_grid.stop]},
        "calibration_statistics": res["survey"],
        "scenario": {"name": cfg.scenario, "radio": res["shared"]["radio"].to_dict(),
                     "beacons": len(res["shared"]["site"].anchors), "route_length_m": cfg.length_m,
                     "scans_per_run_mean": float(np.mean([r["n_scans"] for r in runs])),
                     "readings_per_scan_mean": float(np.mean([r["readings_per_scan"] for r in runs])),
                     "los_share_mean": float(np.mean([r["los_share"] for r in runs])),
                     "failures": [f"{f.beacon_id}: {f.kind}" for f in res["shared"]["radio"].failures]},
        "per_run": {"rmse_m": {v: [r["rmse_m"][v] for r in runs] for v in SPECS},
                    "time_s": {v: [r["time_s"][v] for r in runs] for v in SPECS},
                    "sqrt_crlb_m": {lik: [r["sqrt_crlb_m"][lik] for r in runs] for lik in ("gaussian", "lognormal")}},
        "wall_s": res["wall_s"],
        "figures": figures,
        "figures_note": figures_note,
    })


def write_figures(res: dict[str, Any], out: Path) -> list[str]:
    """Figs. 1-6 of the paper's kind as PNG in ``out``; returns the file names."""
    from blepos.tools.experiments import plots

    clf, rounds, runs = res["classifier"], res["rounds"], res["runs"]
    model = clf.model
    names = []
    plots.decision_surface(out / FIGURES["fig1"], model.surface, clf.X_train, clf.y_train, threshold=model.p_los,
                           title="Fig. 1: GPC decision surface and training points")
    names.append(FIGURES["fig1"])
    tracks = runs[0]["tracks"]
    plots.floor_plan(out / FIGURES["fig2"], res["shared"]["site"], tracks["truth"],
                     {v: tracks[v] for v in SPECS},
                     title="Fig. 2: the office, true (black) and estimated trajectories of run 1 "
                           "(view clipped 3 m beyond the floor)")
    names.append(FIGURES["fig2"])
    dgrid = np.linspace(0.5, 10.5, 100)
    groups = {k.replace("_", " "): (r.distance_m, r.rssi_dbm) for k, r in rounds.items()}
    plots.rssi_vs_distance(out / FIGURES["fig3"], groups,
                           {"fit (LOS rounds)": (dgrid, res["fit"].model.mean_dbm(dgrid)),
                            "Table I": (dgrid, PathLoss().mean_dbm(dgrid))},
                           title="Fig. 3: raw RSSI of the calibration rounds and the path-loss fit")
    names.append(FIGURES["fig3"])
    label = {"round1_nlos_round2_los": "Round I NLOS + Round II LOS", "all_rounds": "all readings, both rounds"}
    Xa, ya = roc_sets(rounds)["round1_nlos_round2_los"]
    score = model.surface.lookup(Xa[:, 0], Xa[:, 1])
    pt = (float(np.mean(score[ya < 0] >= model.p_los)), float(np.mean(score[ya > 0] >= model.p_los)))
    plots.roc(out / FIGURES["fig4"], {label[k]: (r["fpr"], r["tpr"], r["auc"]) for k, r in clf.roc.items()},
              points={f"p_los = {model.p_los:.2f}": pt}, title="Fig. 4: ROC of the classifier (raw readings)")
    names.append(FIGURES["fig4"])
    plots.error_cdf(out / FIGURES["fig5"], {v: [r["errors"][v] for r in runs] for v in SPECS},
                    title=f"Fig. 5: error CDF, median over {len(runs)} runs (band: 25-75 %)",
                    xmax_m=float(np.percentile(np.concatenate([r["errors"]["PFL"] for r in runs]), 95)))
    names.append(FIGURES["fig5"])
    plots.box_plot(out / FIGURES["fig6"], {v: np.concatenate([r["errors"][v] for r in runs]) for v in SPECS},
                   title=f"Fig. 6: error over all epochs of {len(runs)} runs (whiskers 5-95 %)", log_y=True)
    names.append(FIGURES["fig6"])
    return names


def _f(x, nd: int = 2) -> str:
    return "n/a" if x is None or (isinstance(x, float) and not math.isfinite(x)) else f"{x:.{nd}f}"


def calibration_markdown(survey: dict[str, Any]) -> str:
    """The calibration walk's statistics next to the real flat's, as a markdown table."""
    s, t, rg = survey["simulated"], survey["targets"], survey["target_ranges"]

    def rng_(k):
        return f"{rg[k][0]:g}-{rg[k][1]:g}" if k in rg else ""

    ext = s.get("nlos_extra_db_range")
    ext_s = "n/a"
    if ext:
        ext_s = (f"{_f(s.get('nlos_extra_db_mean'))} (per anchor {_f(ext[0], 1)}-{_f(ext[1], 1)}, "
                 f"{s['anchors_fitted']} anchors)")
    t_ext = t["nlos_extra_db_per_anchor"]
    rows = [
        ("LOS share of the readings", _f(s.get("los_share"), 3), f"{t['los_share']:.3f}", rng_("los_share")),
        ("residual sigma, LOS readings (dB)", _f(s.get("los_sigma_db")), f"{t['los_sigma_db']:.2f}",
         rng_("los_sigma_db")),
        ("NLOS extra loss, mean of the per-anchor exponential (dB)", ext_s,
         f"{t['nlos_extra_db_mean']:.2f} (per anchor {min(t_ext):.1f}-{max(t_ext):.1f})", rng_("nlos_extra_db_mean")),
        ("path loss on all readings: a (dBm) at d0 = 1.78 m", _f(s.get("all_a_dbm")), f"{t['all_a_dbm']:.2f}",
         "hardware: Table I's a is -64.53"),
        ("path loss on all readings: gamma", _f(s.get("all_gamma")), f"{t['all_gamma']:.3f}", ""),
        ("path loss on all readings: residual sigma (dB)", _f(s.get("all_sigma_db")), f"{t['all_sigma_db']:.2f}", ""),
        ("GPC AUC on spatially held-out readings", _f(s.get("auc_held_out"), 3), f"{t['auc_held_out']:.3f}", ""),
    ]
    lines = ["| statistic | simulated | real flat | range aimed at |", "|---|---|---|---|"]
    lines += [f"| {a} | {b} | {c} | {d} |" for a, b, c, d in rows]
    return "\n".join(lines)


def _report_markdown(res: dict[str, Any], results: dict[str, Any]) -> str:
    cfg, table = res["config"], res["table"]
    sc = results["scenario"]
    fit = results["pathloss"]["fit"]
    survey = results["calibration_statistics"]
    pc = survey["paper_classifier"]
    sv = survey["simulated"]
    lines = [
        "# The ICRA 2018 experiment on simulated data (`blepos experiment paper`)",
        "",
        f"Scenario: **{cfg.scenario}**. Command: `{results['command']}` (wall time {res['wall_s']:.0f} s).",
        "",
        f"Table II over {cfg.runs} runs (mean ± standard error over runs; sqrt(CRLB) is the mean over runs of the "
        "posterior Cramér-Rao bound along the true track; eta = 100 sqrt(CRLB) / RMSE):",
        "",
        table_markdown(table),
        "",
        f"- Classifier time overhead: PFG-C / PFG = {results['time_ratio']['PFG-C/PFG']:.2f}x, "
        f"PFL-C / PFL = {results['time_ratio']['PFL-C/PFL']:.2f}x.",
        f"- ROC AUC: {results['auc_round1_nlos_round2_los']:.3f} on Round I NLOS + Round II LOS raw readings, "
        f"{results['auc_all_rounds']:.3f} on all raw readings of both rounds (the paper: 0.591 on the larger set); "
        f"p_los = {results['p_los']:.3f} (max Youden J on the first).",
        f"- Path loss fitted on the LOS rounds: a = {fit['a_dbm']:.2f} dBm, gamma = {fit['gamma']:.3f}, "
        f"sigma = {fit['sigma_db']:.2f} dB (d0 = {fit['d0_m']} m; Table I: -64.53 dBm, 1.72). "
        f"Ranges use the {'fit' if cfg.pathloss == 'fit' else 'Table I model'}.",
        f"- GPC: {results['classifier']['n_train']} training points, hyperparameters "
        f"{json.dumps(results['classifier']['hyperparameters'])}; decision surface over "
        f"{'the training domain' if cfg.surface == 'training' else 'a wide grid'} "
        f"(RSSI {results['classifier']['surface_rssi_dbm']} dBm, distance "
        f"{results['classifier']['surface_distance_m']} m), clamped outside"
        + (" (--surface wide: beyond the calibration distances the GP extrapolates)." if cfg.surface == "wide"
           else "."),
        f"- Each run: {sc['beacons']} beacons, a {sc['route_length_m']:g} m route at 0.2 m/s, "
        f"{sc['scans_per_run_mean']:.0f} scans ({sc['readings_per_scan_mean']:.1f} readings per scan, "
        f"{100 * sc['los_share_mean']:.0f} % of them LOS), failures: {', '.join(sc['failures']) or 'none'}; a new "
        "simulated day (shadowing, fading, people, drops) and new filter seeds per run.",
        "",
        f"## Simulated calibration against the real flat ({cfg.scenario} scenario)",
        "",
        f"A calibration walk ({survey['walk']}, {sv.get('n_readings', 0)} readings, "
        f"{_f(sv.get('readings_per_epoch'), 1)} per scan) measured as the Kolakowski flat's calibration set "
        "(docs/results/kolakowski): geometric labels, robust soft-L1 path-loss fits at d0 = 1.78 m, the NLOS extra "
        "loss per anchor from blepos.engine.fit.fit_los_nlos, a GPC on (RSSI, distance) scored on 30 % of the readings held "
        f"out in 1.5 m blocks ({sv.get('auc_n_train')} training points).",
        "",
        calibration_markdown(survey),
        "",
        f"The experiment's classifier (trained on the calibration rounds) on the walk's readings: AUC {pc['auc']:.3f}; "
        f"at p_los = {pc['p_los']:.3f} it accepts {100 * pc['accepted_los']:.0f} % of the LOS readings and "
        f"{100 * pc['accepted_nlos']:.0f} % of the NLOS ones.",
        "",
    ]
    if results["figures"]:
        lines += ["Figures: " + ", ".join(f"[{f}]({f})" for f in results["figures"]), ""]
    if results["figures_note"]:
        lines += [results["figures_note"], ""]
    return "\n".join(lines)


def write_report(res: dict[str, Any], out: Path, command: str) -> dict[str, Any]:
    """table.md, results.csv, results.json (and figures when possible) in ``out``; returns the results dict."""
    out.mkdir(parents=True, exist_ok=True)
    figures: list[str] = []
    note = None
    if res["config"].figures:
        from blepos.tools.experiments import plots

        if plots.available():
            figures = write_figures(res, out)
        else:
            note = "Figures skipped: matplotlib is not installed (pip install 'blepos[plots]')."
    else:
        note = "Figures skipped (--no-figures)."
    res["wall_s"] = time.perf_counter() - res["t0"]  # everything, the figures included
    results = results_dict(res, command, figures, note)
    (out / "results.json").write_text(json.dumps(results, indent=2) + "\n")
    cols = ["spec", "sqrt_crlb_m", "rmse_m_mean", "rmse_m_se", "eta_pct_mean", "eta_pct_se", "time_s_mean",
            "time_s_se", "median_error_m", "p90_error_m", "paper_rmse_m"]
    with open(out / "results.csv", "w", newline="") as f:
        w = csv.writer(f)
        w.writerow(cols)
        for v, row in res["table"].items():
            w.writerow([v] + [f"{row[c]:.6g}" for c in cols[1:]])
    (out / "table.md").write_text(_report_markdown(res, results))
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos experiment paper",
        description="The ICRA 2018 experiment on simulated data: calibration rounds, path-loss fit, GP classifier, "
                    "ROC, N seeded runs of PFG, PFG-C, PFL and PFL-C on the office route; writes Table II "
                    "(table.md, results.csv, results.json) and Figs. 1-6 (PNG, with the `plots` extra).",
    )
    ap.add_argument("--runs", type=int, default=100, help="independent runs (default 100)")
    ap.add_argument("--out", type=Path, default=Path("reports/paper"), help="report folder (default reports/paper)")
    ap.add_argument("--jobs", type=int, default=min(2, os.cpu_count() or 1),
                    help="worker processes for the runs (default: 2, or 1 on a single core)")
    ap.add_argument("--seed", type=int, default=0, help="root seed of calibration, training and runs (default 0)")
    ap.add_argument("--length", type=float, default=70.0, help="route length in m (default 70, the paper's)")
    ap.add_argument("--max-train", type=int, default=1000, help="GPC training points at most (default 1000)")
    ap.add_argument("--pathloss", choices=["fit", "table1"], default="fit",
                    help="ranges from the calibration fit (default) or Table I")
    ap.add_argument("--surface", choices=["training", "wide"], default="training",
                    help="decision surface over the calibration data's domain, clamped outside (default), or "
                         "over 0-30 m with the GP extrapolating beyond the calibration distances (ablation)")
    ap.add_argument("--scenario", choices=SCENARIOS, default="harsh",
                    help="the simulated radio: harsh (default: walls cost their summed attenuation, readings down "
                         "to -100 dBm) or realistic (NLOS statistics calibrated to the real Kolakowski flat)")
    ap.add_argument("--no-figures", action="store_true", help="write the tables only")
    args = ap.parse_args(argv)
    try:
        cfg = ExperimentConfig(runs=args.runs, seed=args.seed, length_m=args.length, max_train=args.max_train,
                               pathloss=args.pathloss, surface=args.surface, jobs=args.jobs,
                               figures=not args.no_figures, scenario=args.scenario)
    except ValueError as exc:
        print(f"blepos experiment paper: {exc}", file=sys.stderr)
        return 2
    argv = list(sys.argv[1:] if argv is None else argv)
    command = " ".join(["blepos experiment paper", *(shlex.quote(a) for a in argv)])
    res = run_experiment(cfg, log=lambda s: print(s, flush=True))
    results = write_report(res, args.out, command)
    print()
    print(f"Table II, {cfg.scenario} scenario:")
    print(table_markdown(res["table"]))
    print(f"\ntime overhead of the classifier: PFG-C/PFG {results['time_ratio']['PFG-C/PFG']:.2f}x, "
          f"PFL-C/PFL {results['time_ratio']['PFL-C/PFL']:.2f}x")
    if results["figures_note"]:
        print(results["figures_note"])
    print(f"wrote {args.out}/table.md, results.csv, results.json" +
          (f" and {len(results['figures'])} figures" if results["figures"] else ""))
    print(f"\ncalibration walk against the real flat:\n{calibration_markdown(results['calibration_statistics'])}")
    print(f"wall time {res['wall_s']:.1f} s")
    return 0
