"""Beacon health from what the localizer sees (issue 8, part 3).

Per anchor, from each filtered epoch (the pose estimate and the readings it used):

- **LOS rate**: share of its readings the classifier judged LOS at the pose
  (``PoseEstimate.anchors_nlos``), an EWMA over ``tau_s`` and the same share
  over its first ``baseline_n`` readings (its own baseline);
- **residual**: measured RSSI minus the RSSI the site predicts at the pose
  estimate (path loss at the distance to the anchor, minus the attenuation of
  the site's walls on the way), dB; reported as an EWMA over ``tau_s`` and
  the mean of its first ``baseline_n`` residuals;
- **revisit residual** (like with like): the pose's place, on a grid of
  ``cell_m`` squares, keeps the mean of the anchor's first
  ``cell_baseline_n`` residuals there. A reading in a place whose baseline is
  at least ``revisit_after_s`` old is compared with it; the median of those
  differences over the last ``compare_window_s``, once they come from at least
  ``min_cells`` places, is the revisit residual. A weak battery lowers every
  reading everywhere: *drifting* when the revisit residual is below
  ``-drift_db``. Comparing like with like matters: shadowing is a property
  of the place, so along a route a healthy beacon's residual swings by
  ±10 dB (its EWMA against its first readings raised false alarms on 4 of
  the simulator's 18 healthy beacons), while at the same place it stays
  within a few dB (tests/test_health.py). The square (4 m) must be larger
  than the pose error, or a later lap's "same place" is another one
  (docs/health.md);
- **silence**: time the anchor went unheard while the pose says it should be
  heard (path-loss RSSI at the pose above ``audible_dbm``): *silent* after
  ``silent_after_s`` of that. An anchor never heard and never expected is
  *unknown*;
- **rejection rate**: the share of readings judged NLOS among those the
  site's walls say are LOS at the pose (so that walking behind a wall does
  not count), reported as an EWMA and its first ``baseline_n``; compared like
  with like as the residual (each place's first LOS share against the
  recent ones there): *degraded* when the NLOS share at revisited places
  rose by more than ``reject_rise``.

Without the walls in the prediction, the residual and the NLOS share of a
healthy beacon swing by 10 dB and 0.8 as the target walks behind walls
(measured on the simulated office, tests/test_health.py); with them they
track the beacon, not the place.

Only epochs whose pose standard deviation is below ``max_pose_sd_m`` count
(a filter still converging says little about a beacon). Status precedence:
silent > drifting > degraded > ok. A site walked once never revisits a place,
so drift and degradation need a route that comes back (a patrol, a day of
people walking the same corridors); until then they stay ok. Memory: at most
``max_cells`` places and 20,000 comparisons (a preallocated ring) per anchor.
Pure: times are the epochs' t_s.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import log_distance_dbm

__all__ = ["AnchorHealth", "BeaconHealthTracker", "HealthConfig", "STATUSES"]

STATUSES = ("ok", "degraded", "silent", "drifting", "unknown")
Status = Literal["ok", "degraded", "silent", "drifting", "unknown"]


@dataclass(frozen=True)
class HealthConfig:
    """Thresholds of the health status (dB, s, shares)."""

    tau_s: float = 30.0  # EWMA time constant, s
    baseline_n: int = 150  # readings in an anchor's overall baseline (reported, not judged)
    drift_db: float = 10.0  # revisit residual this far below zero: drifting
    reject_rise: float = 0.35  # NLOS share at revisited places this much higher: degraded
    cell_m: float = 4.0  # side of a place, m: larger than the pose error (2-5 m median in the simulator)
    cell_baseline_n: int = 10  # readings in a place's baseline
    revisit_after_s: float = 120.0  # a place's baseline must be this old to be compared with
    compare_window_s: float = 200.0  # revisit differences kept, s
    min_cells: int = 4  # places the differences must come from before any verdict
    min_comparisons: int = 20  # and at least this many differences
    max_cells: int = 4096  # places kept per anchor
    silent_after_s: float = 10.0  # expected but unheard this long: silent
    audible_dbm: float = -80.0  # path-loss RSSI at the pose above this: the anchor should be heard
    max_pose_sd_m: float = 2.0  # epochs with a less certain pose are ignored

    def __post_init__(self) -> None:
        if self.tau_s <= 0 or self.baseline_n < 1 or self.silent_after_s <= 0 or self.max_pose_sd_m <= 0:
            raise ValueError("need tau_s > 0, baseline_n >= 1, silent_after_s > 0, max_pose_sd_m > 0")
        if (self.cell_m <= 0 or self.cell_baseline_n < 1 or self.compare_window_s <= 0 or self.min_cells < 1
                or self.max_cells < 1):
            raise ValueError("need cell_m > 0, cell_baseline_n >= 1, compare_window_s > 0, min_cells >= 1, "
                             "max_cells >= 1")


@dataclass
class _Place:
    """One anchor's baseline at one place: its first residuals and LOS judgements there."""

    res_sum: float = 0.0
    res_n: int = 0
    los_sum: float = 0.0
    los_n: int = 0
    t_last_s: float = 0.0  # time of the newest baseline reading


