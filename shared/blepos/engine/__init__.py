"""The filter engine: one spec string selects the same filter in the localizer, `blepos eval`, `blepos demo`,
`blepos train`'s cross-validation and the experiments.

A spec is a base filter with options, e.g. ``PFL+wall-loss+walls+tuned``:

- bases: ``PFG``, ``PFG-C``, ``PFL``, ``PFL-C`` (Ghaffari Jadidi et al.,
  ICRA 2018, Sec. V; the -C variants are eqs. 3-4 exactly) and ``PFL-M``
  (per reading, a mixture of a LOS and an NLOS RSSI density weighted by the
  classifier's p(LOS) at each particle; NLOS readings are weaker only),
  ``PFL-N`` (a proper likelihood of each reading: the mixture of a LOS and an
  NLOS density fitted on the labelled calibration readings, weighted by the
  anchor's LOS share) and ``PFL-NC`` (the same mixture weighted per reading by
  the classifier's p(LOS) averaged over the predicted cloud, the same for
  every particle, so no particle gains by standing where a reading looks
  NLOS; docs/classifier.md derives it);
- ``+per-anchor``: ranges (or dB means) from per-anchor path-loss fits;
- ``+wall-loss``: the mean RSSI at a particle includes the fitted attenuation
  of the walls between it and the anchor (PFL only);
- ``+radio-map``: the wall-loss mean plus a smoothed map of the calibration
  residuals (PFL only; fingerprinting, not the paper's range model);
- ``+walls``: a predicted move through a wall is undone, and the first cloud
  is drawn inside the site's outline;
- ``+relative`` (dB models): only the differences between an epoch's
  readings count: the residuals' weighted mean is removed, which is the
  likelihood with an unknown offset common to all readings (the tag's
  transmit power, a reference power nobody calibrated) integrated out under
  a flat prior;
- ``+tuned``: the parameters `blepos train` learned: white-noise-acceleration
  motion whose noise grows with the real time step (density q), particles
  kept inside the site's bounds, likelihood spreads from the fit, a share of
  outliers in the dB densities, the log-likelihood divided by a temperature
  (consecutive readings are strongly correlated), more particles, and the
  reported covariance scaled so that its 2-sigma ellipse holds what it says.

Without ``+tuned`` the parameters are Table I's, as in the paper: process
noise per step, 100 particles, sigma_n = 3 m, sigma_ln = 0.4.

:class:`EngineParams` holds what was learned (or the site's defaults when
nothing was), :class:`Engine` turns a spec and params into the pieces of one
SIR step for :class:`blepos.engine.tracker.Tracker`.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass, field

import numpy as np
from scipy.special import log_ndtr

from blepos.core import pf
from blepos.engine.fit import LosNlosModel, PathLossTable, RadioMap, WallLoss, log_emg
from blepos.core.geometry import floor_index
from blepos.core.walls import WallConstraint, WallCountMap, inside_outline

__all__ = ["BASES", "DEFAULT_SPEC", "Engine", "EngineParams", "FilterSpec", "OPTIONS", "parse_spec"]

BASES = ("PFG", "PFG-C", "PFL", "PFL-C", "PFL-M", "PFL-N", "PFL-NC")
OPTIONS = ("per-anchor", "wall-loss", "radio-map", "walls", "relative", "tuned")
DEFAULT_SPEC = "PFL+per-anchor+relative+tuned"
"""The spec used when no model names one: dB-domain log-normal ranging with the site's path loss, blind to
a common offset of the epoch's readings (an uncalibrated site's reference power is a guess), motion noise
per second and the outlier share; it needs no calibration, no classifier and no walls."""

WALKING_Q_M2PS3 = 0.5
"""White-noise-acceleration density for a person walking: the velocity's standard deviation grows by
sqrt(q) = 0.7 m/s per axis over a second, enough to turn at a corner."""
FLOOR_DWELL_S = 60.0
"""Mean time a particle stays on its floor before the prediction moves it to another (sites with floors)."""
DEFAULT_TEMPERATURE = 4.0
DEFAULT_PARTICLES = 500
DEFAULT_OUTLIER_SHARE = 0.05
OUTLIER_SPAN_DB = 60.0  # an outlier reading is uniform over this many dB
NLOS_SCALE_DB = 8.0  # mean extra loss of an NLOS reading when no wall-loss fit gives one
BOUNDS_SIGMA_M = 0.5  # soft floor constraint of the untuned filters (blepos.engine.tracker)
TWO_SIGMA_COVERAGE = 1.0 - math.exp(-2.0)  # P(chi2_2 <= 4): truth inside the 2-sigma ellipse


@dataclass(frozen=True)
class FilterSpec:
    """One filter: a base (:data:`BASES`) and options (see the module docstring)."""

    base: str
    measurement: str = "range"  # "range", "wall-loss" or "radio-map"
    per_anchor: bool = False
    walls: bool = False
    tuned: bool = False
    relative: bool = False

    def __post_init__(self) -> None:
        if self.relative and (not self.db_domain or self.base in ("PFL-M", "PFL-N", "PFL-NC")):
            raise ValueError("+relative applies to the dB-domain filters: PFL+tuned, wall-loss, radio-map")
        if self.base not in BASES:
            raise ValueError(f"unknown base filter {self.base!r}; bases: {', '.join(BASES)}")
        if self.measurement not in ("range", "wall-loss", "radio-map"):
            raise ValueError(f"unknown measurement model {self.measurement!r}")
        if self.measurement != "range" and self.base != "PFL":
            raise ValueError("wall-loss and radio-map are dB-domain models: use them with PFL")
        if self.per_anchor and (self.measurement != "range" or self.base in ("PFL-M", "PFL-N", "PFL-NC")):
            raise ValueError("wall-loss, radio-map, PFL-M, PFL-N and PFL-NC are per-anchor fits already: drop "
                             "+per-anchor")

    @property
    def name(self) -> str:
        parts = [self.base] + (["per-anchor"] if self.per_anchor else [])
        parts += [self.measurement] if self.measurement != "range" else []
        parts += (["walls"] if self.walls else []) + (["relative"] if self.relative else [])
        return "+".join(parts + (["tuned"] if self.tuned else []))

    def __str__(self) -> str:
        return self.name

    @property
    def uses_classifier(self) -> bool:
        return self.base in ("PFG-C", "PFL-C", "PFL-M", "PFL-NC")

    @property
    def uses_map(self) -> bool:
        """Whether the filter uses the site's walls or a radio map at run time."""
        return self.walls or self.measurement != "range"

    @property
    def paper(self) -> bool:
        """One of the paper's four filters with Table I parameters (no option)."""
        return self.name in pf.VARIANTS

    @property
    def db_domain(self) -> bool:
        """Whether the readings are scored in dB (RSSI against a mean at the particle), not as ranges."""
        return (self.measurement != "range" or self.base in ("PFL-M", "PFL-N", "PFL-NC")
                or (self.base == "PFL" and self.tuned))

    @property
    def plain(self) -> "FilterSpec":
        """The same filter without the classifier (what an epoch without LOS curves is filtered with)."""
        base = {"PFG-C": "PFG", "PFL-C": "PFL", "PFL-M": "PFL", "PFL-NC": "PFL-N"}.get(self.base, self.base)
        if self.base == "PFL-M":
            return dataclasses.replace(self, base=base, per_anchor=False, measurement="range")
        return dataclasses.replace(self, base=base, relative=self.relative and (base != "PFL" or self.tuned
                                                                                 or self.measurement != "range"))


