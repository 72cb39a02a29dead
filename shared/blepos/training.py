"""`blepos train`: labelled readings -> path-loss fit -> GP classifier -> model file.

Labelled readings come from a recording (docs/formats.md): ``calib`` lines
(RSSI with a true distance or position and optionally a LOS label), or scans
with ground-truth poses, whose distances follow from the site geometry and
whose labels follow from the walls (a link is NLOS when the 2-D segment
between anchor and target crosses a wall). The ROC and p_los are measured on
a held-out 30 %: whole spatial blocks when positions are known, so
neighbouring points do not leak between training and validation.
"""

from __future__ import annotations

import argparse
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from .model import LosModel, train_los_model
from .pathloss import PathLossModel, fit_per_anchor, fit_pathloss
from .recording import read_recording
from .schemas import PathLossParams
from .site import Site, load_site, save_site
from .surface import training_domain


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


def link_geometry(site: Site, anchor_ids, xy_m: np.ndarray):
    """3-D distance and 2-D wall-crossing LOS label for anchor-target links.

    anchor_ids: (n,) ids; xy_m: (n, 2) target positions -> (distance_m (n,), los (n,) bool).
    The target is at the site's receiver height.
    """
    idx = site.anchor_index()
    A = site.anchor_positions()[[idx[a] for a in anchor_ids]]
    dz = A[:, 2] - site.receiver_height_m
    d = np.sqrt(((xy_m - A[:, :2]) ** 2).sum(1) + dz**2)
    crossed = site.walls_crossed(xy_m, A[:, :2]) if site.walls else np.zeros(len(d), int)
    return d, np.asarray(crossed) == 0


def readings_from_recording(path, site: Site) -> LabelledReadings:
    """Extract labelled readings from a recording's calib lines and/or scans with truth."""
    rec = read_recording(path)
    rows = {k: [] for k in ("anchor_id", "target_id", "t_s", "rssi_dbm", "distance_m", "los", "x", "y")}
    need_geom = []  # row indices whose distance/label comes from geometry

    def add(anchor, target, t, rssi, dist, los, x, y):
        for k, v in zip(rows, (anchor, target, t, rssi, dist, los, x, y)):
            rows[k].append(v)

    anchors = set(site.anchor_ids())
    for batch in rec.calib:
        for r in batch.readings:
            if r.anchor_id not in anchors:
                continue
            x = r.x_m if r.x_m is not None else np.nan
            y = r.y_m if r.y_m is not None else np.nan
            if r.distance_m is None or r.los is None:
                need_geom.append(len(rows["t_s"]))
            add(r.anchor_id, batch.target_id, r.t_s if r.t_s is not None else batch.t_s, r.rssi_dbm,
                np.nan if r.distance_m is None else r.distance_m, r.los, x, y)
    for scan in rec.scans:
        for rd in scan.readings:
            anchor, target = (rd.id, scan.source_id) if scan.kind == "receiver" else (scan.source_id, rd.id)
            if anchor not in anchors or target not in rec.truth:
                continue
            xy = rec.truth_at(target, scan.t_s)
            if not np.all(np.isfinite(xy)):
                continue
            need_geom.append(len(rows["t_s"]))
            add(anchor, target, scan.t_s, rd.rssi_dbm, np.nan, None, float(xy[0]), float(xy[1]))
    if not rows["t_s"]:
        raise ValueError(f"{path}: no labelled readings (need calib lines, or scans with truth poses)")
    xy = np.column_stack([np.asarray(rows["x"], float), np.asarray(rows["y"], float)])
    dist = np.asarray(rows["distance_m"], float)
    los = np.array([bool(v) if v is not None else False for v in rows["los"]])
    label_known = np.array([v is not None for v in rows["los"]])
    if need_geom:
        g = np.asarray(need_geom)
        ok = np.all(np.isfinite(xy[g]), axis=1)
        if not site.walls:  # no walls: every link is LOS, a known distance needs no position
            no_pos = g[~ok & np.isfinite(dist[g])]
            los[no_pos], label_known[no_pos] = True, True
        if not np.all(ok | (np.isfinite(dist[g]) & label_known[g])):
            raise ValueError(f"{path}: readings lack a distance/label and a true position to derive them")
        gg = g[ok]
        d_geo, los_geo = link_geometry(site, np.asarray(rows["anchor_id"])[gg], xy[gg])
        dist[gg] = np.where(np.isfinite(dist[gg]), dist[gg], d_geo)
        los[gg] = np.where(label_known[gg], los[gg], los_geo)
    return LabelledReadings(
        np.asarray(rows["anchor_id"]), np.asarray(rows["target_id"]), np.asarray(rows["t_s"], float),
        np.asarray(rows["rssi_dbm"], float), dist, los, xy,
    )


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


