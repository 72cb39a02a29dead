"""The trained LOS model: GP classifier + decision surface + path loss + threshold.

This is what `blepos train` writes and the classifier service loads: one .npz
(no pickle) holding the GPC (training inputs and EP sites), its sampled
decision surface, the fitted path-loss model(s), the decision threshold p_los
chosen from the ROC, and a training summary. ``version`` is a content hash,
so two services holding the same file agree on the version string.
"""

from __future__ import annotations

import hashlib
import json
import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from blepos.core.gpc import GPClassifier
from blepos.core.gpc_file import DENSE_FORMAT, SPARSE_FORMAT
from blepos.core.sparse_gpc import SparseGPClassifier

if TYPE_CHECKING:
    from blepos.engine.params import EngineParams
from blepos.core.metrics import choose_threshold, roc_auc, roc_curve
from blepos.core.pathloss import PathLoss
from blepos.core.surface import DecisionSurface, Grid, interp_regular, training_domain

__all__ = ["LosModel", "Model", "load_classifier_with_extras", "train_los_model"]


@dataclass
class LosModel:
    """A trained LOS/NLOS model ready for online use.

    classifier: the GPC over [rssi_dbm, distance_m]; surface: its p(LOS)
    sampled on a grid; pathloss: global path-loss model used for ranges;
    anchor_pathloss: optional per-anchor fits; p_los: decision threshold
    (paper eqs. 3-4); summary: training facts (n_train, auc, ...).
    """

    classifier: GPClassifier | SparseGPClassifier
    surface: DecisionSurface
    pathloss: PathLoss = field(default_factory=PathLoss)
    p_los: float = 0.4  # Table I
    anchor_pathloss: dict[str, PathLoss] = field(default_factory=dict)
    summary: dict[str, Any] = field(default_factory=dict)
    created_t_s: float = 0.0

    @property
    def version(self) -> str:
        h = hashlib.sha256()
        h.update(np.ascontiguousarray(self.surface.P).tobytes())
        h.update(json.dumps([self.classifier.hyperparameters, self.pathloss.to_dict(), self.p_los],
                            sort_keys=True).encode())
        return f"gpc-{h.hexdigest()[:12]}"

    def pathloss_for(self, anchor_id: str) -> PathLoss:
        return self.anchor_pathloss.get(anchor_id, self.pathloss)

    def curves(self, rssi_dbm, grid: Grid | None = None) -> np.ndarray:
        """LOS curves (K, G) at each reading's RSSI, on ``grid`` (default: the surface's distance grid)."""
        c = self.surface.slice_at(rssi_dbm)
        if grid is None or grid == self.surface.distance_grid:
            return c
        # resample onto a (coarser) wire grid
        return interp_regular(c[:, None, :], self.surface.distance_grid,
                              grid.values[None, :])

    def los_probability(self, rssi_dbm, distance_m) -> np.ndarray:
        """p(LOS | rssi, distance) by surface lookup, broadcasting (e.g. (T,1,K) with (T,N,K))."""
        return self.surface.lookup(rssi_dbm, distance_m)

    # ------------------------------------------------------------------ I/O
    def save(self, path, extra_meta: dict | None = None, extra_arrays: dict | None = None) -> Path:
        meta = {
            "kind": "blepos-los-model",
            "version": self.version,
            "p_los": self.p_los,
            "pathloss": self.pathloss.to_dict(),
            "anchor_pathloss": {k: v.to_dict() for k, v in self.anchor_pathloss.items()},
            "summary": self.summary,
            "created_t_s": self.created_t_s,
            **(extra_meta or {}),
        }
        return self.classifier.save(path, extra_metadata=meta, arrays={**self.surface.to_arrays(),
                                                                       **(extra_arrays or {})})

    @classmethod
    def load(cls, path) -> "LosModel":
        path = Path(path)
        _check_model_file(path)
        return cls.from_parts(path, *load_classifier_with_extras(path))

    @classmethod
    def from_parts(cls, path, clf, meta: dict, arrays: dict) -> "LosModel":
        """The model of a loaded classifier file's parts (:func:`load_classifier_with_extras`)."""
        if meta.get("kind") != "blepos-los-model":
            raise ValueError(f"{path}: a GPC file without the LOS-model parts (surface, path loss)")
        model = cls(
            classifier=clf,
            surface=DecisionSurface.from_arrays(arrays),
            pathloss=PathLoss.from_dict(meta["pathloss"]),
            p_los=float(meta["p_los"]),
            anchor_pathloss={k: PathLoss.from_dict(v) for k, v in meta.get("anchor_pathloss", {}).items()},
            summary=meta.get("summary", {}),
            created_t_s=float(meta.get("created_t_s", 0.0)),
        )
        if model.version != meta.get("version"):
            raise ValueError(f"{path}: content does not match its recorded version {meta.get('version')}")
        return model


