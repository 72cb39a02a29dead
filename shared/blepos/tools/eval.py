"""The streaming pipeline run offline: the services' own handlers, in one process.

`blepos eval` and the tests use this to score a recording exactly as the live
services would process it (same ingest windows, same classifier curves, same
tracker), minus Zenoh. Time is the recording's: each scan is handed over at
its own t_s.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from pathlib import Path

import numpy as np

from blepos.runtime.offline import annotate_offline, ingest_offline, localize_offline
from blepos.wire.keys import Keys
from blepos.core.metrics import mahalanobis2, mean_se, percentiles
from blepos.wire.recording import Recording, read_recording
from blepos.wire.schemas import Observations, PoseEstimate
from blepos.wire.site import Site, load_site


def score(poses: list[PoseEstimate], rec: Recording, site: Site | None = None) -> dict:
    """Position errors of the poses against the recording's ground truth (interpolated at pose t_s), and
    whether each truth lies inside the pose's 2-sigma ellipse. On a ``site`` with floors the errors are 3-D
    (the pose's z is its floor's target height) where the truth has z, and ``floor_hit`` is the share of
    poses on the truth's floor."""
    floors = site is not None and len(site.floors) >= 2
    est, true, cov, dz, hit = [], [], [], [], []
    for p in poses:
        if p.target_id in rec.truth:
            xy = rec.truth_at(p.target_id, p.t_s)
            if np.all(np.isfinite(xy)):
                est.append((p.x_m, p.y_m))
                true.append(xy)
                cov.append(p.cov_xy_m2)
                if floors:
                    tz = float(rec.truth[p.target_id].z_at(p.t_s))
                    ok = math.isfinite(tz) and p.z_m is not None
                    dz.append(p.z_m - tz if ok else 0.0)
                    if ok:
                        hit.append(p.floor == site.floors[int(site.floor_index(tz))].id)
    if not est:
        raise ValueError("no pose has ground truth at its time")
    est, true = np.asarray(est), np.asarray(true)
    d = est - true
    err = np.sqrt((d * d).sum(1) + (np.asarray(dz) ** 2 if floors else 0.0))
    inside = mahalanobis2(d, np.asarray(cov, float)) <= 4.0
    out = {"n": int(len(err)), "rmse_m": float(np.sqrt(np.mean(err**2))), "errors": err, "inside_2sigma": inside,
           **{f"p{int(q)}_m": v for q, v in percentiles(err, (50, 90, 95)).items()}}
    if hit:
        out["floor_hit"] = float(np.mean(hit))
    return out


BASELINE_MAX_AGE_S = 2.0
"""The baselines hold each anchor's latest reading this long, as ESPresense-companion keeps each node's
latest distance: an ingest epoch of a gateway site holds only the gateways heard in its short window."""


