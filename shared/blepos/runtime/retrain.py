"""Online retraining of the LOS model from calibration streams (issue 8, part 1).

The classifier service hears ``calib/**`` (:class:`~blepos.wire.schemas.CalibBatch`:
labelled readings), keeps them in a bounded :class:`CalibBuffer` and, once
enough new readings came, trains a candidate with :func:`retrain` (in a
background thread of the service). The candidate is validated on held-out
*time blocks*: readings are numbered as they arrive, and every
``holdout_every``-th block of ``block_n`` consecutive readings is never
trained on. The newest ``holdout_recent_n`` of those are the validation set.
Consecutive readings of a calibration run are correlated (same place, same
shadowing), so holding out whole blocks keeps neighbours from leaking between
training and validation, and the numbering keeps a reading held out for
every later candidate too. A candidate is accepted when its AUC on that set
is not more than ``max_auc_drop`` below the current model's AUC on the same
set (:func:`accept`).

Pure: no Zenoh, no clock, no logging configuration; randomness via ``rng``.
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from blepos.core.metrics import roc_auc
from blepos.engine.model import LosModel, train_los_model
from blepos.wire.schemas import CalibBatch
from blepos.wire.site import Site
from blepos.core.surface import training_domain
from blepos.engine.los_training import LabelledReadings, fit_los_pathloss, link_geometry

__all__ = ["CalibBuffer", "RetrainConfig", "RetrainResult", "accept", "holdout_auc", "retrain"]


@dataclass(frozen=True)
class RetrainConfig:
    """When and how to retrain. Counts are readings."""

    min_new: int = 2000  # new readings since the last training that trigger a retrain
    buffer_max: int = 100_000  # readings kept (oldest dropped first, counted)
    block_n: int = 50  # readings per time block
    holdout_every: int = 5  # every 5th block is held out (20 %)
    holdout_recent_n: int = 2000  # validation: the newest held-out readings
    min_holdout_per_class: int = 20  # fewer LOS or NLOS held-out readings: no decision (reason)
    max_auc_drop: float = 0.02  # candidate AUC >= current AUC - this
    dense_max: int = 1500  # training sets larger than this use the sparse FITC-EP classifier
    n_inducing: int = 200  # inducing inputs of the sparse classifier
    gpc_kw: dict = field(default_factory=dict)  # extra keyword arguments of the (dense) classifier

    def __post_init__(self) -> None:
        if self.min_new < 1 or self.buffer_max < 1 or self.block_n < 1 or self.holdout_every < 2:
            raise ValueError("need min_new >= 1, buffer_max >= 1, block_n >= 1, holdout_every >= 2")
        if not 0.0 <= self.max_auc_drop <= 1.0:
            raise ValueError(f"max_auc_drop must be in [0, 1], got {self.max_auc_drop}")


_FIELDS = ("seq", "t_s", "rssi_dbm", "distance_m", "los")


class CalibBuffer:
    """Bounded buffer of labelled readings with arrival numbers; counts what it took and dropped.

    Each reading needs a distance (``distance_m``, or the true position and a
    known anchor) and a label (``los``, or the site's walls with the true
    position). Readings that cannot be resolved are skipped and counted by reason.
    """

    def __init__(self, site: Site, cfg: RetrainConfig):
        self.site = site
        self.cfg = cfg
        self.anchor_index = site.anchor_index()
        self._rows: deque[tuple[int, float, float, float, bool]] = deque(maxlen=cfg.buffer_max)
        self.seq = 0  # readings taken so far (the next arrival number)
        self.seq_at_last_train = 0
        self.evicted = 0
        self.skipped_by_reason: dict[str, int] = {}

    def __len__(self) -> int:
        return len(self._rows)

    @property
    def new_since_train(self) -> int:
        return self.seq - self.seq_at_last_train

    def _skip(self, reason: str, n: int = 1) -> None:
        self.skipped_by_reason[reason] = self.skipped_by_reason.get(reason, 0) + n

    def add(self, batch: CalibBatch) -> int:
        """Take a batch's readings; returns how many were taken (the rest are in ``skipped_by_reason``)."""
        rows: list[list[Any]] = []
        geom: list[int] = []  # rows needing the site geometry
        for r in batch.readings:
            t = r.t_s if r.t_s is not None else batch.t_s
            if r.distance_m is None or r.los is None:
                if r.anchor_id not in self.anchor_index:
                    self._skip("unknown_anchor")
                    continue
                if r.x_m is None:
                    self._skip("no_label")  # a distance without a LOS label, and no position for the walls
                    continue
                geom.append(len(rows))
            rows.append([r.anchor_id, t, r.rssi_dbm, r.distance_m, r.los, r.x_m, r.y_m])
        if geom:
            xy = np.array([[rows[i][5], rows[i][6]] for i in geom], float)
            d, los = link_geometry(self.site, [rows[i][0] for i in geom], xy)
            for j, i in enumerate(geom):
                if rows[i][3] is None:
                    rows[i][3] = float(d[j])
                if rows[i][4] is None:
                    rows[i][4] = bool(los[j])
        for _, t, rssi, d, los, _, _ in rows:
            if len(self._rows) == self._rows.maxlen:
                self.evicted += 1
            self._rows.append((self.seq, float(t), float(rssi), float(d), bool(los)))
            self.seq += 1
        return len(rows)

    def arrays(self) -> dict[str, np.ndarray]:
        """A copy of the buffer as arrays (seq, t_s, rssi_dbm, distance_m, los), in arrival order."""
        if not self._rows:
            return {k: np.zeros(0) for k in _FIELDS}
        cols = list(zip(*self._rows))
        return {k: np.asarray(c, bool if k == "los" else (np.int64 if k == "seq" else float))
                for k, c in zip(_FIELDS, cols)}

    def mark_trained(self, seq: int) -> None:
        self.seq_at_last_train = seq


