"""Calibration effort on a simulated office, as a user runs it (``blepos experiment effort``).

For each building condition (path-loss exponent, reference power off the site file's, anchor gains +-4 dB;
the radio of :mod:`blepos.tools.experiments.selfcal`, one shadowing field per building) the experiment
records what a user would, as recordings: a calibration walk of ``--walk-min`` minutes with its truth
every second; a static survey (:func:`blepos.tools.sim.trajectories.survey_route`: a grid of points
``--spacing-m`` apart, ``--hold-s`` at each, truth marked every second while standing, as `blepos mark
--hold-s` does, so the walks between points are interpolated straight); and test walks on other routes.
Then the user's commands: `blepos train` on each calibration (no classifier) and `blepos eval` of every
test walk, with no model (the self-calibrating default) and with each model. Reported: RMSE over the
test walks, 2-sigma coverage, the spec train chose, and what it said.
"""

from __future__ import annotations

import contextlib
import io
import json
import sys
import time
from pathlib import Path

import numpy as np

from blepos.tools.experiments.selfcal import GAIN_SPREAD_DB, Truth, building, readings
from blepos.tools.sim.propagation import shadowing_field
from blepos.tools.sim.trajectories import random_walk, survey_route

__all__ = ["CONDITIONS", "main", "run_condition", "write_recording"]

CONDITIONS = ((2.0, 0.0), (2.75, -10.0), (3.5, 10.0))
"""(exponent, reference-power offset from the site file's, dB): one per row of the selfcal experiment's
range, each far from the site file's 1.72 and Table I's reference power in a different way."""
TARGET = "phone"


def write_recording(path: Path, site, t_s: np.ndarray, rssi: np.ndarray, truth_t: np.ndarray,
                    truth_xy: np.ndarray, description: str) -> int:
    """A receiver-mode recording: one scan a second from the tag (its heard anchors' RSSI) and truth poses
    at ``truth_t`` (N,), in time order (a pose first at equal times). Returns the number of scans."""
    from blepos.wire.recording import RecordingWriter
    from blepos.wire.schemas import ScanReading, ScanReport

    ids = [a.id for a in site.anchors]
    events = sorted([(float(t), 0, i) for i, t in enumerate(truth_t)] + [(float(t), 1, i) for i, t in enumerate(t_s)])
    n = 0
    with RecordingWriter(path, site_id=site.site_id, description=description) as w:
        for t, kind, i in events:
            if kind == 0:
                w.write_truth(TARGET, t, float(truth_xy[i, 0]), float(truth_xy[i, 1]), site.receiver_height_m)
                continue
            heard = np.flatnonzero(np.isfinite(rssi[i]))
            if len(heard):
                w.write_scan(ScanReport(source_id=TARGET, kind="receiver", t_s=t, seq=n, site_id=site.site_id,
                                        readings=tuple(ScanReading(id=ids[k], rssi_dbm=float(rssi[i, k]))
                                                       for k in heard)))
                n += 1
    return n


def _quiet(fn, argv: list[str]) -> tuple[int, str]:
    """Run a command's main(argv), its standard output and error captured: (exit code, output)."""
    buf = io.StringIO()
    with contextlib.redirect_stdout(buf), contextlib.redirect_stderr(buf):
        rc = fn(argv)
    return rc, buf.getvalue()