def score_baselines(obs: list[Observations], rec: Recording, site: Site, params,
                    max_age_s: float = BASELINE_MAX_AGE_S) -> dict[str, dict]:
    """The baselines of :mod:`blepos.core.baselines` at the same epochs (ingest's obs) with each anchor's latest
    reading of the last ``max_age_s``, ranges from the engine's per-anchor path loss; scored against the
    truth at each epoch."""
    from blepos.core.baselines import BASELINES, multilaterate, nadaraya_watson, nearest_anchor
    from blepos.engine import Geometry

    g = Geometry.of_site(site)
    p = params.for_anchors(g.anchor_ids, params)
    index = site.anchor_index()
    errs: dict[str, list] = {b: [] for b in BASELINES}
    for target in sorted({o.target_id for o in obs} & set(rec.truth)):
        mine = [o for o in obs if o.target_id == target]
        R = np.full((len(mine), len(index)), np.nan)
        last = np.full(len(index), np.nan)
        last_t = np.full(len(index), -np.inf)
        for m, o in enumerate(mine):
            for a, v in zip(o.anchor_ids, o.rssi_dbm):
                if a in index:
                    last[index[a]], last_t[index[a]] = v, o.t_s
            R[m] = np.where(o.t_s - last_t <= max_age_s, last, np.nan)
        ts = np.array([o.t_s for o in mine])
        truth = rec.truth_at(target, ts)
        z = p.anchor_pl.range_m(R)
        if g.n_floors > 1:  # 3-D: the height solved for (multilateration) or averaged, against the truth's
            tz = rec.truth[target].z_at(ts)
            truth = np.column_stack([truth, np.where(np.isfinite(tz), tz, g.floor_z[0])])
            z_range = (site.floors[0].z_min_m, site.floors[-1].z_max_m)
            ests = {"multilateration": multilaterate(z, g.anchors_xyz, g.height_m, g.bounds_xy, z_range_m=z_range),
                    "nadaraya-watson": nadaraya_watson(z, g.anchors_xyz, dims=3),
                    "nearest-anchor": nearest_anchor(R, g.anchors_xyz, dims=3)}
        else:
            ests = {"multilateration": multilaterate(z, g.anchors_xyz, g.height_m, g.bounds_xy),
                    "nadaraya-watson": nadaraya_watson(z, g.anchors_xyz),
                    "nearest-anchor": nearest_anchor(R, g.anchors_xyz)}
        ok = np.all(np.isfinite(truth), axis=1)
        for b, e in ests.items():
            errs[b].append(np.linalg.norm(e[ok] - truth[ok], axis=1))
    out = {}
    for b, parts in errs.items():
        e = np.concatenate(parts) if parts else np.zeros(0)
        if e.size:
            pc = percentiles(e, (50, 90))
            out[b] = {"rmse_m_mean": float(np.sqrt(np.mean(e**2))), "rmse_m_se": 0.0, "median_m": pc[50],
                      "p90_m": pc[90], "n": int(e.size)}
    return out


def selfcal_line(learned: list) -> str:
    """One line on what self-calibration learned over the runs (SelfCalEstimate each, cold starts)."""
    off = np.array([x.offset_db for x in learned])
    gam = np.array([x.gamma for x in learned])
    gains = np.array([x.gains_db for x in learned]).mean(0)
    big = sorted(zip(learned[0].anchor_ids, gains), key=lambda t: -abs(t[1]))[:3]
    return (f"self-calibration learned (from a cold start, over {len(learned)} runs of {learned[0].epochs} epochs): "
            f"reference power {np.mean(off):+.1f} dB from the site file's (sd {learned[0].offset_sd_db:.1f} dB, "
            f"spread over runs {np.ptp(off):.1f} dB), exponent {np.mean(gam):.2f} "
            f"({learned[0].gamma - learned[0].gamma_delta:.2f} to start), largest anchor gains "
            + ", ".join(f"{a} {g:+.1f}" for a, g in big) + " dB")