class _Revisits:
    """Same-place differences in a preallocated ring (memory fixed from the first): per entry the
    time, residual minus the place's, LOS minus the place's share (nan if unjudged) and the place."""

    def __init__(self, capacity: int = 20_000):
        self.capacity = capacity
        self.data: np.ndarray | None = None  # (capacity, 4): t_s, d_res, d_los, cell code
        self.n = 0  # entries ever written

    def append(self, t_s: float, d_res: float, d_los: float, cell: tuple[int, int]) -> None:
        if self.data is None:
            self.data = np.full((self.capacity, 4), np.nan)
        self.data[self.n % self.capacity] = (t_s, d_res, d_los, cell[0] * 65_536 + cell[1])
        self.n += 1

    def since(self, t0_s: float) -> np.ndarray:
        """The entries from ``t0_s`` on, any order, as (m, 4)."""
        if self.data is None:
            return np.empty((0, 4))
        kept = self.data[: min(self.n, self.capacity)]
        return kept[kept[:, 0] >= t0_s]


@dataclass
class AnchorHealth:
    """Running numbers of one anchor."""

    anchor_id: str
    readings: int = 0
    classified: int = 0  # readings with a LOS/NLOS judgement
    last_seen_t_s: float | None = None
    unheard_expected_s: float = 0.0
    expected_ever: bool = False
    residual_ewma_db: float | None = None
    residual_baseline_db: float | None = None
    los_rate_ewma: float | None = None
    los_rate_baseline: float | None = None
    _res_sum: float = 0.0
    _res_n: int = 0
    _los_sum: float = 0.0
    _los_n: int = 0
    _t_res: float | None = None
    _t_los: float | None = None
    places: dict = field(default_factory=dict)  # (i, j) cell -> _Place
    revisits: _Revisits = field(default_factory=_Revisits)
    revisit_residual_db: float | None = None
    revisit_los_change: float | None = None
    revisit_cells: int = 0
    status: Status = "unknown"
    reasons: list[str] = field(default_factory=list)


def _ewma(prev: float | None, x: float, dt_s: float, tau_s: float) -> float:
    """EWMA with a time constant: weight 1 - exp(-dt / tau) on the new value (irregular sampling)."""
    if prev is None:
        return x
    w = 1.0 - math.exp(-max(dt_s, 0.0) / tau_s)
    return prev + w * (x - prev)


