"""Self-calibration against the truth it never sees (``blepos experiment selfcal``).

Simulated buildings whose radio differs from what their site file says: path-loss exponents 2-3.5, a
reference power 10 dB under or over the site file's, anchor gains +-4 dB. A person walks for
``--minutes`` with a tag heard by the anchors once a second (gateway windows). Each filter runs as the
localizer runs it (the Tracker, the site file's parameters, no calibration), and the same dB filter given
the true parameters is the reference. Reported per building and condition: RMSE over the track after the
first five minutes, the 2-sigma coverage, error against time, and what self-calibration learned.

The radio of a reading of anchor k at the tag (x, z): a + delta + g_k - 10 gamma log10(d / d0) minus the
walls crossed on the tag's floor and the floors between, plus spatially correlated shadowing (3 dB, 3 m),
a window's fading (2.5 dB) and a common offset of the epoch (1.5 dB); heard above -95 dBm with
probability 0.9.
"""

from __future__ import annotations

import dataclasses
import json
import sys
import time
from pathlib import Path

import numpy as np

from blepos.core.baselines import multilaterate
from blepos.core.geometry import attenuation_db
from blepos.core.pathloss import PathLoss
from blepos.engine import Engine, EngineParams, Geometry
from blepos.engine.spec import default_spec
from blepos.engine.tracker import Tracker, run_track
from blepos.tools.sim.propagation import shadowing_field
from blepos.tools.sim.trajectories import random_walk

__all__ = ["CONDITIONS", "Truth", "building", "main", "readings", "simulate"]

GAMMAS = (2.0, 2.75, 3.5)
OFFSETS_DB = (-10.0, 0.0, 10.0)
CONDITIONS = tuple((g, o) for g in GAMMAS for o in OFFSETS_DB)
GAIN_SPREAD_DB = 4.0
FLOOR_LOSS_DB = 10.0
SENSITIVITY_DBM = -95.0


def specs_for(site) -> dict[str, str]:
    """The filters compared on a building: its default spec (``selfcal``), the same with the per-epoch
    offset (``relative``) or with none (``absolute``, and ``oracle``, which gets the true parameters)."""
    selfcal = default_spec(Geometry.of_site(site))
    return {"oracle": selfcal.replace("+selfcal", ""), "selfcal": selfcal,
            "relative": selfcal.replace("+selfcal", "+relative"), "absolute": selfcal.replace("+selfcal", "")}
WARMUP_S = 300.0


@dataclasses.dataclass(frozen=True)
class Truth:
    """The building's true radio: exponent, reference-power offset from the site file's, gains (K,)."""

    gamma: float
    offset_db: float
    gains_db: np.ndarray

    def pathloss(self, site) -> PathLoss:
        pl = site.pathloss
        K = len(site.anchors)
        return PathLoss(pl.a_dbm + self.offset_db + self.gains_db, np.full(K, self.gamma), np.full(K, 4.0), pl.d0_m)


def building(name: str):
    """The simulated building ``name``: "house" (two floors, 8 gateways) or "office" (20 anchors, one floor)."""
    if name == "house":
        from blepos.tools.datasets.espresense import site_from_config
        from blepos.tools.sim.house import house_config

        site = site_from_config(house_config())
        return site.model_copy(update={"floor_attenuation_db": FLOOR_LOSS_DB})
    if name == "office":
        from blepos.tools.sim.office import office_site

        return office_site()
    raise ValueError(f"unknown building {name!r}: house or office")


def simulate(site, truth: Truth, rng: np.random.Generator, duration_s: float):
    """A walk and its readings: t_s (M,), xy (M, 2), z (M,) the tag's height, rssi_dbm (M, K) (NaN unheard)."""
    t, xy = random_walk(site, rng, duration_s, speed_mps=0.7, rate_hz=1.0)
    floors = site.floors
    level = int(rng.integers(len(floors))) if floors else 0
    z = np.full(len(t), (floors[level].z_min_m if floors else 0.0) + site.receiver_height_m)
    shadow = shadowing_field(rng, site.bounds, len(site.anchors), 3.0, 3.0)
    return t, xy, z, readings(site, truth, shadow, rng, xy, level)


def readings(site, truth: Truth, shadow, rng: np.random.Generator, xy: np.ndarray, level: int = 0) -> np.ndarray:
    """RSSI (M, K) of a tag at xy (M, 2) on floor ``level`` (NaN unheard), one epoch per row: the module
    docstring's radio, with the building's shadowing field ``shadow``
    (:func:`blepos.tools.sim.propagation.shadowing_field`, the same for every walk through one building)."""
    g = Geometry.of_site(site)
    A = np.asarray(g.anchors_xyz, float)
    floors = site.floors
    z = (floors[level].z_min_m if floors else 0.0) + site.receiver_height_m
    d = np.sqrt(((xy[:, None, :] - A[None, :, :2]) ** 2).sum(-1) + (z - A[None, :, 2]) ** 2)
    pl = truth.pathloss(site)
    r = pl.a_dbm[None] - 10.0 * pl.gamma[None] * np.log10(np.maximum(d, 0.1) / pl.d0_m)
    walls = [w for w in site.walls if not floors or getattr(w, "floor", None) in (None, floors[level].id)]
    if walls:
        W = np.array([[w.x1_m, w.y1_m, w.x2_m, w.y2_m] for w in walls])
        att = np.array([w.attenuation_db for w in walls])
        for k in range(len(A)):
            r[:, k] -= attenuation_db(xy, np.broadcast_to(A[k, :2], xy.shape), W, att)
    if floors:
        fa = g.floor_of(A[:, 2])
        r -= site.floor_attenuation_db * np.abs(fa[None] - level)
    r += shadow.at(xy) + 2.5 * rng.standard_normal(r.shape) + 1.5 * rng.standard_normal((len(xy), 1))
    heard = (r > SENSITIVITY_DBM) & (rng.random(r.shape) < 0.9)
    return np.where(heard, np.round(r), np.nan)


