"""The measurement model of a spec: a mean, a noise and an offset model, and the epochs' log-likelihood.

- mean (:class:`Mean`): the RSSI a reading of anchor k is expected to have at a
  particle: log-distance with the global fit (default) or each anchor's own
  (``+per-anchor``), plus the walls crossed (``+wall-loss``), plus a radio map
  of the calibration residuals (``+radio-map``); the mixtures bring their own
  LOS lines. On a site with floors every mean loses the floor attenuation per
  floor between particle and anchor.
- noise (:class:`Noise`): the density of the readings about the mean. In range
  (ranges from the mean's inverse): Gaussian (PFG) or log-normal (PFL), the
  -C bases gated by the classifier (the paper's eq. 4, :func:`blepos.core.pf.log_likelihood`).
  In dB: a Gaussian with a share of uniform outliers (PFL with ``+tuned`` or a
  wall-loss or radio-map mean), or per reading a mixture of a LOS Gaussian and
  an NLOS exponentially modified Gaussian (walls and bodies only weaken the
  signal) weighted by the classifier at each particle (PFL-M), by the
  anchor's LOS share (PFL-N) or by the classifier averaged over the predicted
  cloud (PFL-NC, docs/classifier.md).
- offset (:class:`Offset`): what an epoch's readings share beyond the mean:
  nothing, an unknown offset common to the epoch, integrated out under a
  flat prior (``+relative``), or the site's offset, exponent and anchor gains
  learned across epochs from the traffic (``+selfcal``,
  :mod:`blepos.engine.selfcal`).

Each model checks the spec it is part of (``check``) and the parameters and
site it is bound to (``check_site``), naming the spec in its message.
:class:`MeasurementModel` binds a spec's three models to an engine.
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import TYPE_CHECKING, ClassVar

import numpy as np

from blepos.core import pf
from blepos.core.pathloss import MIN_DISTANCE_M, PathLoss
from blepos.core.walls import WallCountMap
from blepos.engine.fit import RadioMap, log_emg
from blepos.engine.kernels import db_loglik, log_distance_residuals, silence_loglik

if TYPE_CHECKING:
    from blepos.engine.geometry import Geometry
    from blepos.engine.params import EngineParams
    from blepos.engine.spec import FilterSpec

__all__ = ["ClassifierGate", "ClassifierMixture", "CloudClassifierMixture", "DbGaussian", "EpochOffset",
           "GaussianRange", "LearnedOffset", "LogDistanceMean", "LogNormalRange", "LosLineMean", "LosNlosLineMean",
           "LosShareMixture", "Mean", "MeasurementModel", "NLOS_SCALE_DB", "NoOffset", "Noise", "OUTLIER_SPAN_DB",
           "Offset", "RadioMapMean", "Readings", "WallLossMean"]

OUTLIER_SPAN_DB = 60.0  # an outlier reading is uniform over this many dB
NLOS_SCALE_DB = 8.0  # mean extra loss of an NLOS reading when no wall-loss fit gives one (PFL-M)
MIN_SIGMA_DB = 0.5  # floor of a dB Gaussian's spread (a fit on few readings can come out near zero)
PLACEHOLDER_DBM = -70.0  # the RSSI of an empty reading slot (masked out of every sum)
COUNT_MAP_MAX_CELLS = 250_000
_LOG_SQRT_2PI = 0.5 * math.log(2.0 * math.pi)


@dataclass(frozen=True)
class Readings:
    """One batched update's readings: T epochs padded to K slots.

    idx: (T, K) anchor indices; z_m: (T, K) the ingest's ranges; rssi_dbm:
    (T, K) or None; mask: (T, K) bool, True where a reading is; los_fn:
    distances (T, N, K) -> the classifier's p(LOS) (T, N, K), or None;
    prior_lw: (T, N) the predicted cloud's log-weights (None: equal);
    cal_slots: (T,) each epoch's self-calibration group slot (+selfcal).
    """

    idx: np.ndarray
    z_m: np.ndarray
    rssi_dbm: np.ndarray | None
    mask: np.ndarray
    los_fn: Callable[[np.ndarray], np.ndarray] | None = None
    prior_lw: np.ndarray | None = None
    cal_slots: np.ndarray | None = None  # (T,) each epoch's self-calibration group (+selfcal)
    silence: Silence | None = None  # the anchors on the air that an epoch did not hear (tuned dB filters)


@dataclass(frozen=True)
class Silence:
    """The anchors an epoch did not hear though they are on the air: a censored reading, weaker than what
    the receivers report. idx, mask: (T, J) anchor indices, True where one is; floor_dbm: the weakest
    level the receivers report; hear: (T, J) the probability that a reading above the floor is heard (a
    scan misses packets). At a particle where anchor j's reading would be r ~ N(mu_j, s_j^2), not
    hearing it has probability 1 - hear_j P(r > floor_dbm)."""

    idx: np.ndarray
    mask: np.ndarray
    floor_dbm: float
    hear: np.ndarray


def _log_gauss(u: np.ndarray, s_k: np.ndarray) -> np.ndarray:
    """log N(r; mu, s) for u = (r - mu) / s."""
    return -0.5 * u * u - np.log(s_k) - _LOG_SQRT_2PI


def _with_outliers(ll: np.ndarray, eps: float) -> np.ndarray:
    """log((1 - eps) p + eps / OUTLIER_SPAN_DB) of log p: a share eps of readings uniform over the span."""
    if eps <= 0.0:
        return ll
    return np.logaddexp(math.log1p(-eps) + ll, math.log(eps / OUTLIER_SPAN_DB))


# --------------------------------------------------------------------------- mean models


class FloorLoss:
    """The floors' loss between each particle (its height in X[..., 4]) and each reading's anchor, dB."""

    def __init__(self, geometry: Geometry, anchors: np.ndarray):
        self.geometry = geometry
        self.anchor_floor = geometry.floor_of(anchors[:, 2])

    @classmethod
    def of(cls, geometry: Geometry, anchors: np.ndarray) -> FloorLoss | None:
        """None on a site without floors or without a floor loss."""
        return cls(geometry, anchors) if geometry.n_floors > 1 and geometry.floor_db != 0.0 else None

    def at(self, idx: np.ndarray) -> Callable[[np.ndarray], np.ndarray]:
        """X (T, N, 5) -> the loss (T, N, K) towards the anchors idx (T, K)."""
        g, fa = self.geometry, self.anchor_floor[idx][:, None, :]

        def loss(X: np.ndarray) -> np.ndarray:
            return g.floor_db * np.abs(g.floor_of(X[..., 4])[..., None] - fa)
        return loss


@dataclass
class BoundMean:
    """A mean model bound to an engine: its log-distance line and spread (K,) and the terms added per particle.

    wall_db with count_map: the wall-loss term; residual_map: the radio map's
    residual; ranges_from_rssi: the range filters invert the line (else they
    take the ingest's ranges, which use the same site path loss).
    """

    line: PathLoss
    sigma_db: np.ndarray
    floor_loss: FloorLoss | None = None
    wall_db: np.ndarray | None = None
    count_map: WallCountMap | None = None
    residual_map: RadioMap | None = None
    ranges_from_rssi: bool = False

    def at(self, idx: np.ndarray, line: PathLoss | None = None) -> Callable[[np.ndarray, np.ndarray], np.ndarray]:
        """The mean RSSI of the readings of anchors idx (T, K): (X (T, N, 4|5), d (T, N, K)) -> (T, N, K) dBm;
        ``line``: the log-distance rows (T, 1, K) to use instead of the bound line's (self-calibration)."""
        idx_b = idx[:, None, :]
        line = self.line.take(idx_b) if line is None else line
        floor = None if self.floor_loss is None else self.floor_loss.at(idx)
        cm, rm = self.count_map, self.residual_map
        w_k = None if cm is None else self.wall_db[idx_b]

        def mean_dbm(X: np.ndarray, d: np.ndarray) -> np.ndarray:
            mu = line.mean_dbm(d)
            if floor is not None:
                mu = mu - floor(X)
            if cm is not None:  # the heard anchors' counts only
                i, j = cm.cells(X[..., 0], X[..., 2])
                mu = mu - w_k * cm.counts[i[..., None], j[..., None], idx_b]
            if rm is not None:
                i, j = rm.cells(X[..., 0], X[..., 2])
                mu = mu + rm.residual_dbm[i[..., None], j[..., None], idx_b]
            return mu
        return mean_dbm

    def residuals(self, idx: np.ndarray, r: np.ndarray, anchors: np.ndarray, height_m: float, dtype,
                  line: PathLoss | None = None, with_log: bool = False) -> Callable[[np.ndarray], np.ndarray]:
        """The readings' residuals r - mu(X) of anchors idx (T, K), readings by particles: X (T, N, 4|5) -> a
        new (T, K, N) array in ``dtype``; r (T, K) the RSSI; ``line``: as in :meth:`at`; ``with_log``:
        X -> (residuals, the regressor log10(max(d, d_min) / d0) (T, K, N)) from the same log.

        The log-distance part is a - 10 gamma log10(max(d, d_min) / d0) written as
        (a + 10 gamma log10 d0) - (5 gamma / ln 10) ln max(d^2, d_min^2): one log of the squared distance
        (no square root, no log10), every per-reading constant made once per batch in ``dtype`` (float32
        arithmetic stays float32), the log-distance part one compiled pass
        (:func:`blepos.engine.kernels.log_distance_residuals`). Only the heard anchors' wall counts and
        radio-map cells are read.
        """
        dtype = np.dtype(dtype)
        T, K = idx.shape
        line = self.line.take(idx[:, None, :]) if line is None else line

        gamma = np.broadcast_to(line.gamma, (T, 1, K))[:, 0]  # (T, K) per reading
        a_dbm = np.broadcast_to(line.a_dbm, (T, 1, K))[:, 0]
        y0 = (r - a_dbm - 10.0 * math.log10(line.d0_m) * gamma).astype(dtype)
        slope = ((5.0 / math.log(10.0)) * gamma).astype(dtype)
        A = anchors[idx]  # (T, K, 3)
        ax, ay, az = (np.ascontiguousarray(A[..., c], dtype) for c in range(3))
        hz2 = ((height_m - A[..., 2]) ** 2).astype(dtype)
        d2_min = dtype.type(MIN_DISTANCE_M**2)
        # the floor binds only where a particle can come within d_min: not when every anchor is further
        # than that above or below the receiver (d^2 >= hz2 holds in floating point too)
        floored = bool(hz2.size) and not bool(hz2.min() >= d2_min)
        half_log10e, log10_d0 = dtype.type(0.5 / math.log(10.0)), dtype.type(math.log10(line.d0_m))
        floor = None if self.floor_loss is None else self.floor_loss.at(idx)
        cm, rm = self.count_map, self.residual_map
        w_k = None if cm is None else self.wall_db[idx][..., None].astype(dtype)
        idx_c = idx[:, :, None]
        no_L = np.empty((0, 0, 0), dtype)

        def residual(X: np.ndarray) -> np.ndarray:
            X = np.ascontiguousarray(X, float)
            N, use_z = X.shape[1], X.shape[-1] == 5
            e = np.empty((T, K, N), dtype)
            L = np.empty((T, K, N), dtype) if with_log else no_L
            log_distance_residuals(X, ax, ay, az, hz2, y0, slope, d2_min, floored or use_z, use_z, e, L,
                                   half_log10e, log10_d0)
            if floor is not None:
                e += np.swapaxes(floor(X), 1, 2).astype(dtype)
            if cm is not None:
                i, j = cm.cells(X[..., 0], X[..., 2])
                e += w_k * cm.counts[i[:, None, :], j[:, None, :], idx_c].astype(dtype)
            if rm is not None:
                i, j = rm.cells(X[..., 0], X[..., 2])
                e -= rm.residual_dbm[i[:, None, :], j[:, None, :], idx_c].astype(dtype, copy=False)
            return (e, L) if with_log else e
        return residual

    def ranges(self, readings: Readings, spec: FilterSpec) -> np.ndarray:
        """The readings' ranges (T, K), m: the line's inverse of the RSSI, clipped, or the ingest's."""
        if not self.ranges_from_rssi:
            return readings.z_m
        if readings.rssi_dbm is None:
            raise ValueError(f"{spec} ranges with the learned path loss: the epochs need rssi_dbm")
        line = self.line.take(readings.idx)
        return line.range_m(np.where(readings.mask, readings.rssi_dbm, line.a_dbm), clipped=True)


class Mean:
    """Base of the mean models: the RSSI a reading is expected to have at a particle.

    token: the spec option that selects it ("" for none); invertible: its
    inverse gives ranges (what the range-domain noises need); uses_map: it
    reads the site's walls at run time.
    """

    token: ClassVar[str] = ""
    invertible: ClassVar[bool] = False
    uses_map: ClassVar[bool] = False

    def check(self, spec: FilterSpec) -> None:
        """Raise ValueError, naming the spec, when the spec's other models cannot use this mean."""

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        """Raise ValueError, naming the spec, when the parameters lack what this mean needs."""

    def line(self, params: EngineParams) -> PathLoss:
        """The log-distance part (K,)."""
        raise NotImplementedError

    def bind(self, params: EngineParams, geometry: Geometry, anchors: np.ndarray) -> BoundMean:
        line = self.line(params)
        return BoundMean(line, line.sigma_db, FloorLoss.of(geometry, anchors))


@dataclass(frozen=True)
class LogDistanceMean(Mean):
    """a_k - 10 gamma_k log10(d / d0): the global fit (the site file's without calibration), or each anchor's
    own with ``per_anchor`` (+per-anchor)."""

    per_anchor: bool = False
    invertible: ClassVar[bool] = True

    @property
    def token(self) -> str:
        return "per-anchor" if self.per_anchor else ""

    def line(self, params: EngineParams) -> PathLoss:
        return params.anchor_pl if self.per_anchor else params.global_pl

    def bind(self, params: EngineParams, geometry: Geometry, anchors: np.ndarray) -> BoundMean:
        return dataclasses.replace(super().bind(params, geometry, anchors),
                                   ranges_from_rssi=self.per_anchor or params.fitted)


@dataclass(frozen=True)
class WallLossMean(Mean):
    """The wall-loss fit's line minus wall_db_k per wall face crossed between particle and anchor (+wall-loss),
    from the site's wall-count raster (no term on a site without walls)."""

    token: ClassVar[str] = "wall-loss"
    uses_map: ClassVar[bool] = True

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        if params.wall_loss is None:
            raise ValueError(f"{spec}: the model has no wall-loss fit (train on a site with walls)")

    def line(self, params: EngineParams) -> PathLoss:
        return params.wall_loss.los

    def bind(self, params: EngineParams, geometry: Geometry, anchors: np.ndarray) -> BoundMean:
        walls = geometry.wall_array()
        bounds = tuple(float(b) for b in geometry.bounds_xy)
        return dataclasses.replace(super().bind(params, geometry, anchors), wall_db=params.wall_loss.wall_db,
                                   count_map=_count_map(anchors, walls, bounds) if len(walls) else None)


@dataclass(frozen=True)
class RadioMapMean(WallLossMean):
    """The wall-loss mean plus the radio map's residual at the particle's cell (+radio-map: fingerprinting,
    not the paper's range model); its spread is the map's held-out residual spread."""

    token: ClassVar[str] = "radio-map"

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        if params.radio_map is None or params.wall_loss is None:
            raise ValueError(f"{spec}: the model has no radio map (train on a recording with true positions)")

    def bind(self, params: EngineParams, geometry: Geometry, anchors: np.ndarray) -> BoundMean:
        return dataclasses.replace(super().bind(params, geometry, anchors), residual_map=params.radio_map,
                                   sigma_db=params.radio_map.sigma_db)


@dataclass(frozen=True)
class LosLineMean(Mean):
    """PFL-M's LOS line: the log-distance part of the wall-loss fit (the walls' loss is the NLOS component's),
    or the per-anchor fit on a site without one."""

    def line(self, params: EngineParams) -> PathLoss:
        return params.anchor_pl if params.wall_loss is None else params.wall_loss.los


@dataclass(frozen=True)
class LosNlosLineMean(Mean):
    """PFL-N's and PFL-NC's LOS line: the LOS part of the LOS/NLOS densities fitted on labelled readings."""

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        if params.los_nlos is None:
            raise ValueError(f"{spec}: the model has no LOS/NLOS densities (train on a site with walls, whose "
                             "geometry labels the calibration readings)")

    def line(self, params: EngineParams) -> PathLoss:
        return params.los_nlos.los


_COUNT_MAPS: dict = {}


def _count_map(anchors: np.ndarray, walls: np.ndarray, bounds_xy) -> WallCountMap:
    """The site's wall-count raster, built once per geometry (engines of one site share it)."""
    key = (anchors.tobytes(), walls.tobytes(), tuple(bounds_xy))
    m = _COUNT_MAPS.get(key)
    if m is None:
        if len(_COUNT_MAPS) >= 8:
            _COUNT_MAPS.clear()
        xmin, xmax, ymin, ymax = bounds_xy
        # 5 cm cells, coarser on a large site so the raster stays within COUNT_MAP_MAX_CELLS
        step = max(0.05, math.sqrt((xmax - xmin) * (ymax - ymin) / COUNT_MAP_MAX_CELLS))
        m = _COUNT_MAPS[key] = WallCountMap.build(anchors, walls, bounds_xy, step_m=step)
    return m


# --------------------------------------------------------------------------- offset models


class Offset:
    """Base of the offset models: what an epoch's readings share beyond the mean.

    ``bind`` gives, for one batch, the line the mean uses (T, 1, K) and the
    correction of the dB residuals (a :class:`CommonOffset`), or None to
    leave them as they are. ``learns``: the model keeps
    estimates across epochs (:class:`blepos.engine.selfcal.SelfCalibration`).
    """

    token: ClassVar[str] = ""
    learns: ClassVar[bool] = False

    def check(self, spec: FilterSpec) -> None:
        """Raise ValueError, naming the spec, when the spec's noise cannot take this offset."""
        if self.token and not spec.noise.takes_offset:
            raise ValueError(f"{spec}: +{self.token} applies to the dB-domain Gaussian filters: PFL+tuned, "
                             "PFL+wall-loss, PFL+radio-map")

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        """Raise ValueError, naming the spec, when the parameters lack what this offset needs."""

    def bind(self, m: MeasurementModel, readings: Readings, line_k: PathLoss, s_k: np.ndarray, mask: np.ndarray):
        raise NotImplementedError


@dataclass(frozen=True)
class NoOffset(Offset):
    """The readings share nothing beyond the mean (the paper's model)."""

    def bind(self, m: MeasurementModel, readings: Readings, line_k: PathLoss, s_k: np.ndarray, mask: np.ndarray):
        return line_k, None


@dataclass(frozen=True)
class CommonOffset:
    """The correction that integrates out an offset common to an epoch's readings, N(0, 1 / prior_precision)
    (0: a flat prior): e -> (e - c, -prior_precision c^2 / 2), c = v . e the offset's posterior mean
    sum(w e) / (prior_precision + sum(w)), w = 1 / s^2. Exact for the Gaussian part: the quadratic form of
    N(e; 0, S + 11' / prior_precision) up to a constant per epoch. v: (T, K), 0 where no reading;
    prior_precision: (T,). :func:`blepos.engine.kernels.db_loglik` applies it to the residuals."""

    v: np.ndarray
    prior_precision: np.ndarray


def common_offset(s_k: np.ndarray, mask: np.ndarray, prior_precision: np.ndarray | None = None) -> CommonOffset:
    """The :class:`CommonOffset` of readings with spreads s_k and mask (T, 1, K); prior_precision (T, 1, 1),
    None for the flat prior (the offset's maximum-likelihood value, its flat-prior marginal)."""
    wt_k = np.where(mask, 1.0 / s_k**2, 0.0)
    wt_sum = np.maximum(wt_k.sum(-1, keepdims=True), 1e-12)
    den = wt_sum if prior_precision is None else prior_precision + wt_sum
    prec = np.zeros(len(s_k)) if prior_precision is None else np.broadcast_to(prior_precision, (len(s_k), 1, 1))
    return CommonOffset((wt_k / den)[:, 0], np.ascontiguousarray(prec.reshape(-1), float))


@dataclass(frozen=True)
class EpochOffset(Offset):
    """An unknown offset common to an epoch's readings (the tag's transmit power, a reference power nobody
    calibrated), integrated out under a flat prior (+relative): the residuals' weighted mean is removed, so
    only the differences between the readings count. That is the marginal up to a constant per epoch."""

    token: ClassVar[str] = "relative"

    def bind(self, m: MeasurementModel, readings: Readings, line_k: PathLoss, s_k: np.ndarray, mask: np.ndarray):
        return line_k, common_offset(s_k, mask)


@dataclass(frozen=True)
class LearnedOffset(Offset):
    """The site's reference-power offset, path-loss exponent and anchor gains, learned across epochs from
    the traffic itself (+selfcal, :mod:`blepos.engine.selfcal`): the mean runs on the learned line, and
    each epoch integrates out a common offset with the estimate's remaining variance."""

    token: ClassVar[str] = "selfcal"
    learns: ClassVar[bool] = True

    def bind(self, m: MeasurementModel, readings: Readings, line_k: PathLoss, s_k: np.ndarray, mask: np.ndarray):
        if readings.cal_slots is None:
            raise ValueError(f"{m.spec}: self-calibration needs each epoch's calibration group (cal_slots)")
        line_k, prec = m.selfcal.line(readings.cal_slots, readings.idx, line_k)
        return line_k, common_offset(s_k, mask, prec)


# --------------------------------------------------------------------------- noise models


class Noise:
    """Base of the noise models: the density of the readings about the mean, which names the spec's base.

    likelihood, uses_classifier: the paper's filter (:func:`blepos.core.pf.make_config`)
    the engine's configuration starts from; takes_offset: an offset model
    other than none applies to it; plain_base: the base of the same filter
    without the classifier (what an epoch without LOS curves is scored with).
    """

    base: ClassVar[str] = ""
    likelihood: ClassVar[str] = "lognormal"
    uses_classifier: ClassVar[bool] = False
    takes_offset: ClassVar[bool] = False

    @property
    def plain_base(self) -> str:
        return self.base

    @property
    def paper_filter(self) -> str:
        """The paper's filter ("PFG", "PFG-C", "PFL", "PFL-C") whose configuration this one starts from."""
        return ("PFG" if self.likelihood == "gaussian" else "PFL") + ("-C" if self.uses_classifier else "")

    def default_mean(self) -> Mean:
        """The mean of a spec that names none."""
        return LogDistanceMean()

    def check(self, spec: FilterSpec) -> None:
        """Raise ValueError, naming the spec, when this noise cannot take the spec's mean."""

    def check_site(self, spec: FilterSpec, params: EngineParams, geometry: Geometry) -> None:
        """Raise ValueError, naming the spec, when the parameters lack what this noise needs."""

    def loglik(self, m: MeasurementModel, readings: Readings, cfg: pf.FilterConfig):
        """The batch's log-likelihood as a function of the particles, X (T, N, 4|5) -> (T, N)."""
        raise NotImplementedError


class RangeNoise(Noise):
    """Ranges from the mean's inverse, scored by :func:`blepos.core.pf.log_likelihood` (Sec. V)."""

    def check(self, spec: FilterSpec) -> None:
        if not spec.mean.invertible:
            raise ValueError(f"{spec}: +{spec.mean.token} is a dB-domain model, without ranges: use it with PFL")

    def loglik(self, m: MeasurementModel, readings: Readings, cfg: pf.FilterConfig):
        z = m.mean.ranges(readings, m.spec)
        if cfg.use_classifier != self.uses_classifier:
            cfg = dataclasses.replace(cfg, use_classifier=self.uses_classifier)
        return pf.make_range_loglik(m.anchors[readings.idx], z, readings.mask, cfg, readings.los_fn)


@dataclass(frozen=True)
class GaussianRange(RangeNoise):
    """PFG: each range z_k ~ N(d_k, sigma_n^2), Table I's 3 m or the fitted spread with +tuned."""

    base: ClassVar[str] = "PFG"
    likelihood: ClassVar[str] = "gaussian"


@dataclass(frozen=True)
class LogNormalRange(RangeNoise):
    """PFL: ln z_k ~ N(ln d_k, sigma_ln^2), Table I's 0.4 or the fitted spread's with +tuned."""

    base: ClassVar[str] = "PFL"


@dataclass(frozen=True)
class ClassifierGate(RangeNoise):
    """The -C bases (the paper's eqs. 3-4): a reading counts with its classifier weight p(LOS) when that is
    above p_los, else with the constant p_rand."""

    inner: RangeNoise
    uses_classifier: ClassVar[bool] = True

    @property
    def base(self) -> str:
        return self.inner.base + "-C"

    @property
    def likelihood(self) -> str:
        return self.inner.likelihood

    @property
    def plain_base(self) -> str:
        return self.inner.base


@dataclass(frozen=True)
class DbGaussian(Noise):
    """PFL in the dB domain: r_k ~ (1 - eps) N(mu_k(x), s_k^2) + eps U(OUTLIER_SPAN_DB), eps the learned
    outlier share with +tuned (else 0), s_k the mean's spread (at least MIN_SIGMA_DB)."""

    base: ClassVar[str] = "PFL"
    takes_offset: ClassVar[bool] = True

    def loglik(self, m: MeasurementModel, readings: Readings, cfg: pf.FilterConfig):
        r, mask = m.rssi(readings)
        s_k = np.maximum(m.mean.sigma_db[readings.idx], MIN_SIGMA_DB)[:, None, :]
        base = m.mean.line.take(readings.idx[:, None, :])
        line_k, offset = m.spec.offset.bind(m, readings, base, s_k, mask)
        residual = m.mean.residuals(readings.idx, r[:, 0], m.anchors, cfg.receiver_height_m, cfg.likelihood_dtype,
                                    None if line_k is base else line_k)
        dtype = np.dtype(cfg.likelihood_dtype)
        g, p, q, const = db_constants(s_k[:, 0], mask[:, 0], m.outlier_share, dtype)
        T, K = g.shape
        if offset is None:
            v, prec = np.zeros((T, K), dtype), np.zeros(T)
        else:
            v, prec = np.ascontiguousarray(offset.v, dtype), offset.prior_precision
        outliers = m.outlier_share > 0.0
        silent = _silence_loglik(m, readings, cfg, dtype) if readings.silence is not None else None

        def loglik(X: np.ndarray) -> np.ndarray:
            e = residual(X)
            ll = np.empty((T, e.shape[-1]))
            db_loglik(e, v, prec, g, p, q, outliers, ll)
            if not outliers:
                ll += const[:, None]
            if silent is not None:
                ll += silent(X, np.einsum("tk,tkn->tn", v, e))
            return ll
        return loglik


def _silence_loglik(m: MeasurementModel, readings: Readings, cfg: pf.FilterConfig, dtype):
    """The log-probability of the epochs' silent anchors (:class:`Silence`) as a function of the particles
    and the epoch offset c (T, N) the heard readings give them: X, c -> (T, N); None when no epoch has one.
    A silent anchor's mean is the one its heard readings would be scored on (the learned line with
    +selfcal), shifted by c; per silence log(1 - hear Phi((mu_j + c - floor) / s_j)), one compiled pass
    (:func:`blepos.engine.kernels.silence_loglik`)."""
    sil = readings.silence
    if not sil.mask.any():
        return None
    s_j = np.maximum(m.mean.sigma_db[sil.idx], MIN_SIGMA_DB)
    base = m.mean.line.take(sil.idx[:, None, :])
    line = base if m.selfcal is None else m.selfcal.line(readings.cal_slots, sil.idx, base)[0]
    floor = np.full(sil.idx.shape, sil.floor_dbm)
    residual = m.mean.residuals(sil.idx, floor, m.anchors, cfg.receiver_height_m, dtype,
                                None if line is base else line)
    inv_s = np.where(sil.mask, 1.0 / s_j, 0.0).astype(dtype)
    hear = np.where(sil.mask, sil.hear, 0.0).astype(dtype)

    def loglik(X: np.ndarray, c: np.ndarray) -> np.ndarray:
        e = residual(X)  # floor - mu_j
        ll = np.zeros(e.shape[::2])
        silence_loglik(e, np.ascontiguousarray(c, e.dtype), inv_s, hear, ll)
        return ll
    return loglik


def db_constants(s_k: np.ndarray, mask: np.ndarray, eps: float, dtype) -> tuple[np.ndarray, ...]:
    """The per-reading constants of the summed log-density of dB residuals under :class:`DbGaussian`
    (:func:`blepos.engine.kernels.db_loglik`), s_k and mask (T, K): g, p, q (T, K) in ``dtype`` and the
    Gaussian's constant (T,) float64.

    Per reading log((1 - eps) N(e; 0, s^2) + eps / OUTLIER_SPAN_DB) is log(p exp(-(e g)^2) + q) with
    g = 1 / (sqrt(2) s), p = (1 - eps) / (sqrt(2 pi) s), q = eps / OUTLIER_SPAN_DB (a masked reading has
    g = p = 0, q = 1: it adds nothing): one exp and one log a value. With eps = 0 it is the Gaussian's
    quadratic form -(e g)^2 plus the constant sum(-log s - log sqrt(2 pi)) over the readings."""
    g = np.where(mask, math.sqrt(0.5) / s_k, 0.0).astype(dtype)
    if eps <= 0.0:
        const = np.where(mask, -np.log(s_k) - _LOG_SQRT_2PI, 0.0).sum(-1)
        return g, np.zeros_like(g), np.ones_like(g), const
    p = np.where(mask, (1.0 - eps) / (s_k * math.sqrt(2.0 * math.pi)), 0.0).astype(dtype)
    q = np.where(mask, eps / OUTLIER_SPAN_DB, 1.0).astype(dtype)
    return g, p, q, np.zeros(len(g))


class LosNlosMixture(Noise):
    """Per reading log[w N(r; mu, s) + (1 - w) EMG(r; mu, s, lam)] (with the outlier share of +tuned): a LOS
    Gaussian about the mixture's own LOS line and an NLOS reading weaker by an extra loss ~ Exp(mean lam).
    Subclasses say where the line, lam and the LOS weight w come from."""

    min_sigma_db: ClassVar[float | None] = None

    def check(self, spec: FilterSpec) -> None:
        if spec.mean != self.default_mean():
            raise ValueError(f"{spec}: {self.base} has per-anchor fits already: drop +{spec.mean.token}")

    def nlos_scale_db(self, params: EngineParams, idx: np.ndarray) -> np.ndarray:
        """lam of the readings of anchors idx (T, K): (T, 1, K) dB."""
        raise NotImplementedError

    def los_weight(self, params: EngineParams, readings: Readings):
        """w as a function of (d (T, N, K), X): broadcastable to (T, N, K)."""
        raise NotImplementedError

    def loglik(self, m: MeasurementModel, readings: Readings, cfg: pf.FilterConfig):
        r, mask = m.rssi(readings)
        mean_dbm = m.mean.at(readings.idx)
        s_k = m.mean.sigma_db[readings.idx]
        s_k = (s_k if self.min_sigma_db is None else np.maximum(s_k, self.min_sigma_db))[:, None, :]
        lam_k = self.nlos_scale_db(m.params, readings.idx)
        weight = self.los_weight(m.params, readings)
        eps, distances = m.outlier_share, m.distances(readings, cfg)

        def loglik(X: np.ndarray) -> np.ndarray:
            d = distances(X)
            mu = mean_dbm(X, d)
            l_los = _log_gauss((r - mu) / s_k, s_k)
            l_nlos = log_emg(r, mu, s_k, lam_k)
            w = weight(d, X)
            ll = _with_outliers(np.logaddexp(np.log(w) + l_los, np.log1p(-w) + l_nlos), eps)
            return np.where(mask, ll, 0.0).sum(-1, dtype=float)
        return loglik


@dataclass(frozen=True)
class ClassifierMixture(LosNlosMixture):
    """PFL-M: w is the classifier's p(LOS) at each particle's distance (0.5 without LOS curves); the line
    and lam (at least 1 dB) from the wall-loss fit, or the per-anchor fit and NLOS_SCALE_DB without one."""

    base: ClassVar[str] = "PFL-M"
    uses_classifier: ClassVar[bool] = True
    min_sigma_db: ClassVar[float | None] = MIN_SIGMA_DB

    @property
    def plain_base(self) -> str:
        return "PFL"

    def default_mean(self) -> Mean:
        return LosLineMean()

    def nlos_scale_db(self, params: EngineParams, idx: np.ndarray) -> np.ndarray:
        wl = params.wall_loss
        lam = np.full(len(params.anchor_ids), NLOS_SCALE_DB) if wl is None else wl.nlos_extra_db
        return np.maximum(lam[idx], 1.0)[:, None, :]

    def los_weight(self, params: EngineParams, readings: Readings):
        los_fn = readings.los_fn

        def weight(d: np.ndarray, X: np.ndarray) -> np.ndarray:
            if los_fn is None:
                return np.full(d.shape, 0.5)
            return np.clip(np.asarray(los_fn(d), float), 1e-6, 1 - 1e-6)
        return weight


@dataclass(frozen=True)
class LosShareMixture(LosNlosMixture):
    """PFL-N: a proper likelihood of each reading, w the anchor's LOS share of the labelled calibration
    readings (in [0.01, 0.99]); line and lam from the LOS/NLOS densities."""

    base: ClassVar[str] = "PFL-N"

    def default_mean(self) -> Mean:
        return LosNlosLineMean()

    def nlos_scale_db(self, params: EngineParams, idx: np.ndarray) -> np.ndarray:
        return params.los_nlos.nlos_db[idx][:, None, :]

    def los_weight(self, params: EngineParams, readings: Readings):
        share = params.los_nlos.los_share[readings.idx][:, None, :]

        def weight(d: np.ndarray, X: np.ndarray) -> np.ndarray:
            return np.clip(share, 0.01, 0.99)
        return weight


@dataclass(frozen=True)
class CloudClassifierMixture(LosShareMixture):
    """PFL-NC: w per reading is the classifier's p(LOS | r_k, d_k(x)) averaged over the predicted cloud with
    its weights, the same for every particle, so no particle gains by standing where a reading looks NLOS
    (docs/classifier.md); without LOS curves, PFL-N's share."""

    base: ClassVar[str] = "PFL-NC"
    uses_classifier: ClassVar[bool] = True

    @property
    def plain_base(self) -> str:
        return "PFL-N"

    def los_weight(self, params: EngineParams, readings: Readings):
        if readings.los_fn is None:
            return super().los_weight(params, readings)
        los_fn, prior_lw = readings.los_fn, readings.prior_lw

        def weight(d: np.ndarray, X: np.ndarray) -> np.ndarray:
            pc = np.asarray(los_fn(d), float)  # (T, N, K) at each particle's distance
            wt = np.full(X.shape[:2], 1.0 / X.shape[1]) if prior_lw is None else np.exp(pf.normalise(prior_lw))
            return np.clip(np.einsum("tn,tnk->tk", wt, pc)[:, None, :], 0.01, 0.99)
        return weight


# --------------------------------------------------------------------------- bound to an engine


class MeasurementModel:
    """A spec's mean, noise and offset bound to one engine's parameters and site: :meth:`loglik`."""

    def __init__(self, spec: FilterSpec, params: EngineParams, geometry: Geometry, anchors: np.ndarray):
        self.spec = spec
        self.params = params
        self.anchors = anchors
        self.mean = spec.mean.bind(params, geometry, anchors)
        self.outlier_share = params.outlier_share if spec.tuned else 0.0
        self.selfcal = None
        if spec.offset.learns:
            from blepos.engine.selfcal import SelfCalibration

            self.selfcal = SelfCalibration(self.mean.line.gamma, fitted=params.fitted,
                                           temperature=params.temperature if spec.tuned else 1.0,
                                           outlier_share=self.outlier_share, outlier_span_db=OUTLIER_SPAN_DB)

    def loglik(self, readings: Readings, cfg: pf.FilterConfig) -> Callable[[np.ndarray], np.ndarray]:
        """The readings' log-likelihood, X (T, N, 4|5) -> (T, N) (untempered)."""
        return self.spec.noise.loglik(self, readings, cfg)

    def rssi(self, readings: Readings) -> tuple[np.ndarray, np.ndarray]:
        """The readings' RSSI and mask as (T, 1, K), for the dB-domain noises."""
        if readings.rssi_dbm is None:
            raise ValueError(f"{self.spec} scores RSSI: the epochs need rssi_dbm")
        return (np.where(readings.mask, readings.rssi_dbm, PLACEHOLDER_DBM)[:, None, :],
                readings.mask[:, None, :])

    def learn(self, readings: Readings, X_pred: np.ndarray, X_post: np.ndarray, lw_post: np.ndarray,
              cfg: pf.FilterConfig, rng: np.random.Generator) -> None:
        """Self-calibration's update from one step: the readings, the predicted cloud (T, N, D) the step
        scored and the posterior (X_post, lw_post); a no-op without +selfcal."""
        sc = self.selfcal
        if sc is None or readings.rssi_dbm is None or not readings.mask.any():
            return
        T, N = lw_post.shape
        M = min(N, sc.settings.subset)
        pick = rng.choice(N, M, replace=False) if M < N else np.arange(N)
        r, mask = readings.rssi_dbm, readings.mask
        r = np.where(mask, r, PLACEHOLDER_DBM)
        s_k = np.maximum(self.mean.sigma_db[readings.idx], MIN_SIGMA_DB)
        residual = self.mean.residuals(readings.idx, r, self.anchors, cfg.receiver_height_m,
                                       cfg.likelihood_dtype, with_log=True)

        def at(X: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
            e, L = residual(X)  # (T, K, M)
            return np.swapaxes(r[..., None] - e, 1, 2), np.swapaxes(L, 1, 2)  # the mean and regressor (T, M, K)

        mu_pred, L_pred = at(X_pred[:, pick])
        mu_post, L_post = at(X_post[:, pick])
        w = lw_post[:, pick]
        w = np.exp(w - w.max(-1, keepdims=True))
        w /= w.sum(-1, keepdims=True)
        silent = None
        sil = readings.silence
        if sil is not None and sil.mask.any():  # the silent anchors' base mean and regressor at the subset
            floor = np.full(sil.idx.shape, sil.floor_dbm)
            e, L = self.mean.residuals(sil.idx, floor, self.anchors, cfg.receiver_height_m, cfg.likelihood_dtype,
                                       with_log=True)(X_pred[:, pick])
            silent = (sil, np.maximum(self.mean.sigma_db[sil.idx], MIN_SIGMA_DB),
                      np.swapaxes(floor[..., None] - e, 1, 2), np.swapaxes(L, 1, 2))
        sc.update(readings.cal_slots, readings.idx, r, mask, s_k, mu_pred, L_pred, mu_post, L_post, w,
                  dtype=cfg.likelihood_dtype, silent=silent)

    def distances(self, readings: Readings, cfg: pf.FilterConfig) -> Callable[[np.ndarray], np.ndarray]:
        """X -> the particles' 3-D distances to the readings' anchors (T, N, K), in the likelihood's dtype."""
        A, h, dtype = self.anchors[readings.idx], cfg.receiver_height_m, cfg.likelihood_dtype

        def distances(X: np.ndarray) -> np.ndarray:
            return pf.particle_distances(X, A, h, dtype)
        return distances
