"""The engine: a spec's models bound to learned parameters and a site, as the parts of one SIR step."""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from blepos.core import pf
from blepos.engine.geometry import Geometry
from blepos.engine.measurement import DbGaussian, MeasurementModel, Readings
from blepos.engine.motion import BOUNDS_SIGMA_M, MotionModel
from blepos.engine.params import EngineParams
from blepos.engine.spec import FilterSpec, parse_spec

__all__ = ["Engine", "TWO_SIGMA_COVERAGE"]

TWO_SIGMA_COVERAGE = 1.0 - math.exp(-2.0)  # P(chi2_2 <= 4): truth inside the 2-sigma ellipse


class Engine:
    """A spec and its parameters made into the parts of one SIR step, for T targets at a time.

    :meth:`init` draws first clouds; ``predict_fn`` / ``hook`` move them (None:
    :func:`blepos.core.pf.predict` with Table I's per-step noise, no wall
    test); :meth:`loglik` scores an epoch's readings; :meth:`report_cov`
    scales the covariance a pose reports. ``cfg`` is the paper's configuration
    the spec starts from, with the learned sizes and spreads when tuned; the
    tracker may replace it (a new p_los).
    """

    def __init__(self, spec: FilterSpec | str, params: EngineParams, geometry: Geometry, *,
                 n_particles: int | None = None, p_los: float | None = None,
                 likelihood_dtype: str = "float64", bounds_sigma_m: float | None = BOUNDS_SIGMA_M):
        self.spec = spec = parse_spec(spec)
        if params.floor_db is not None and geometry.n_floors > 1:  # a calibration's floor loss over the site's
            geometry = dataclasses.replace(geometry, floor_db=float(params.floor_db))
        self.geometry = g = geometry
        if len(params.anchor_ids) == 0 or params.anchor_pl.a_dbm.shape[0] != len(params.anchor_ids):
            raise ValueError("engine parameters without anchors")
        row = params.global_pl.row(0).rows(len(g.anchor_ids))
        self.params = p = params.for_anchors(g.anchor_ids, EngineParams(g.anchor_ids, row, row))
        self.anchors = np.asarray(g.anchors_xyz, float)
        self.bounds_sigma_m = bounds_sigma_m
        kw: dict = {"receiver_height_m": g.height_m, "d0_m": p.global_pl.d0_m, "likelihood_dtype": likelihood_dtype}
        if spec.tuned:
            n = n_particles or p.n_particles
            ranges_pl = spec.mean.line(p) if spec.mean.invertible else p.global_pl
            kw.update(n_particles=n, n_threshold=0.2 * n, sigma_n_m=p.sigma_n_m,
                      sigma_ln=float(np.median(ranges_pl.range_sigma_ln())))
        elif n_particles:
            kw["n_particles"] = n_particles
        if p_los is not None:
            kw["p_los"] = p_los
        self.cfg = pf.make_config(spec.noise.paper_filter, **kw)
        spec.check_site(p, g)
        self.measurement = MeasurementModel(spec, p, g, self.anchors)
        plain = spec.plain
        self.plain_measurement = self.measurement if plain is spec else MeasurementModel(plain, p, g, self.anchors)
        self.motion = MotionModel(spec.motion, g, p, lambda: self.cfg, bounds_sigma_m)
        self.temperature = p.temperature if spec.tuned else 1.0
        self._pending = None

    # ---- motion
    @property
    def state_dim(self) -> int:
        """Columns of a particle: [x, vx, y, vy], and its height z on a site with floors."""
        return self.motion.state_dim

    def init(self, T: int, N: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """First clouds: X (T, N, state_dim), log-weights (T, N) (:meth:`MotionModel.init`)."""
        return self.motion.init(T, N, rng)

    @property
    def predict_fn(self) -> pf.PredictFn | None:
        return self.motion.predict_fn

    @property
    def hook(self) -> pf.MotionHook | None:
        """The wall test of a predicted move (+walls), else None."""
        return self.motion.hook

    def floor_probs(self, X: np.ndarray, lw: np.ndarray) -> np.ndarray | None:
        """Each target's probability of each floor (T, F); None on a site without floors."""
        return self.motion.floor_probs(X, lw)

    # ---- measurement
    def loglik(self, idx: np.ndarray, z_m: np.ndarray, rssi_dbm: np.ndarray | None, mask: np.ndarray,
               los_fn=None, prior_lw: np.ndarray | None = None, *, plain: bool = False,
               cal_slots: np.ndarray | None = None, silence=None):
        """The epochs' log-likelihood X (T, N, 4|5) -> (T, N), tempered, with the soft floor constraint.

        idx: (T, K) anchor indices; z_m: (T, K) the ingest's ranges (used by
        the untuned range filters on the site's path loss); rssi_dbm: (T, K)
        (the dB models and the fitted ranges need it); mask: (T, K) bool;
        los_fn: distances (T, N, K) -> p(LOS) (T, N, K) for the classifier;
        prior_lw: (T, N) the weights the predicted cloud carries (PFL-NC
        averages the classifier over it; default: equal); plain: score with the
        spec's plain twin (epochs without LOS curves); cal_slots: (T,) the
        epochs' self-calibration groups (:meth:`cal_slots`; +selfcal); silence: the anchors on the air that
        the epochs did not hear (:class:`blepos.engine.measurement.Silence`), which the dB Gaussian scores
        (the Tracker passes it when :attr:`scores_silence`).
        """
        model = self.plain_measurement if plain else self.measurement
        readings = Readings(idx, z_m, rssi_dbm, mask, los_fn, prior_lw, cal_slots, silence)
        inner = model.loglik(readings, self.cfg)
        temp, bounds_loglik = self.temperature, self.motion.bounds_loglik
        learns = model.selfcal is not None

        def loglik_fn(X: np.ndarray) -> np.ndarray:
            if learns:  # the step's predicted cloud, for :meth:`learn`
                self._pending = (model, readings, X)
            ll = inner(X)
            if temp != 1.0:
                ll = ll / temp
            return ll + bounds_loglik(X)

        return loglik_fn

    @property
    def scores_silence(self) -> bool:
        """The spec scores the anchors an epoch did not hear: a tuned dB filter that learns its level from the
        traffic (+selfcal), whose learner takes the truncation bias out of the heard readings. A line fitted
        to a calibration's heard readings alone is too strong where they sit near the floor, and would make
        every silence look like distance."""
        return self.spec.tuned and self.spec.offset.learns and any(
            isinstance(m.spec.noise, DbGaussian) for m in (self.measurement, self.plain_measurement))

    # ---- self-calibration
    @property
    def selfcal(self):
        """The self-calibration state (:class:`blepos.engine.selfcal.SelfCalibration`), None without +selfcal."""
        return self.measurement.selfcal

    def cal_slots(self, groups) -> np.ndarray | None:
        """The self-calibration slots (T,) of the epochs' groups; None without +selfcal."""
        return None if self.selfcal is None else self.selfcal.slots(groups)

    def learn(self, X_post: np.ndarray, lw_post: np.ndarray, rng: np.random.Generator) -> None:
        """Self-calibration's update from the step just scored (:meth:`loglik`) and its posterior cloud."""
        pending, self._pending = self._pending, None
        if pending is not None:
            model, readings, X_pred = pending
            model.learn(readings, X_pred, X_post, lw_post, self.cfg, rng)

    def report_cov(self, cov_xy: np.ndarray) -> np.ndarray:
        """The covariance a pose reports: the cloud's, times the calibrated scale of a tuned spec."""
        return cov_xy * self.params.cov_scale if self.spec.tuned else cov_xy
