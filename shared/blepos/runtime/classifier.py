"""Classifier handler: Observations -> LosObservations, plus the model's info.

For each reading the handler sends the slice of the decision surface at that
reading's RSSI, resampled on a wire grid over distance (default 0.25 m steps
up to the site's diagonal): the localizer interpolates it at every particle's
distance, which keeps the paper's per-particle p(c | z, x^[i]) exact to the
grid (docs/architecture.md) while the model stays in this process.
"""

from __future__ import annotations

import json
import logging
import math
import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
from pydantic import Field

from blepos.wire import codec
from blepos.runtime.bundles import unbundle
from blepos.runtime.messages import Incoming, Outgoing, Rejections, decode_incoming
from blepos.wire.keys import Keys
from blepos.engine.model import LosModel
from blepos.runtime.retrain import CalibBuffer, RetrainConfig, RetrainResult, retrain
from blepos.wire.schemas import (
    CalibBatch,
    ClassifierModelInfo,
    DistanceGrid,
    GpHyperparameters,
    LosObservations,
    Observations,
    RssiGrid,
    quantise_curves,
    trusted,
)
from blepos.runtime.settings import BusSettings
from blepos.wire.site import Site
from blepos.core.surface import Grid

SERVICE = "classifier"
CURVE_CACHE_MAX = 4096  # cached LOS curves per model (RSSI values); cleared when full
log = logging.getLogger("blepos.classifier")


class ClassifierSettings(BusSettings):
    """
    blepos classifier: per-reading LOS curves from the trained GP classifier.

    Loads a model file written by `blepos train`, publishes its info and decision
    surface on {prefix}/{site}/model/classifier (and answers queries there),
    subscribes to obs/** and publishes los/{target}: the observations plus, per
    reading, p(LOS) over a distance grid at that reading's RSSI. Rejected input
    goes to errors/classifier with a reason. Every flag is also a BLEPOS_*
    environment variable (BLEPOS_MODEL=/models/site.npz).
    """

    model: Path | None = Field(None, description="model file (.npz) written by `blepos train`",
                               json_schema_extra={"cli": "main", "required": True, "metavar": "FILE"})
    wait_for_model: bool = Field(
        False, description="a --model file that does not exist yet is waited for (logged, checked every few "
        "seconds) instead of failing: for a deployment whose site has no model yet")
    wire_step_m: float = Field(0.25, gt=0.0, description="distance step of the LOS curves sent per reading, m")
    wire_max_m: float | None = Field(
        None, gt=0.0, description="largest distance of the LOS curves, m (default: site diagonal + 2 m)"
    )
    retrain_min_new: int = Field(
        2000, ge=0, description="retrain once this many new calib readings arrived (0: never retrain)",
        json_schema_extra={"cli": "main", "metavar": "N"})
    calib_buffer_max: int = Field(100_000, ge=1, description="calib readings kept for retraining (oldest dropped)")
    max_auc_drop: float = Field(
        0.02, ge=0.0, le=1.0, description="a candidate whose held-out AUC is lower than the current model's "
        "on the same readings by more than this is rejected")
    holdout_block_n: int = Field(50, ge=1, description="calib readings per time block; every 5th block is held out")
    holdout_recent_n: int = Field(2000, ge=1, description="validation: the newest held-out calib readings")
    dense_max: int = Field(1500, ge=1, description="training sets above this size use the sparse FITC-EP classifier")
    n_inducing: int = Field(200, ge=1, description="inducing inputs of the sparse classifier")
    models_dir: Path | None = Field(
        None, description="directory for every model in use (npz + json metadata) and history.jsonl",
        json_schema_extra={"cli": "main", "metavar": "DIR"})
    retrain_seed: int = Field(0, description="seed of the retraining's random choices")


def wire_grid(site: Site, step_m: float, max_m: float | None) -> Grid:
    if max_m is None:
        b = site.bounds
        dz = max(abs(a.z_m - site.receiver_height_m) for a in site.anchors)
        max_m = math.hypot(b.xmax_m - b.xmin_m, b.ymax_m - b.ymin_m, dz) + 2.0
    return Grid.by_step(0.0, float(max_m), step_m)