def _track(spec: str, params: EngineParams, site, t, rssi, seed: int, runs: int, silences: bool | None = None):
    eng = Engine(spec, params, Geometry.of_site(site))
    tr = Tracker.from_engine(eng, np.random.default_rng(seed), silences)
    est, cov = run_track(tr, t, rssi, runs)
    return est, cov, eng


def _score(est, cov, xy, t, after_s: float) -> dict:
    e = est - xy[None]
    err = np.sqrt((e**2).sum(-1))  # (R, M)
    late = t >= t[0] + after_s
    ok = np.isfinite(err) & late[None]
    inv = np.linalg.inv(cov[ok] + 1e-9 * np.eye(2))
    d2 = np.einsum("ni,nij,nj->n", e[ok], inv, e[ok])
    bins = np.arange(t[0], t[-1] + 30.0, 30.0)
    which = np.digitize(t, bins) - 1
    curve = [float(np.sqrt(np.nanmean(err[:, which == b] ** 2))) if np.any(which == b) else None
             for b in range(len(bins) - 1)]
    return {"rmse_m": round(float(np.sqrt(np.mean(err[ok] ** 2))), 3), "coverage_2sigma": round(float(np.mean(d2 <= 4)), 3),
            "rmse_by_30s": [None if c is None else round(c, 3) for c in curve]}


def run_condition(name: str, gamma: float, offset_db: float, seed: int, minutes: float, runs: int,
                  warmup_s: float = WARMUP_S) -> dict:
    """One building and condition: every filter's score, the multilateration baseline and what
    self-calibration learned."""
    site = building(name)
    rng = np.random.default_rng(seed)
    K = len(site.anchors)
    truth = Truth(gamma, offset_db, rng.uniform(-GAIN_SPREAD_DB, GAIN_SPREAD_DB, K))
    t, xy, _, rssi = simulate(site, truth, rng, 60.0 * minutes)
    site_params = EngineParams.from_site(site)
    oracle_pl = truth.pathloss(site)
    oracle = dataclasses.replace(site_params, global_pl=PathLoss(
        np.full(K, np.median(oracle_pl.a_dbm)), oracle_pl.gamma, oracle_pl.sigma_db, oracle_pl.d0_m),
        anchor_pl=oracle_pl)
    out = {"building": name, "gamma": gamma, "offset_db": offset_db, "gains_db": np.round(truth.gains_db, 2).tolist(),
           "site_gamma": float(np.median(site_params.global_pl.gamma)),
           "epochs": len(t), "readings_per_epoch": round(float(np.isfinite(rssi).sum(1).mean()), 2), "filters": {}}
    out["specs"] = specs_for(site)
    for label, spec in out["specs"].items():
        t0 = time.perf_counter()
        # the oracle is the default's filter on the true line: it scores the silences as the default does
        est, cov, eng = _track(spec, oracle if label == "oracle" else site_params, site, t, rssi, seed + 1, runs,
                               True if label == "oracle" else None)
        s = _score(est, cov, xy, t, warmup_s)
        s["time_s"] = round(time.perf_counter() - t0, 2)
        if eng.selfcal is not None:
            s["learned"] = [eng.selfcal.summary(f"run{r}") for r in range(runs)]
        out["filters"][label] = s
    g = Geometry.of_site(site)
    z = site.pathloss.range_m(rssi)
    ml = multilaterate(z, g.anchors_xyz, g.height_m, g.bounds_xy)
    out["filters"]["multilateration"] = _score(ml[None], np.broadcast_to(np.eye(2), (1,) + ml.shape + (2,)), xy, t,
                                               warmup_s)
    return out