def _check_model_file(path: Path) -> None:
    """A model file exists and is an .npz (zip) archive; else an error that says so (np.load would
    take any other file for a pickle and advise loading it unsafely)."""
    if not path.exists():
        raise FileNotFoundError(f"model file {path} not found (write one with `blepos train`)")
    if path.is_dir() or not zipfile.is_zipfile(path):
        raise ValueError(f"{path}: not a blepos model file (not an .npz archive; `blepos train` writes one)")


MODEL_KIND = "blepos-model"  # a model file without a classifier (calibration with one class only)


@dataclass
class Model:
    """Everything `blepos train` learned, in one file: the filter engine's parameters, the spec that
    cross-validation chose, its table, and the LOS classifier when the calibration had both classes.

    A file with a classifier is a LOS-model file (the classifier service loads
    it with :meth:`LosModel.load`) whose metadata also carries the engine's
    part; one without is a small .npz of kind ``blepos-model``. A LOS-model
    file written before the engine existed loads with ``params`` None.
    """

    spec: str | None
    params: "EngineParams | None"
    los: LosModel | None = None
    cv: dict = field(default_factory=dict)

    def save(self, path) -> Path:
        meta, arrays = self.params.to_meta() if self.params is not None else (None, {})
        extra = {"engine": meta, "spec": self.spec, "cv": self.cv}
        arrays = {f"engine_{k}": v for k, v in arrays.items()}
        if self.los is not None:
            return self.los.save(path, extra, arrays)
        payload = {"metadata_json": np.array(json.dumps({"kind": MODEL_KIND, **extra}, default=float)), **arrays}
        path = Path(path)
        with open(path, "wb") as fh:
            np.savez_compressed(fh, **payload)
        return path

    @classmethod
    def load(cls, path) -> "Model":
        from blepos.engine.params import EngineParams

        path = Path(path)
        _check_model_file(path)
        try:
            with np.load(path, allow_pickle=False) as z:
                meta = json.loads(str(z["metadata_json"]))
                if meta.get("kind") == MODEL_KIND:
                    arrays = {k[7:]: z[k] for k in z.files if k.startswith("engine_")}
                    los = None
                else:
                    meta, arrays, los = None, None, None
        except (OSError, ValueError, KeyError) as exc:
            raise ValueError(f"{path}: not a blepos model file ({exc})") from None
        if meta is None:  # a LOS-model file: the classifier is read (and its EP rebuilt) once
            clf, meta, extra = load_classifier_with_extras(path)
            los = LosModel.from_parts(path, clf, meta, extra)
            arrays = {k[7:]: v for k, v in extra.items() if k.startswith("engine_")}
        params = EngineParams.from_meta(meta["engine"], arrays) if meta.get("engine") else None
        return cls(meta.get("spec"), params, los, dict(meta.get("cv") or {}))


def load_classifier_with_extras(path):
    """(classifier, extra metadata, extra arrays) of a dense or sparse GPC file, by its format."""
    with np.load(path, allow_pickle=False) as z:
        fmt = json.loads(str(z["metadata_json"])).get("format") if "metadata_json" in z.files else None
    if fmt == SPARSE_FORMAT:
        return SparseGPClassifier.load_with_extras(path)
    if fmt == DENSE_FORMAT:
        return GPClassifier.load_with_extras(path)
    raise ValueError(f"{path}: not a blepos GPC model (format={fmt!r})")


