"""Importer for an ESPresense-companion ``config.yaml``: floors, rooms and nodes -> a gateway-mode site.

ESPresense (espresense.com) nodes are ESP32 gateways that hear BLE devices and
publish each one on MQTT (``espresense/devices/{device_id}/{node_id}``, see
docs/espresense.md); ESPresense-companion's ``config.yaml`` places them:

```yaml
floors:
  - id: first                       # optional; default: the name in snake case
    name: First Floor
    bounds: [[0, 0, 0], [17, 18, 3]]   # (x, y, z) min and max corners, m
    rooms:
      - name: Kitchen
        points: [[6, 0.8], [6, 4.5], [12.4, 7.4], [12.4, 1.75]]   # polygon, m
nodes:
  - name: Kitchen                   # node id: `id`, or the name in snake case ("kitchen")
    point: [8, 6.5, 1]              # x, y, z in m (z absolute, as the floor bounds)
    floors: ["first"]
```

What becomes what (blepos words, docs/architecture.md): the site is in **gateway**
mode; every enabled, stationary node of the chosen floor is an anchor with the
node id ESPresense puts in its topics, at (x, y) and a height ``z - z_floor``
above the floor (``z_floor`` is the floor's lower bound, 0 without bounds);
every room polygon edge is a wall, edges shared by two rooms (same two ends,
to the millimetre) only once, and every room is a room of the site (a pose
inside it names it). The floor's bounds are the site's bounds
(without them: the rooms' and nodes' extent grown by 0.5 m).

Choices the file does not make: the wall attenuation (default 5 dB per wall,
the same assumption as the Kolakowski importer), the height of the tracked
devices (``receiver_height_m``, default 1.0 m) and the path-loss model (blepos
defaults, Table I of the paper). Companion's own calibration (absorption,
``rssi@1m``) is not imported. Nodes that are disabled or not stationary are
skipped (a moving node is no anchor), and so are nodes of other floors.
"""

from __future__ import annotations

import argparse
import re
import sys
from pathlib import Path
from typing import Any

import yaml

from blepos.wire.keys import chunk_problem
from blepos.wire.site import (FLOOR_LOSS_PRIOR_DB, Anchor, Bounds, Floor, Room, Site, SiteError, Wall, save_site,
                              yaml_error_text)
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = ["DEFAULT_WALL_ATTENUATION_DB", "EspresenseConfigError", "load_config", "main", "site_from_config", "snake_id"]

DEFAULT_WALL_ATTENUATION_DB = 5.0
"""Assumed loss per wall, dB (the config gives none; same default as the Kolakowski importer)."""
_MARGIN_M = 0.5


class EspresenseConfigError(ValueError):
    """A config.yaml that cannot become a site; the message names the file and the entry."""


def snake_id(name: str) -> str:
    """Companion's default id of a named entry: snake case, lower case ("Back Stairs" -> "back_stairs",
    "MasterBedroom" -> "master_bedroom")."""
    s = re.sub(r"(?<=[a-z0-9])(?=[A-Z])", "_", name.strip())
    s = re.sub(r"[^0-9A-Za-z]+", "_", s).strip("_")
    return s.lower()


def _entry_id(entry: dict, where: str) -> str:
    raw = entry.get("id")
    if raw is None:
        name = entry.get("name")
        if not isinstance(name, str) or not name.strip():
            raise EspresenseConfigError(f"{where}: needs an 'id' or a 'name'")
        raw = snake_id(name)
    raw = str(raw)
    problem = chunk_problem(raw)
    if problem is not None:
        raise EspresenseConfigError(f"{where}: id {raw!r} cannot be a blepos id: {problem}")
    return raw


def _numbers(value: Any, n: int, where: str) -> list[float]:
    if (not isinstance(value, (list, tuple)) or len(value) != n
            or any(isinstance(v, bool) or not isinstance(v, (int, float)) for v in value)):
        raise EspresenseConfigError(f"{where}: expected {n} numbers, got {value!r}")
    return [float(v) for v in value]


def _list(cfg: dict, key: str, where: str) -> list:
    value = cfg.get(key) or []
    if not isinstance(value, list):
        raise EspresenseConfigError(f"{where}: '{key}' must be a list, got {type(value).__name__}")
    for i, item in enumerate(value):
        if not isinstance(item, dict):
            raise EspresenseConfigError(f"{where}: {key}[{i}] must be a mapping, got {type(item).__name__}")
    return value