def fit_site_pathloss(data: LabelledReadings, d0_m: float = 1.78, loss: str = "soft_l1"):
    """Global and per-anchor path loss fitted on the LOS readings (robust loss)."""
    los = data.subset(data.los) if data.los.sum() >= 10 else data
    glob = fit_pathloss(los.rssi_dbm, los.distance_m, d0_m=d0_m, loss=loss)
    per = fit_per_anchor(los.anchor_id, los.rssi_dbm, los.distance_m, d0_m=d0_m, loss=loss, fallback=glob)
    return glob, per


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
    glob, per = fit_site_pathloss(train)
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


class _Progress:
    """One status line on stderr, rewritten in place, for the optimiser's evaluations."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.last = 0.0

    def __call__(self, info: dict) -> None:
        now = time.monotonic()
        if now - self.last < 0.2 and self.tty:
            return
        self.last = now
        line = f"  optimising hyperparameters: {info['stage']}, evaluation {info['n_eval']}, log Z = {info['log_Z']:.2f}"
        if self.tty:
            self.stream.write("\r" + line.ljust(100))
        elif info["n_eval"] % 10 == 1:
            self.stream.write(line + "\n")
        self.stream.flush()

    def done(self) -> None:
        if self.tty:
            self.stream.write("\n")


def site_with_pathloss(site: Site, model: LosModel) -> Site:
    """The site with the model's fitted path loss: global, and per anchor where fitted."""
    anchors = tuple(
        a.model_copy(update={"pathloss": PathLossParams(**model.anchor_pathloss[a.id].to_dict())})
        if a.id in model.anchor_pathloss else a
        for a in site.anchors
    )
    return site.model_copy(update={"pathloss": PathLossParams(**model.pathloss.to_dict()), "anchors": anchors})


