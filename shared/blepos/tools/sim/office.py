"""The simulated site: a 40 m x 20 m office partitioned into cabins (the paper's set-up).

Ghaffari Jadidi, Patel and Valls Miro (ICRA 2018) ran their robot through an
office partitioned into cabins with BLE beacons on the walls. Their floor plan
is not public; :func:`office_site` builds one faithful to the description:

- floor x in [0, 40] m, y in [0, 20] m, closed by concrete exterior walls;
- an east-west corridor, y in [8.5, 11.5] m, along the whole floor;
- a row of eight 5 m x 8.5 m cabins on each side of the corridor; partitions
  between cabins and along the corridor (``partition``, 3 dB each, the
  drywall/glass of cabins), each cabin opening onto the corridor through a
  1 m door (a gap in the corridor wall, centred on the cabin);
- a concrete service core (stairs, lifts) in the fifth north cabin,
  x in [20, 25] m, without a door, and a concrete structural wall at x = 20 m
  across the south row (``concrete``, 12 dB), so some links lose 10-15 dB at once;
- beacon mounts: one on the back wall of each of the 15 cabins (z = 2.4 m) and
  nine on the corridor ceiling every 4 m (z = 2.6 m), 24 in all. ``n_beacons``
  of them are used in a fixed priority order (:func:`beacon_mounts`) so that
  any count spreads over the floor; the default 20 is one beacon per cabin
  plus one on the corridor ceiling every 8 m (x = 4, 12, 20, 28, 36 m).

Twenty beacons on 800 m^2 (one per 40 m^2) is within the paper's "about 15-25"
and a typical iBeacon density for room-level coverage: from most points a
receiver hears several beacons, one or two of them in LOS.
"""

from __future__ import annotations

import numpy as np

from blepos.core.pathloss import PathLoss
from blepos.wire.site import Anchor, Bounds, Site, Wall

__all__ = [
    "CONCRETE_DB",
    "EXTERIOR_DB",
    "OFFICE_SITE_ID",
    "PARTITION_DB",
    "beacon_mounts",
    "office_doors",
    "office_site",
]

OFFICE_SITE_ID = "sim-office"
LENGTH_M = 40.0  # x extent
WIDTH_M = 20.0  # y extent
CORRIDOR_Y_M = (8.5, 11.5)
CABIN_W_M = 5.0
N_CABINS_PER_ROW = 8
CORE_CABIN = 4  # north cabin x in [20, 25]: the concrete core
DOOR_W_M = 1.0
PARTITION_DB = 3.0  # cabin partitions: a few dB (drywall, glass)
CONCRETE_DB = 12.0  # structural concrete: 10-15 dB
EXTERIOR_DB = 15.0
CABIN_BEACON_Z_M = 2.4
CORRIDOR_BEACON_Z_M = 2.6
RECEIVER_HEIGHT_M = 1.0  # the phone on the robot


def office_doors() -> list[tuple[float, float, float]]:
    """Door openings ``(x_from_m, x_to_m, y_m)``: gaps in the corridor walls, one per cabin but the core."""
    doors = []
    for i in range(N_CABINS_PER_ROW):
        x0 = CABIN_W_M * i + (CABIN_W_M - DOOR_W_M) / 2.0
        doors.append((x0, x0 + DOOR_W_M, CORRIDOR_Y_M[0]))
        if i != CORE_CABIN:
            doors.append((x0, x0 + DOOR_W_M, CORRIDOR_Y_M[1]))
    return doors


def _walls(partition_db: np.ndarray | float, concrete_db: np.ndarray | float) -> list[Wall]:
    """Wall list; partition_db/concrete_db: one value per wall of that kind, or a scalar."""
    segs: list[tuple[float, float, float, float, str]] = []
    L, W = LENGTH_M, WIDTH_M
    ys, yn = CORRIDOR_Y_M
    # exterior
    segs += [(0, 0, L, 0, "exterior"), (L, 0, L, W, "exterior"), (L, W, 0, W, "exterior"), (0, W, 0, 0, "exterior")]
    # side walls between cabins
    for i in range(1, N_CABINS_PER_ROW):
        x = CABIN_W_M * i
        south_kind = "concrete" if i == CORE_CABIN else "partition"
        north_kind = "concrete" if i in (CORE_CABIN, CORE_CABIN + 1) else "partition"
        segs.append((x, 0.0, x, ys, south_kind))
        segs.append((x, yn, x, W, north_kind))
    # corridor walls with door gaps (the core's front is concrete, no door)
    for y in (ys, yn):
        gaps = sorted((d[0], d[1]) for d in office_doors() if d[2] == y)
        core = (CABIN_W_M * CORE_CABIN, CABIN_W_M * (CORE_CABIN + 1)) if y == yn else None
        cuts = sorted(gaps + ([core] if core else []))
        x = 0.0
        for a, b in cuts:
            if a > x:
                segs.append((x, y, a, y, "partition"))
            if core is not None and (a, b) == core:
                segs.append((a, y, b, y, "concrete"))
            x = b
        if x < L:
            segs.append((x, y, L, y, "partition"))
    part = iter(np.broadcast_to(partition_db, (sum(s[4] == "partition" for s in segs),)).tolist())
    conc = iter(np.broadcast_to(concrete_db, (sum(s[4] == "concrete" for s in segs),)).tolist())
    walls = []
    for x1, y1, x2, y2, kind in segs:
        att = EXTERIOR_DB if kind == "exterior" else next(part) if kind == "partition" else next(conc)
        walls.append(Wall(x1_m=x1, y1_m=y1, x2_m=x2, y2_m=y2, attenuation_db=float(att), kind=kind))
    return walls


