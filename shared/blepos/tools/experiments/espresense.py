"""`blepos experiment espresense`: which ESPresense measurement blepos should use, on simulated houses.

An ESPresense message carries the RSSI, the node's ``rssi@1m`` calibration of
the device and the node's own ``distance``. Ingest can refer the RSSI to
``rssi@1m``, take the ``distance`` as the measurement, or take the RSSI as
sent (``--espresense-reference``). This experiment runs the user's flow
(`blepos import espresense`, `blepos import espresense-capture --reference
R`, `blepos eval` with defaults: no model, the site's path loss) on the
two-floor house of :mod:`blepos.tools.sim.house` for devices standing still at
six points (three a floor), over houses whose true path-loss exponent and
floor loss differ, and reports the 3-D RMSE, the share of poses on the right
floor and the baselines at the same epochs for each choice. The choice with
the lowest mean RMSE over all houses is the default.
"""

from __future__ import annotations

import argparse
from blepos.runtime.helpfmt import DefaultsHelpFormatter
import json
import tempfile
import time
from pathlib import Path

import numpy as np

__all__ = ["POINTS", "main", "run"]

POINTS = ((2.0, 2.0, 1.0), (7.0, 4.0, 1.0), (2.5, 6.5, 1.0), (2.5, 5.0, 3.8), (8.0, 1.5, 3.8), (8.0, 6.0, 3.8))
"""Where the device stands, (x, y, z) m: three points on each floor of the simulated house."""
GAMMAS = (2.0, 2.5, 3.0, 3.5)
FLOOR_DB = (8.0, 15.0)


def _one(cfg, site, point, reference, radio, seed, seeds, duration_s):
    from blepos.tools.datasets.espresense_capture import convert_capture
    from blepos.wire.keys import Keys
    from blepos.runtime.offline import ingest_offline, localize_offline
    from blepos.tools.eval import score, score_baselines
    from blepos.engine import EngineParams
    from blepos.wire.recording import read_recording
    from blepos.tools.sim.house import house_capture

    lines = house_capture(cfg, {"watch:sim": point}, duration_s, np.random.default_rng(seed), radio)
    with tempfile.TemporaryDirectory() as tmp:
        cap, rec_path = Path(tmp) / "cap.jsonl", Path(tmp) / "rec.jsonl.gz"
        cap.write_text("".join(json.dumps(x) + "\n" for x in lines))
        convert_capture(cap, site, rec_path, truth_xyz=point, reference=reference)
        rec = read_recording(rec_path)
    keys = Keys(site.site_id)
    obs, _ = ingest_offline(rec, site, keys)
    rm, hit = [], []
    for s in range(seeds):
        sc = score(localize_offline(obs, site, keys, None, s), rec, site)
        rm.append(sc["rmse_m"])
        hit.append(sc.get("floor_hit", float("nan")))
    base = score_baselines(obs, rec, site, EngineParams.from_site(site))
    return {"rmse_m": float(np.mean(rm)), "floor_hit": float(np.mean(hit)),
            **{f"{k}_rmse_m": v["rmse_m_mean"] for k, v in base.items()}}


def run(seeds: int = 2, duration_s: float = 120.0, log=print) -> dict:
    """Every house x point x reference; returns the rows and the summary per reference."""
    from blepos.tools.datasets.espresense import site_from_config
    from blepos.runtime.espresense import REFERENCES
    from blepos.tools.sim.house import HouseRadio, house_config

    cfg = house_config()
    site = site_from_config(cfg, source="simulated house")
    rows = []
    houses = [(g, f) for f in FLOOR_DB for g in GAMMAS]
    for h, (gamma, floor_db) in enumerate(houses):
        radio = HouseRadio(gamma=gamma, floor_db=floor_db)
        for k, point in enumerate(POINTS):
            for reference in REFERENCES:
                r = _one(cfg, site, point, reference, radio, 1000 * h + k, seeds, duration_s)
                rows.append({"gamma": gamma, "floor_db": floor_db, "point": list(point), "reference": reference, **r})
        last = [x for x in rows if x["gamma"] == gamma and x["floor_db"] == floor_db]
        log(f"house gamma {gamma:g}, floor loss {floor_db:g} dB: " + ", ".join(
            f"{ref} {np.mean([x['rmse_m'] for x in last if x['reference'] == ref]):.2f} m" for ref in REFERENCES))
    summary = {}
    for ref in REFERENCES:
        mine = [x for x in rows if x["reference"] == ref]
        summary[ref] = {key: float(np.mean([x[key] for x in mine])) for key in mine[0]
                        if key.endswith("rmse_m") or key == "floor_hit"}
    best = min(summary, key=lambda r: summary[r]["rmse_m"])
    return {"rows": rows, "summary": summary, "best": best, "seeds": seeds, "duration_s": duration_s,
            "gammas": list(GAMMAS), "floor_db": list(FLOOR_DB)}


