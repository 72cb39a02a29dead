"""NLOS statistics of simulated readings, measured as on the real Kolakowski flat.

The realistic scenario (:data:`blepos.tools.sim.scenario.REALISTIC_RADIO`) is
calibrated so that a calibration walk through the simulated office gives the
statistics measured on the real flat (``blepos experiment kolakowski``, all
4,104 calibration positions, geometric labels: a link is NLOS when the
anchor-tag segment crosses a wall). :data:`FLAT_TARGETS` holds those
measurements; :func:`reading_statistics` measures the same quantities, with
the same estimators, on simulated readings:

- LOS share of the readings heard;
- path loss fitted on all readings (robust soft-L1, d0 = 1.78 m): a, gamma
  and the residual sigma;
- the same fit on the LOS readings only: residual sigma;
- the NLOS extra loss: per anchor, the maximum-likelihood LOS/NLOS model of
  :func:`blepos.engine.fit.fit_los_nlos` (LOS readings Gaussian about a per-anchor
  log-distance line, NLOS readings the same line minus an exponential loss;
  the loss's mean per anchor).

:func:`classifier_auc` adds the GPC's AUC on spatially held-out readings, as
the flat's experiment measures it. Pure numerics; no I/O.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from blepos.engine import fit
from blepos.core.pathloss import D0_M, fit_pathloss
from blepos.tools.sim.propagation import LinkSample

__all__ = ["FLAT_TARGETS", "TARGET_RANGES", "classifier_auc", "reading_statistics", "survey_readings"]


# Measured on the real Kolakowski flat (docs/results/kolakowski/results.json and its experiment; all calibration
# readings, geometric labels). nlos_extra_db_per_anchor: blepos.engine.fit.fit_los_nlos on that set.
FLAT_TARGETS: dict[str, Any] = {
    "los_share": 0.4094,
    "all_a_dbm": -52.01,  # hardware: the flat's tags and anchors, not the paper's beacons (Table I: -64.53)
    "all_gamma": 2.031,
    "all_sigma_db": 6.92,
    "los_sigma_db": 4.82,
    "nlos_extra_db_mean": 5.76,
    "nlos_extra_db_per_anchor": [7.68, 5.17, 4.05, 7.14, 5.11, 5.41],
    "auc_held_out": 0.896,
}
# What "matches within reason" means (issue 20): the ranges the realistic scenario is checked against
TARGET_RANGES: dict[str, tuple[float, float]] = {
    "los_share": (0.35, 0.50),
    "nlos_extra_db_mean": (4.0, 8.0),
    "los_sigma_db": (4.0, 5.5),
}


def survey_readings(links: LinkSample) -> dict[str, np.ndarray]:
    """The heard readings of a dense :class:`LinkSample`, one row each: rssi_dbm, distance_m, los, anchor (index),
    xy_m (receiver, (n, 2)), row (epoch index)."""
    m, k = np.nonzero(links.heard)
    return {"rssi_dbm": links.rssi_dbm[m, k], "distance_m": links.distance_m[m, k], "los": links.los[m, k],
            "anchor": k, "xy_m": links.xy_m[m], "row": m}


def reading_statistics(links: LinkSample) -> dict[str, Any]:
    """The flat's statistics (:data:`FLAT_TARGETS`' keys but the AUC) on the heard readings of ``links``.

    Also: readings per epoch, the share of links heard, the per-anchor LOS
    sigma and the number of anchors with an NLOS fit (those with at least
    ``blepos.engine.fit.MIN_READINGS`` readings of each class).
    """
    r = survey_readings(links)
    rssi, dist, los = r["rssi_dbm"], r["distance_m"], r["los"]
    if len(rssi) < 10 or los.sum() < 3 or (~los).sum() < 3:
        raise ValueError(f"need readings of both classes: {int(los.sum())} LOS, {int((~los).sum())} NLOS")
    all_fit = fit_pathloss(rssi, dist, d0_m=D0_M, loss="soft_l1")
    los_fit = fit_pathloss(rssi[los], dist[los], d0_m=D0_M, loss="soft_l1")
    K = links.rssi_dbm.shape[1]
    heard = links.heard
    n_los = (heard & links.los).sum(0)
    n_nlos = (heard & ~links.los).sum(0)
    ok = np.flatnonzero((n_los >= fit.MIN_READINGS) & (n_nlos >= fit.MIN_READINGS))
    extra: list[float] = []
    if len(ok):
        R = np.where(heard[:, ok], links.rssi_dbm[:, ok], np.nan)
        ln = fit.fit_los_nlos(R, links.distance_m[:, ok], links.los[:, ok], D0_M)
        extra = [float(x) for x in ln.nlos_db]
    return {
        "n_readings": int(len(rssi)),
        "readings_per_epoch": float(len(rssi) / max(len(links.t_s), 1)),
        "share_of_links_heard": float(heard.mean()),
        "los_share": float(los.mean()),
        "all_a_dbm": float(all_fit.model.a_dbm),
        "all_gamma": float(all_fit.model.gamma),
        "all_sigma_db": float(all_fit.sigma_db),
        "los_gamma": float(los_fit.model.gamma),
        "los_sigma_db": float(los_fit.sigma_db),
        "nlos_extra_db_mean": float(np.mean(extra)) if extra else float("nan"),
        "nlos_extra_db_per_anchor": {links.anchor_ids[k]: round(e, 3) for k, e in zip(ok, extra)},
        "nlos_extra_db_range": [float(min(extra)), float(max(extra))] if extra else None,
        "anchors_fitted": int(len(ok)),
        "anchors": int(K),
    }


def classifier_auc(links: LinkSample, pathloss, rng: np.random.Generator, *, max_train: int = 1000,
                   holdout: float = 0.3) -> dict[str, Any]:
    """AUC of a GPC on (RSSI, true distance) -> geometric label, trained and scored as on the flat:
    ``holdout`` of the readings held out in whole 1.5 m blocks of the floor
    (:func:`blepos.engine.los_training.spatial_holdout`), at most ``max_train`` training
    points, the decision surface over blepos' full grid. Returns {"auc_held_out", "n_train", "n_held_out", "p_los"}.
    """
    from blepos.engine.model import train_los_model
    from blepos.engine.los_training import spatial_holdout

    r = survey_readings(links)
    X = np.column_stack([r["rssi_dbm"], r["distance_m"]])
    y = np.where(r["los"], 1.0, -1.0)
    val = spatial_holdout(r["xy_m"], rng, holdout)
    model = train_los_model(X[~val], y[~val], pathloss, X_val=X[val], y_val=y[val], max_train=max_train, rng=rng,
                            anchor_pathloss=None, surface_domain="full")
    return {"auc_held_out": float(model.summary["auc"]), "n_train": int(model.summary["n_train"]),
            "n_held_out": int(val.sum()), "p_los": float(model.p_los)}
