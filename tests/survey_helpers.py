"""A synthetic static survey: a tag stood at each point of a grid, heard by fixed gateways.

``python tests/survey_helpers.py OUT_DIR`` writes OUT_DIR/site.json and OUT_DIR/survey.jsonl.gz: a
20 m x 16 m office with three interior walls (4 dB each, a doorway in each), 12 gateways on the
walls at 2.5 m, and a tag at 1.2 m standing ``--seconds`` (60) at each of 9 x 9 grid points, walking
0.6 m/s between them (one session; truth marked on arrival and before leaving, as `blepos mark`
does). Each gateway reports the tag at ``--hz`` (1.9) with 10 % of its scans lost: 81 x 60 s x 12
gateways x 1.9 Hz x 0.9 is about 100,000 scans plus the walks between the points.
RSSI: per-gateway path loss (a = -58 +- 3 dBm, gamma 2.0-2.6), the walls' loss, a smooth
per-gateway shadowing field (3 dB) and 4 dB of fast fading, rounded to whole dB. `blepos train`
benchmarks use it (BENCHMARKS.md, "blepos train").
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np

WALLS = [(8.0, 0.0, 8.0, 7.0), (8.0, 9.0, 8.0, 16.0), (8.0, 8.0, 20.0, 8.0)]  # x=8 with a doorway, y=8 east half
WALL_DB = 4.0
BOUNDS = (0.0, 20.0, 0.0, 16.0)
HEIGHT_M, GATEWAY_Z_M = 1.2, 2.5


def gateways() -> list[tuple[str, float, float]]:
    pts = [(0.3, 2), (0.3, 8), (0.3, 14), (19.7, 2), (19.7, 8), (19.7, 14),
           (5, 0.3), (12, 0.3), (17, 0.3), (5, 15.7), (12, 15.7), (10, 8.3)]
    return [(f"gw{i + 1:02d}", float(x), float(y)) for i, (x, y) in enumerate(pts)]


def site_json() -> dict:
    x0, x1, y0, y1 = BOUNDS
    return {"site_id": "survey", "mode": "gateway", "receiver_height_m": HEIGHT_M,
            "bounds": {"xmin_m": x0, "xmax_m": x1, "ymin_m": y0, "ymax_m": y1},
            "anchors": [{"id": a, "x_m": x, "y_m": y, "z_m": GATEWAY_Z_M} for a, x, y in gateways()],
            "walls": [{"x1_m": w[0], "y1_m": w[1], "x2_m": w[2], "y2_m": w[3], "attenuation_db": WALL_DB}
                      for w in WALLS]}


def _crossings(p: np.ndarray, a: np.ndarray) -> np.ndarray:
    """Walls crossed by the segments p (n, 2) -> a (2,)."""
    n = np.zeros(len(p), int)
    for x1, y1, x2, y2 in WALLS:
        d = np.array([x2 - x1, y2 - y1])
        r = a - p
        den = r[:, 0] * d[1] - r[:, 1] * d[0]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = ((x1 - p[:, 0]) * d[1] - (y1 - p[:, 1]) * d[0]) / den
            u = ((x1 - p[:, 0]) * r[:, 1] - (y1 - p[:, 1]) * r[:, 0]) / den
        n += ((t > 0) & (t < 1) & (u >= 0) & (u <= 1)).astype(int)
    return n


def write_survey(out: Path, *, seconds: float = 60.0, hz: float = 1.9, grid: int = 9, seed: int = 0) -> dict:
    from blepos.wire.recording import RecordingWriter
    from blepos.wire.schemas import ScanReading, ScanReport
    from blepos.wire.site import parse_site, save_site

    rng = np.random.default_rng(seed)
    out.mkdir(parents=True, exist_ok=True)
    save_site(parse_site(json.dumps(site_json()), "json"), out / "site.json")
    gws = gateways()
    A = np.array([[x, y] for _, x, y in gws])
    a_dbm = -58.0 + rng.uniform(-3, 3, len(gws))
    gamma = rng.uniform(2.0, 2.6, len(gws))
    # smooth shadowing: a sum of a few random cosines per gateway, 3 dB rms
    k = rng.normal(0, 2 * math.pi / 6.0, (len(gws), 8, 2))
    ph = rng.uniform(0, 2 * math.pi, (len(gws), 8))

    def shadow(p):  # (n, 2) -> (n, G)
        arg = np.einsum("nd,gjd->ngj", p, k) + ph[None]
        return 3.0 * math.sqrt(2.0 / 8) * np.cos(arg).sum(-1)

    xs = np.linspace(1.5, 18.5, grid)
    ys = np.linspace(1.5, 14.5, grid)
    points = [(x, y) for j, y in enumerate(ys) for x in (xs if j % 2 == 0 else xs[::-1])]  # boustrophedon
    # the tag's path: stand, walk, stand, ...; truth at every arrival and departure
    marks = []
    t = 1000.0
    for i, p in enumerate(points):
        if i:
            t += math.dist(points[i - 1], p) / 0.6
        marks.append((t, p))
        t += seconds
        marks.append((t, p))
    mt = np.array([m[0] for m in marks])
    mxy = np.array([m[1] for m in marks])
    rows = []  # (t, gateway, rssi) of every scan, written in time order
    for g in range(len(gws)):
        ts = np.arange(mt[0], mt[-1], 1.0 / hz) + rng.uniform(0, 1.0 / hz)
        ts = ts[(ts < mt[-1]) & (rng.random(len(ts)) > 0.1)]
        p = np.column_stack([np.interp(ts, mt, mxy[:, 0]), np.interp(ts, mt, mxy[:, 1])])
        d = np.sqrt(((p - A[g]) ** 2).sum(-1) + (GATEWAY_Z_M - HEIGHT_M) ** 2)
        r = (a_dbm[g] - 10 * gamma[g] * np.log10(d) - WALL_DB * _crossings(p, A[g]) + shadow(p)[:, g]
             + 4.0 * rng.standard_normal(len(ts)))
        heard = r > -98.0
        rows += [(float(ti), g, float(ri)) for ti, ri in zip(ts[heard], np.round(r[heard]))]
    rows.sort()
    lines = sorted([(float(tm), -1, (float(x), float(y))) for tm, (x, y) in marks] + rows, key=lambda r: r[0])
    with RecordingWriter(out / "survey.jsonl.gz", site_id="survey",
                         description="synthetic static survey (tests/survey_helpers.py)") as w:
        for ti, g, v in lines:
            if g < 0:
                w.write_truth("tag", ti, v[0], v[1])
            else:
                w.write_scan(ScanReport(source_id=gws[g][0], kind="gateway", t_s=ti, seq=0,
                                        readings=(ScanReading(id="tag", rssi_dbm=v),), site_id="survey"))
    n_scans = len(rows)
    return {"site": out / "site.json", "survey": out / "survey.jsonl.gz", "scans": n_scans, "points": len(points)}


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("out", type=Path)
    ap.add_argument("--seconds", type=float, default=60.0)
    ap.add_argument("--hz", type=float, default=1.9)
    ap.add_argument("--grid", type=int, default=9)
    ap.add_argument("--seed", type=int, default=0)
    a = ap.parse_args()
    info = write_survey(a.out, seconds=a.seconds, hz=a.hz, grid=a.grid, seed=a.seed)
    print(f"wrote {info['survey']} ({info['scans']} scans at {info['points']} points) and {info['site']}")