def parse_spec(text: str | FilterSpec) -> FilterSpec:
    """'PFL+wall-loss+walls+tuned' -> FilterSpec (case-insensitive). Raises ValueError naming a bad part."""
    if isinstance(text, FilterSpec):
        return text
    base, *opts = str(text).strip().split("+")
    kw: dict = {}
    for o in (x.strip().lower() for x in opts):
        if o == "per-anchor":
            kw["per_anchor"] = True
        elif o in ("wall-loss", "radio-map"):
            if "measurement" in kw:
                raise ValueError(f"{text!r}: give one of wall-loss and radio-map")
            kw["measurement"] = o
        elif o in ("walls", "tuned", "relative"):
            kw[o] = True
        else:
            raise ValueError(f"unknown option {o!r} in {text!r}; options: {', '.join(OPTIONS)}")
    return FilterSpec(base.strip().upper(), **kw)


# --------------------------------------------------------------------------- learned parameters


@dataclass
class EngineParams:
    """What the engine's options need, per anchor in ``anchor_ids`` order.

    global_pl / anchor_pl: path loss on all calibration readings (global as K
    equal rows); wall_loss, radio_map: None when not fitted (no walls, no
    positions); motion_q: m^2/s^3; temperature: the log-likelihood's divisor;
    sigma_n_m: the Gaussian range spread; cov_scale: factor on the reported
    covariance; outlier_share: weight of the uniform outlier density in the
    dB models; p_los: the classifier's threshold when one was trained.
    """

    anchor_ids: tuple[str, ...]
    global_pl: PathLossTable
    anchor_pl: PathLossTable
    wall_loss: WallLoss | None = None
    radio_map: RadioMap | None = None
    motion_q: float = WALKING_Q_M2PS3
    temperature: float = DEFAULT_TEMPERATURE
    n_particles: int = DEFAULT_PARTICLES
    sigma_n_m: float = 3.0
    cov_scale: float = 1.0
    outlier_share: float = DEFAULT_OUTLIER_SHARE
    fitted: bool = False
    info: dict = field(default_factory=dict)
    los_nlos: LosNlosModel | None = None

    @classmethod
    def from_site(cls, site) -> "EngineParams":
        """No calibration: the site file's path loss (Table I unless it says otherwise), defaults elsewhere."""
        ids = site.anchor_ids()
        per = PathLossTable.from_params([site.pathloss_for(a) for a in ids])
        per = dataclasses.replace(per, d0_m=site.pathloss.d0_m)
        return cls(ids, PathLossTable.from_params(site.pathloss, len(ids)), per,
                   info={"source": "site file (no calibration)"})

    def for_anchors(self, ids, defaults: "EngineParams") -> "EngineParams":
        """The same parameters in the order of ``ids``; anchors not learned take ``defaults``' rows."""
        ids = tuple(ids)
        if ids == self.anchor_ids:
            return self
        mine = {a: k for k, a in enumerate(self.anchor_ids)}
        theirs = {a: k for k, a in enumerate(defaults.anchor_ids)}

        def pick(mine_arr, def_arr):
            return np.array([mine_arr[mine[a]] if a in mine else def_arr[theirs[a]] for a in ids])

        def table(t: PathLossTable, d: PathLossTable) -> PathLossTable:
            return PathLossTable(pick(t.a_dbm, d.a_dbm), pick(t.gamma, d.gamma), pick(t.sigma_db, d.sigma_db), t.d0_m)

        wl = rm = None
        if self.wall_loss is not None:
            w, dpl = self.wall_loss, defaults.anchor_pl
            z = np.zeros(len(defaults.anchor_ids))
            wl = WallLoss(pick(w.a_dbm, dpl.a_dbm), pick(w.gamma, dpl.gamma), pick(w.wall_db, z),
                          pick(w.sigma_db, dpl.sigma_db), pick(w.nlos_extra_db, z), w.d0_m)
        if self.radio_map is not None:
            r = self.radio_map
            cols = [r.residual_dbm[..., mine[a]] if a in mine else np.zeros(r.residual_dbm.shape[:2], np.float32)
                    for a in ids]
            rm = dataclasses.replace(r, residual_dbm=np.stack(cols, -1),
                                     sigma_db=pick(r.sigma_db, defaults.anchor_pl.sigma_db))
        ln = None
        if self.los_nlos is not None:
            m, dpl = self.los_nlos, defaults.anchor_pl
            ln = LosNlosModel(pick(m.a_dbm, dpl.a_dbm), pick(m.gamma, dpl.gamma), pick(m.sigma_db, dpl.sigma_db),
                              pick(m.nlos_db, np.full(len(defaults.anchor_ids), 6.0)),
                              pick(m.los_share, np.full(len(defaults.anchor_ids), 0.5)), m.d0_m)
        return dataclasses.replace(self, anchor_ids=ids, global_pl=table(self.global_pl, defaults.global_pl),
                                   anchor_pl=table(self.anchor_pl, defaults.anchor_pl), wall_loss=wl, radio_map=rm,
                                   los_nlos=ln)

    # ---- file form: JSON metadata and arrays (blepos.engine.model writes them into the model file)
    def to_meta(self) -> tuple[dict, dict[str, np.ndarray]]:
        meta = {"anchor_ids": list(self.anchor_ids), "global_pathloss": self.global_pl.to_dict(),
                "anchor_pathloss": self.anchor_pl.to_dict(),
                "wall_loss": None if self.wall_loss is None else self.wall_loss.to_dict(),
                "motion_q_m2ps3": self.motion_q, "temperature": self.temperature, "n_particles": self.n_particles,
                "sigma_n_m": self.sigma_n_m, "cov_scale": self.cov_scale, "outlier_share": self.outlier_share,
                "fitted": self.fitted, "info": self.info,
                "los_nlos": None if self.los_nlos is None else self.los_nlos.to_dict()}
        arrays = {}
        if self.radio_map is not None:
            r = self.radio_map
            meta["radio_map"] = {"origin_xy": r.origin_xy.tolist(), "step_m": r.step_m,
                                 "sigma_db": np.round(r.sigma_db, 4).tolist(), "bandwidth_m": r.bandwidth_m,
                                 "cv_rmse_db": r.cv_rmse_db}
            arrays["radio_map_residual_dbm"] = np.asarray(r.residual_dbm, np.float32)
        return meta, arrays

    @classmethod
    def from_meta(cls, meta: dict, arrays: dict) -> "EngineParams":
        rm = None
        if meta.get("radio_map") is not None:
            m = meta["radio_map"]
            rm = RadioMap(np.asarray(m["origin_xy"], float), float(m["step_m"]),
                          np.asarray(arrays["radio_map_residual_dbm"], np.float32), np.asarray(m["sigma_db"], float),
                          float(m["bandwidth_m"]), dict(m.get("cv_rmse_db", {})))
        return cls(tuple(meta["anchor_ids"]), PathLossTable.from_dict(meta["global_pathloss"]),
                   PathLossTable.from_dict(meta["anchor_pathloss"]),
                   None if meta.get("wall_loss") is None else WallLoss.from_dict(meta["wall_loss"]), rm,
                   float(meta["motion_q_m2ps3"]), float(meta["temperature"]), int(meta["n_particles"]),
                   float(meta["sigma_n_m"]), float(meta.get("cov_scale", 1.0)),
                   float(meta.get("outlier_share", DEFAULT_OUTLIER_SHARE)), bool(meta.get("fitted", True)),
                   dict(meta.get("info", {})),
                   None if meta.get("los_nlos") is None else LosNlosModel.from_dict(meta["los_nlos"]))

    def sigma_ln(self, per_anchor: bool) -> np.ndarray:
        """Log-normal shape of the range error the fit implies: sigma_db ln(10) / (10 gamma), (K,)."""
        t = self.anchor_pl if per_anchor else self.global_pl
        return t.sigma_db * math.log(10.0) / (10.0 * t.gamma)