def _candidate_mounts() -> tuple[np.ndarray, list[str]]:
    """All 24 mounts (x, y, z), m, and where each is ('cabin' or 'corridor')."""
    pts, where = [], []
    for i in range(N_CABINS_PER_ROW):
        cx = CABIN_W_M * i + CABIN_W_M / 2.0
        pts.append((cx, 0.25, CABIN_BEACON_Z_M))
        where.append("cabin")
        if i != CORE_CABIN:
            pts.append((cx, WIDTH_M - 0.25, CABIN_BEACON_Z_M))
            where.append("cabin")
    for x in np.arange(4.0, LENGTH_M, 4.0):
        pts.append((float(x), sum(CORRIDOR_Y_M) / 2.0, CORRIDOR_BEACON_Z_M))
        where.append("corridor")
    return np.array(pts, dtype=float), where


def beacon_mounts(n_beacons: int = 20) -> tuple[np.ndarray, list[str]]:
    """The first ``n_beacons`` of the 24 mounts in priority order: ((n, 3) m, kinds).

    Priority: the five corridor mounts every 8 m (x = 4, 12, 20, 28, 36 m; the
    robot's main path then always has LOS beacons), then the 15 cabin mounts in
    farthest-point order (start at the cabin nearest the floor's centre, then
    repeatedly the cabin farthest from those taken, ties to the lower index),
    then the four remaining corridor mounts. So the default 20 is every cabin
    plus one corridor beacon every 8 m, and any count spreads over the floor.
    Returned sorted by (y, x) so ids run row by row.
    """
    P, where = _candidate_mounts()
    if not 1 <= n_beacons <= len(P):
        raise ValueError(f"n_beacons must be in 1..{len(P)}, got {n_beacons}")
    corridor = [k for k, w in enumerate(where) if w == "corridor"]
    first = [k for k in corridor if P[k, 0] % 8.0 == 4.0]
    rest = [k for k in corridor if k not in first]
    cabins = [k for k, w in enumerate(where) if w == "cabin"]
    centre = np.array([LENGTH_M / 2.0, WIDTH_M / 2.0])
    C = P[cabins, :2]
    fps = [int(np.argmin(np.linalg.norm(C - centre, axis=1)))]
    dmin = np.linalg.norm(C - C[fps[0]], axis=1)
    while len(fps) < len(cabins):
        dmin[fps] = -np.inf
        j = int(np.argmax(dmin))
        fps.append(j)
        dmin = np.minimum(dmin, np.linalg.norm(C - C[j], axis=1))
    order = first + [cabins[j] for j in fps] + rest
    chosen = sorted(order[:n_beacons], key=lambda k: (P[k, 1], P[k, 0]))
    return P[chosen], [where[k] for k in chosen]


def office_site(
    rng: np.random.Generator | None = None,
    n_beacons: int = 20,
    *,
    partition_db: float = PARTITION_DB,
    concrete_db: float = CONCRETE_DB,
    receiver_height_m: float = RECEIVER_HEIGHT_M,
    site_id: str = OFFICE_SITE_ID,
) -> Site:
    """The simulated office as a receiver-mode :class:`~blepos.wire.site.Site` (beacons ``b01``..).

    rng: None gives the nominal layout (deterministic). A generator varies it:
      each beacon slides along its mounting wall by U(-0.5, 0.5) m and each
      wall's attenuation is drawn, partitions U(2, 5) dB and concrete
      U(10, 15) dB (the issue's ranges); exterior walls stay at 15 dB.
    n_beacons: 1..24 mounts, see :func:`beacon_mounts`.
    partition_db, concrete_db: nominal attenuations (used when rng is None).
    """
    P, kinds = beacon_mounts(n_beacons)
    nominal = _walls(0.0, 0.0)
    n_part = sum(1 for w in nominal if w.kind == "partition")
    n_conc = sum(1 for w in nominal if w.kind == "concrete")
    if rng is None:
        part, conc = partition_db, concrete_db
    else:
        P = P.copy()
        P[:, 0] += rng.uniform(-0.5, 0.5, size=len(P))
        part = rng.uniform(2.0, 5.0, size=n_part)
        conc = rng.uniform(10.0, 15.0, size=n_conc)
    walls = _walls(part, conc)
    anchors = tuple(
        Anchor(id=f"b{k + 1:02d}", x_m=float(x), y_m=float(y), z_m=float(z), role="beacon")
        for k, (x, y, z) in enumerate(P)
    )
    n_cab = sum(k == "cabin" for k in kinds)
    return Site(
        site_id=site_id,
        name="Simulated office (Ghaffari Jadidi et al., ICRA 2018 set-up)",
        mode="receiver",
        anchors=anchors,
        bounds=Bounds(xmin_m=0.0, xmax_m=LENGTH_M, ymin_m=0.0, ymax_m=WIDTH_M),
        walls=tuple(walls),
        receiver_height_m=receiver_height_m,
        pathloss=PathLoss(),
        attribution="synthetic: blepos.tools.sim (no real data)",
        description=(
            f"40 m x 20 m office: corridor y 8.5-11.5 m, 2 x 8 cabins of 5 m x 8.5 m with 1 m doors, "
            f"concrete core at x 20-25 m north and a concrete wall at x = 20 m south; "
            f"{len(anchors)} beacons ({n_cab} on cabin back walls at 2.4 m, {len(anchors) - n_cab} on the "
            f"corridor ceiling at 2.6 m); receiver at {receiver_height_m} m."
        ),
    )