def train_los_model(
    X: np.ndarray,
    y: np.ndarray,
    pathloss: PathLoss,
    *,
    X_val: np.ndarray | None = None,
    y_val: np.ndarray | None = None,
    threshold: str = "youden",
    target_fpr: float = 0.1,
    max_train: int = 1000,
    rng: np.random.Generator,
    surface_kw: dict | None = None,
    surface_domain: str = "training",
    gpc_kw: dict | None = None,
    anchor_pathloss: dict[str, PathLoss] | None = None,
    progress=None,
    created_t_s: float = 0.0,
    sparse: bool = False,
    n_inducing: int = 200,
) -> LosModel:
    """Train the GPC on (rssi_dbm, distance_m) -> y in {-1, +1}, choose p_los from the ROC.

    Dense (default): at most ``max_train`` points (uniform subsample with
    ``rng``; the paper used about 1,000). ``sparse=True``: the FITC-EP
    classifier (:mod:`blepos.core.sparse_gpc`) with ``n_inducing`` inducing inputs
    on every point. The ROC and p_los come from (X_val, y_val) when given,
    else from the training points (stated in the summary).

    The decision surface: ``surface_kw`` (keyword arguments of
    :meth:`DecisionSurface.from_classifier`) when given; else
    ``surface_domain="training"`` samples it over the training readings
    (:func:`blepos.core.surface.training_domain`, clamped outside: beyond its data
    the GP extrapolates to p(LOS) near 0.5-0.8, which accepts far, weak
    readings; docs/paper_experiment.md) and ``"full"`` over blepos' default
    grid (-110..-30 dBm, 0-30 m).
    """
    if surface_domain not in ("training", "full"):
        raise ValueError(f"surface_domain must be 'training' or 'full', got {surface_domain!r}")
    X = np.asarray(X, float)
    y = np.asarray(y, float)
    n_all = len(y)
    if n_all > max_train and not sparse:
        idx = rng.choice(n_all, max_train, replace=False)
        Xt, yt = X[idx], y[idx]
    else:
        Xt, yt = X, y
    seed = int(rng.integers(2**31))
    if sparse:
        clf = SparseGPClassifier(random_state=seed, n_inducing=n_inducing, **(gpc_kw or {})).fit(
            Xt, yt, progress=progress)
    else:
        clf = GPClassifier(random_state=seed, **(gpc_kw or {})).fit(Xt, yt, progress=progress)
    if surface_kw is None:
        surface_kw = training_domain(X) if surface_domain == "training" else {}
    surface = DecisionSurface.from_classifier(clf, **surface_kw)
    on_val = X_val is not None and y_val is not None and len(y_val) > 0
    Xr, yr = (np.asarray(X_val, float), np.asarray(y_val, float)) if on_val else (Xt, yt)
    score = surface.lookup(Xr[:, 0], Xr[:, 1])
    fpr, tpr, thr = roc_curve(yr, score)
    auc = roc_auc(yr, score)
    p_los = choose_threshold(fpr, tpr, thr, method=threshold, target_fpr=target_fpr)
    p_los = float(np.clip(p_los, 0.0, 1.0)) if np.isfinite(p_los) else 1.0
    summary = {
        "n_available": int(n_all),
        "n_train": int(len(yt)),
        "classifier": "sparse-fitc-ep" if sparse else "dense-ep",
        "los_fraction_train": float(np.mean(yt > 0)),
        "auc": float(auc),
        "auc_on": "validation" if on_val else "training",
        "n_roc": int(len(yr)),
        "threshold_method": threshold,
        "hyperparameters": clf.hyperparameters,
        "ep_converged": clf.converged,
        "optimizer": clf.optimizer_result_,
    }
    return LosModel(clf, surface, pathloss, p_los, dict(anchor_pathloss or {}), summary, created_t_s)
