"""Figures shared by the experiments (matplotlib, the optional `plots` extra).

Every function takes plain arrays (or a :class:`~blepos.wire.site.Site` /
:class:`~blepos.core.surface.DecisionSurface`), draws one figure and writes it as
a PNG to ``path``; it returns the path. Nothing here knows which experiment
calls it. matplotlib is imported (with the non-interactive Agg backend) on
the first drawing call, so :func:`available` can be asked first.
"""

from __future__ import annotations

import importlib.util
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np

__all__ = [
    "available",
    "box_plot",
    "decision_surface",
    "error_cdf",
    "floor_plan",
    "roc",
    "rssi_vs_distance",
]

DPI = 100
# wall kinds of blepos sites -> (colour, line width)
_WALL_STYLE = {"exterior": ("black", 2.2), "concrete": ("dimgray", 2.2), "partition": ("silver", 1.2),
               "furniture": ("peru", 1.5)}


def available() -> bool:
    """Whether matplotlib can be imported (the `plots` extra is installed)."""
    return importlib.util.find_spec("matplotlib") is not None


def _plt():
    """matplotlib.pyplot on the Agg backend (no display needed)."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _save(fig, path) -> Path:
    plt = _plt()
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    if fig.get_layout_engine() is None:
        fig.tight_layout()
    fig.savefig(path, dpi=DPI)
    plt.close(fig)
    return path


def error_cdf(path, errors: Mapping[str, Sequence[np.ndarray] | np.ndarray], *, title: str = "",
              xmax_m: float | None = None, n_grid: int = 400) -> Path:
    """Error CDF per method.

    errors: {method: errors_m (M,)} for one empirical CDF each, or {method:
    [errors_m of run 1, run 2, ...]} for the pointwise median over runs of the
    runs' CDFs, with the 25-75 % band shaded. xmax_m: right end of the axis
    (default: the 99th percentile of all errors).
    """
    runs = {k: [np.asarray(r, float) for r in v] if isinstance(v, (list, tuple)) else [np.asarray(v, float)]
            for k, v in errors.items()}
    every = np.concatenate([r for rs in runs.values() for r in rs])
    hi = float(xmax_m) if xmax_m is not None else float(np.percentile(every, 99))
    grid = np.linspace(0.0, max(hi, 1e-6), n_grid)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, rs in runs.items():
        F = np.array([np.searchsorted(np.sort(r), grid, side="right") / r.size for r in rs])
        med = np.median(F, axis=0)
        (line,) = ax.plot(grid, med, label=name, lw=1.6)
        if len(rs) > 1:
            lo, up = np.percentile(F, [25, 75], axis=0)
            ax.fill_between(grid, lo, up, color=line.get_color(), alpha=0.15, lw=0)
    ax.set_xlim(0.0, grid[-1])
    ax.set_ylim(0.0, 1.0)
    ax.set_xlabel("position error (m)")
    ax.set_ylabel("P(error <= x)" + (" (median over runs)" if any(len(r) > 1 for r in runs.values()) else ""))
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right")
    ax.set_title(title)
    return _save(fig, path)


def box_plot(path, values: Mapping[str, np.ndarray], *, ylabel: str = "position error (m)", title: str = "",
             log_y: bool = False) -> Path:
    """One box per method, values (n,) each: median, quartiles, whiskers at the 5th and 95th percentiles."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    names = list(values)
    ax.boxplot([np.asarray(values[k], float) for k in names], whis=(5, 95), showfliers=False, widths=0.5)
    ax.set_xticks(range(1, len(names) + 1), names)
    if log_y:
        ax.set_yscale("log")
    ax.set_ylabel(ylabel)
    ax.grid(axis="y", alpha=0.3)
    ax.set_title(title)
    return _save(fig, path)


