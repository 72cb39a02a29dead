"""The paper's experiment as one seeded scenario, and the files it is written to.

:func:`make_scenario` (pure) assembles the office site, the robot's 70 m
route at 0.2 m/s, the phone's scans along it (with people walking about, one
beacon drifting like a weak battery and one dead) and the three calibration
rounds. :func:`write_scenario` writes them in blepos formats
(docs/formats.md):

- ``site.json``: the office (:func:`blepos.tools.sim.office.office_site`);
- ``track.jsonl.gz``: a recording of receiver scans (source ``phone``) and
  ground-truth poses at 10 Hz, interleaved in time order;
- ``calibration.jsonl.gz``: one ``calib`` batch per round (readings with
  distance and LOS label).

Two scenarios share the office, the beacons and the route and differ in the
radio (:func:`scenario_radio`): "harsh" (the default :class:`RadioModel`:
walls cost their summed attenuation, the receiver hears down to -100 dBm)
and "realistic" (:data:`REALISTIC_RADIO`, calibrated to the NLOS statistics
measured on the real Kolakowski flat).

``blepos sim --out DIR --seed S [--scenario realistic]`` runs :func:`main`.
"""

from __future__ import annotations

import argparse
import json
import sys
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from blepos.wire.recording import RecordingWriter
from blepos.wire.schemas import ScanReport
from blepos.wire.site import Site, save_site
from blepos.tools.sim.calibration import ROUNDS, CalibRound, calibration_rounds
from blepos.tools.sim.office import office_site
from blepos.tools.sim.propagation import Failure, RadioModel, ReadingTruth, simulate_scans
from blepos.tools.sim.trajectories import path_length_m, patrol, robot_trajectory
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = ["DEFAULT_FAILURES", "REALISTIC_RADIO", "SCENARIOS", "Scenario", "main", "make_scenario", "scenario_radio",
           "write_scenario"]

TARGET_ID = "phone"
DEFAULT_FAILURES = (
    # b12 hangs over the corridor's centre (x = 20 m), heard along most of the route
    Failure("b12", "drift", start_s=60.0, drift_db_per_s=0.05),
    # b17 is the beacon of the north cabin at x 15-20 m, which the default route enters
    Failure("b17", "dead"),
)
SCENARIOS = ("harsh", "realistic")
# The realistic scenario's radio: every parameter that differs from RadioModel's defaults (the harsh scenario).
# Calibrated so that a calibration walk along the office route, measured with the flat's estimators
# (blepos.tools.sim.statistics.reading_statistics), gives what the real Kolakowski flat gave on all its calibration
# readings with geometric labels (docs/results/kolakowski; blepos.tools.sim.statistics.FLAT_TARGETS):
#   LOS share 0.41 of readings; LOS-only residual sigma 4.82 dB; NLOS extra loss exponential with a mean of
#   4.0-7.7 dB per anchor (mean 5.8; blepos.engine.fit.fit_los_nlos); all readings a = -52.0 dBm, gamma 2.03,
#   sigma 6.92 dB at d0 = 1.78 m; GPC AUC 0.896 on spatially held-out readings; no reading below -93 dBm.
# Simulated, mean (min-max) over 16 seeds: LOS share 0.435 (0.41-0.48), LOS sigma 4.7 (4.3-5.3) dB, NLOS extra loss
# 5.1 (4.3-5.8) dB per anchor on average, all readings gamma 2.03 and sigma 7.1 dB; AUC about 0.84
# (docs/paper_experiment.md, "Two scenarios").
REALISTIC_RADIO: dict[str, Any] = {
    # NLOS: each wall crossed costs an exponential extra loss (on the flat "an exponential extra loss fits well"),
    # mean 10 dB per partition (median 6.9 dB), 4x and 5x that for concrete and the exterior (the harsh 3/12/15 dB
    # ratios); the calibration furniture keeps its 6 dB as the mean. The flat's links cross 1-2 walls, the office's
    # 0-6, and the readings through the lossiest walls go unheard: with 10 dB the extra loss measured on the heard
    # readings is 5.1 dB per anchor on average (the flat: 5.8)
    "nlos_loss": "exponential",
    "nlos_mean_db_by_kind": {"partition": 10.0, "concrete": 40.0, "exterior": 50.0, "furniture": 6.0},
    "nlos_decorr_m": 3.0,  # spatially correlated like the shadowing (Gudmundson, 3 m)
    # reception falls off around -94 dBm (50 % heard there, sd 2 dB; the flat's weakest reading is -93 dBm). With
    # the NLOS loss it sets the LOS share of the readings (0.41 on the flat): far links through many walls go unheard
    "reception_mid_dbm": -94.0,
    "reception_width_db": 2.0,
    # shadowing 3.5 dB with the Rician K = 4 fading (3.3 dB) and the people: LOS residual sigma 4.7 dB (flat 4.82)
    "shadow_sigma_db": 3.5,
}
_PAPER = "Ghaffari Jadidi, Patel, Valls Miro, ICRA 2018 (set-up simulated; the paper's data are not public)"