def main(argv=None) -> int:
    from blepos.runtime.helpfmt import DefaultsHelpFormatter

    p = argparse.ArgumentParser(
        prog="blepos eval",
        description="Run ingest -> classifier -> localizer offline (the services' handlers, no Zenoh) on a "
                    "recording with ground truth; print RMSE, percentiles, the error CDF and the baselines "
                    "a user would otherwise run (multilateration, Nadaraya-Watson, nearest anchor).",
        formatter_class=DefaultsHelpFormatter,
    )
    p.add_argument("recording", help="recording (.jsonl[.gz]) with scans and truth poses (required)")
    p.add_argument("--site", metavar="FILE", help="site file (default: the bundled Kolakowski site)")
    p.add_argument("--model", metavar="FILE",
                   help="model file from `blepos train` (default: none, the site's path loss)")
    p.add_argument("--spec", default=None, metavar="SPEC,...",
                   help="filter spec(s), comma-separated, e.g. PFL+wall-loss+walls+tuned,PFG-C "
                        "(default: the model's choice, else the engine's default spec)")
    p.add_argument("--seeds", type=int, default=5, metavar="N", help="independent filter runs, seeds 0..N-1")
    p.add_argument("--json", type=Path, default=None, metavar="FILE",
                   help="also write the results as JSON to this file (default: none)")
    args = p.parse_args(argv)
    from blepos.tools.demo import bundled
    from blepos.engine import EngineParams, Geometry, default_spec, parse_spec
    from blepos.engine.model import Model

    try:
        rec = read_recording(args.recording)
        site = load_site(args.site) if args.site else load_site(bundled("site"))
        model = Model.load(args.model) if args.model else None
        default = parse_spec((model.spec if model is not None and model.spec else None)
                             or default_spec(Geometry.of_site(site))).name
        specs = [parse_spec(v).name for v in args.spec.split(",")] if args.spec else [default]
    except (OSError, ValueError) as exc:
        print(f"blepos eval: {exc}", file=sys.stderr)
        return 2
    los_model = model.los if model is not None else None
    params = model.params if model is not None and model.params is not None else EngineParams.from_site(site)
    keys = Keys(site.site_id)
    if len(site.floors) >= 2:
        print(f"{len(site.floors)} floors: errors are 3-D (x, y and the height of the pose's floor)")
    obs, rejected = ingest_offline(rec, site, keys)
    print(f"{len(rec.scans)} scans -> {len(obs)} obs ({rejected} readings rejected); default spec {default}"
          + ("" if model is not None else " (no model: the site's path loss)"))
    los = annotate_offline(obs, los_model, site, keys) if los_model is not None else None
    # the live localizer takes p_los from the model info the classifier publishes
    loc_kw = {"p_los": float(los_model.p_los)} if los_model is not None else {}
    result: dict = {"default": default, "specs": {}, "baselines": {}}
    marks = [0.5, 1.0, 1.5, 2.0, 3.0, 5.0]
    for spec in specs:
        use_c = parse_spec(spec).uses_classifier
        if use_c and los is None:
            print(f"blepos eval: {spec} needs a model with a classifier (--model)", file=sys.stderr)
            return 2
        rm, allerr, inside, hits, learned = [], [], [], [], []
        for seed in range(args.seeds):
            poses = localize_offline(los if use_c else obs, site, keys, spec, seed, model=model, learned=learned,
                                     **loc_kw)
            s = score(poses, rec, site)
            rm.append(s["rmse_m"])
            allerr.append(s["errors"])
            inside.append(s["inside_2sigma"])
            if "floor_hit" in s:
                hits.append(s["floor_hit"])
        m, se = mean_se(rm) if len(rm) > 1 else (rm[0], float("nan"))
        err = np.concatenate(allerr)
        pc = percentiles(err, (50, 90, 95))
        cover = float(np.mean(np.concatenate(inside)))
        print(f"{spec:30s} RMSE {m:.3f} +/- {se:.3f} m over {args.seeds} seeds; median {pc[50]:.2f} m, "
              f"p90 {pc[90]:.2f} m, p95 {pc[95]:.2f} m; truth inside the 2-sigma ellipse {cover:.0%}")
        print("        CDF: " + ", ".join(f"P(e<={t:g} m)={np.mean(err <= t):.2f}" for t in marks))
        result["specs"][spec] = {"rmse_m_mean": m, "rmse_m_se": se, "median_m": pc[50], "p90_m": pc[90],
                                       "coverage_2sigma": cover, "seeds": args.seeds}
        if hits:
            print(f"        on the truth's floor {np.mean(hits):.0%} of the poses")
            result["specs"][spec]["floor_hit"] = float(np.mean(hits))
        learned = [x for x in learned if x is not None]
        if learned:
            print("        " + selfcal_line(learned))
            result["specs"][spec]["selfcal"] = [x.model_dump() for x in learned]
    print(f"baselines at the same epochs (each anchor's latest reading of the last {BASELINE_MAX_AGE_S:g} s, "
          "ranges from the same path loss):")
    for name, b in score_baselines(obs, rec, site, params).items():
        print(f"  {name:28s} RMSE {b['rmse_m_mean']:.3f} m; median {b['median_m']:.2f} m, p90 {b['p90_m']:.2f} m")
        result["baselines"][name] = b
    if args.json:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(result, indent=2, default=float))
        print(f"wrote {args.json}")
    return 0
