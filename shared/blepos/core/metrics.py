"""Evaluation metrics: position errors (Sec. VI-A) and ROC analysis of the LOS classifier (Sec. IV-C).

Pure numpy. Position arrays are (M, D) with D = 2 (x, y) or 3, in metres.
Classifier labels are {-1, +1} (the paper's convention) or {0, 1} / bool, with
+1 / 1 / True the positive class (LOS).
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

__all__ = [
    "mahalanobis2",
    "position_errors",
    "rmse",
    "error_cdf",
    "percentiles",
    "mean_se",
    "roc_curve",
    "auc",
    "roc_auc",
    "choose_threshold",
]


def position_errors(est_xy: Any, true_xy: Any) -> np.ndarray:
    """Euclidean error per step (m): est_xy, true_xy (M, D) -> (M,)."""
    est_xy = np.asarray(est_xy, dtype=float)
    true_xy = np.asarray(true_xy, dtype=float)
    if est_xy.ndim != 2 or est_xy.shape != true_xy.shape:
        raise ValueError(f"est_xy and true_xy must both be (M, D), got {est_xy.shape} and {true_xy.shape}")
    if not (np.all(np.isfinite(est_xy)) and np.all(np.isfinite(true_xy))):
        raise ValueError("est_xy and true_xy must be finite (drop steps without an estimate first)")
    return np.sqrt(np.sum((est_xy - true_xy) ** 2, axis=1))


def rmse(est_xy: Any, true_xy: Any) -> float:
    """Root mean square position error (m) over M steps: sqrt(mean ||est - true||^2)."""
    e = position_errors(est_xy, true_xy)
    if e.size == 0:
        raise ValueError("rmse of zero steps is undefined")
    return float(np.sqrt(np.mean(e**2)))


def _errors_1d(errors: Any) -> np.ndarray:
    errors = np.asarray(errors, dtype=float).ravel()
    if errors.size == 0:
        raise ValueError("need at least one error value")
    if not np.all(np.isfinite(errors)):
        raise ValueError("errors must be finite")
    return errors


def error_cdf(errors: Any) -> tuple[np.ndarray, np.ndarray]:
    """Empirical CDF: errors (M,) -> (sorted_errors (M,), cdf (M,)) with cdf[i] = (i + 1) / M."""
    e = np.sort(_errors_1d(errors))
    return e, np.arange(1, e.size + 1) / e.size


def percentiles(errors: Any, q: Sequence[float] = (50, 90, 95)) -> dict[float, float]:
    """{q: q-th percentile of errors} (linear interpolation between order statistics)."""
    e = _errors_1d(errors)
    values = np.percentile(e, list(q))
    return {qi: float(v) for qi, v in zip(q, values)}


def mean_se(values: Any) -> tuple[float, float]:
    """(mean, standard error std(ddof=1) / sqrt(n)) of values (n,); SE is nan for n = 1."""
    v = _errors_1d(values)
    if v.size == 1:
        return float(v[0]), float("nan")
    return float(np.mean(v)), float(np.std(v, ddof=1) / np.sqrt(v.size))


def _binary_labels(y_true: Any) -> np.ndarray:
    y = np.asarray(y_true).ravel()
    if y.dtype == bool:
        return y
    values = set(np.unique(y).tolist())
    if values <= {-1, 1}:
        return y == 1
    if values <= {0, 1}:
        return y == 1
    raise ValueError(f"labels must be in {{-1, +1}} or {{0, 1}}, got values {sorted(values)[:5]}")


def roc_curve(y_true: Any, score: Any) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Exact ROC curve: predict positive when score >= threshold.

    y_true: (n,) labels ({-1, +1}, {0, 1} or bool; both classes present).
    score: (n,) finite, larger = more likely positive.
    Returns fpr, tpr, thresholds, each (T + 1,) for T distinct scores:
    thresholds decreasing, starting at +inf (nothing positive, (0, 0)) and
    ending at the lowest score ((1, 1)). Tied scores form one point, so the
    trapezoid between points counts a tied positive-negative pair as 1/2.
    """
    pos = _binary_labels(y_true)
    score = np.asarray(score, dtype=float).ravel()
    if score.shape != pos.shape:
        raise ValueError(f"y_true and score must have the same length, got {pos.shape} and {score.shape}")
    if not np.all(np.isfinite(score)):
        raise ValueError("score must be finite")
    n_pos = int(pos.sum())
    n_neg = pos.size - n_pos
    if n_pos == 0 or n_neg == 0:
        raise ValueError(f"need both classes for a ROC curve, got {n_pos} positive and {n_neg} negative")

    order = np.argsort(-score, kind="mergesort")
    s = score[order]
    p = pos[order]
    # Last index of each run of equal scores: cumulative counts there are the counts at score >= s.
    last = np.r_[np.nonzero(np.diff(s))[0], s.size - 1]
    tp = np.cumsum(p)[last]
    fp = (last + 1) - tp
    tpr = np.r_[0.0, tp / n_pos]
    fpr = np.r_[0.0, fp / n_neg]
    thresholds = np.r_[np.inf, s[last]]
    return fpr, tpr, thresholds


