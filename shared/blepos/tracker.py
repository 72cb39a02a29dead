"""Many targets, one particle filter each, updated in batches.

The localizer service and the offline evaluator (`blepos eval`) both drive
this class, so a live run and an offline run of the same recording go
through the same numbers. Targets are created at their first epoch (global
localisation: particles uniform over the site bounds) and evicted by the
caller. All targets given to one :meth:`Tracker.update` call are filtered
in one batched :func:`blepos.pf.step` per group (classified / plain), with
arrays (T, N, 4).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np

from . import pf
from .surface import Grid, interp_curves

__all__ = ["Epoch", "TrackResult", "Tracker"]


@dataclass
class Epoch:
    """One target's readings at one time.

    anchor_idx: (K,) indices into the tracker's anchors; z_m: (K,) ranges
    from the path-loss inverse; curves: (K, G) LOS curves on ``grid`` (None
    for an unclassified epoch).
    """

    target_id: str
    t_s: float
    anchor_idx: np.ndarray
    z_m: np.ndarray
    curves: np.ndarray | None = None
    grid: Grid | None = None

    @property
    def classified(self) -> bool:
        return self.curves is not None


@dataclass
class TrackResult:
    target_id: str
    t_s: float
    mean: np.ndarray  # (4,) [x, vx, y, vy]
    cov_xy: np.ndarray  # (2, 2)
    n_eff: float
    nlos_idx: np.ndarray  # anchors judged NLOS at the estimate (classified epochs)
    classified: bool


@dataclass
class _State:
    X: np.ndarray  # (N, 4)
    lw: np.ndarray  # (N,)
    t_s: float


class Tracker:
    """Per-target SIR filters with batched updates.

    cfg: the variant's FilterConfig (its use_classifier says whether
    classified epochs use eqs. 3-4); unclassified epochs always use the plain
    likelihood of the same family. anchors_xyz: (A, 3); bounds_xy: (xmin,
    xmax, ymin, ymax) for initialisation and the soft floor constraint
    (bounds_sigma_m; None turns it off, giving the paper's plain filter).
    """

    def __init__(self, cfg: pf.FilterConfig, anchors_xyz: np.ndarray, bounds_xy, rng: np.random.Generator,
                 bounds_sigma_m: float | None = 0.5):
        self.cfg = cfg
        self.plain_cfg = dataclasses.replace(cfg, use_classifier=False)
        self.anchors = np.asarray(anchors_xyz, float)
        self.bounds_xy = tuple(float(b) for b in bounds_xy)
        self.rng = rng
        self.bounds_sigma_m = bounds_sigma_m
        self.states: dict[str, _State] = {}

    def _bounds_loglik(self, X: np.ndarray) -> np.ndarray:
        """Soft floor constraint: -0.5 (d_out / bounds_sigma_m)^2 for a particle d_out m outside the bounds.

        Without it a target whose readings are all judged NLOS (eq. 4 gives
        them the constant p_rand) coasts on the constant-velocity model and
        drifts off the floor; with it the cloud stays on the site. X: (T, N, 4) -> (T, N).
        """
        if self.bounds_sigma_m is None:
            return np.zeros(X.shape[:2])
        xmin, xmax, ymin, ymax = self.bounds_xy
        dx = np.maximum(xmin - X[..., 0], 0.0) + np.maximum(X[..., 0] - xmax, 0.0)
        dy = np.maximum(ymin - X[..., 2], 0.0) + np.maximum(X[..., 2] - ymax, 0.0)
        return -0.5 * (dx * dx + dy * dy) / self.bounds_sigma_m**2

    def __contains__(self, target_id: str) -> bool:
        return target_id in self.states

    def __len__(self) -> int:
        return len(self.states)

    def evict(self, target_id: str) -> None:
        self.states.pop(target_id, None)

    def last_t(self, target_id: str) -> float | None:
        s = self.states.get(target_id)
        return None if s is None else s.t_s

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
        for key, idx in groups.items():
            for i, r in zip(idx, self._update_group([epochs[i] for i in idx], key[0] == "c")):
                results[i] = r
        return [results[i] for i in range(len(epochs))]

    def _update_group(self, epochs: list[Epoch], classified: bool) -> list[TrackResult]:
        cfg = self.cfg if classified else self.plain_cfg
        T, N = len(epochs), cfg.n_particles
        K = max(1, max(len(e.anchor_idx) for e in epochs))
        anchors = np.zeros((T, K, 3))
        z = np.ones((T, K))
        mask = np.zeros((T, K), bool)
        X = np.empty((T, N, 4))
        lw = np.empty((T, N))
        dt = np.zeros(T)
        new = [e.target_id not in self.states for e in epochs]
        if any(new):
            X0, lw0 = pf.init_uniform(sum(new), N, self.bounds_xy, self.rng)
        j = 0
        for t, e in enumerate(epochs):
            k = len(e.anchor_idx)
            anchors[t, :k] = self.anchors[e.anchor_idx]
            z[t, :k] = e.z_m
            mask[t, :k] = True
            if new[t]:
                # a new target starts from the uniform prior; dt = 0 (the
                # prediction only adds the per-step noise Q)
                X[t], lw[t] = X0[j], lw0[j]
                j += 1
            else:
                s = self.states[e.target_id]
                X[t], lw[t] = s.X, s.lw
                dt[t] = max(0.0, e.t_s - s.t_s)
        los_fn = None
        curves = None
        if classified:
            G = epochs[0].grid.n
            curves = np.zeros((T, K, G))
            for t, e in enumerate(epochs):
                curves[t, : len(e.anchor_idx)] = e.curves
            grid = epochs[0].grid

            def los_fn(distance_m):  # (T, N, K) -> (T, N, K)
                return interp_curves(curves, grid, distance_m)

        range_ll = pf.make_range_loglik(anchors, z, mask, cfg, los_fn)
        X, lw, info = pf.sir_step(X, lw, dt, lambda P: range_ll(P) + self._bounds_loglik(P), cfg, self.rng)
        if classified:
            # the readings judged NLOS at each target's estimate: p(LOS) at the mean's distances, all
            # targets in one lookup (T, 1, K)
            m = info.mean
            d = np.sqrt((anchors[..., 0] - m[:, 0:1]) ** 2 + (anchors[..., 1] - m[:, 2:3]) ** 2
                        + (anchors[..., 2] - cfg.receiver_height_m) ** 2)
            p_mean = interp_curves(curves, epochs[0].grid, d[:, None, :])[:, 0]
        out = []
        no_nlos = np.zeros(0, int)
        for t, e in enumerate(epochs):
            prev = self.states.get(e.target_id)
            self.states[e.target_id] = _State(X[t], lw[t], max(e.t_s, prev.t_s) if prev else e.t_s)
            nlos = no_nlos
            if classified:
                nlos = np.asarray(e.anchor_idx)[p_mean[t, : len(e.anchor_idx)] <= cfg.p_los]
            out.append(TrackResult(e.target_id, e.t_s, info.mean[t], info.cov_xy[t], float(info.n_eff[t]),
                                   nlos, classified))
        return out