# --------------------------------------------------------------------------- the engine


@dataclass(frozen=True)
class Geometry:
    """What the engine needs of a site: anchors (A, 3), bounds (xmin, xmax, ymin, ymax), walls (W, 4), tag
    height; with two or more floors, the tag's height on each (F,), where floors 1.. start (F - 1,) and the
    loss per floor crossed, dB."""

    anchor_ids: tuple[str, ...]
    anchors_xyz: np.ndarray
    bounds_xy: tuple[float, float, float, float]
    walls: np.ndarray
    height_m: float
    floor_z: tuple[float, ...] = ()
    floor_starts: tuple[float, ...] = ()
    floor_db: float = 0.0

    @classmethod
    def of_site(cls, site) -> "Geometry":
        b = site.bounds
        heights = site.target_heights()
        floors = {}
        if len(heights) >= 2:
            floors = {"floor_z": tuple(float(z) for z in heights), "floor_starts": site.floor_starts(),
                      "floor_db": float(site.floor_attenuation_db)}
        return cls(site.anchor_ids(), site.anchor_positions(), (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m),
                   site.walls_array(), float(heights[0]), **floors)

    @property
    def n_floors(self) -> int:
        """Floors the filter chooses between (1 for a site without floors or with one)."""
        return max(1, len(self.floor_z))

    def floor_of(self, z_m) -> np.ndarray:
        """The floor index holding each height (:func:`blepos.core.geometry.floor_index`): (...) -> int (...)."""
        return floor_index(self.floor_starts, z_m)


