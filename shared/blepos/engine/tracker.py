"""Many targets, one particle filter each, updated in batches.

The localizer service and the offline evaluator (`blepos eval`) both drive
this class, so a live run and an offline run of the same recording go
through the same numbers. Targets are created at their first epoch (global
localisation: particles uniform over the site bounds) and evicted by the
caller. The targets given to one :meth:`Tracker.update` call are filtered
in batched :func:`blepos.core.pf.sir_step` calls per group (classified / plain),
with arrays (T, N, 4) ((T, N, 5) with the height on a site with floors), at
most :attr:`Tracker.max_group` targets and :attr:`Tracker.max_group_particles`
particles a call.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from blepos.core import pf
from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import PathLoss
from blepos.core.surface import Grid, interp_curves
from blepos.engine import Engine, EngineParams, Geometry
from blepos.engine.silence import AirTime

__all__ = ["Epoch", "TrackResult", "Tracker"]


@dataclass
class Epoch:
    """One target's readings at one time.

    anchor_idx: (K,) indices into the tracker's anchors; z_m: (K,) ranges
    from the path-loss inverse; curves: (K, G) LOS curves on ``grid`` (None
    for an unclassified epoch); rssi_dbm: (K,) the readings (the engine's dB
    models and learned path loss need them); cal_group: the self-calibration
    group (+selfcal; all live targets share the default).
    """

    target_id: str
    t_s: float
    anchor_idx: np.ndarray
    z_m: np.ndarray
    curves: np.ndarray | None = None
    grid: Grid | None = None
    rssi_dbm: np.ndarray | None = None
    cal_group: str = ""  # whose self-calibration the epoch feeds and uses (+selfcal): live targets share one

    @property
    def classified(self) -> bool:
        return self.curves is not None


@dataclass
class TrackResult:
    target_id: str
    t_s: float
    mean: np.ndarray  # (4,) [x, vx, y, vy], or (5,) with the mean height z
    cov_xy: np.ndarray  # (2, 2)
    n_eff: float
    nlos_idx: np.ndarray  # anchors judged NLOS at the estimate (classified epochs)
    classified: bool
    floor_probs: np.ndarray | None = None  # (F,) on a site with floors: each floor's probability

    @property
    def floor(self) -> int | None:
        """The most probable floor's index (sites with floors), else None."""
        return None if self.floor_probs is None else int(np.argmax(self.floor_probs))