def holdout_mask(seq: np.ndarray, cfg: RetrainConfig) -> np.ndarray:
    """True for readings in held-out time blocks: every ``holdout_every``-th block of ``block_n``."""
    return (np.asarray(seq) // cfg.block_n) % cfg.holdout_every == cfg.holdout_every - 1


def holdout_auc(model: LosModel, X: np.ndarray, y: np.ndarray) -> float:
    """ROC AUC of ``model``'s surface on (X (n, 2) [rssi_dbm, distance_m], y in {-1, +1})."""
    return float(roc_auc(y, model.los_probability(X[:, 0], X[:, 1])))


@dataclass
class RetrainResult:
    """A retrain's outcome: the candidate (None if training failed) and the decision."""

    accepted: bool
    reason: str  # "accepted", or why not: "auc_drop", "holdout_one_class", "train_failed", ...
    candidate: LosModel | None
    auc_candidate: float | None
    auc_current: float | None
    n_train: int
    n_holdout: int
    seq_end: int  # readings up to this arrival number were available
    detail: str = ""

    def facts(self) -> dict[str, Any]:
        """JSON-able summary (logs, the models directory)."""
        return {"accepted": self.accepted, "reason": self.reason,
                "candidate_version": self.candidate.version if self.candidate else None,
                "auc_candidate": self.auc_candidate, "auc_current": self.auc_current,
                "n_train": self.n_train, "n_holdout": self.n_holdout, "seq_end": self.seq_end,
                "detail": self.detail}


def accept(auc_candidate: float, auc_current: float, max_auc_drop: float) -> bool:
    """The acceptance rule: the candidate's held-out AUC falls by at most ``max_auc_drop``."""
    return bool(np.isfinite(auc_candidate) and auc_candidate >= auc_current - max_auc_drop)


def retrain(data: dict[str, np.ndarray], current: LosModel, cfg: RetrainConfig, *,
            rng: np.random.Generator, created_t_s: float = 0.0) -> RetrainResult:
    """Train a candidate on the buffer's training blocks and validate it against ``current``.

    data: :meth:`CalibBuffer.arrays`. Training: every reading outside the
    held-out blocks (dense EP up to ``cfg.dense_max`` points, sparse FITC-EP
    above); the path loss is refitted on its LOS readings. Validation: the
    newest ``cfg.holdout_recent_n`` held-out readings, which also set p_los.
    """
    seq = data["seq"]
    seq_end = int(seq[-1]) + 1 if len(seq) else 0
    X = np.column_stack([data["rssi_dbm"], data["distance_m"]])
    y = np.where(data["los"], 1.0, -1.0)
    held = holdout_mask(seq, cfg)
    iv = np.nonzero(held)[0][-cfg.holdout_recent_n:]
    Xv, yv = X[iv], y[iv]
    Xt, yt = X[~held], y[~held]
    base = dict(candidate=None, auc_candidate=None, auc_current=None, n_train=int(len(yt)),
                n_holdout=int(len(yv)), seq_end=seq_end)
    n_pos, n_neg = int((yv > 0).sum()), int((yv < 0).sum())
    if min(n_pos, n_neg) < cfg.min_holdout_per_class:
        return RetrainResult(False, "holdout_one_class", detail=f"held out {n_pos} LOS / {n_neg} NLOS, "
                             f"need {cfg.min_holdout_per_class} of each", **base)
    if min((yt > 0).sum(), (yt < 0).sum()) < cfg.min_holdout_per_class:
        return RetrainResult(False, "train_one_class", detail=f"training has {(yt > 0).sum()} LOS / "
                             f"{(yt < 0).sum()} NLOS", **base)
    sparse = len(yt) > cfg.dense_max
    pool = LabelledReadings(np.full(len(yt), "calib"), np.full(len(yt), "calib"), data["t_s"][~held],
                            Xt[:, 0], Xt[:, 1], yt > 0, np.full((len(yt), 2), np.nan))
    try:
        glob, _ = fit_los_pathloss(pool, d0_m=current.pathloss.d0_m)
        cand = train_los_model(Xt, yt, glob.model, X_val=Xv, y_val=yv, max_train=max(len(yt), 1), rng=rng,
                               sparse=sparse, n_inducing=cfg.n_inducing,
                               gpc_kw=None if sparse else (cfg.gpc_kw or None),
                               anchor_pathloss=current.anchor_pathloss, created_t_s=created_t_s,
                               surface_kw=training_domain(Xt))  # clamped outside the data, as `blepos train`
    except (ValueError, np.linalg.LinAlgError, FloatingPointError) as exc:
        return RetrainResult(False, "train_failed", detail=f"{type(exc).__name__}: {exc}", **base)
    auc_cand = holdout_auc(cand, Xv, yv)
    auc_cur = holdout_auc(current, Xv, yv)
    cand.summary.update({"online": True, "auc_current_on_holdout": auc_cur, "parent_version": current.version,
                         "holdout": f"time blocks of {cfg.block_n}, every {cfg.holdout_every}th, "
                                    f"newest {len(yv)}", "calib_seq_end": seq_end})
    base.update(candidate=cand, auc_candidate=auc_cand, auc_current=auc_cur)
    if not accept(auc_cand, auc_cur, cfg.max_auc_drop):
        return RetrainResult(False, "auc_drop", detail=f"held-out AUC {auc_cand:.4f} < current {auc_cur:.4f} "
                             f"- {cfg.max_auc_drop}", **base)
    return RetrainResult(True, "accepted", **base)
