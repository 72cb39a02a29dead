"""Calibration rounds of Sec. IV-A: six co-located beacons, the robot along a 10 m line.

The paper collected labelled (RSSI, distance) data to train its LOS
classifier by driving the robot with the phone along a straight 10 m line
away from a cluster of six beacons:

- Round I, LOS: nothing between the beacons and the line;
- Round I, NLOS: the same line (same day, same shadowing) blocked by
  furniture: a wall segment of kind "furniture" just in front of the
  beacons, so every link crosses it (extra attenuation) and fades like NLOS
  (Rayleigh instead of Rician);
- Round II, LOS: the line again on another day: a new shadowing draw, the
  clock one day later.

Each reading carries its ground-truth 3-D distance and a LOS label from the
geometry (no wall crossed). The beacons are the office's first six ids
(``b01``..``b06``: calibrated before installation), so ``blepos train
--data calibration.jsonl.gz --site site.json`` accepts the readings.
Co-located beacons see the same obstacles: half their shadowing variance is
shared (``colocated_shadow_frac``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from blepos.wire.schemas import CalibBatch, CalibReading
from blepos.wire.site import Anchor, Bounds, Site, Wall
from blepos.tools.sim.propagation import RadioModel, receiver_scan_times, shadowing_field, simulate_links

__all__ = ["ROUNDS", "CalibRound", "calibration_rounds", "calibration_site"]

ROUNDS = ("round1_los", "round1_nlos", "round2_los")
CALIB_SITE_ID = "sim-calibration"
FURNITURE_DB = 6.0  # a cabinet or desk between beacons and robot


@dataclass(frozen=True)
class CalibRound:
    """One calibration round; arrays (n,) per reading, in time order.

    anchor_id, t_s, rssi_dbm (integer dBm), distance_m (3-D truth),
    los (geometric label), walls_crossed, along_m (robot position along the line).
    """

    name: str
    anchor_id: np.ndarray
    t_s: np.ndarray
    rssi_dbm: np.ndarray
    distance_m: np.ndarray
    los: np.ndarray
    walls_crossed: np.ndarray
    along_m: np.ndarray

    def __len__(self) -> int:
        return int(self.rssi_dbm.shape[0])

    @property
    def target_id(self) -> str:
        """Id of the round in recordings, e.g. ``round1-los``."""
        return self.name.replace("_", "-")

    def to_batch(self, site_id: str | None = None) -> CalibBatch:
        """The round as one CalibBatch (readings with distance_m and los; t_s of the first reading)."""
        readings = tuple(
            CalibReading(anchor_id=str(a), rssi_dbm=float(r), t_s=float(t), distance_m=float(d), los=bool(l))
            for a, r, t, d, l in zip(self.anchor_id, self.rssi_dbm, self.t_s, self.distance_m, self.los)
        )
        return CalibBatch(target_id=self.target_id, t_s=float(self.t_s[0]), readings=readings, site_id=site_id)


def calibration_site(
    n_beacons: int = 6,
    *,
    beacon_ids: tuple[str, ...] | None = None,
    blocked: bool = False,
    furniture_db: float = FURNITURE_DB,
    line_length_m: float = 10.0,
    start_m: float = 0.5,
    height_m: float = 1.0,
    cluster_radius_m: float = 0.1,
) -> Site:
    """The calibration set-up as a site: beacons on a circle of ``cluster_radius_m`` around the origin at
    ``height_m``, the robot's line along +x from ``start_m`` to ``start_m + line_length_m`` at y = 0 (same height),
    and with ``blocked`` a 1.5 m furniture wall across the line at x = 0.3 m."""
    ids = beacon_ids if beacon_ids is not None else tuple(f"b{k + 1:02d}" for k in range(n_beacons))
    if len(ids) != n_beacons:
        raise ValueError(f"{len(ids)} beacon ids for {n_beacons} beacons")
    if not cluster_radius_m < 0.3 < start_m:
        raise ValueError("need cluster_radius_m < 0.3 m < start_m (the furniture sits at x = 0.3 m)")
    ang = 2.0 * np.pi * np.arange(n_beacons) / n_beacons
    anchors = tuple(
        Anchor(id=i, x_m=float(cluster_radius_m * np.cos(a)), y_m=float(cluster_radius_m * np.sin(a)), z_m=height_m,
               role="beacon")
        for i, a in zip(ids, ang)
    )
    walls = (Wall(x1_m=0.3, y1_m=-0.75, x2_m=0.3, y2_m=0.75, attenuation_db=furniture_db, kind="furniture"),) if blocked else ()
    return Site(
        site_id=CALIB_SITE_ID,
        name="Calibration line (Sec. IV-A)" + (", blocked by furniture" if blocked else ""),
        mode="receiver",
        anchors=anchors,
        bounds=Bounds(xmin_m=-1.0, xmax_m=start_m + line_length_m + 1.0, ymin_m=-2.0, ymax_m=2.0),
        walls=walls,
        receiver_height_m=height_m,
        attribution="synthetic: blepos.tools.sim (no real data)",
    )


def _one_round(name, site, radio, rng, shadow, t0_s, start_m, line_length_m, speed_mps,
               nlos_field=None) -> CalibRound:
    duration = line_length_m / speed_mps
    t = receiver_scan_times(0.0, duration, radio, rng)
    along = start_m + speed_mps * t
    xy = np.column_stack([along, np.zeros_like(along)])
    L = simulate_links(site, t0_s + t, xy, radio, rng, shadow=shadow, nlos_field=nlos_field,
                       people_xy=np.zeros((len(t), 0, 2)))
    m, k = np.nonzero(L.heard)
    return CalibRound(
        name=name, anchor_id=np.asarray(L.anchor_ids)[k], t_s=L.t_s[m], rssi_dbm=L.rssi_dbm[m, k],
        distance_m=L.distance_m[m, k], los=L.los[m, k], walls_crossed=L.walls_crossed[m, k], along_m=along[m],
    )


def calibration_rounds(
    rng: np.random.Generator,
    radio: RadioModel | None = None,
    *,
    n_beacons: int = 6,
    beacon_ids: tuple[str, ...] | None = None,
    line_length_m: float = 10.0,
    start_m: float = 0.5,
    speed_mps: float = 0.2,
    height_m: float = 1.0,
    furniture_db: float = FURNITURE_DB,
    colocated_shadow_frac: float = 0.5,
    gap_s: float = 60.0,
    day_s: float = 86400.0,
) -> dict[str, CalibRound]:
    """Round I LOS, Round I NLOS and Round II LOS: {name: CalibRound} with names :data:`ROUNDS`.

    radio: propagation and receiver (default :class:`RadioModel`); people and
      failures are switched off (a controlled run). Each round drives the
      line once at ``speed_mps`` (10 m at 0.2 m/s: 50 s, about 350 scans).
    Round I NLOS starts ``gap_s`` after Round I LOS ends and shares its
    shadowing; Round II starts ``day_s`` after Round I with a new draw.
    With ``radio.nlos_loss == "exponential"`` (the realistic scenario) the
    furniture costs a random extra loss instead of ``furniture_db``: its mean
    is ``radio.nlos_mean_db_by_kind["furniture"]`` (``furniture_db`` if not
    listed), drawn from a field shared like the shadowing
    (``colocated_shadow_frac``), after Round I LOS.
    """
    radio = (radio or RadioModel()).with_(n_people=0, failures=())
    kw = dict(n_beacons=n_beacons, beacon_ids=beacon_ids, line_length_m=line_length_m, start_m=start_m,
              height_m=height_m, furniture_db=furniture_db)
    clear = calibration_site(blocked=False, **kw)
    blocked = calibration_site(blocked=True, **kw)

    def day() -> object:
        return shadowing_field(rng, clear.bounds, n_beacons, radio.shadow_sigma_db, radio.shadow_decorr_m,
                               radio.shadow_step_m, common_frac=colocated_shadow_frac)

    duration = line_length_m / speed_mps
    day1 = day()
    out = {"round1_los": _one_round("round1_los", clear, radio, rng, day1, 0.0, start_m, line_length_m, speed_mps)}
    nlos_field = None
    if radio.nlos_loss == "exponential":
        nlos_field = shadowing_field(rng, blocked.bounds, n_beacons, 1.0, radio.nlos_decorr_m, radio.shadow_step_m,
                                     common_frac=colocated_shadow_frac)
    out["round1_nlos"] = _one_round("round1_nlos", blocked, radio, rng, day1, duration + gap_s, start_m,
                                    line_length_m, speed_mps, nlos_field=nlos_field)
    day2 = day()
    out["round2_los"] = _one_round("round2_los", clear, radio, rng, day2, day_s, start_m, line_length_m, speed_mps)
    return out
