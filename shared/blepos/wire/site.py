"""The site model: anchors, floor bounds, walls; loaded from YAML or JSON.

See docs/formats.md for the file format and docs/examples/site-example.yaml.
Coordinates are metres in one right-handed site frame (x, y on the floor, z up).
A site without ``floors`` is one floor at z = 0; a site with floors gives each
its height range, and its anchors' z and the rooms' floor refer to them.
"""

from __future__ import annotations

import json
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any, Literal

import numpy as np
import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, ValidationInfo, field_validator, model_validator

from blepos.core import geometry
from blepos.core.geometry import floor_index
from blepos.wire.keys import KeyChunk
from blepos.core.pathloss import PathLoss
from blepos.wire.schemas import WirePathLoss

__all__ = ["FLOOR_LOSS_PRIOR_DB", "Anchor", "Bounds", "Floor", "Room", "Site", "SiteError", "Wall", "floor_index",
           "load_site", "parse_site", "save_site", "yaml_error_text"]


class _Frozen(BaseModel):
    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


class Anchor(_Frozen):
    """A radio at a known position: a beacon (receiver mode) or a gateway (gateway mode)."""

    id: KeyChunk
    x_m: float
    y_m: float
    z_m: float = Field(description="height, m: above the floor, or in the site frame when the site has floors")
    role: Literal["beacon", "gateway"] | None = Field(
        default=None, description="beacon or gateway; defaults from the site mode and must agree with it"
    )
    pathloss: WirePathLoss | None = Field(default=None, description="per-anchor override of the site's model")


class Bounds(_Frozen):
    """Axis-aligned floor rectangle, m."""

    xmin_m: float
    xmax_m: float
    ymin_m: float
    ymax_m: float

    @model_validator(mode="after")
    def _ordered(self) -> Bounds:
        if not self.xmin_m < self.xmax_m:
            raise ValueError(f"xmin_m ({self.xmin_m}) must be less than xmax_m ({self.xmax_m})")
        if not self.ymin_m < self.ymax_m:
            raise ValueError(f"ymin_m ({self.ymin_m}) must be less than ymax_m ({self.ymax_m})")
        return self

    def contains(self, xy, margin_m: float = 0.0) -> np.ndarray:
        """Whether points are inside the bounds grown by ``margin_m``: xy (..., 2) -> bool (...)."""
        xy = np.asarray(xy, dtype=float)
        x, y = xy[..., 0], xy[..., 1]
        return (
            (x >= self.xmin_m - margin_m)
            & (x <= self.xmax_m + margin_m)
            & (y >= self.ymin_m - margin_m)
            & (y <= self.ymax_m + margin_m)
        )


class Wall(_Frozen):
    """A wall segment (x1, y1) -> (x2, y2), m, attenuating a crossing path by ``attenuation_db``."""

    x1_m: float
    y1_m: float
    x2_m: float
    y2_m: float
    attenuation_db: float = Field(ge=0.0, le=200.0)
    kind: str | None = Field(default=None, max_length=64, description="free label, e.g. 'concrete', 'glass'")
    floor: str | None = Field(default=None, max_length=128, description="the floor id it is on (sites with floors)")

    @model_validator(mode="after")
    def _not_a_point(self) -> Wall:
        if self.x1_m == self.x2_m and self.y1_m == self.y2_m:
            raise ValueError("wall has zero length (both ends at the same point)")
        return self


class Room(_Frozen):
    """A named area of the floor: a polygon (x, y) in m, closed implicitly; poses inside it name it."""

    name: str = Field(min_length=1, max_length=128)
    points: tuple[tuple[float, float], ...] = Field(min_length=3, description="polygon corners, m")
    floor: str | None = Field(default=None, max_length=128, description="the floor id it is on (sites with floors)")

    def contains(self, x_m: float, y_m: float) -> bool:
        """Even-odd rule: whether (x, y) is inside the polygon."""
        inside = False
        pts = self.points
        for (x1, y1), (x2, y2) in zip(pts, pts[1:] + pts[:1]):
            if (y1 > y_m) != (y2 > y_m) and x_m < x1 + (y_m - y1) * (x2 - x1) / (y2 - y1):
                inside = not inside
        return inside


class Floor(_Frozen):
    """One storey: the heights it spans in the site frame, m (its floor at ``z_min_m``)."""

    id: str = Field(min_length=1, max_length=128)
    name: str = ""
    z_min_m: float
    z_max_m: float

    @model_validator(mode="after")
    def _ordered(self) -> Floor:
        if not self.z_min_m < self.z_max_m:
            raise ValueError(f"floor {self.id!r}: z_min_m ({self.z_min_m}) must be less than z_max_m ({self.z_max_m})")
        return self