def load_config(path: str | Path) -> dict:
    """Read config.yaml (YAML mapping at the top level)."""
    path = Path(path)
    try:
        data = yaml.safe_load(path.read_text(encoding="utf-8"))
    except yaml.YAMLError as exc:
        raise EspresenseConfigError(yaml_error_text(str(path), exc)) from None
    except (OSError, UnicodeDecodeError) as exc:
        raise EspresenseConfigError(f"{path}: cannot read: {exc}") from exc
    if not isinstance(data, dict):
        raise EspresenseConfigError(f"{path}: expected a YAML mapping at the top level")
    return data


def _walls(rooms: list[dict], attenuation_db: float, where: str) -> list[Wall]:
    """Room polygon edges as walls, closed, zero-length edges dropped, shared edges once."""
    seen: set[tuple] = set()
    walls: list[Wall] = []
    for i, room in enumerate(rooms):
        pts = [_numbers(p, 2, f"{where}.rooms[{i}].points[{j}]") for j, p in enumerate(room.get("points") or [])]
        if len(pts) < 2:
            continue
        if pts[0] != pts[-1]:
            pts.append(pts[0])
        label = str(room.get("name") or room.get("id") or f"room{i}")[:64]
        for (x1, y1), (x2, y2) in zip(pts[:-1], pts[1:]):
            a, b = (round(x1, 3), round(y1, 3)), (round(x2, 3), round(y2, 3))
            if a == b or (min(a, b), max(a, b)) in seen:
                continue
            seen.add((min(a, b), max(a, b)))
            walls.append(Wall(x1_m=x1, y1_m=y1, x2_m=x2, y2_m=y2, attenuation_db=attenuation_db, kind=label))
    return walls


def _bounds_of(fl: dict, where: str) -> tuple[tuple[float, float, float, float], float, float] | None:
    """A floor's (xmin, xmax, ymin, ymax) and its z range, or None without bounds."""
    if fl.get("bounds") is None:
        return None
    b = fl["bounds"]
    if not isinstance(b, list) or len(b) != 2:
        raise EspresenseConfigError(f"{where}.bounds: expected [[x, y, z], [x, y, z]], got {b!r}")
    lo, hi = _numbers(b[0], 3, f"{where}.bounds[0]"), _numbers(b[1], 3, f"{where}.bounds[1]")
    return ((min(lo[0], hi[0]), max(lo[0], hi[0]), min(lo[1], hi[1]), max(lo[1], hi[1])),
            min(lo[2], hi[2]), max(lo[2], hi[2]))


def _rooms(rooms: list[dict], where: str, floor: str | None) -> list[Room]:
    out = []
    for i, room in enumerate(rooms):
        pts = [tuple(_numbers(p, 2, f"{where}.rooms[{i}].points[{j}]")) for j, p in enumerate(room.get("points") or [])]
        if len(pts) > 1 and pts[0] == pts[-1]:
            pts = pts[:-1]
        if len(pts) >= 3:
            out.append(Room(name=str(room.get("name") or room.get("id") or f"room {i + 1}")[:128],
                            points=tuple(pts), floor=floor))
    return out


def _nodes(cfg: dict, source: str, floor_ids: list[str], z_floor: float) -> tuple[list[Anchor], list[str]]:
    """The enabled, stationary nodes on any of ``floor_ids`` (a node without ``floors`` is on all), at
    z - z_floor; the skipped ones' ids."""
    anchors: list[Anchor] = []
    skipped: list[str] = []
    for i, node in enumerate(_list(cfg, "nodes", source)):
        nw = f"{source}: nodes[{i}]"
        nid = _entry_id(node, nw)
        node_floors = node.get("floors")
        if node_floors is not None and not set(floor_ids) & {str(f) for f in node_floors}:
            continue
        if node.get("enabled", True) is False or node.get("stationary", True) is False:
            skipped.append(nid)
            continue
        if node.get("point") is None:
            raise EspresenseConfigError(f"{nw} ({nid!r}): no 'point' [x, y, z]")
        x, y, z = _numbers(node["point"], 3, f"{nw}.point")
        if any(a.id == nid for a in anchors):
            raise EspresenseConfigError(f"{nw}: node id {nid!r} appears twice")
        anchors.append(Anchor(id=nid, x_m=x, y_m=y, z_m=z - z_floor, role="gateway"))
    return anchors, skipped