def main(argv=None) -> int:
    from .cli import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="blepos train",
        description="Learn everything the filter engine needs from a calibration recording (path loss, wall "
                    "loss, radio map, motion noise, temperature) and the GP LOS/NLOS classifier; choose the "
                    "filter spec by cross-validation on the calibration data alone and print that table; "
                    "save one model file that the localizer, the classifier, eval and the demo use.",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("--data", required=True, type=Path, metavar="REC",
                   help="recording (.jsonl[.gz]) with scans + truth poses (or calib lines: classifier only)")
    p.add_argument("--site", required=True, type=Path, metavar="FILE", help="site file (anchors, bounds, walls)")
    p.add_argument("--out", required=True, type=Path, metavar="FILE", help="model file to write (.npz)")
    p.add_argument("--specs", default=None, metavar="SPEC,...",
                   help="comma-separated candidate specs for the cross-validation (default: every dB-domain "
                        "spec the site and the data allow)")
    p.add_argument("--no-classifier", action="store_true", help="do not train the GP classifier")
    g = p.add_argument_group("classifier")
    g.add_argument("--max-train", type=int, default=1000, metavar="N",
                   help="GPC training points, a subsample (the paper's ~1,000)")
    g.add_argument("--holdout", type=float, default=0.3, metavar="FRACTION",
                   help="fraction held out for the ROC, whole spatial blocks")
    g.add_argument("--threshold", choices=["youden", "target_fpr"], default="youden", help="how p_los is chosen")
    g.add_argument("--site-out", type=Path, default=None, metavar="FILE",
                   help="also write the site with the classifier's LOS path loss (global + per anchor)")
    g.add_argument("--global-pathloss", action="store_true", help="do not fit per-anchor LOS path loss")
    g.add_argument("--sparse", action="store_true",
                   help="train the sparse FITC-EP classifier on every training reading (--max-train ignored)")
    g.add_argument("--inducing", type=int, default=200, metavar="N", help="inducing inputs of the sparse classifier")
    g.add_argument("--surface-domain", choices=["training", "full"], default="training",
                   help="sample the decision surface over the training readings only, clamped outside, or "
                        "over the full 0-30 m box, where the GP extrapolates")
    p.add_argument("--seed", type=int, default=0, metavar="N", help="random seed")
    args = p.parse_args(argv)
    from .engine import DEFAULT_SPEC, EngineParams
    from .learn import calib_track, choose
    from .model import Model

    try:
        site = load_site(args.site)
        rec = read_recording(args.data)
        data = readings_from_recording(args.data, site)
    except (OSError, ValueError) as exc:
        print(f"blepos train: {exc}", file=sys.stderr)
        return 2
    n_los = int(data.los.sum())
    can_classify = not args.no_classifier and 0 < n_los < len(data)
    track = calib_track(rec, site)
    if track is None:
        from .learn import params_from_readings

        spec, cv = DEFAULT_SPEC, {}
        known = np.isfinite(data.distance_m)
        if known.sum() >= 10:
            params = params_from_readings(data.anchor_id[known], data.rssi_dbm[known], data.distance_m[known], site,
                                          log=print)
            print(f"filter engine: no positions in the recording (no track to cross-validate); path loss fitted "
                  f"on {int(known.sum())} readings with their distances; spec {spec}")
        else:
            params = EngineParams.from_site(site)
            print(f"filter engine: the recording has no positions; using {spec} with the site's path loss")
    else:
        print(f"filter engine: {len(track)} epochs with truth in {int(track.session.max()) + 1} sessions; "
              "cross-validating the candidate specs (held-out RMSE):")
        try:
            spec, params, cv = choose(track, site, specs=args.specs.split(",") if args.specs else None,
                                      seed=args.seed, classifier=can_classify)
        except ValueError as exc:
            print(f"blepos train: {exc}", file=sys.stderr)
            return 2
        c = cv["chosen"]
        if cv.get("classifier"):
            k = cv["classifier"]
            print(f"classifier in the filter: best with it {k['best_with']} {k['rmse_with_m']:.3f} m, best without "
                  f"{k['best_without']} {k['rmse_without_m']:.3f} m: it {'pays' if k['pays'] else 'does not pay'} "
                  "on this calibration")
        print(f"chosen: {spec} with temperature {c['temperature']:g} (held-out RMSE {c['rmse_m_mean']:.3f} m over "
              f"{cv['folds']} folds by {cv['fold_of']}); covariance scale {cv['cov_scale']:g}; motion q "
              f"{params.motion_q:.4f} m^2/s^3 ({params.info['motion_q_source']})")
    los = None
    if args.no_classifier:
        print("classifier: not trained (--no-classifier)")
    elif n_los == 0 or n_los == len(data):
        print(f"classifier: not trained: all {len(data)} readings are {'LOS' if n_los else 'NLOS'} (the site has no "
              "walls and the calibration no labels); the filters without the classifier do not need it")
    else:
        prog = _Progress()
        los = train_from_readings(data, seed=args.seed, max_train=args.max_train, holdout=args.holdout,
                                  threshold=args.threshold, progress=prog, per_anchor=not args.global_pathloss,
                                  sparse=args.sparse, n_inducing=args.inducing,
                                  surface_domain=args.surface_domain,
                                  log=lambda s: (prog.done() if prog.tty else None, print(s)))
        prog.done()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    Model(spec, params, los, cv).save(args.out)
    print(f"wrote {args.out} (spec {spec}" + (f", classifier {los.version})" if los is not None else ", no classifier)"))
    if args.site_out and los is not None:
        args.site_out.parent.mkdir(parents=True, exist_ok=True)
        save_site(site_with_pathloss(site, los), args.site_out)
        print(f"wrote {args.site_out} (site with the fitted path loss)")
    return 0