FLOOR_LOSS_PRIOR_DB = 10.0
"""The floor loss of a site file that gives none: Recommendation ITU-R P.1238, Table 3 (floor penetration
loss factor L_f, one floor, 2.4 GHz) gives 5 dB for a house, 10 dB for an apartment block and 14 dB for an
office; the middle value, until a calibration fits the building's own."""


class Site(_Frozen):
    """One site file. ``mode`` says who hears whom (docs/architecture.md, "Words"):

    - ``receiver``: anchors are beacons, the moving target (phone/robot) hears them;
    - ``gateway``: anchors are fixed gateways that hear the moving tags.
    """

    site_id: KeyChunk
    name: str = ""
    mode: Literal["receiver", "gateway"] = "receiver"
    anchors: tuple[Anchor, ...] = Field(min_length=1)
    bounds: Bounds
    walls: tuple[Wall, ...] = ()
    rooms: tuple[Room, ...] = Field(default=(), description="named areas; a pose names the first that holds it")
    floors: tuple[Floor, ...] = Field(
        default=(), description="storeys, lowest first; with two or more the filter also estimates the floor")
    floor_attenuation_db: float = Field(
        default=FLOOR_LOSS_PRIOR_DB, ge=0.0, le=100.0,
        description="loss per floor between a target and an anchor, dB (sites with floors; default: "
        "ITU-R P.1238's floor penetration loss at 2.4 GHz, see FLOOR_LOSS_PRIOR_DB)")
    receiver_height_m: float = Field(
        default=1.0,
        ge=0.0,
        description="height of the moving target above the floor, m (the phone/robot in receiver mode, the tag in gateway mode)",
    )
    pathloss: WirePathLoss = Field(default_factory=PathLoss)
    attribution: str | None = Field(default=None, description="where the data came from, licence")
    description: str | None = None

    @field_validator("anchors")
    @classmethod
    def _unique_and_roles(cls, anchors: tuple[Anchor, ...], info: ValidationInfo) -> tuple[Anchor, ...]:
        first: dict[str, int] = {}
        for i, a in enumerate(anchors):
            if a.id in first:
                raise ValueError(f"duplicate anchor id {a.id!r} at anchors.{first[a.id]} and anchors.{i}")
            first[a.id] = i
        mode = info.data.get("mode")
        if mode is None:  # mode itself invalid; reported there
            return anchors
        want = "beacon" if mode == "receiver" else "gateway"
        out = []
        for i, a in enumerate(anchors):
            if a.role is not None and a.role != want:
                raise ValueError(
                    f"anchors.{i} ({a.id!r}) has role {a.role!r} but a {mode!r}-mode site needs {want!r} anchors"
                )
            out.append(a if a.role is not None else a.model_copy(update={"role": want}))
        return tuple(out)

    @model_validator(mode="after")
    def _floors_consistent(self) -> Site:
        fl = self.floors
        ids = [f.id for f in fl]
        if len(set(ids)) != len(ids):
            raise ValueError(f"duplicate floor ids in {ids}")
        for a, b in zip(fl, fl[1:]):
            if b.z_min_m < a.z_max_m - 1e-9:
                raise ValueError(f"floors must be listed lowest first without overlap: {a.id!r} spans up to "
                                 f"{a.z_max_m} m, {b.id!r} starts at {b.z_min_m} m")
        for i, w in enumerate(self.walls):
            if w.floor is not None and w.floor not in ids:
                raise ValueError(f"walls.{i} is on floor {w.floor!r}, which the site does not have (floors: {ids})")
        for i, r in enumerate(self.rooms):
            if r.floor is not None and r.floor not in ids:
                raise ValueError(f"rooms.{i} ({r.name!r}) is on floor {r.floor!r}, which the site does not have "
                                 f"(floors: {ids})")
        return self

    # ------------------------------------------------------------------ lookups

    def target_heights(self) -> np.ndarray:
        """The target's height on each floor in the site frame, m: z_min + receiver_height_m, (F,);
        a site without floors: (receiver_height_m,)."""
        if not self.floors:
            return np.array([self.receiver_height_m])
        return np.array([f.z_min_m + self.receiver_height_m for f in self.floors])

    def floor_starts(self) -> tuple[float, ...]:
        """Where floors 1.. start, m (F - 1,): what :func:`floor_index` needs."""
        return tuple(float(f.z_min_m) for f in self.floors[1:])

    def floor_index(self, z_m) -> np.ndarray:
        """The floor holding each height (:func:`floor_index`; 0 on a site without floors): (...) -> int."""
        return floor_index(self.floor_starts(), z_m)

    def anchor_ids(self) -> tuple[str, ...]:
        return tuple(a.id for a in self.anchors)

    def room_at(self, x_m: float, y_m: float, floor: str | None = None) -> str | None:
        """The name of the first room holding (x, y) (on ``floor``, for rooms that name one), or None."""
        for r in self.rooms:
            if (floor is None or r.floor is None or r.floor == floor) and r.contains(x_m, y_m):
                return r.name
        return None

    def rooms_at(self) -> Callable[..., list[str | None]]:
        """:meth:`room_at` for many points at once: (x (n,), y (n,), floors (n floor ids or None each, or
        None for all)) -> n names or None, the same
        even-odd test and arithmetic as :meth:`Room.contains` over every room's edges in one array
        operation (no Python loop per point or room). Build it once per site."""
        rooms = self.rooms
        names = [r.name for r in rooms]
        if rooms:  # every room's edges (x1, y1) -> (x2, y2), and which room each belongs to
            p1 = np.concatenate([np.asarray(r.points, float) for r in rooms])
            p2 = np.concatenate([np.roll(np.asarray(r.points, float), -1, axis=0) for r in rooms])
            (x1, y1), (x2, y2) = p1.T, p2.T
            owner = np.concatenate([np.full(len(r.points), i) for i, r in enumerate(rooms)])
            member = (owner[:, None] == np.arange(len(rooms))[None, :]).astype(np.float64)  # (E, R)

        def rooms_at(x_m: np.ndarray, y_m: np.ndarray, floors: Sequence[str | None] | None = None) -> list[str | None]:
            if not rooms:
                return [None] * len(x_m)
            x, y = np.asarray(x_m, float)[:, None], np.asarray(y_m, float)[:, None]
            with np.errstate(divide="ignore", invalid="ignore"):  # a level edge never crosses (first test)
                cross = ((y1 > y) != (y2 > y)) & (x < x1 + (y - y1) * (x2 - x1) / (y2 - y1))  # (n, E)
            inside = cross.astype(np.float64) @ member  # (n, R) edges crossed per room
            on = {f: [f is None or r.floor is None or r.floor == f for r in rooms]
                  for f in (set(floors) if floors is not None else {None})}
            ok = (inside % 2 == 1) & np.array([on[f] for f in floors] if floors is not None else [on[None]])
            first = ok.argmax(-1)
            return [names[i] if hit else None for i, hit in zip(first.tolist(), ok.any(-1).tolist())]
        return rooms_at

    def anchor_index(self) -> dict[str, int]:
        """Anchor id -> row in :meth:`anchor_positions`."""
        return {a.id: i for i, a in enumerate(self.anchors)}

    def anchor(self, anchor_id: str) -> Anchor:
        """The anchor with this id (KeyError if none)."""
        return self.anchors[self.anchor_index()[anchor_id]]

    def anchor_positions(self) -> np.ndarray:
        """Anchor positions (x, y, z), m: (K, 3)."""
        return np.array([[a.x_m, a.y_m, a.z_m] for a in self.anchors], dtype=float)

    def pathloss_for(self, anchor_id: str) -> PathLoss:
        """The anchor's path-loss override, or the site default."""
        a = self.anchor(anchor_id)
        return a.pathloss if a.pathloss is not None else self.pathloss

    # ------------------------------------------------------------------ walls

    def walls_array(self) -> np.ndarray:
        """Wall segments (x1, y1, x2, y2), m: (W, 4)."""
        return np.array([[w.x1_m, w.y1_m, w.x2_m, w.y2_m] for w in self.walls], dtype=float).reshape(-1, 4)

    def wall_attenuations_db(self) -> np.ndarray:
        """Per-wall attenuation, dB: (W,)."""
        return np.array([w.attenuation_db for w in self.walls], dtype=float)

    def walls_crossed(self, p, q) -> np.ndarray:
        """Walls crossed by p -> q (floor plane): p, q (..., 2) -> int (...). Rule in :mod:`blepos.core.geometry`."""
        return geometry.walls_crossed(p, q, self.walls_array())

    def attenuation_db(self, p, q) -> np.ndarray:
        """Total wall attenuation on p -> q, dB: p, q (..., 2) -> (...)."""
        return geometry.attenuation_db(p, q, self.walls_array(), self.wall_attenuations_db())