class Engine:
    """A spec and its parameters made into the parts of one SIR step, for T targets at a time.

    :meth:`init` draws first clouds; :meth:`predict_fn` / :meth:`motion_hook`
    move them (None: :func:`blepos.core.pf.predict` with Table I's per-step
    noise, no wall test); :meth:`loglik` scores an epoch's readings;
    :meth:`report_cov` scales the covariance a pose reports.
    """

    def __init__(self, spec: FilterSpec | str, params: EngineParams, geometry: Geometry, *,
                 n_particles: int | None = None, p_los: float | None = None,
                 likelihood_dtype: str = "float64", bounds_sigma_m: float | None = BOUNDS_SIGMA_M):
        self.spec = spec = parse_spec(spec)
        self.geometry = g = geometry
        if len(params.anchor_ids) == 0 or params.anchor_pl.a_dbm.shape[0] != len(params.anchor_ids):
            raise ValueError("engine parameters without anchors")
        K, gp = len(g.anchor_ids), params.global_pl
        row = PathLossTable(np.full(K, gp.a_dbm[0]), np.full(K, gp.gamma[0]), np.full(K, gp.sigma_db[0]), gp.d0_m)
        self.params = p = params.for_anchors(g.anchor_ids, EngineParams(g.anchor_ids, row, row))
        self.anchors = np.asarray(g.anchors_xyz, float)
        self.bounds_xy = tuple(float(b) for b in g.bounds_xy)
        self.bounds_sigma_m = bounds_sigma_m
        kw: dict = {"receiver_height_m": g.height_m, "d0_m": p.global_pl.d0_m, "likelihood_dtype": likelihood_dtype}
        if spec.tuned:
            n = n_particles or p.n_particles
            kw.update(n_particles=n, n_threshold=0.2 * n, sigma_n_m=p.sigma_n_m,
                      sigma_ln=float(np.median(p.sigma_ln(spec.per_anchor))))
        elif n_particles:
            kw["n_particles"] = n_particles
        if p_los is not None:
            kw["p_los"] = p_los
        cfg_base = {"PFL-M": "PFL-C", "PFL-NC": "PFL-C", "PFL-N": "PFL"}.get(spec.base, spec.base)
        self.cfg = pf.make_config(cfg_base, **kw)
        self.floors = g.n_floors > 1
        if self.floors and (spec.walls or spec.measurement != "range"):
            raise ValueError(f"{spec}: walls and radio maps are per floor plan, and the site has {g.n_floors} "
                             "floors; use a spec without +walls, +wall-loss or +radio-map")
        walls = np.asarray(g.walls, float).reshape(-1, 4)
        if spec.measurement == "wall-loss" and p.wall_loss is None:
            raise ValueError(f"{spec}: the model has no wall-loss fit (train on a site with walls)")
        if spec.measurement == "radio-map" and (p.radio_map is None or p.wall_loss is None):
            raise ValueError(f"{spec}: the model has no radio map (train on a recording with true positions)")
        if spec.base in ("PFL-N", "PFL-NC") and p.los_nlos is None:
            raise ValueError(f"{spec}: the model has no LOS/NLOS densities (train on a site with walls, whose "
                             "geometry labels the calibration readings)")
        if spec.walls and len(walls) == 0:
            raise ValueError(f"{spec}: the site has no walls")
        self.state_dim = 5 if self.floors else 4
        self._floor_z = np.asarray(g.floor_z, float)
        self._anchor_floor = g.floor_of(self.anchors[:, 2]) if self.floors else None
        self.count_map = (_count_map(self.anchors, walls, self.bounds_xy)
                          if spec.measurement != "range" and len(walls) else None)
        self.hook = WallConstraint(walls) if spec.walls else None
        self._outline = walls if spec.walls and _closed_outline(walls, self.bounds_xy) else None
        self.temperature = p.temperature if spec.tuned else 1.0
        self._q = p.motion_q if spec.tuned else None

    # ---- motion
    def init(self, T: int, N: int, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
        """First clouds: uniform over the bounds, or over the site's outline with +walls."""
        if self._outline is None:
            X, lw = pf.init_uniform(T, N, self.bounds_xy, rng)
            if self.floors:  # each particle on a floor drawn uniformly
                X = np.concatenate([X, self._floor_z[rng.integers(0, len(self._floor_z), (T, N, 1))]], axis=-1)
            return X, lw
        X = np.empty((T, N, 4))
        for t in range(T):
            got = np.empty((0, 4))
            while len(got) < N:
                c, _ = pf.init_uniform(1, 2 * N, self.bounds_xy, rng)
                got = np.vstack([got, c[0][inside_outline(c[0][:, [0, 2]], self._outline)]])
            X[t] = got[:N]
        return X, np.full((T, N), -math.log(N))

    @property
    def predict_fn(self) -> pf.PredictFn | None:
        if self.floors:
            return self._predict_floors
        return None if self._q is None else self._predict_dwna

    def _predict_floors(self, X: np.ndarray, dt_s, rng: np.random.Generator) -> np.ndarray:
        """The plane's motion, then each particle moves to another floor (uniformly chosen) with probability
        1 - exp(-dt / FLOOR_DWELL_S): a target changes floors rarely, and a wrong first floor recovers."""
        out = self._predict_dwna(X, dt_s, rng) if self._q is not None else pf.predict(X, dt_s, self.cfg, rng)
        T, N = X.shape[:2]
        dt = np.broadcast_to(np.asarray(dt_s, float), (T,))[:, None]
        move = rng.random((T, N)) < -np.expm1(-dt / FLOOR_DWELL_S)
        if move.any():
            F = len(self._floor_z)
            cur = self.geometry.floor_of(out[..., 4][move])
            new = (cur + rng.integers(1, F, cur.shape)) % F
            out[..., 4][move] = self._floor_z[new]
        return out

    def floor_probs(self, X: np.ndarray, lw: np.ndarray) -> np.ndarray | None:
        """Each target's probability of each floor: X (T, N, 5), lw (T, N) -> (T, F); None without floors."""
        if not self.floors:
            return None
        w = np.exp(pf.normalise(lw))
        f = self.geometry.floor_of(X[..., 4])
        return np.stack([(w * (f == k)).sum(-1) for k in range(len(self._floor_z))], axis=-1)

    @property
    def motion_hook(self) -> pf.MotionHook | None:
        return self.hook

    def _predict_dwna(self, X: np.ndarray, dt_s, rng: np.random.Generator) -> np.ndarray:
        """Constant velocity with white-noise acceleration of density q (Bar-Shalom et al. 2001, Sec. 6.2.2):
        Q(dt) per axis = q [[dt^3/3, dt^2/2], [dt^2/2, dt]], dt per target; positions are then clipped to the
        bounds (the velocity across a bound set to 0), so no particle and no pose leaves the site."""
        T = X.shape[0]
        dt = np.broadcast_to(np.asarray(dt_s, float), (T,))[:, None]
        q = self._q
        c11, c12, c22 = q * dt**3 / 3.0, q * dt**2 / 2.0, q * dt
        l11 = np.sqrt(c11)
        l21 = np.divide(c12, l11, out=np.zeros_like(c12), where=l11 > 0)
        l22 = np.sqrt(np.maximum(c22 - l21**2, 0.0))
        e = rng.standard_normal(X.shape[:-1] + (4,))
        out = X.copy()
        out[..., 0] += dt * X[..., 1] + l11 * e[..., 0]
        out[..., 1] += l21 * e[..., 0] + l22 * e[..., 1]
        out[..., 2] += dt * X[..., 3] + l11 * e[..., 2]
        out[..., 3] += l21 * e[..., 2] + l22 * e[..., 3]
        xmin, xmax, ymin, ymax = self.bounds_xy
        for c, v, lo, hi in ((0, 1, xmin, xmax), (2, 3, ymin, ymax)):
            outside = (out[..., c] < lo) | (out[..., c] > hi)
            if outside.any():
                np.clip(out[..., c], lo, hi, out=out[..., c])
                out[..., v][outside] = 0.0
        return out

    # ---- measurement
    def bounds_loglik(self, X: np.ndarray) -> np.ndarray:
        """Soft floor constraint of the untuned filters: -0.5 (d_out / bounds_sigma_m)^2; X (T, N, 4) -> (T, N)."""
        if self.bounds_sigma_m is None or self.spec.tuned:  # tuned particles are clipped to the bounds
            return np.zeros(X.shape[:2])
        xmin, xmax, ymin, ymax = self.bounds_xy
        dx = np.maximum(xmin - X[..., 0], 0.0) + np.maximum(X[..., 0] - xmax, 0.0)
        dy = np.maximum(ymin - X[..., 2], 0.0) + np.maximum(X[..., 2] - ymax, 0.0)
        return -0.5 * (dx * dx + dy * dy) / self.bounds_sigma_m**2

    def loglik(self, idx: np.ndarray, z_m: np.ndarray, rssi_dbm: np.ndarray | None, mask: np.ndarray,
               los_fn=None, spec: FilterSpec | None = None, prior_lw: np.ndarray | None = None):
        """The epochs' log-likelihood X (T, N, 4) -> (T, N), tempered, with the floor constraint.

        idx: (T, K) anchor indices; z_m: (T, K) the ingest's ranges (used by the
        untuned range filters on the site's path loss); rssi_dbm: (T, K) (the
        dB models and the fitted ranges need it); mask: (T, K) bool; los_fn:
        distances (T, N, K) -> p(LOS) (T, N, K) for the classifier; spec: the
        filter to use (default: the engine's; its plain twin for epochs
        without LOS curves); prior_lw: (T, N) the weights the predicted cloud
        carries (PFL-NC averages the classifier over it; default: equal).
        """
        spec = self.spec if spec is None else spec
        A = self.anchors[idx]  # (T, K, 3)
        if spec.db_domain:
            if rssi_dbm is None:
                raise ValueError(f"{spec} scores RSSI: the epochs need rssi_dbm")
            inner = self._db_loglik(spec, idx, A, rssi_dbm, mask, los_fn, prior_lw)
        else:
            z = z_m
            if spec.per_anchor or self.params.fitted:
                if rssi_dbm is None:
                    raise ValueError(f"{spec} ranges with the learned path loss: the epochs need rssi_dbm")
                t = self.params.anchor_pl if spec.per_anchor else self.params.global_pl
                r = np.where(mask, rssi_dbm, t.a_dbm[idx])
                z = np.clip(t.d0_m * 10.0 ** ((t.a_dbm[idx] - r) / (10.0 * t.gamma[idx])), 0.05, 1000.0)
            cfg = self.cfg if spec.uses_classifier == self.cfg.use_classifier else dataclasses.replace(
                self.cfg, use_classifier=spec.uses_classifier)
            inner = pf.make_range_loglik(A, z, mask, cfg, los_fn)
        temp = self.temperature

        def loglik_fn(X: np.ndarray) -> np.ndarray:
            ll = inner(X)
            if temp != 1.0:
                ll = ll / temp
            return ll + self.bounds_loglik(X)

        return loglik_fn

    def _db_loglik(self, spec: FilterSpec, idx, A, rssi, mask, los_fn, prior_lw=None):
        p = self.params
        h = self.cfg.receiver_height_m
        dtype = self.cfg.likelihood_dtype
        r = np.where(mask, rssi, -70.0)[:, None, :]  # (T, 1, K)
        eps = p.outlier_share if spec.tuned else 0.0
        log_out = math.log(eps / OUTLIER_SPAN_DB) if eps > 0 else None
        cm, rm = self.count_map, p.radio_map
        if spec.base == "PFL-M" or spec.measurement != "range":
            wl = p.wall_loss
            if wl is None:  # PFL-M on a site without walls: the per-anchor fit, a default NLOS scale
                a, g, s, d0 = p.anchor_pl.a_dbm, p.anchor_pl.gamma, p.anchor_pl.sigma_db, p.anchor_pl.d0_m
                w = lam = None
            else:
                a, g, s, d0, w, lam = wl.a_dbm, wl.gamma, wl.sigma_db, wl.d0_m, wl.wall_db, wl.nlos_extra_db
        else:
            t = p.anchor_pl if spec.per_anchor else p.global_pl
            a, g, s, d0, w, lam = t.a_dbm, t.gamma, t.sigma_db, t.d0_m, None, None
        if spec.measurement == "radio-map":
            s = rm.sigma_db
        a_k, g_k = a[idx][:, None, :], g[idx][:, None, :]
        s_k = np.maximum(s[idx], 0.5)[:, None, :]
        w_k = None if w is None else w[idx][:, None, :]
        m = mask[:, None, :]
        idx_b = idx[:, None, :]

        floor_loss = self._floor_loss(idx)

        def mean_dbm(X, d):
            mu = a_k - 10.0 * g_k * np.log10(np.maximum(d, 1e-3) / d0)
            if floor_loss is not None:
                mu = mu - floor_loss(X)
            if spec.measurement != "range":
                if cm is not None:
                    n = np.take_along_axis(cm.lookup(X[..., 0], X[..., 2]), np.broadcast_to(idx_b, d.shape), -1)
                    mu = mu - w_k * n
                if spec.measurement == "radio-map":
                    i, j = rm.cells(X[..., 0], X[..., 2])
                    mu = mu + np.take_along_axis(rm.residual_dbm[i, j], np.broadcast_to(idx_b, d.shape), -1)
            return mu

        def gaussian(u):
            ll = -0.5 * u * u - np.log(s_k) - 0.5 * math.log(2.0 * math.pi)
            return ll if log_out is None else np.logaddexp(math.log1p(-eps) + ll, log_out)

        if spec.base in ("PFL-N", "PFL-NC"):
            return self._mixture_loglik(spec, idx, A, r, mask, los_fn, prior_lw, log_out, eps)
        if spec.base == "PFL-M":
            lam_k = np.maximum(NLOS_SCALE_DB if lam is None else lam[idx], 1.0)[:, None, :]

            def loglik(X):
                d = pf.particle_distances(X, A, h, dtype)
                mu = a_k - 10.0 * g_k * np.log10(np.maximum(d, 1e-3) / d0)
                if floor_loss is not None:
                    mu = mu - floor_loss(X)
                u = (r - mu) / s_k
                l_los = -0.5 * u * u - np.log(s_k) - 0.5 * math.log(2.0 * math.pi)
                l_nlos = (-np.log(lam_k) + (r - mu) / lam_k + s_k**2 / (2 * lam_k**2)
                          + log_ndtr((mu - r) / s_k - s_k / lam_k))
                if los_fn is None:
                    pc = np.full(d.shape, 0.5)
                else:
                    pc = np.clip(np.asarray(los_fn(d), float), 1e-6, 1 - 1e-6)
                ll = np.logaddexp(np.log(pc) + l_los, np.log1p(-pc) + l_nlos)
                if log_out is not None:
                    ll = np.logaddexp(math.log1p(-eps) + ll, log_out)
                return np.where(m, ll, 0.0).sum(-1, dtype=float)
            return loglik

        relative = spec.relative
        if relative:
            wt_k = np.where(m, 1.0 / s_k**2, 0.0)
            wt_sum = np.maximum(wt_k.sum(-1, keepdims=True), 1e-12)

        def loglik(X):
            d = pf.particle_distances(X, A, h, dtype)
            e = r - mean_dbm(X, d)
            if relative:  # the common offset's maximum-likelihood value (its flat-prior marginal up to a constant)
                e = e - (wt_k * e).sum(-1, keepdims=True) / wt_sum
            return np.where(m, gaussian(e / s_k), 0.0).sum(-1, dtype=float)
        return loglik

    def _floor_loss(self, idx: np.ndarray):
        """X (T, N, 5) -> the floors' loss between each particle and each reading's anchor, dB (T, N, K); None
        on a site without floors or without a floor loss."""
        g = self.geometry
        if not self.floors or g.floor_db == 0.0:
            return None
        fa = self._anchor_floor[idx][:, None, :]

        def loss(X):
            return g.floor_db * np.abs(g.floor_of(X[..., 4])[..., None] - fa)
        return loss

    def _mixture_loglik(self, spec, idx, A, r, mask, los_fn, prior_lw, log_out, eps):
        """PFL-N / PFL-NC: sum over readings of log[w_k N(r; mu_k(d), s_k) + (1 - w_k) EMG(r; mu_k(d), s_k,
        lam_k)], w_k the anchor's LOS share (PFL-N) or the classifier's p(LOS | r_k, d_k(x)) averaged over
        the predicted cloud with its weights (PFL-NC): one number per reading, not per particle."""
        m = self.params.los_nlos
        h = self.cfg.receiver_height_m
        dtype = self.cfg.likelihood_dtype
        a_k, g_k = m.a_dbm[idx][:, None, :], m.gamma[idx][:, None, :]
        s_k, lam_k = m.sigma_db[idx][:, None, :], m.nlos_db[idx][:, None, :]
        share = m.los_share[idx][:, None, :]
        msk = mask[:, None, :]
        floor_loss = self._floor_loss(idx)

        def loglik(X):
            d = pf.particle_distances(X, A, h, dtype)
            mu = a_k - 10.0 * g_k * np.log10(np.maximum(d, 1e-3) / m.d0_m)
            if floor_loss is not None:
                mu = mu - floor_loss(X)
            u = (r - mu) / s_k
            l_los = -0.5 * u * u - np.log(s_k) - 0.5 * math.log(2.0 * math.pi)
            l_nlos = log_emg(r, mu, s_k, lam_k)
            w = share
            if spec.base == "PFL-NC" and los_fn is not None:
                pc = np.asarray(los_fn(d), float)  # (T, N, K) at each particle's distance
                if prior_lw is None:
                    wt = np.full(X.shape[:2], 1.0 / X.shape[1])
                else:
                    wt = np.exp(pf.normalise(prior_lw))
                w = np.einsum("tn,tnk->tk", wt, pc)[:, None, :]
            w = np.clip(w, 0.01, 0.99)
            ll = np.logaddexp(np.log(w) + l_los, np.log1p(-w) + l_nlos)
            if log_out is not None:
                ll = np.logaddexp(math.log1p(-eps) + ll, log_out)
            return np.where(msk, ll, 0.0).sum(-1, dtype=float)
        return loglik

    def report_cov(self, cov_xy: np.ndarray) -> np.ndarray:
        """The covariance a pose reports: the cloud's, times the calibrated scale of a tuned spec."""
        return cov_xy * self.params.cov_scale if self.spec.tuned else cov_xy


_COUNT_MAPS: dict = {}
COUNT_MAP_MAX_CELLS = 250_000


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


def _closed_outline(walls: np.ndarray, bounds_xy) -> bool:
    """Whether the walls draw a closed outline (the even-odd rule puts 10-99 % of the bounds inside)."""
    rng = np.random.default_rng(12345)
    xmin, xmax, ymin, ymax = bounds_xy
    P = rng.uniform([xmin, ymin], [xmax, ymax], (400, 2))
    share = float(np.mean(inside_outline(P, walls)))
    return 0.1 <= share <= 0.99
