"""`blepos train`: a calibration recording -> the filter engine's parameters and spec (chosen by
cross-validation) and the GP LOS/NLOS classifier -> one model file."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np
from tqdm import tqdm

from blepos.engine.los_training import train_from_readings
from blepos.engine.model import LosModel
from blepos.runtime.offline import readings_from_recording
from blepos.wire.recording import read_recording
from pydantic import TypeAdapter

from blepos.wire.schemas import WirePathLoss
from blepos.wire.site import Site, load_site, save_site
from blepos.runtime.helpfmt import DefaultsHelpFormatter


class _Progress:
    """The GP optimiser's evaluations: a tqdm counter on stderr when it is a terminal, else a line every
    10 evaluations."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.bar = None

    def __call__(self, info: dict) -> None:
        if self.tty:
            if self.bar is None:
                self.bar = tqdm(desc="  classifier hyperparameters", unit=" evaluations", file=self.stream,
                                leave=False, dynamic_ncols=True)
            self.bar.set_postfix_str(f"{info['stage']}, log Z = {info['log_Z']:.2f}", refresh=False)
            self.bar.update(info["n_eval"] - self.bar.n)
        elif info["n_eval"] % 10 == 1:
            self.stream.write(f"  optimising hyperparameters: {info['stage']}, evaluation {info['n_eval']}, "
                              f"log Z = {info['log_Z']:.2f}\n")
            self.stream.flush()

    def done(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None


class _CvProgress:
    """Cross-validation's progress: tqdm bars on stderr with the time left, shown only when stderr is a
    terminal (a log gets the table's lines alone); the table's lines go above the bar."""

    def __init__(self, stream=sys.stderr):
        self.stream = stream
        self.tty = stream.isatty()
        self.bar = None
        self.kind = None

    def __call__(self, stage: str, done: int, total: int) -> None:
        if not self.tty:
            return
        kind = "fold" if stage.startswith("fitting") else "epoch"
        if kind != self.kind:
            self.close()
            self.kind = kind
            self.bar = tqdm(total=total, desc=f"  {stage}", unit=kind,
                            file=self.stream, dynamic_ncols=True, leave=False, smoothing=0.1)
        self.bar.set_description_str(f"  cross-validation: {stage}" if kind == "epoch" else f"  {stage}",
                                     refresh=False)
        self.bar.total = max(total, done)
        self.bar.update(done - self.bar.n)

    def log(self, text: str) -> None:
        if self.bar is not None:
            tqdm.write(text, file=sys.stdout)
        else:
            print(text)

    def close(self) -> None:
        if self.bar is not None:
            self.bar.close()
            self.bar = None
            self.kind = None


def site_with_pathloss(site: Site, model: LosModel) -> Site:
    """The site with the model's fitted path loss: global, and per anchor where fitted (each checked against
    the site file's limits)."""
    checked = TypeAdapter(WirePathLoss).validate_python
    anchors = tuple(
        a.model_copy(update={"pathloss": checked(model.anchor_pathloss[a.id])}) if a.id in model.anchor_pathloss
        else a for a in site.anchors
    )
    return site.model_copy(update={"pathloss": checked(model.pathloss), "anchors": anchors})


def main(argv=None) -> int:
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
    from blepos.engine.learn import choose, default_workers

    p.add_argument("--workers", type=int, default=default_workers(), metavar="N",
                   help="processes for the cross-validation (the cores this process may use; the result does "
                        "not depend on it)")
    args = p.parse_args(argv)
    from blepos.engine import EngineParams, Geometry, default_spec
    from blepos.runtime.offline import calib_track
    from blepos.engine.model import Model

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
        from blepos.engine.learn import params_from_readings

        spec, cv = default_spec(Geometry.of_site(site)), {}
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
        bar = _CvProgress()
        try:
            spec, params, cv = choose(track, site, specs=args.specs.split(",") if args.specs else None,
                                      seed=args.seed, classifier=can_classify, workers=max(1, args.workers),
                                      log=bar.log, progress=bar)
        except ValueError as exc:
            bar.close()
            print(f"blepos train: {exc}", file=sys.stderr)
            return 2
        bar.close()
        c, u, b = cv["chosen"], cv["uncalibrated"], cv["best"]
        if cv.get("classifier"):
            k = cv["classifier"]
            on = k.get("folds")
            where = f" on fold{'s' if len(on) > 1 else ''} {', '.join(map(str, on))}" if on else ""
            print(f"classifier in the filter: best with it {k['best_with']} {k['rmse_with_m']:.3f} m, best without "
                  f"{k['best_without']} {k['rmse_without_m']:.3f} m{where}: it "
                  f"{'pays' if k['pays'] else 'does not pay'} on this calibration")
        folds = (f"{cv['folds']} folds by {cv['fold_of']}, {cv['n_particles']} particles, {cv['time_s']:.0f} s on "
                 f"{cv['workers']} worker{'s' if cv['workers'] > 1 else ''}")
        if not cv["calibration_pays"]:
            cal = [r for r in cv["candidates"] if r["calibrated"]]
            if cal:
                bc = min(cal, key=lambda r: r["rmse_m_mean"])
                how = "better than" if not b["calibrated"] else "within one standard error of"
                why = (f"the uncalibrated default {u['spec']} ({u['rmse_m_mean']:.3f} m held out) is {how} the best "
                       f"calibrated spec {bc['spec']} ({bc['rmse_m_mean']:.3f} +/- {bc['rmse_m_se']:.3f} m; {folds})")
            else:
                why = cv["note"]
            print(f"calibration does not pay: {why}. The model keeps the default {spec}: the site file's path "
                  "loss, nothing learned. To calibrate, record more: another session on another day, or a walk "
                  "or survey over every room (docs/calibrate.md)")
        else:
            print(f"calibration pays: {spec} with temperature {c['temperature']:g}, held-out RMSE "
                  f"{c['rmse_m_mean']:.3f} +/- {c['rmse_m_se']:.3f} m against {u['rmse_m_mean']:.3f} m for the "
                  f"uncalibrated default {u['spec']} ({folds})")
            print(f"chosen: {spec} with temperature {c['temperature']:g} (the simplest within one standard error "
                  f"of the best, {b['spec']} {b['rmse_m_mean']:.3f} m); covariance scale {cv['cov_scale']:g}; "
                  f"motion q {params.motion_q:.4f} m^2/s^3 ({params.info['motion_q_source']})")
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