def scenario_radio(scenario: str = "harsh", failures: tuple[Failure, ...] = ()) -> RadioModel:
    """The radio of a scenario: "harsh" (:class:`RadioModel`'s defaults) or "realistic" (:data:`REALISTIC_RADIO`)."""
    if scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
    kw = REALISTIC_RADIO if scenario == "realistic" else {}
    return RadioModel(failures=tuple(failures), **kw)


@dataclass(frozen=True)
class Scenario:
    """One simulated experiment. traj_t_s (T,), traj_xy (T, 2): the robot's truth at 10 Hz."""

    seed: int
    site: Site
    radio: RadioModel
    traj_t_s: np.ndarray
    traj_xy: np.ndarray
    scans: list[ScanReport]
    truth: ReadingTruth
    calibration: dict[str, CalibRound]
    target_id: str = TARGET_ID
    meta: dict[str, Any] = field(default_factory=dict)

    def summary(self) -> dict[str, Any]:
        """The scenario's numbers (JSON-able)."""
        duration = float(self.traj_t_s[-1] - self.traj_t_s[0])
        kinds = [w.kind for w in self.site.walls]
        return {
            "seed": self.seed,
            "site_id": self.site.site_id,
            "beacons": len(self.site.anchors),
            "walls": len(self.site.walls),
            "walls_by_kind": {k: kinds.count(k) for k in sorted(set(map(str, kinds)))},
            "track_length_m": round(path_length_m(self.traj_xy), 3),
            "duration_s": round(duration, 3),
            "scans": len(self.scans),
            "scan_rate_hz": round(len(self.scans) / duration, 3) if duration > 0 else None,
            "readings": len(self.truth),
            "readings_per_scan": round(len(self.truth) / max(len(self.scans), 1), 2),
            "los_share": round(self.truth.los_share(), 4),
            "failures": [f"{f.beacon_id}: {f.kind}" for f in self.radio.failures],
            "calibration_readings": {name: len(r) for name, r in self.calibration.items()},
        }


def make_scenario(
    seed: int,
    *,
    n_beacons: int = 20,
    length_m: float = 70.0,
    speed_mps: float = 0.2,
    radio: RadioModel | None = None,
    route_seed: int | None = None,
    target_id: str = TARGET_ID,
    laps: int = 1,
    scenario: str = "harsh",
) -> Scenario:
    """Simulate the experiment for ``seed`` (no I/O).

    radio: default :func:`scenario_radio` of ``scenario`` with
      :data:`DEFAULT_FAILURES` (those naming beacons absent from the site,
      with fewer beacons, are dropped).
    route_seed: None keeps the default route (the same for every seed, like
      the paper's one route); an int draws another.
    laps: walk the route this many times, turning back at each end (a patrol,
      :func:`blepos.tools.sim.trajectories.patrol`): 1 is the paper's single pass.
    Independent streams from ``SeedSequence(seed)``: scans, calibration.
    """
    site = office_site(n_beacons=n_beacons)
    if radio is None:
        ids = set(site.anchor_ids())
        radio = scenario_radio(scenario, tuple(f for f in DEFAULT_FAILURES if f.beacon_id in ids))
    elif scenario not in SCENARIOS:
        raise ValueError(f"scenario must be one of {SCENARIOS}, got {scenario!r}")
    route_rng = None if route_seed is None else np.random.default_rng(route_seed)
    t_s, xy = robot_trajectory(site, route_rng, speed_mps=speed_mps, length_m=length_m, rate_hz=10.0)
    if laps != 1:
        t_s, xy = patrol(t_s, xy, laps)
    scan_ss, calib_ss = np.random.SeedSequence(seed).spawn(2)
    scans, truth = simulate_scans(site, t_s, xy, radio, np.random.default_rng(scan_ss), target_id=target_id)
    calib = calibration_rounds(np.random.default_rng(calib_ss), radio)
    return Scenario(seed=seed, site=site, radio=radio, traj_t_s=t_s, traj_xy=xy, scans=scans, truth=truth,
                    calibration=calib, target_id=target_id,
                    meta={"route_seed": route_seed, "length_m": length_m, "speed_mps": speed_mps, "laps": laps,
                          **({"scenario": scenario} if scenario != "harsh" else {})})