class BeaconHealthTracker:
    """Health of every anchor of a site from the localizer's epochs.

    anchor_ids: (A,); anchors_xyz: (A, 3) m; pathloss: (A, 3) rows of (a_dbm,
    gamma, d0_m) per anchor; receiver_height_m: the target's height;
    wall_db(x, y) -> (A,): attenuation of the walls between (x, y) and each
    anchor, dB (None: no walls). :meth:`for_site` builds all from a site.
    """

    def __init__(self, anchor_ids, anchors_xyz, pathloss, receiver_height_m: float,
                 cfg: HealthConfig | None = None, wall_db: Callable[[float, float], np.ndarray] | None = None):
        self.cfg = cfg or HealthConfig()
        self.ids = tuple(anchor_ids)
        self.index = {a: i for i, a in enumerate(self.ids)}
        self.xyz = np.asarray(anchors_xyz, float).reshape(len(self.ids), 3)
        self.pl = np.asarray(pathloss, float).reshape(len(self.ids), 3)
        self.h = float(receiver_height_m)
        self.wall_db = wall_db
        self.anchors = {a: AnchorHealth(a) for a in self.ids}
        self._t_prev: dict[str, float] = {}  # target -> previous epoch t_s
        self.epochs = 0
        self.epochs_ignored = 0
        self.t_s = 0.0

    @classmethod
    def for_site(cls, site, cfg: HealthConfig | None = None) -> "BeaconHealthTracker":
        """A tracker for a :class:`blepos.wire.site.Site`: its anchors, path loss (per anchor) and walls."""
        ids = site.anchor_ids()
        pl = [(p.a_dbm, p.gamma, p.d0_m) for p in map(site.pathloss_for, ids)]
        A = site.anchor_positions()[:, :2]

        def wall_db(x_m: float, y_m: float) -> np.ndarray:
            return np.asarray(site.attenuation_db(np.broadcast_to([x_m, y_m], A.shape), A), float)

        return cls(ids, site.anchor_positions(), pl, site.receiver_height_m, cfg,
                   wall_db if site.walls else None)

    def predicted_rssi_dbm(self, x_m: float, y_m: float) -> tuple[np.ndarray, np.ndarray]:
        """(RSSI the site predicts from every anchor at (x, y), dBm (A,); wall attenuation, dB (A,))."""
        d = anchor_distances(x_m, y_m, self.h, self.xyz)
        a, g, d0 = self.pl.T
        walls = self.wall_db(x_m, y_m) if self.wall_db is not None else np.zeros(len(self.ids))
        return log_distance_dbm(a, g, d0, np.maximum(d, 0.1)) - walls, walls

    def update(self, target_id: str, t_s: float, x_m: float, y_m: float, pose_sd_m: float,
               rssi_dbm: dict[str, float], nlos: set[str] | None) -> None:
        """One epoch: the pose (x, y, its sd), the readings used (anchor -> RSSI, dBm), and the
        anchors judged NLOS (None: an unclassified epoch, no judgement)."""
        cfg = self.cfg
        self.t_s = max(self.t_s, t_s)
        dt = max(0.0, t_s - self._t_prev.get(target_id, t_s))
        self._t_prev[target_id] = t_s
        for a in rssi_dbm:
            st = self.anchors.get(a)
            if st is not None:
                st.readings += 1
                st.last_seen_t_s = t_s if st.last_seen_t_s is None else max(st.last_seen_t_s, t_s)
                st.unheard_expected_s = 0.0
        if not (pose_sd_m <= cfg.max_pose_sd_m):
            self.epochs_ignored += 1
            return
        self.epochs += 1
        pred, walls = self.predicted_rssi_dbm(x_m, y_m)
        cell = (math.floor(x_m / cfg.cell_m), math.floor(y_m / cfg.cell_m))
        for i in np.nonzero(pred >= cfg.audible_dbm)[0]:
            st = self.anchors[self.ids[i]]
            st.expected_ever = True
            if st.anchor_id not in rssi_dbm:
                st.unheard_expected_s += dt
        for a, r in rssi_dbm.items():
            st = self.anchors.get(a)
            i = self.index.get(a)
            # only where the site's prediction holds: no wall on the way (the pose says), and near
            # enough that the receiver's sensitivity does not censor the weak readings
            if st is None or walls[i] > 0.0 or pred[i] < cfg.audible_dbm:
                continue
            res = float(r) - float(pred[i])
            if st._res_n < cfg.baseline_n:
                st._res_sum += res
                st._res_n += 1
                st.residual_baseline_db = st._res_sum / st._res_n
            st.residual_ewma_db = _ewma(st.residual_ewma_db, res, t_s - (st._t_res or t_s), cfg.tau_s)
            st._t_res = t_s
            los = math.nan if nlos is None else (0.0 if a in nlos else 1.0)
            self._revisit(st, cell, t_s, res, los)
            if nlos is not None:
                st.classified += 1
                if st._los_n < cfg.baseline_n:
                    st._los_sum += los
                    st._los_n += 1
                    st.los_rate_baseline = st._los_sum / st._los_n
                st.los_rate_ewma = _ewma(st.los_rate_ewma, los, t_s - (st._t_los or t_s), cfg.tau_s)
                st._t_los = t_s

    def forget(self, target_id: str) -> None:
        """Drop what is kept per target (its previous epoch time): call when the target is gone."""
        self._t_prev.pop(target_id, None)

    def _revisit(self, st: AnchorHealth, cell: tuple[int, int], t_s: float, res: float, los: float) -> None:
        """Build the place's baseline, or compare with it once it is old enough."""
        cfg = self.cfg
        pl = st.places.get(cell)
        if pl is None:
            if len(st.places) >= cfg.max_cells:
                return
            pl = st.places[cell] = _Place()
        if pl.res_n < cfg.cell_baseline_n:
            pl.res_sum += res
            pl.res_n += 1
            if not math.isnan(los):
                pl.los_sum += los
                pl.los_n += 1
            pl.t_last_s = t_s
            return
        if t_s - pl.t_last_s < cfg.revisit_after_s:
            return  # the same visit (or too soon after it): not a revisit
        d_los = los - pl.los_sum / pl.los_n if pl.los_n and not math.isnan(los) else math.nan
        st.revisits.append(t_s, res - pl.res_sum / pl.res_n, d_los, cell)

    def _revisit_numbers(self, st: AnchorHealth) -> None:
        """The revisit residual and LOS change (None until enough places were revisited)."""
        cfg = self.cfg
        recent = st.revisits.since(self.t_s - cfg.compare_window_s)
        st.revisit_cells = len(np.unique(recent[:, 3]))
        st.revisit_residual_db = st.revisit_los_change = None
        if st.revisit_cells >= cfg.min_cells and len(recent) >= cfg.min_comparisons:
            st.revisit_residual_db = float(np.median(recent[:, 1]))
            d_los = recent[:, 2][~np.isnan(recent[:, 2])]
            if len(d_los) >= cfg.min_comparisons:
                st.revisit_los_change = float(np.mean(d_los))

    def _status(self, st: AnchorHealth) -> tuple[Status, list[str]]:
        cfg = self.cfg
        reasons = []
        if st.unheard_expected_s >= cfg.silent_after_s:
            reasons.append(f"unheard for {st.unheard_expected_s:.0f} s where it should be heard")
            return "silent", reasons
        if st.readings == 0:
            return ("unknown", ["never heard, never expected"]) if not st.expected_ever else ("ok", reasons)
        status: Status = "ok"
        self._revisit_numbers(st)
        if st.revisit_residual_db is not None and st.revisit_residual_db < -cfg.drift_db:
            reasons.append(f"{-st.revisit_residual_db:.1f} dB weaker than before at {st.revisit_cells} places "
                           f"revisited in the last {cfg.compare_window_s:.0f} s")
            status = "drifting"
        if st.revisit_los_change is not None and -st.revisit_los_change > cfg.reject_rise:
            reasons.append(f"judged NLOS {-st.revisit_los_change:.2f} more often than before at "
                           f"{st.revisit_cells} places revisited")
            if status == "ok":
                status = "degraded"
        return status, reasons

    def report(self) -> dict[str, dict[str, Any]]:
        """anchor -> {status, reasons, numbers}; also sets each AnchorHealth's status."""
        out = {}
        for a, st in self.anchors.items():
            st.status, st.reasons = self._status(st)
            out[a] = {
                "status": st.status, "reasons": list(st.reasons), "readings": st.readings,
                "last_seen_t_s": st.last_seen_t_s,
                "silent_s": (self.t_s - st.last_seen_t_s) if st.last_seen_t_s is not None else None,
                "unheard_expected_s": st.unheard_expected_s,
                "los_rate": st.los_rate_ewma, "los_rate_baseline": st.los_rate_baseline,
                "residual_db": st.residual_ewma_db, "residual_baseline_db": st.residual_baseline_db,
                "revisit_residual_db": st.revisit_residual_db, "revisit_los_change": st.revisit_los_change,
                "revisit_cells": st.revisit_cells,
            }
        return out