def model_info(model: LosModel) -> ClassifierModelInfo:
    s = model.surface
    hp = model.classifier.hyperparameters
    return ClassifierModelInfo(
        model_version=model.version,
        created_t_s=max(model.created_t_s, 0.0),
        # (a sparse classifier keeps no training set: the summary says how many it saw)
        n_train=int(model.summary["n_train"] if "n_train" in model.summary else model.classifier.X_.shape[0]),
        hyperparameters=GpHyperparameters(**hp),
        p_los=float(model.p_los),
        auc=model.summary.get("auc"),
        rssi_grid=RssiGrid(start_dbm=s.rssi_grid.start, stop_dbm=s.rssi_grid.stop, n=s.rssi_grid.n),
        distance_grid=DistanceGrid(start_m=s.distance_grid.start, stop_m=s.distance_grid.stop,
                                   n=s.distance_grid.n),
        surface=tuple(tuple(r) for r in s.P.tolist()),
        pathloss=model.pathloss,
    )


class ClassifierHandler:
    """obs in, los out; calib in, new model versions out. No Zenoh inside.

    The model in use is one reference, ``_current`` (model, version, info,
    curve cache), swapped in one assignment: each obs is annotated with the
    state it read once, so its ``model_version`` is the model that made its
    curves. Retraining runs in a background thread (:meth:`_start_retrain`);
    :meth:`tick` collects its result, switches to an accepted candidate
    (keeping the previous model as ``fallback``) and returns the new
    ClassifierModelInfo to publish on model/classifier. If the model in use
    fails on valid input, the handler rolls back to the fallback.
    """

    def __init__(self, model: LosModel, site: Site, keys: Keys, settings: ClassifierSettings | None = None):
        settings = settings or ClassifierSettings()
        self.settings = settings
        self.keys = keys
        self.grid = wire_grid(site, settings.wire_step_m, settings.wire_max_m)
        self.wire = DistanceGrid(start_m=self.grid.start, stop_m=self.grid.stop, n=self.grid.n)
        self.rejections = Rejections(SERVICE, keys)
        self._calib_head = keys.base + "/calib/"
        self.obs_received = 0
        self.los_published = 0
        self.readings_annotated = 0
        self.retrain_cfg = RetrainConfig(
            min_new=max(settings.retrain_min_new, 1), buffer_max=settings.calib_buffer_max,
            block_n=settings.holdout_block_n, holdout_recent_n=settings.holdout_recent_n,
            max_auc_drop=settings.max_auc_drop, dense_max=settings.dense_max, n_inducing=settings.n_inducing)
        self.buffer = CalibBuffer(site, self.retrain_cfg)
        self._rng = np.random.default_rng(settings.retrain_seed)
        self._job: threading.Thread | None = None
        self._job_result: RetrainResult | None = None
        self.fallback: tuple | None = None
        self.n = {"calib_batches": 0, "calib_readings": 0, "retrains_started": 0, "models_accepted": 0,
                  "candidates_rejected": 0, "rollbacks": 0}
        self.rejected_by_reason: dict[str, int] = {}
        self.last_retrain: dict[str, Any] | None = None
        self.set_model(model)
        self._save(model, {"event": "initial"})

    # ------------------------------------------------------------- the model
    def set_model(self, model: LosModel) -> None:
        # one assignment of a tuple: a batch sees either the old or the new model (and its curve cache)
        self._current = (model, model.version, model_info(model), {})

    def _switch(self, model: LosModel) -> Outgoing:
        """Make ``model`` current, the current one the fallback; returns its info to publish."""
        self.fallback = self._current
        self.set_model(model)
        info = self._current[2]
        return Outgoing(info.key_expr(self.keys), info)

    def rollback(self, reason: str) -> Outgoing | None:
        """Go back to the fallback model (None when there is none); returns its info to publish."""
        if self.fallback is None:
            return None
        bad = self._current[1]
        self._current, self.fallback = self.fallback, None
        self.n["rollbacks"] += 1
        log.warning("classifier model rolled back", extra={"event": "rollback", "from_version": bad,
                                                           "model_version": self._current[1], "reason": reason})
        self._history({"event": "rollback", "from_version": bad, "model_version": self._current[1],
                       "reason": reason})
        info = self._current[2]
        return Outgoing(info.key_expr(self.keys), info)

    @property
    def model(self) -> LosModel:
        return self._current[0]

    @property
    def model_version(self) -> str:
        return self._current[1]

    def info(self) -> ClassifierModelInfo:
        return self._current[2]

    # --------------------------------------------------------- models on disk
    def _history(self, facts: dict[str, Any]) -> None:
        d = self.settings.models_dir
        if d is None:
            return
        d.mkdir(parents=True, exist_ok=True)
        with open(d / "history.jsonl", "a") as f:
            f.write(json.dumps({"t_s": time.time(), **facts}, default=str) + "\n")

    def _save(self, model: LosModel, facts: dict[str, Any]) -> None:
        """Write ``{version}.npz`` (the model, its training summary inside) and ``{version}.json``."""
        d = self.settings.models_dir
        if d is None:
            return
        d.mkdir(parents=True, exist_ok=True)
        model.save(d / f"{model.version}.npz")
        meta = {"model_version": model.version, "created_t_s": model.created_t_s, "p_los": model.p_los,
                "pathloss": model.pathloss.to_dict(), "summary": model.summary, **facts}
        tmp = d / f".{model.version}.json.tmp"
        tmp.write_text(json.dumps(meta, indent=1, default=str))
        tmp.replace(d / f"{model.version}.json")
        self._history({"model_version": model.version, **facts})

    # ------------------------------------------------------------ retraining
    @property
    def retraining(self) -> bool:
        return self._job is not None

    def _on_calib(self, item: Incoming, now_s: float) -> list[Outgoing]:
        try:
            batch = codec.decode(CalibBatch, item.payload, item.encoding)
        except codec.DecodeError as exc:
            return [self.rejections.reject(exc.reason_code, exc.detail, item.key, now_s)]
        before = dict(self.buffer.skipped_by_reason)
        try:
            taken = self.buffer.add(batch)
        except Exception as exc:  # noqa: BLE001 - reported, never a crash
            log.exception("calib batch failed", extra={"event": "internal_error", "key": item.key})
            return [self.rejections.reject("internal", f"{type(exc).__name__}: {exc}", item.key, now_s,
                                           batch.target_id)]
        self.n["calib_batches"] += 1
        self.n["calib_readings"] += taken
        out = []
        for reason, n in self.buffer.skipped_by_reason.items():
            if n > before.get(reason, 0):
                out.append(self.rejections.reject(reason, f"{n - before.get(reason, 0)} calib readings skipped",
                                                  item.key, now_s, batch.target_id, count=n - before.get(reason, 0)))
        return out

    def _maybe_start_retrain(self) -> None:
        if (self.settings.retrain_min_new > 0 and self._job is None
                and self.buffer.new_since_train >= self.retrain_cfg.min_new):
            self._start_retrain()

    def _start_retrain(self) -> None:
        data = self.buffer.arrays()
        self.buffer.mark_trained(self.buffer.seq)
        current = self._current[0]
        rng = np.random.default_rng(self._rng.integers(2**63))
        self.n["retrains_started"] += 1
        log.info("retraining", extra={"event": "retrain_start", "readings": len(data["seq"]),
                                      "model_version": current.version})

        def job() -> None:
            try:
                res = retrain(data, current, self.retrain_cfg, rng=rng, created_t_s=time.time())
            except Exception as exc:  # noqa: BLE001 - a failed retrain is a rejected candidate
                log.exception("retraining failed", extra={"event": "retrain_error"})
                res = RetrainResult(False, "train_failed", None, None, None, 0, 0, int(self.buffer.seq),
                                    f"{type(exc).__name__}: {exc}")
            self._job_result = res

        self._job_result = None
        self._job = threading.Thread(target=job, name="classifier-retrain", daemon=True)
        self._job.start()

    def _collect_retrain(self) -> list[Outgoing]:
        if self._job is None or self._job.is_alive():
            return []
        self._job.join()
        self._job = None
        res, self._job_result = self._job_result, None
        if res is None:
            return []
        self.last_retrain = res.facts()
        if not res.accepted:
            self.n["candidates_rejected"] += 1
            self.rejected_by_reason[res.reason] = self.rejected_by_reason.get(res.reason, 0) + 1
            log.warning("retrained candidate rejected", extra={"event": "candidate_rejected", **res.facts()})
            self._history({"event": "rejected", **res.facts()})
            return []
        self.n["models_accepted"] += 1
        cand = res.candidate
        self._save(cand, {"event": "accepted", "parent_version": self.model_version, **res.facts()})
        log.info("new classifier model", extra={"event": "model_switch", "from_version": self.model_version,
                                                **res.facts()})
        return [self._switch(cand)]

    def wait_retrain(self, timeout_s: float | None = None) -> bool:
        """Block until a running retrain finished (tests, tools); True when none is running now."""
        job = self._job
        if job is not None:
            job.join(timeout_s)
        return self._job is None or not self._job.is_alive()

    # ------------------------------------------------------------ annotation
    def _curves(self, rssi_dbm: list[float], model: LosModel, cache: dict) -> list[bytes]:
        """The wire-grid LOS curve at each RSSI, clipped to [0, 1], quantised as the message holds it.

        A curve depends on the RSSI alone and receivers report whole (or, as
        medians, half) dBm, so a few hundred curves serve every reading: cached
        per model, computed for the misses in one call.
        """
        missing = [r for r in dict.fromkeys(rssi_dbm) if r not in cache]
        if missing:
            curves = np.clip(model.curves(np.asarray(missing, float), self.grid), 0.0, 1.0)
            if not np.all(np.isfinite(curves)):
                raise ValueError(f"the model gave non-finite LOS probabilities at RSSI {missing}")
            if len(cache) + len(missing) > CURVE_CACHE_MAX:
                cache.clear()
            cache.update(zip(missing, (quantise_curves(c) for c in curves)))
        return [cache[r] for r in rssi_dbm]

    def annotate(self, obs: Observations, state: tuple | None = None) -> LosObservations:
        """``obs`` with the LOS curves of one model state (default: the current one, read once)."""
        model, version, _, cache = self._current if state is None else state
        curves = self._curves(obs.rssi_dbm, model, cache)
        # not validated again: the obs was (on receipt), the curves are the model's on the wire grid,
        # checked finite and clipped to [0, 1], and the version is a key chunk. The localizer validates
        # the los it receives
        return trusted(LosObservations, {**obs.__dict__, "los_curves": b"".join(curves),
                                         "distance_grid": self.wire, "model_version": version})

    def _annotate_or_rollback(self, obs: Observations, key: str, now_s: float) -> list[Outgoing]:
        state = self._current
        try:
            los = self.annotate(obs, state)
        except Exception as exc:  # noqa: BLE001 - reported, never a crash
            log.exception("annotation failed", extra={"event": "internal_error", "key": key,
                                                      "model_version": state[1]})
            out = [self.rejections.reject("internal", f"{type(exc).__name__}: {exc}", key, now_s, obs.target_id)]
            if self.fallback is None or state is not self._current:
                return out
            # the new model fails on valid input: back to the previous one, and retry with it
            out.append(self.rollback(f"annotation failed: {type(exc).__name__}: {exc}"))
            try:
                los = self.annotate(obs)
            except Exception:  # noqa: BLE001
                return out
        else:
            out = []
        self.readings_annotated += len(obs.anchor_ids)
        self.los_published += 1
        return out + [Outgoing(los.key_expr(self.keys), los)]

    def _is_calib(self, key: str) -> bool:
        return key.startswith(self._calib_head)  # a prefix test: obs keys pay no parsing

    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]:
        batch, bad = unbundle(batch, self.keys)
        out = [self.rejections.reject(exc.reason_code, f"bundle: {exc.detail}", inc.key, now_s) for inc, exc in bad]
        for item in batch:
            if self._is_calib(item.key):
                out += self._on_calib(item, now_s)
                continue
            self.obs_received += 1
            try:
                obs = decode_incoming(Observations, item)
            except codec.DecodeError as exc:
                out.append(self.rejections.reject(exc.reason_code, exc.detail, item.key, now_s))
                continue
            out += self._annotate_or_rollback(obs, item.key, now_s)
        self._maybe_start_retrain()
        return out

    def tick(self, now_s: float) -> list[Outgoing]:
        return self._collect_retrain()

    def counters(self) -> dict[str, Any]:
        return {
            "obs_received": self.obs_received,
            "los_published": self.los_published,
            "readings_annotated": self.readings_annotated,
            "rejected": self.rejections.total,
            "rejected_by_reason": dict(self.rejections.by_reason),
            "model_version": self.model_version,
            "fallback_version": self.fallback[1] if self.fallback else None,
            **self.n,
            "calib_buffered": len(self.buffer),
            "calib_evicted": self.buffer.evicted,
            "calib_new_since_train": self.buffer.new_since_train,
            "retraining": self.retraining,
            "candidates_rejected_by_reason": dict(self.rejected_by_reason),
        }