def _extent(anchors: list[Anchor], walls: list[Wall]) -> tuple[float, float, float, float]:
    xs = [a.x_m for a in anchors] + [c for w in walls for c in (w.x1_m, w.x2_m)]
    ys = [a.y_m for a in anchors] + [c for w in walls for c in (w.y1_m, w.y2_m)]
    return min(xs) - _MARGIN_M, max(xs) + _MARGIN_M, min(ys) - _MARGIN_M, max(ys) + _MARGIN_M


def site_from_config(
    cfg: dict,
    *,
    floor: str | None = None,
    site_id: str = "espresense",
    wall_attenuation_db: float = DEFAULT_WALL_ATTENUATION_DB,
    receiver_height_m: float = 1.0,
    floor_attenuation_db: float = FLOOR_LOSS_PRIOR_DB,
    source: str = "config.yaml",
) -> Site:
    """The gateway-mode site of a companion config: every floor (a site with floors, anchors at their z in
    the house) when it has two or more and ``floor`` is None, else the one floor (the first by default)."""
    floors = _list(cfg, "floors", source)
    if not floors:
        raise EspresenseConfigError(f"{source}: no 'floors'")
    ids = [_entry_id(f, f"{source}: floors[{i}]") for i, f in enumerate(floors)]
    if len(set(ids)) != len(ids):
        raise EspresenseConfigError(f"{source}: floor ids repeat: {ids}")
    if floor is None and len(floors) >= 2:
        return _house(cfg, floors, ids, site_id, wall_attenuation_db, receiver_height_m, floor_attenuation_db,
                      source)
    if floor is None:
        k = 0
    elif floor in ids:
        k = ids.index(floor)
    else:
        raise EspresenseConfigError(f"{source}: no floor {floor!r}; floors: {ids}")
    fl, floor_id, where = floors[k], ids[k], f"{source}: floors[{k}] ({ids[k]!r})"
    fb = _bounds_of(fl, where)
    z_floor = fb[1] if fb is not None else 0.0
    anchors, skipped = _nodes(cfg, source, [floor_id], z_floor)
    if not anchors:
        raise EspresenseConfigError(f"{source}: no enabled, stationary node on floor {floor_id!r}")
    rooms = _list(fl, "rooms", where)
    walls = _walls(rooms, wall_attenuation_db, where)
    bounds = fb[0] if fb is not None else _extent(anchors, walls)
    desc = (f"imported from ESPresense-companion {source}, floor {floor_id!r}: {len(anchors)} nodes as gateways, "
            f"{len(walls)} walls from {len(rooms)} rooms at {wall_attenuation_db:g} dB each (assumed)")
    if skipped:
        desc += f"; skipped disabled or moving nodes {skipped}"
    return _site(site_id, str(fl.get("name") or floor_id), anchors, bounds, walls, _rooms(rooms, where, None),
                 (), receiver_height_m, 0.0, desc, source)


def _house(cfg, floors, ids, site_id, wall_attenuation_db, receiver_height_m, floor_attenuation_db, source):
    """Every floor of the config: storeys with their z ranges, nodes at their z, rooms and walls per floor.

    Config floors that start at the same height (to the centimetre; e.g. a garden beside the ground
    floor) are one storey: its id is the lowest-listed one's, its name all of theirs, and their rooms
    and walls carry that id. A storey reaches up to the next one's start (overlapping bounds in the
    config are cut there)."""
    parts = []  # (z_min, z_max, id, name, rooms, walls, xy box) per config floor
    for k, (fl, fid) in enumerate(zip(floors, ids)):
        where = f"{source}: floors[{k}] ({fid!r})"
        fb = _bounds_of(fl, where)
        if fb is None:
            raise EspresenseConfigError(f"{where}: no 'bounds'; a house of several floors needs each floor's "
                                        "height range (or import one floor with --floor)")
        raw = _list(fl, "rooms", where)
        parts.append((fb[1], fb[2], fid, str(fl.get("name") or fid), _rooms(raw, where, None),
                      _walls(raw, wall_attenuation_db, where), fb[0]))
    storeys: dict[float, list] = {}
    for part in sorted(parts, key=lambda q: q[0]):
        storeys.setdefault(round(part[0], 2), []).append(part)
    fls, walls, rooms = [], [], []
    starts = sorted(storeys)
    for i, z0 in enumerate(starts):
        group = storeys[z0]
        sid = group[0][2]
        top = max(q[1] for q in group)
        if i + 1 < len(starts):
            top = min(top, starts[i + 1])
        fls.append(Floor(id=sid, name=" / ".join(q[3] for q in group), z_min_m=group[0][0], z_max_m=max(top, z0 + 0.01)))
        for q in group:
            rooms += [r.model_copy(update={"floor": sid}) for r in q[4]]
            walls += [w.model_copy(update={"floor": sid}) for w in q[5]]
    boxes = [q[6] for q in parts]
    anchors, skipped = _nodes(cfg, source, ids, 0.0)
    if not anchors:
        raise EspresenseConfigError(f"{source}: no enabled, stationary node")
    bounds = (min(b[0] for b in boxes), max(b[1] for b in boxes), min(b[2] for b in boxes), max(b[3] for b in boxes))
    desc = (f"imported from ESPresense-companion {source}: {len(fls)} floors ({', '.join(f.id for f in fls)}), "
            f"{len(anchors)} nodes as gateways at their height in the house, {len(walls)} walls from "
            f"{len(rooms)} rooms at {wall_attenuation_db:g} dB each (assumed), {floor_attenuation_db:g} dB per floor")
    if skipped:
        desc += f"; skipped disabled or moving nodes {skipped}"
    return _site(site_id, str(cfg.get("name") or site_id), anchors, bounds, walls, rooms, tuple(fls),
                 receiver_height_m, floor_attenuation_db, desc, source)