def _table(res: dict, command: str, wall_s: float) -> str:
    from blepos.runtime.espresense import REFERENCES

    lines = ["# Which ESPresense measurement (`blepos experiment espresense`)", "",
             f"Command: `{command}` (wall time {wall_s:.0f} s). The simulated two-floor house of "
             "`blepos.tools.sim.house` (8 nodes, 4 a floor; nodes' rssi@1m -58 to -71 dBm with a 2 dB calibration "
             "error; absorption 3.5 in the nodes' distance), a device standing still for "
             f"{res['duration_s']:g} s at each of {len(POINTS)} points (3 a floor), houses with path-loss "
             f"exponent {', '.join(f'{g:g}' for g in res['gammas'])} and floor loss "
             f"{', '.join(f'{f:g}' for f in res['floor_db'])} dB; `blepos eval` defaults (no model, the "
             f"site's Table I path loss), {res['seeds']} filter seeds. RMSE is 3-D.", "",
             "| --reference | blepos RMSE (m) | on the right floor | multilateration (m) | nadaraya-watson (m) | "
             "nearest node (m) |", "|---|---|---|---|---|---|"]
    for ref in REFERENCES:
        s = res["summary"][ref]
        lines.append(f"| {ref} | {s['rmse_m']:.2f} | {s['floor_hit']:.0%} | {s['multilateration_rmse_m']:.2f} | "
                     f"{s['nadaraya-watson_rmse_m']:.2f} | {s['nearest-anchor_rmse_m']:.2f} |")
    lines += ["", "Per house (blepos RMSE, m, mean over the points):", "",
              "| gamma | floor loss (dB) | " + " | ".join(REFERENCES) + " |", "|---|---|" + "---|" * len(REFERENCES)]
    for f in res["floor_db"]:
        for g in res["gammas"]:
            cells = [np.mean([x["rmse_m"] for x in res["rows"]
                              if x["gamma"] == g and x["floor_db"] == f and x["reference"] == r]) for r in REFERENCES]
            lines.append(f"| {g:g} | {f:g} | " + " | ".join(f"{c:.2f}" for c in cells) + " |")
    lines += ["", f"Lowest mean RMSE: **{res['best']}**.", ""]
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, prog="blepos experiment espresense", description=__doc__.splitlines()[0])
    p.add_argument("--seeds", type=int, default=2, help="filter seeds per capture (default %(default)s)")
    p.add_argument("--duration-s", type=float, default=120.0, help="capture length, s (default %(default)s)")
    p.add_argument("--out", type=Path, default=Path("docs/results/espresense"),
                   help="report folder (default %(default)s)")
    args = p.parse_args(argv)
    t0 = time.monotonic()
    res = run(args.seeds, args.duration_s)
    args.out.mkdir(parents=True, exist_ok=True)
    cmd = "blepos experiment espresense" + (f" --seeds {args.seeds}" if args.seeds != 2 else "") + (
        f" --duration-s {args.duration_s:g}" if args.duration_s != 120.0 else "")
    (args.out / "results.json").write_text(json.dumps(res, indent=1))
    (args.out / "table.md").write_text(_table(res, cmd, time.monotonic() - t0))
    print(f"wrote {args.out}/table.md and results.json; lowest mean RMSE: {res['best']}")
    return 0