def auc(fpr: Any, tpr: Any) -> float:
    """Area under a curve by the trapezoid rule; fpr must be monotone (either direction)."""
    x = np.asarray(fpr, dtype=float).ravel()
    y = np.asarray(tpr, dtype=float).ravel()
    if x.shape != y.shape or x.size < 2:
        raise ValueError(f"fpr and tpr must be 1-D of equal length >= 2, got {x.shape} and {y.shape}")
    dx = np.diff(x)
    if np.all(dx >= 0):
        sign = 1.0
    elif np.all(dx <= 0):
        sign = -1.0
    else:
        raise ValueError("fpr must be monotone")
    return float(sign * np.sum(dx * (y[1:] + y[:-1]) / 2.0))


def roc_auc(y_true: Any, score: Any) -> float:
    """Area under the ROC curve = P(score_pos > score_neg) + 0.5 P(tie) (Mann-Whitney)."""
    fpr, tpr, _ = roc_curve(y_true, score)
    return auc(fpr, tpr)


def choose_threshold(
    fpr: Any,
    tpr: Any,
    thresholds: Any,
    method: str = "youden",
    target_fpr: float = 0.1,
) -> float:
    """Pick a decision threshold on a ROC curve (from :func:`roc_curve`).

    method "youden": maximise J = tpr - fpr (Youden 1950).
    method "target_fpr": the highest-tpr point with fpr <= target_fpr.
    Ties go to the highest threshold (the first such point). The result may
    be +inf (predict nothing positive) when no finite threshold does better.
    """
    fpr = np.asarray(fpr, dtype=float).ravel()
    tpr = np.asarray(tpr, dtype=float).ravel()
    thresholds = np.asarray(thresholds, dtype=float).ravel()
    if not (fpr.shape == tpr.shape == thresholds.shape) or fpr.size == 0:
        raise ValueError("fpr, tpr and thresholds must be non-empty and of equal length")
    if method == "youden":
        return float(thresholds[int(np.argmax(tpr - fpr))])
    if method == "target_fpr":
        if not 0.0 <= target_fpr <= 1.0:
            raise ValueError(f"target_fpr must be in [0, 1], got {target_fpr!r}")
        ok = np.nonzero(fpr <= target_fpr)[0]
        if ok.size == 0:
            raise ValueError(f"no ROC point has fpr <= {target_fpr} (curve should start at fpr = 0)")
        return float(thresholds[ok[int(np.argmax(tpr[ok]))]])
    raise ValueError(f"method must be 'youden' or 'target_fpr', got {method!r}")


def mahalanobis2(e: np.ndarray, C: np.ndarray) -> np.ndarray:
    """e^T C^-1 e for errors (n, 2) and covariances (n, 2, 2) (a singular C gets a 1 mm^2 floor); <= 4
    means inside the 2-sigma ellipse."""
    C = np.asarray(C, float) + 1e-6 * np.eye(2)
    det = C[:, 0, 0] * C[:, 1, 1] - C[:, 0, 1] * C[:, 1, 0]
    x, y = e[:, 0], e[:, 1]
    return (C[:, 1, 1] * x * x - 2 * C[:, 0, 1] * x * y + C[:, 0, 0] * y * y) / det