def _site(site_id, name, anchors, bounds, walls, rooms, floors, receiver_height_m, floor_db, desc, source) -> Site:
    try:
        return Site(site_id=site_id, name=name, mode="gateway", anchors=tuple(anchors),
                    bounds=Bounds(xmin_m=bounds[0], xmax_m=bounds[1], ymin_m=bounds[2], ymax_m=bounds[3]),
                    walls=tuple(walls), rooms=tuple(rooms), floors=floors, floor_attenuation_db=floor_db,
                    receiver_height_m=receiver_height_m, description=desc)
    except ValueError as exc:  # pydantic ValidationError is a ValueError
        raise EspresenseConfigError(f"{source}: the imported site is invalid: {exc}") from exc


def main(argv: list[str] | None = None) -> int:
    """``blepos import espresense config.yaml --out site.json``."""
    p = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos import espresense",
        description="Convert an ESPresense-companion config.yaml (floors, rooms, nodes) into a gateway-mode "
                    "blepos site file: nodes become anchors, room edges walls. See docs/espresense.md.")
    p.add_argument("config", type=Path, help="ESPresense-companion config.yaml")
    p.add_argument("--out", type=Path, required=True, help="site file to write (.json, .yaml or .yml)")
    p.add_argument("--floor", help="import this floor only, as a one-floor site (default: every floor; a "
                                   "config with one floor gives a one-floor site)")
    p.add_argument("--floor-attenuation-db", type=float, default=FLOOR_LOSS_PRIOR_DB,
                   help="loss per floor between a device and a node, dB, for a site of several floors "
                        "(default %(default)s: ITU-R P.1238's floor penetration loss at 2.4 GHz, a house's 5 dB to an office's 14 dB)")
    p.add_argument("--site-id", default="espresense", help="site id for the keys (default %(default)s)")
    p.add_argument("--wall-attenuation-db", type=float, default=DEFAULT_WALL_ATTENUATION_DB,
                   help="assumed loss per wall, dB (default %(default)s; the config gives none)")
    p.add_argument("--receiver-height-m", type=float, default=1.0,
                   help="height of the tracked devices above the floor, m (default %(default)s)")
    args = p.parse_args(argv)
    try:
        site = site_from_config(load_config(args.config), floor=args.floor, site_id=args.site_id,
                                wall_attenuation_db=args.wall_attenuation_db,
                                receiver_height_m=args.receiver_height_m,
                                floor_attenuation_db=args.floor_attenuation_db, source=str(args.config))
        save_site(site, args.out)
    except (EspresenseConfigError, SiteError, OSError) as exc:
        print(f"blepos import espresense: error: {exc}", file=sys.stderr)
        return 1
    floors = f"{len(site.floors)} floors, " if site.floors else ""
    print(f"wrote {args.out}: site {site.site_id!r} (gateway mode), {floors}{len(site.anchors)} anchors "
          f"({', '.join(site.anchor_ids())}), {len(site.walls)} walls")
    return 0