def _header_meta(sc: Scenario) -> dict[str, Any]:
    return {
        "generator": "blepos.tools.sim",
        "seed": sc.seed,
        "paper": _PAPER,
        "target_id": sc.target_id,
        "radio": sc.radio.to_dict(),
        **sc.meta,
        "summary": sc.summary(),
    }


def write_scenario(out_dir: str | Path, seed: int, **kw: Any) -> dict[str, Path]:
    """Simulate (:func:`make_scenario` with ``kw``) and write site.json, track.jsonl.gz, calibration.jsonl.gz.

    Returns {"site", "track", "calibration"} -> path. Overwrites existing files.
    """
    sc = make_scenario(seed, **kw)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {"site": out / "site.json", "track": out / "track.jsonl.gz", "calibration": out / "calibration.jsonl.gz"}
    save_site(sc.site, paths["site"])
    meta = _header_meta(sc)
    z = sc.site.receiver_height_m
    # time order; at equal times the truth pose first
    t_truth = sc.traj_t_s
    t_scan = np.array([s.t_s for s in sc.scans])
    order = np.lexsort((np.r_[np.zeros(len(t_truth)), np.ones(len(t_scan))], np.r_[t_truth, t_scan]))
    with RecordingWriter(paths["track"], site_id=sc.site.site_id, attribution=sc.site.attribution,
                         description="simulated robot run through the office (blepos.tools.sim)", meta=meta) as w:
        n = len(t_truth)
        for i in order:
            if i < n:
                w.write_truth(sc.target_id, t_s=float(t_truth[i]), x_m=float(sc.traj_xy[i, 0]),
                              y_m=float(sc.traj_xy[i, 1]), z_m=z)
            else:
                w.write_scan(sc.scans[i - n])
    cal_meta = {
        "generator": "blepos.tools.sim",
        "seed": sc.seed,
        "paper": _PAPER,
        "setup": "Sec. IV-A: 6 co-located beacons, robot along a 10 m line at 0.2 m/s; Round I LOS and NLOS "
                 "(furniture in front of the beacons), Round II LOS on another day (new shadowing)",
        "rounds": {name: {"target_id": sc.calibration[name].target_id, "readings": len(sc.calibration[name])}
                   for name in ROUNDS},
        "radio": sc.radio.with_(n_people=0, failures=()).to_dict(),
    }
    with RecordingWriter(paths["calibration"], site_id=sc.site.site_id, attribution=sc.site.attribution,
                         description="simulated calibration rounds (blepos.tools.sim)", meta=cal_meta) as w:
        for name in ROUNDS:
            w.write_calib(sc.calibration[name].to_batch(site_id=sc.site.site_id))
    return paths


def main(argv: list[str] | None = None) -> int:
    """`blepos sim --out DIR [--seed S] [--beacons N] [--length M]`: write a simulated scenario."""
    ap = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos sim",
        description="Simulate the ICRA 2018 experiment (office, robot, BLE beacons, calibration rounds) "
                    "and write site.json, track.jsonl.gz and calibration.jsonl.gz.",
    )
    ap.add_argument("--out", required=True, help="output directory (created if missing)")
    ap.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    ap.add_argument("--beacons", type=int, default=20, help="number of beacons, 1..24 (default 20)")
    ap.add_argument("--length", type=float, default=70.0, help="route length, m (default 70)")
    ap.add_argument("--route-seed", type=int, default=None, help="draw another route (default: the fixed one)")
    ap.add_argument("--laps", type=int, default=1,
                    help="walk the route this many times, turning back at each end (default 1)")
    ap.add_argument("--scenario", choices=SCENARIOS, default="harsh",
                    help="radio: harsh (default) or realistic (calibrated to the real Kolakowski flat)")
    args = ap.parse_args(argv)
    try:
        paths = write_scenario(args.out, args.seed, n_beacons=args.beacons, length_m=args.length,
                               route_seed=args.route_seed, laps=args.laps, scenario=args.scenario)
    except ValueError as exc:
        print(f"blepos sim: {exc}", file=sys.stderr)
        return 2
    from blepos.wire.recording import read_recording

    summary = read_recording(paths["track"]).header.meta["summary"]
    for name, p in paths.items():
        print(f"{name}: {p}")
    print(json.dumps(summary, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
