"""What the filter engine learned from a calibration (or takes from the site file when nothing was learned).

:class:`EngineParams` is the engine's part of a model file (:meth:`EngineParams.to_meta`,
:meth:`EngineParams.from_meta`); :meth:`EngineParams.for_anchors` puts it in a site's anchor order.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

import numpy as np

from blepos.core.pathloss import PathLoss
from blepos.engine.fit import LosNlosModel, RadioMap, WallLoss

__all__ = ["DEFAULT_OUTLIER_SHARE", "DEFAULT_PARTICLES", "DEFAULT_TEMPERATURE", "EngineParams", "WALKING_Q_M2PS3"]

WALKING_Q_M2PS3 = 0.5
"""White-noise-acceleration density for a person walking: the velocity's standard deviation grows by
sqrt(q) = 0.7 m/s per axis over a second, enough to turn at a corner."""
DEFAULT_TEMPERATURE = 4.0
DEFAULT_PARTICLES = 500
DEFAULT_OUTLIER_SHARE = 0.05


@dataclass
class EngineParams:
    """What the engine's models need, per anchor in ``anchor_ids`` order.

    global_pl / anchor_pl: path loss on all calibration readings, (K,) tables
    (global as K equal rows); wall_loss, radio_map, los_nlos: None when not
    fitted (no walls, no positions, one class only); motion_q: m^2/s^3;
    temperature: the log-likelihood's divisor; sigma_n_m: the Gaussian range
    spread; cov_scale: factor on the reported covariance; outlier_share:
    weight of the uniform outlier density in the dB models; fitted: learned
    from a calibration (else the site file's path loss and the defaults);
    floor_db: the loss per floor learned (None: the site file's).
    """

    anchor_ids: tuple[str, ...]
    global_pl: PathLoss
    anchor_pl: PathLoss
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
    floor_db: float | None = None

    @classmethod
    def from_site(cls, site) -> "EngineParams":
        """No calibration: the site file's path loss (Table I unless it says otherwise), defaults elsewhere."""
        ids = site.anchor_ids()
        per = PathLoss.stack([site.pathloss_for(a) for a in ids], site.pathloss.d0_m)
        return cls(ids, site.pathloss.rows(len(ids)), per, info={"source": "site file (no calibration)"})

    def for_anchors(self, ids, defaults: "EngineParams") -> "EngineParams":
        """The same parameters in the order of ``ids``; anchors not learned take ``defaults``' rows."""
        ids = tuple(ids)
        if ids == self.anchor_ids:
            return self
        mine = {a: k for k, a in enumerate(self.anchor_ids)}
        theirs = {a: k for k, a in enumerate(defaults.anchor_ids)}

        def pick(mine_arr, def_arr):
            return np.array([mine_arr[mine[a]] if a in mine else def_arr[theirs[a]] for a in ids])

        def table(t: PathLoss, d: PathLoss) -> PathLoss:
            return PathLoss(pick(t.a_dbm, d.a_dbm), pick(t.gamma, d.gamma), pick(t.sigma_db, d.sigma_db), t.d0_m)

        wl = rm = ln = None
        none = np.zeros(len(defaults.anchor_ids))
        if self.wall_loss is not None:
            w = self.wall_loss
            wl = WallLoss(table(w.los, defaults.anchor_pl), pick(w.wall_db, none), pick(w.nlos_extra_db, none))
        if self.radio_map is not None:
            r = self.radio_map
            cols = [r.residual_dbm[..., mine[a]] if a in mine else np.zeros(r.residual_dbm.shape[:2], np.float32)
                    for a in ids]
            rm = dataclasses.replace(r, residual_dbm=np.stack(cols, -1),
                                     sigma_db=pick(r.sigma_db, defaults.anchor_pl.sigma_db))
        if self.los_nlos is not None:
            m = self.los_nlos
            ln = LosNlosModel(table(m.los, defaults.anchor_pl), pick(m.nlos_db, np.full(len(none), 6.0)),
                              pick(m.los_share, np.full(len(none), 0.5)))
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
                "los_nlos": None if self.los_nlos is None else self.los_nlos.to_dict(), "floor_db": self.floor_db}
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
        return cls(tuple(meta["anchor_ids"]), PathLoss.from_dict(meta["global_pathloss"]),
                   PathLoss.from_dict(meta["anchor_pathloss"]),
                   None if meta.get("wall_loss") is None else WallLoss.from_dict(meta["wall_loss"]), rm,
                   float(meta["motion_q_m2ps3"]), float(meta["temperature"]), int(meta["n_particles"]),
                   float(meta["sigma_n_m"]), float(meta.get("cov_scale", 1.0)),
                   float(meta.get("outlier_share", DEFAULT_OUTLIER_SHARE)), bool(meta.get("fitted", True)),
                   dict(meta.get("info", {})),
                   None if meta.get("los_nlos") is None else LosNlosModel.from_dict(meta["los_nlos"]),
                   None if meta.get("floor_db") is None else float(meta["floor_db"]))