def run_condition(gamma: float, offset_db: float, seed: int, out: Path, *, walk_min: float, spacing_m: float,
                  hold_s: float, test_walks: int, test_min: float, seeds: int, workers: int, specs: str | None = None,
                  log=print) -> dict:
    """One building condition: the recordings, the models and the evaluations (see the module docstring)."""
    from blepos.tools import eval as eval_cmd
    from blepos.tools import train as train_cmd
    from blepos.wire.site import save_site

    site = building("office")
    rng = np.random.default_rng(seed)
    K = len(site.anchors)
    truth = Truth(gamma, offset_db, rng.uniform(-GAIN_SPREAD_DB, GAIN_SPREAD_DB, K))
    shadow = shadowing_field(rng, site.bounds, K, 3.0, 3.0)
    out.mkdir(parents=True, exist_ok=True)
    site_path = out / "site.json"
    save_site(site, site_path)
    t0 = 1000.0
    t, xy = random_walk(site, rng, 60.0 * walk_min, speed_mps=0.7, rate_hz=1.0)
    calib = {"walk": out / "walk.jsonl.gz", "survey": out / "survey.jsonl.gz"}
    n_scans = {"walk": write_recording(calib["walk"], site, t0 + t, readings(site, truth, shadow, rng, xy), t0 + t,
                                       xy, "simulated calibration walk (blepos experiment effort)")}
    ts, xys, point = survey_route(site, spacing_m=spacing_m, hold_s=hold_s)
    still = point >= 0
    n_scans["survey"] = write_recording(calib["survey"], site, t0 + ts, readings(site, truth, shadow, rng, xys),
                                        t0 + ts[still], xys[still], "simulated static survey (blepos experiment effort)")
    tests = []
    for j in range(test_walks):
        tt, txy = random_walk(site, rng, 60.0 * test_min, speed_mps=0.7, rate_hz=1.0)
        p = out / f"test{j + 1}.jsonl.gz"
        write_recording(p, site, t0 + tt, readings(site, truth, shadow, rng, txy), t0 + tt, txy,
                        "simulated test walk (blepos experiment effort)")
        tests.append(p)
    rows = {}
    for label in ("none", "walk", "survey"):
        t1 = time.perf_counter()
        model_args, said = [], ""
        if label != "none":
            model = out / f"model_{label}.npz"
            rc, text = _quiet(train_cmd.main, ["--data", str(calib[label]), "--site", str(site_path), "--out",
                                               str(model), "--no-classifier", "--workers", str(workers),
                                               "--seed", str(seed), *(["--specs", specs] if specs else [])])
            if rc != 0:
                raise RuntimeError(f"blepos train on the {label} failed:\n{text}")
            model_args = ["--model", str(model)]
            said = next((ln.strip() for ln in text.splitlines() if ln.startswith("calibration ")), "")
        train_s = time.perf_counter() - t1
        per_walk = []
        for j, p in enumerate(tests):
            js = out / f"eval_{label}_{j + 1}.json"
            rc, text = _quiet(eval_cmd.main, [str(p), "--site", str(site_path), *model_args, "--seeds", str(seeds),
                                              "--json", str(js)])
            if rc != 0:
                raise RuntimeError(f"blepos eval of {p.name} ({label}) failed:\n{text}")
            res = json.loads(js.read_text())
            spec, s = next(iter(res["specs"].items()))
            per_walk.append({"spec": spec, "rmse_m": s["rmse_m_mean"], "coverage_2sigma": s["coverage_2sigma"]})
        rmse = float(np.sqrt(np.mean([w["rmse_m"] ** 2 for w in per_walk])))
        rows[label] = {"spec": per_walk[0]["spec"], "rmse_m": round(rmse, 3),
                       "coverage_2sigma": round(float(np.mean([w["coverage_2sigma"] for w in per_walk])), 3),
                       "walks": per_walk, "scans": n_scans.get(label, 0), "train_said": said,
                       "time_s": round(time.perf_counter() - t1, 1), "train_s": round(train_s, 1)}
        log(f"  {label:6s} {rows[label]['spec']:40s} RMSE {rmse:.2f} m, coverage {rows[label]['coverage_2sigma']:.2f}"
            f" ({rows[label]['time_s']:.0f} s)")
    return {"gamma": gamma, "offset_db": offset_db, "gains_db": np.round(truth.gains_db, 2).tolist(),
            "survey_points": int(point.max()) + 1, "survey_min": round(len(ts) / 60.0, 1), "rows": rows}