class Tracker:
    """Per-target SIR filters with batched updates, each step built by a :class:`blepos.engine.Engine`.

    cfg: the variant's FilterConfig (its use_classifier says whether
    classified epochs use the classifier); unclassified epochs always use the
    plain filter of the same family. anchors_xyz: (A, 3); bounds_xy: (xmin,
    xmax, ymin, ymax) for initialisation and the soft floor constraint
    (bounds_sigma_m; None turns it off, giving the paper's plain filter).
    engine: the filter of any spec (:meth:`from_engine`); without it, the
    paper's filter named by cfg with Table I parameters. silences: whether
    the anchors an epoch did not hear are scored (:mod:`blepos.engine.silence`,
    :attr:`airtime`); None: when the engine's spec does (``scores_silence``).
    """

    max_group = 128
    """Targets filtered in one vectorised step at most; larger updates go in several (see also
    :attr:`max_group_particles`)."""
    max_group_particles = 64_000
    """Particles (targets x particles per target) filtered in one vectorised step at most: 128 targets of
    100 or of 500 particles. The compiled passes of the dB-domain step (:mod:`blepos.engine.kernels`) keep
    one (T, K, N) array, so a larger group spreads the step's fixed cost over more targets (BENCHMARKS.md,
    bench core: 1.35x per target for 128 targets of 500 particles against 32)."""

    def __init__(self, cfg: pf.FilterConfig, anchors_xyz: np.ndarray, bounds_xy, rng: np.random.Generator,
                 bounds_sigma_m: float | None = 0.5, engine: Engine | None = None, silences: bool | None = None):
        self.anchors = np.asarray(anchors_xyz, float)
        self.bounds_xy = tuple(float(b) for b in bounds_xy)
        self.rng = rng
        self.bounds_sigma_m = bounds_sigma_m
        if engine is None:  # the paper's filter of cfg; its ranges come with the epochs (no path loss needed)
            ids = tuple(f"a{k}" for k in range(len(self.anchors)))
            base = ("PFG" if cfg.likelihood == "gaussian" else "PFL") + ("-C" if cfg.use_classifier else "")
            row = PathLoss(d0_m=cfg.d0_m).rows(len(ids))
            engine = Engine(base, EngineParams(ids, row, row),
                            Geometry(ids, self.anchors, self.bounds_xy, np.zeros((0, 4)), cfg.receiver_height_m),
                            bounds_sigma_m=bounds_sigma_m)
            engine.cfg = cfg
        self.engine = engine
        cfg = engine.cfg
        # every target's particles live in one pool, a slot each: an update gathers its targets'
        # clouds with one fancy index and scatters them back with another (no Python loop over the
        # targets), and memory is one block, freed slots reused
        n = cfg.n_particles
        self._slot: dict[str, int] = {}
        self._free: list[int] = []
        self._X = np.empty((0, n, engine.state_dim))
        self._lw = np.empty((0, n))
        self._t = np.empty(0)
        # silences: score the anchors an epoch did not hear (None: when the engine's spec does, scores_silence;
        # True also serves a dB filter that runs on the true parameters)
        self.airtime = AirTime(len(self.anchors)) if (engine.scores_silence if silences is None else silences) else None

    @classmethod
    def from_engine(cls, engine: Engine, rng: np.random.Generator, silences: bool | None = None) -> "Tracker":
        g = engine.geometry
        return cls(engine.cfg, g.anchors_xyz, g.bounds_xy, rng, engine.bounds_sigma_m, engine, silences)

    @property
    def cfg(self) -> pf.FilterConfig:
        return self.engine.cfg

    @cfg.setter
    def cfg(self, value: pf.FilterConfig) -> None:
        self.engine.cfg = value

    def __contains__(self, target_id: str) -> bool:
        return target_id in self._slot

    def __len__(self) -> int:
        return len(self._slot)

    def evict(self, target_id: str) -> None:
        slot = self._slot.pop(target_id, None)
        if slot is not None:
            self._free.append(slot)

    def last_t(self, target_id: str) -> float | None:
        slot = self._slot.get(target_id)
        return None if slot is None else float(self._t[slot])

    def particles(self, target_id: str) -> tuple[np.ndarray, np.ndarray]:
        """A copy of one target's particles (N, 4) or (N, 5) and log-weights (N,)."""
        slot = self._slot[target_id]
        return self._X[slot].copy(), self._lw[slot].copy()

    def _slots(self, epochs: list[Epoch]) -> tuple[np.ndarray, np.ndarray]:
        """Each epoch's pool slot, allocating (and growing the pool) for new targets: (T,), new (T,) bool."""
        T = len(epochs)
        slots = np.empty(T, np.intp)
        new = np.zeros(T, bool)
        for t, e in enumerate(epochs):
            slot = self._slot.get(e.target_id)
            if slot is None:
                if not self._free:
                    self._grow(max(16, len(self._t)))
                slot = self._slot[e.target_id] = self._free.pop()
                new[t] = True
            slots[t] = slot
        return slots, new

    def _grow(self, extra: int) -> None:
        n0 = len(self._t)
        self._X = np.concatenate([self._X, np.zeros((extra,) + self._X.shape[1:])])
        self._lw = np.concatenate([self._lw, np.zeros((extra,) + self._lw.shape[1:])])
        self._t = np.concatenate([self._t, np.zeros(extra)])
        self._free.extend(range(n0 + extra - 1, n0 - 1, -1))  # popped from the end: lowest slot first

    def update(self, epochs: list[Epoch]) -> list[TrackResult]:
        """Filter each epoch (at most one per target per call); results in input order."""
        seen = set()
        for e in epochs:
            if e.target_id in seen:
                raise ValueError(f"two epochs for target {e.target_id!r} in one update call")
            seen.add(e.target_id)
        results: dict[int, TrackResult] = {}
        groups: dict[tuple, list[int]] = {}
        for i, e in enumerate(epochs):
            key = ("c", e.grid) if (e.classified and self.cfg.use_classifier) else ("p",)
            groups.setdefault(key, []).append(i)
        step = max(1, min(self.max_group, self.max_group_particles // self.cfg.n_particles))
        for key, idx in groups.items():
            for c0 in range(0, len(idx), step):
                part = idx[c0:c0 + step]
                for i, r in zip(part, self._update_group([epochs[i] for i in part], key[0] == "c")):
                    results[i] = r
        return [results[i] for i in range(len(epochs))]

    def _update_group(self, epochs: list[Epoch], classified: bool) -> list[TrackResult]:
        cfg = self.cfg if classified else dataclasses.replace(self.cfg, use_classifier=False)
        eng = self.engine
        T, N = len(epochs), cfg.n_particles
        ks = np.fromiter((len(e.anchor_idx) for e in epochs), np.intp, T)
        K = max(1, int(ks.max()))
        # the readings of all epochs, padded to K: valid slots in row-major order are the epochs'
        # readings one after the other, so one boolean assignment fills each array
        mask = np.arange(K)[None, :] < ks[:, None]
        idx = np.zeros((T, K), np.intp)
        z = np.ones((T, K))
        rssi = None
        if ks.sum():
            idx[mask] = np.concatenate([e.anchor_idx for e in epochs]).astype(np.intp)
            z[mask] = np.concatenate([e.z_m for e in epochs])
            if all(e.rssi_dbm is not None for e in epochs):
                rssi = np.full((T, K), -70.0)
                rssi[mask] = np.concatenate([e.rssi_dbm for e in epochs])
        slots, new = self._slots(epochs)
        X = self._X[slots]
        lw = self._lw[slots]
        t_s = np.fromiter((e.t_s for e in epochs), float, T)
        t_prev = self._t[slots]
        # a new target starts from the engine's first cloud with dt = 0 (no motion; the paper's
        # prediction still adds its per-step noise Q)
        dt = np.where(new, 0.0, np.maximum(0.0, t_s - t_prev))
        if new.any():
            X[new], lw[new] = eng.init(int(new.sum()), N, self.rng)
        los_fn = None
        curves = None
        if classified:
            G = epochs[0].grid.n
            curves = np.zeros((T, K, G), cfg.likelihood_dtype)
            if ks.sum():
                curves[mask] = np.concatenate([e.curves for e in epochs])
            grid = epochs[0].grid

            def los_fn(distance_m):  # (T, N, K) -> (T, N, K)
                return interp_curves(curves, grid, distance_m)

        cal = eng.cal_slots([e.cal_group for e in epochs])
        air = self.airtime if rssi is not None else None
        silence = None if air is None else air.silence(t_s, idx, mask)
        loglik = eng.loglik(idx, z, rssi, mask, los_fn, prior_lw=lw, plain=not classified, cal_slots=cal,
                            silence=silence)
        X, lw, info = pf.sir_step(X, lw, dt, loglik, cfg, self.rng, motion_hook=eng.hook, predict_fn=eng.predict_fn)
        if air is not None:
            air.observe(t_s, idx, mask, rssi)
        if cal is not None:
            eng.learn(X, lw, self.rng)
        cov_xy = eng.report_cov(info.cov_xy)
        if classified:
            # the readings judged NLOS at each target's estimate: p(LOS) at the mean's distances, all
            # targets in one lookup (T, 1, K)
            m = info.mean
            h = m[:, 4:5] if m.shape[-1] == 5 else cfg.receiver_height_m
            d = anchor_distances(m[:, 0:1], m[:, 2:3], h, self.anchors[idx])
            p_mean = interp_curves(curves, epochs[0].grid, d[:, None, :].astype(curves.dtype))[:, 0]
        self._X[slots] = X
        self._lw[slots] = lw
        self._t[slots] = np.where(new, t_s, np.maximum(t_s, t_prev))
        floors = eng.floor_probs(X, lw)
        out = []
        no_nlos = np.zeros(0, int)
        judged = p_mean <= cfg.p_los if classified else None  # (T, K), one comparison for all
        for t, e in enumerate(epochs):
            nlos = no_nlos
            if classified:
                nlos = np.asarray(e.anchor_idx)[judged[t, : len(e.anchor_idx)]]
            out.append(TrackResult(e.target_id, e.t_s, info.mean[t], cov_xy[t], float(info.n_eff[t]),
                                   nlos, classified, None if floors is None else floors[t]))
        return out


def run_track(tracker: Tracker, t_s: np.ndarray, rssi_dbm: np.ndarray, n_runs: int = 1,
              session: np.ndarray | None = None, z_m: np.ndarray | None = None,
              curves_fn=None) -> tuple[np.ndarray, np.ndarray]:
    """Filter one track offline through ``tracker``, ``n_runs`` independent runs side by side (as targets).

    t_s: (M,); rssi_dbm: (M, K_all) over the tracker's anchors, NaN = not heard;
    session: (M,) a new session starts new filters (global localisation);
    z_m: (M, K_all) ranges for the untuned range filters (default: the
    engine's global path-loss inverse); curves_fn(m, anchor_idx) -> (curves,
    grid) or None for classified epochs. Returns estimates (R, M, 2) and
    reported covariances (R, M, 2, 2).
    """
    M = len(t_s)
    session = np.zeros(M, int) if session is None else np.asarray(session)
    if z_m is None:
        z_m = tracker.engine.params.global_pl.range_m(rssi_dbm, clipped=True)
    est = np.full((n_runs, M, 2), np.nan)
    cov = np.full((n_runs, M, 2, 2), np.nan)
    for m in range(M):
        ok = np.flatnonzero(np.isfinite(rssi_dbm[m]))
        if ok.size == 0:
            if m:
                est[:, m], cov[:, m] = est[:, m - 1], cov[:, m - 1]
            continue
        cg = curves_fn(m, ok) if curves_fn is not None else None
        curves, grid = cg if cg is not None else (None, None)
        epochs = [Epoch(f"run{r}-s{session[m]}", float(t_s[m]), ok, z_m[m, ok], curves, grid, rssi_dbm[m, ok],
                        cal_group=f"run{r}") for r in range(n_runs)]
        for r, res in enumerate(tracker.update(epochs)):
            est[r, m] = res.mean[[0, 2]]
            cov[r, m] = res.cov_xy
    return est, cov