class SiteError(ValueError):
    """A site file that cannot be read or is invalid; the message names the file and the fields."""


def _errors_text(err: ValidationError) -> str:
    lines = []
    for e in err.errors():
        loc = ".".join(str(x) for x in e["loc"]) or "<root>"
        lines.append(f"{loc}: {e['msg']}")
    return "\n  ".join(lines)


class _UniqueKeyLoader(yaml.SafeLoader):
    """SafeLoader that refuses duplicate mapping keys (a silent last-wins hides typos)."""


def _construct_mapping(loader: _UniqueKeyLoader, node: yaml.MappingNode, deep: bool = False) -> dict:
    loader.flatten_mapping(node)
    out: dict = {}
    for key_node, value_node in node.value:
        key = loader.construct_object(key_node, deep=deep)
        if key in out:
            raise yaml.constructor.ConstructorError(
                "while constructing a mapping", node.start_mark, f"found duplicate key {key!r}", key_node.start_mark
            )
        out[key] = loader.construct_object(value_node, deep=deep)
    return out


_UniqueKeyLoader.add_constructor(yaml.resolver.BaseResolver.DEFAULT_MAPPING_TAG, _construct_mapping)


def yaml_error_text(source: str, exc: yaml.YAMLError) -> str:
    """One line for a YAML error: ``source:line:column: invalid YAML: what`` (PyYAML's own text spans
    several lines with carets; its marks count from 0)."""
    mark = getattr(exc, "problem_mark", None) or getattr(exc, "context_mark", None)
    problem = getattr(exc, "problem", None) or str(exc).splitlines()[0]
    context = getattr(exc, "context", None)
    what = f"{problem} ({context})" if context and problem != context else problem
    where = f"{source}:{mark.line + 1}:{mark.column + 1}" if mark is not None else source
    return f"{where}: invalid YAML: {' '.join(str(what).split())}"