def _table(results: list[dict]) -> str:
    labels = ["oracle", "selfcal", "relative", "absolute", "multilateration"]
    ratio = [r["filters"]["selfcal"]["rmse_m"] / r["filters"]["relative"]["rmse_m"] for r in results]
    mean = {k: float(np.mean([r["filters"][k]["rmse_m"] for r in results])) for k in labels}
    cover = [r["filters"]["selfcal"]["coverage_2sigma"] for r in results]
    head = [f"- selfcal better than relative in {sum(x < 1 for x in ratio)} of {len(ratio)} conditions; median "
            f"selfcal / relative {np.median(ratio):.2f} (range {min(ratio):.2f}-{max(ratio):.2f}).",
            "- mean RMSE over the conditions: " + ", ".join(f"{k} {v:.2f} m" for k, v in mean.items()) + ".",
            f"- selfcal's 2-sigma coverage: median {np.median(cover):.2f}, {sum(0.8 <= c <= 0.95 for c in cover)} of "
            f"{len(cover)} conditions inside 0.80-0.95.", ""]
    lines = head + ["| building | gamma | offset (dB) | " + " | ".join(labels)
                    + " | selfcal / oracle | learned offset, gamma |", "|---|---|---|" + "---|" * len(labels) + "---|---|"]
    for r in results:
        f = r["filters"]
        cells = [f"{f[k]['rmse_m']:.2f} ({f[k]['coverage_2sigma']:.2f})" for k in labels]
        learned = f["selfcal"].get("learned", [{}])[0] or {}
        lo = f"{learned.get('offset_db', float('nan')):+.1f} dB, {r['site_gamma'] + learned.get('gamma_delta', float('nan')):.2f}"
        lines.append(f"| {r['building']} | {r['gamma']:g} | {r['offset_db']:+g} | " + " | ".join(cells)
                     + f" | {f['selfcal']['rmse_m'] / f['oracle']['rmse_m']:.2f} | {lo} |")
    return "\n".join(lines)


def _plot(results: list[dict], path: Path, warmup_min: float) -> bool:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return False
    fig, axes = plt.subplots(1, 2, figsize=(11, 4), sharey=True)
    for ax, name in zip(axes, ("house", "office")):
        rows = [r for r in results if r["building"] == name]
        for label, color in (("oracle", "k"), ("selfcal", "tab:green"), ("relative", "tab:orange"),
                             ("absolute", "tab:red")):
            curves = np.array([[np.nan if v is None else v for v in r["filters"][label]["rmse_by_30s"]] for r in rows])
            if curves.size:
                ax.plot(np.arange(curves.shape[1]) * 0.5 + 0.25, np.nanmedian(curves, 0), color=color, label=label)
        ax.axvline(warmup_min, color="0.7", ls="--")
        ax.set_title(f"{name}: median over {len(rows)} conditions")
        ax.set_xlabel("time since start (min)")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("RMSE per 30 s (m, log scale)")
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return True


def main(argv: list[str] | None = None) -> int:
    from blepos.tools.experiments import experiment_parser

    ap = experiment_parser("selfcal", __doc__, "results.json, table.md, error_vs_time.png")
    ap.add_argument("--minutes", type=float, default=10.0, help="length of each walk")
    ap.add_argument("--runs", type=int, default=2, help="filter runs per walk")
    ap.add_argument("--buildings", default="house,office", help="comma-separated: house, office")
    ap.add_argument("--warmup-min", type=float, default=WARMUP_S / 60, help="minutes of each walk not scored")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    results = []
    t0 = time.perf_counter()
    todo = [(b, g, o) for b in args.buildings.split(",") for g, o in CONDITIONS]
    for i, (b, g, o) in enumerate(todo):
        r = run_condition(b, g, o, args.seed + i, args.minutes, args.runs, 60.0 * args.warmup_min)
        results.append(r)
        f = r["filters"]
        print(f"[{i + 1}/{len(todo)}] {b} gamma {g:g} offset {o:+g} dB: oracle {f['oracle']['rmse_m']:.2f} m, "
              f"selfcal {f['selfcal']['rmse_m']:.2f}, relative {f['relative']['rmse_m']:.2f}, absolute "
              f"{f['absolute']['rmse_m']:.2f}, multilateration {f['multilateration']['rmse_m']:.2f}",
              file=sys.stderr, flush=True)
    table = _table(results)
    (out / "results.json").write_text(json.dumps({"minutes": args.minutes,
                                                  "runs": args.runs, "warmup_s": 60.0 * args.warmup_min, "results": results,
                                                  "wall_time_s": round(time.perf_counter() - t0, 1)}, indent=1))
    plotted = _plot(results, out / "error_vs_time.png", args.warmup_min)
    (out / "table.md").write_text(
        "# Self-calibration on simulated buildings (`blepos experiment selfcal`)\n\n"
        f"Command: `blepos experiment selfcal --minutes {args.minutes:g} --runs {args.runs}` (wall time "
        f"{time.perf_counter() - t0:.0f} s). RMSE (m) after the first {args.warmup_min:g} minutes of each "
        f"{args.minutes:g}-minute walk, over {args.runs} filter runs, 2-sigma coverage in brackets. oracle: the same "
        "dB filter given the true path loss, offset and gains (not the walls' loss), scoring silent anchors as the default does; selfcal: the building's "
        "default spec (" + ", ".join(f"{b}: `{specs_for(building(b))['selfcal']}`" for b in args.buildings.split(","))
        + "); relative: the same with `+relative` instead; absolute: without either, on the site file's path loss; "
        "all from a cold start, no calibration.\n\n" + table + "\n"
        + ("\n![error against time](error_vs_time.png)\n" if plotted else ""))
    print(table)
    return 0


if __name__ == "__main__":
    sys.exit(main())