def _draw_site(ax, site, *, label_anchors: bool = True) -> None:
    for w in site.walls:
        colour, lw = _WALL_STYLE.get(str(w.kind), ("gray", 1.0))
        ax.plot([w.x1_m, w.x2_m], [w.y1_m, w.y2_m], color=colour, lw=lw, solid_capstyle="butt", zorder=1)
    A = site.anchor_positions()
    ax.scatter(A[:, 0], A[:, 1], marker="^", s=28, color="tab:red", zorder=3, label="anchors")
    if label_anchors:
        for a in site.anchors:
            ax.annotate(a.id, (a.x_m, a.y_m), textcoords="offset points", xytext=(3, 3), fontsize=6, color="tab:red")


def floor_plan(path, site, truth_xy: np.ndarray | None, estimates: Mapping[str, np.ndarray] | None = None, *,
               title: str = "", margin_m: float = 3.0, panels: bool = True) -> Path:
    """The site's walls and anchors with the true trajectory and estimated ones.

    truth_xy: (M, 2) m or None; estimates: {method: (M, 2)}. panels: one
    panel per estimate (each with the truth), else all in one axis. The view
    is the floor plus ``margin_m``: estimates that leave it are clipped.
    """
    plt = _plt()
    estimates = dict(estimates or {})
    groups = [[k] for k in estimates] if (panels and estimates) else [list(estimates)]
    n = len(groups)
    cols = 2 if n > 1 else 1
    rows = int(np.ceil(n / cols))
    b = site.bounds
    w = b.xmax_m - b.xmin_m + 2 * margin_m
    h = b.ymax_m - b.ymin_m + 2 * margin_m
    panel_w = 10.0 / cols
    fig, axes = plt.subplots(rows, cols, figsize=(10.0, rows * panel_w * h / w + 1.2), squeeze=False,
                             layout="constrained")
    colours = plt.rcParams["axes.prop_cycle"].by_key()["color"]
    handles = {}
    for ax, names in zip(axes.ravel(), groups):
        _draw_site(ax, site, label_anchors=n == 1)
        if truth_xy is not None:
            (handles["truth"],) = ax.plot(truth_xy[:, 0], truth_xy[:, 1], color="black", lw=1.4, zorder=4)
        for k in names:
            e = np.asarray(estimates[k], float)
            c = colours[list(estimates).index(k) % len(colours)]
            (handles[k],) = ax.plot(e[:, 0], e[:, 1], lw=1.0, color=c, zorder=5, alpha=0.85)
        ax.set_xlim(b.xmin_m - margin_m, b.xmax_m + margin_m)
        ax.set_ylim(b.ymin_m - margin_m, b.ymax_m + margin_m)
        ax.set_aspect("equal")
        ax.tick_params(labelsize=8)
        if len(names) == 1 and n > 1:
            ax.set_title(names[0], fontsize=10)
    for ax in axes[-1]:
        ax.set_xlabel("x (m)")
    for ax in axes[:, 0]:
        ax.set_ylabel("y (m)")
    for ax in axes.ravel()[n:]:
        ax.axis("off")
    handles["anchors"] = axes.ravel()[0].collections[0]
    fig.legend(list(handles.values()), list(handles), loc="outside lower center", ncol=len(handles), fontsize=8,
               frameon=False)
    if title:
        fig.suptitle(title, fontsize=10)
    return _save(fig, path)


def roc(path, curves: Mapping[str, tuple[np.ndarray, np.ndarray, float]], *,
        points: Mapping[str, tuple[float, float]] | None = None, title: str = "") -> Path:
    """ROC curves: {label: (fpr (n,), tpr (n,), auc)}; points: {label: (fpr, tpr)} marked (e.g. the threshold)."""
    plt = _plt()
    fig, ax = plt.subplots(figsize=(5.0, 4.6))
    for name, (fpr, tpr, a) in curves.items():
        ax.plot(fpr, tpr, lw=1.6, label=f"{name} (AUC {a:.3f})")
    for name, (x, y) in (points or {}).items():
        ax.plot([x], [y], "o", ms=6, label=name)
    ax.plot([0, 1], [0, 1], color="gray", lw=0.8, ls="--")
    ax.set_xlim(0, 1)
    ax.set_ylim(0, 1)
    ax.set_xlabel("false positive rate")
    ax.set_ylabel("true positive rate")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower right", fontsize=8)
    ax.set_title(title)
    return _save(fig, path)