def _format_of(path: Path) -> str:
    suffix = path.suffix.lower()
    if suffix in (".yaml", ".yml"):
        return "yaml"
    if suffix == ".json":
        return "json"
    raise SiteError(f"{path}: unknown site file type {suffix!r}; use .yaml, .yml or .json")


def parse_site(text: str, fmt: Literal["yaml", "json"] = "yaml", source: str = "<site>") -> Site:
    """Parse and validate site text; ``source`` names it in errors."""
    try:
        data: Any = yaml.load(text, Loader=_UniqueKeyLoader) if fmt == "yaml" else json.loads(text)
    except yaml.YAMLError as exc:
        raise SiteError(yaml_error_text(source, exc)) from None
    except ValueError as exc:
        raise SiteError(f"{source}: invalid {fmt.upper()}: {exc}") from exc
    if not isinstance(data, dict):
        raise SiteError(f"{source}: a site file must be a mapping at the top level, got {type(data).__name__}")
    try:
        return Site.model_validate(data)
    except ValidationError as exc:
        raise SiteError(f"{source}: invalid site:\n  {_errors_text(exc)}") from exc


def load_site(path: str | Path) -> Site:
    """Load a site file (YAML for .yaml/.yml, JSON for .json). Raises :class:`SiteError`."""
    path = Path(path)
    if not path.exists():
        raise SiteError(f"{path}: no such site file (write one as in docs/formats.md, or with `blepos import`)")
    if path.is_dir():
        raise SiteError(f"{path}: is a folder, not a site file")
    fmt = _format_of(path)
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SiteError(f"{path}: cannot read: {exc}") from exc
    return parse_site(text, fmt, source=str(path))


def save_site(site: Site, path: str | Path) -> None:
    """Write a site file, YAML or JSON by suffix; ``load_site`` gives the same Site back."""
    path = Path(path)
    fmt = _format_of(path)
    data = site.model_dump(mode="json", exclude_none=True)
    for key in ("rooms", "floors"):  # a one-floor site without rooms is written as before either existed
        if not data.get(key):
            data.pop(key, None)
    if not data.get("floors"):  # the floor loss means nothing on one floor
        data.pop("floor_attenuation_db", None)
    if fmt == "yaml":
        text = yaml.safe_dump(data, sort_keys=False, allow_unicode=True)
    else:
        text = json.dumps(data, indent=2, ensure_ascii=False) + "\n"
    path.write_text(text, encoding="utf-8")