def _table(results: list[dict]) -> str:
    head = ("| gamma | offset (dB) | " + " | ".join(f"{k}: spec | {k}: RMSE (cov.)" for k in ("none", "walk", "survey"))
            + " |")
    lines = [head, "|---|---|" + "---|---|" * 3]
    for r in results:
        cells = []
        for k in ("none", "walk", "survey"):
            row = r["rows"][k]
            kept = " (default kept)" if "does not pay" in row["train_said"] else ""
            cells += [f"`{row['spec']}`{kept}", f"{row['rmse_m']:.2f} ({row['coverage_2sigma']:.2f})"]
        lines.append(f"| {r['gamma']:g} | {r['offset_db']:+g} | " + " | ".join(cells) + " |")
    mean = {k: float(np.mean([r["rows"][k]["rmse_m"] for r in results])) for k in ("none", "walk", "survey")}
    worse = {k: sum(r["rows"][k]["rmse_m"] > 1.02 * r["rows"]["none"]["rmse_m"] for r in results)
             for k in ("walk", "survey")}
    lines += ["", "- mean RMSE: " + ", ".join(f"{k} {v:.2f} m" for k, v in mean.items()) + ".",
              f"- a calibration more than 2 % worse than none: walk in {worse['walk']}, survey in {worse['survey']} "
              f"of {len(results)} conditions."]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    from blepos.engine.learn import default_workers
    from blepos.tools.experiments import experiment_parser

    ap = experiment_parser("effort", __doc__, "results.json, table.md, the recordings")
    ap.add_argument("--walk-min", type=float, default=10.0, help="length of the calibration walk")
    ap.add_argument("--spacing-m", type=float, default=5.0, help="survey grid spacing")
    ap.add_argument("--hold-s", type=float, default=20.0, help="time stood at each survey point")
    ap.add_argument("--test-walks", type=int, default=2, help="test walks per condition")
    ap.add_argument("--test-min", type=float, default=5.0, help="length of each test walk")
    ap.add_argument("--seeds", type=int, default=2, help="filter runs per evaluation (blepos eval --seeds)")
    ap.add_argument("--conditions", type=int, default=len(CONDITIONS), help="how many of the conditions to run")
    ap.add_argument("--workers", type=int, default=default_workers(), help="blepos train --workers")
    ap.add_argument("--specs", default=None, help="blepos train --specs (default: every candidate)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    t0 = time.perf_counter()
    results = []
    for i, (g, o) in enumerate(CONDITIONS[:args.conditions]):
        print(f"[{i + 1}/{args.conditions}] office, exponent {g:g}, reference power {o:+g} dB", file=sys.stderr,
              flush=True)
        results.append(run_condition(g, o, args.seed + i, out / f"condition{i + 1}", walk_min=args.walk_min,
                                     spacing_m=args.spacing_m, hold_s=args.hold_s, test_walks=args.test_walks,
                                     test_min=args.test_min, seeds=args.seeds, workers=args.workers, specs=args.specs,
                                     log=lambda s: print(s, file=sys.stderr, flush=True)))
    wall = time.perf_counter() - t0
    table = _table(results)
    (out / "results.json").write_text(json.dumps({"args": vars(args), "results": results,
                                                  "wall_time_s": round(wall, 1)}, indent=1))
    r0 = results[0]
    (out / "table.md").write_text(
        "# Calibration effort on a simulated office (`blepos experiment effort`)\n\n"
        f"Command: `blepos experiment effort --walk-min {args.walk_min:g} --spacing-m {args.spacing_m:g} --hold-s "
        f"{args.hold_s:g} --test-walks {args.test_walks} --test-min {args.test_min:g} --seeds {args.seeds}` (wall "
        f"time {wall:.0f} s). The office of `blepos experiment selfcal` (40 m x 20 m, 20 beacons, a phone scanning "
        "once a second); per condition a calibration walk of "
        f"{args.walk_min:g} min, a static survey of {r0['survey_points']} points ({r0['survey_min']:g} min), and "
        f"{args.test_walks} test walks of {args.test_min:g} min on other routes. none: `blepos eval` without a "
        "model; walk, survey: `blepos train --no-classifier` on that recording, then `blepos eval --model`. RMSE "
        f"over the test walks ({args.seeds} filter runs each), mean 2-sigma coverage in brackets.\n\n"
        + table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