def decision_surface(path, surface, X: np.ndarray | None = None, y: np.ndarray | None = None, *,
                     threshold: float | None = None, title: str = "") -> Path:
    """p(LOS | rssi, distance) of a :class:`~blepos.core.surface.DecisionSurface` with training points.

    X: (n, 2) [rssi_dbm, distance_m]; y: (n,) in {-1, +1} (+1 LOS).
    threshold: draw that probability's contour (the filters' p_los).
    """
    r, d = surface.rssi_grid.values, surface.distance_grid.values
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.6))
    cs = ax.pcolormesh(d, r, surface.P, shading="auto", cmap="RdYlBu", vmin=0.0, vmax=1.0, rasterized=True)
    fig.colorbar(cs, ax=ax, label="p(LOS | rssi, distance)")
    if threshold is not None and np.nanmin(surface.P) < threshold < np.nanmax(surface.P):
        ax.contour(d, r, surface.P, levels=[threshold], colors="black", linewidths=1.2)
    if X is not None and y is not None:
        X = np.asarray(X, float)
        los = np.asarray(y) > 0
        ax.scatter(X[los, 1], X[los, 0], s=5, marker="o", facecolors="none", edgecolors="navy", lw=0.5,
                   label="LOS (training)")
        ax.scatter(X[~los, 1], X[~los, 0], s=5, marker="x", color="darkred", lw=0.5, label="NLOS (training)")
        ax.legend(loc="upper right", fontsize=8, framealpha=0.8)
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("RSSI (dBm)")
    ax.set_title(title + (f"; black: p = {threshold:.2f}" if threshold is not None else ""), fontsize=10)
    return _save(fig, path)


def rssi_vs_distance(path, groups: Mapping[str, tuple[np.ndarray, np.ndarray]],
                     curves: Mapping[str, tuple[np.ndarray, np.ndarray]] | None = None, *, title: str = "",
                     jitter_db: float = 0.3, max_points: int | None = 1500,
                     rng: np.random.Generator | None = None) -> Path:
    """Raw readings {label: (distance_m (n,), rssi_dbm (n,))} and model curves {label: (distance_m, rssi_dbm)}.

    Display only: integer RSSI values are spread by +-jitter_db (uniform) so
    that overlapping points stay visible, and a group with more than
    ``max_points`` readings shows a random subset of that many (keeps the
    PNG small). Pass ``rng`` for another picture (default: seed 0).
    """
    rng = rng if rng is not None else np.random.default_rng(0)
    plt = _plt()
    fig, ax = plt.subplots(figsize=(6.4, 4.2))
    for name, (d, r) in groups.items():
        d, r = np.asarray(d, float), np.asarray(r, float)
        if max_points is not None and len(r) > max_points:
            keep = rng.choice(len(r), max_points, replace=False)
            d, r = d[keep], r[keep]
        ax.scatter(d, r + rng.uniform(-jitter_db, jitter_db, r.shape), s=3, alpha=0.35, label=name,
                   rasterized=True)
    styles = [("black", "-"), ("black", "--"), ("dimgray", ":"), ("dimgray", "-.")]
    for k, (name, (d, r)) in enumerate((curves or {}).items()):
        colour, ls = styles[k % len(styles)]
        ax.plot(d, r, lw=2.0, color=colour, ls=ls, label=name)
    ax.set_xlabel("distance (m)")
    ax.set_ylabel("RSSI (dBm)")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper right", fontsize=8, markerscale=3)
    ax.set_title(title)
    return _save(fig, path)
