"""The LOS/NLOS classifier's training: labelled readings -> LOS path-loss fit -> GP classifier (`blepos train`).

Labelled readings come from a recording (docs/formats.md): ``calib`` lines
(RSSI with a true distance or position and optionally a LOS label), or scans
with ground-truth poses, whose distances follow from the site geometry and
whose labels follow from the walls (a link is NLOS when the 2-D segment
between anchor and target crosses a wall). The ROC and p_los are measured on
a held-out 30 %: whole spatial blocks when positions are known, so
neighbouring points do not leak between training and validation.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np

from blepos.core.geometry import anchor_distances
from blepos.core.pathloss import fit_site_pathloss
from blepos.core.surface import training_domain
from blepos.engine.model import LosModel, train_los_model


@dataclass
class LabelledReadings:
    """One row per reading. xy is NaN where only the distance is known."""

    anchor_id: np.ndarray  # (n,) str
    target_id: np.ndarray  # (n,) str
    t_s: np.ndarray  # (n,)
    rssi_dbm: np.ndarray  # (n,)
    distance_m: np.ndarray  # (n,)
    los: np.ndarray  # (n,) bool
    xy_m: np.ndarray  # (n, 2)

    def __len__(self) -> int:
        return int(self.rssi_dbm.shape[0])

    def subset(self, mask) -> "LabelledReadings":
        return LabelledReadings(*(getattr(self, f)[mask] for f in self.__dataclass_fields__))

    @property
    def y(self) -> np.ndarray:
        """Labels in {-1, +1} (+1 = LOS)."""
        return np.where(self.los, 1.0, -1.0)

    @property
    def X(self) -> np.ndarray:
        """Classifier inputs (n, 2): [rssi_dbm, distance_m]."""
        return np.column_stack([self.rssi_dbm, self.distance_m])


def link_geometry(site, anchor_ids, xy_m: np.ndarray):
    """3-D distance and 2-D wall-crossing LOS label for anchor-target links.

    anchor_ids: (n,) ids; xy_m: (n, 2) target positions -> (distance_m (n,), los (n,) bool).
    The target is at the site's receiver height.
    """
    idx = site.anchor_index()
    A = site.anchor_positions()[[idx[a] for a in anchor_ids]]
    d = anchor_distances(xy_m[:, 0], xy_m[:, 1], site.receiver_height_m, A)
    crossed = site.walls_crossed(xy_m, A[:, :2]) if site.walls else np.zeros(len(d), int)
    return d, np.asarray(crossed) == 0


def spatial_holdout(xy_m: np.ndarray, rng: np.random.Generator, fraction: float = 0.3,
                    block_m: float = 1.5) -> np.ndarray:
    """Validation mask holding out whole square blocks of the floor (about ``fraction`` of rows).

    Rows without a position (NaN) are held out at random with the same fraction.
    """
    n = xy_m.shape[0]
    val = np.zeros(n, bool)
    known = np.all(np.isfinite(xy_m), axis=1)
    if known.any():
        cells = np.floor(xy_m[known] / block_m).astype(np.int64)
        keys, inv = np.unique(cells, axis=0, return_inverse=True)
        inv = inv.ravel()
        counts = np.bincount(inv, minlength=len(keys))
        order = rng.permutation(len(keys))
        take = np.cumsum(counts[order]) <= fraction * known.sum()
        # at least one block, never all of them
        take[0] = True
        if take.all():
            take[-1] = False
        val_cells = np.zeros(len(keys), bool)
        val_cells[order[take]] = True
        val[np.nonzero(known)[0]] = val_cells[inv]
    unknown = np.nonzero(~known)[0]
    val[unknown] = rng.uniform(size=unknown.size) < fraction
    return val


def fit_los_pathloss(data: LabelledReadings, **kw):
    """Global and per-anchor path loss of the classifier's model: fitted on the LOS readings, robust
    (:func:`blepos.core.pathloss.fit_site_pathloss` with ``readings="los"``; kw: d0_m, loss)."""
    return fit_site_pathloss(data.anchor_id, data.rssi_dbm, data.distance_m, readings="los", los=data.los, **kw)


def train_from_readings(data: LabelledReadings, *, seed: int = 0, max_train: int = 1000,
                        holdout: float = 0.3, threshold: str = "youden", per_anchor: bool = True,
                        progress=None, log=print, created_t_s: float | None = None,
                        sparse: bool = False, n_inducing: int = 200,
                        surface_domain: str = "training") -> LosModel:
    """Path loss + GPC from labelled readings, ROC on a spatial hold-out.

    surface_domain: "training" samples the decision surface over the training
    readings' RSSI and distance range only, clamped outside (what the paper's
    kd-tree of classifier outputs does; the GP left to extrapolate beyond the
    calibration distances accepts far, weak readings: docs/paper_experiment.md);
    "full" samples the default 0-30 m x -110..-30 dBm box.
    """
    if surface_domain not in ("training", "full"):
        raise ValueError(f"surface_domain must be 'training' or 'full', got {surface_domain!r}")
    rng = np.random.default_rng(seed)
    val = spatial_holdout(data.xy_m, rng, holdout) if holdout > 0 else np.zeros(len(data), bool)
    train, valid = data.subset(~val), data.subset(val)
    log(f"readings: {len(data)} ({data.los.mean() * 100:.1f}% LOS); training pool {len(train)}, "
        f"held out {len(valid)} (spatial blocks)")
    glob, per = fit_los_pathloss(train)
    log(f"path loss (LOS, robust): a = {glob.model.a_dbm:.2f} +/- {glob.a_dbm_se:.2f} dBm, "
        f"gamma = {glob.model.gamma:.3f} +/- {glob.gamma_se:.3f}, sigma = {glob.sigma_db:.2f} dB, "
        f"d0 = {glob.model.d0_m} m (fixed)")
    model = train_los_model(
        train.X, train.y, glob.model, X_val=valid.X if len(valid) else None,
        y_val=valid.y if len(valid) else None, threshold=threshold, max_train=max_train, rng=rng,
        anchor_pathloss={a: f.model for a, f in per.items() if not f.is_fallback} if per_anchor else None,
        progress=progress, created_t_s=time.time() if created_t_s is None else created_t_s,
        sparse=sparse, n_inducing=n_inducing,
        surface_kw=training_domain(train.X) if surface_domain == "training" else {},
    )
    model.summary["surface_domain"] = surface_domain
    s = model.summary
    log(f"GPC ({s['classifier']}): {s['n_train']} training points, hyperparameters {s['hyperparameters']}, "
        f"EP converged: {s['ep_converged']}")
    log(f"ROC on {s['n_roc']} {s['auc_on']} readings: AUC = {s['auc']:.3f}; "
        f"p_los (max Youden J) = {model.p_los:.3f}")
    return model
