"""Importer for the Kolakowski BLE RSS calibration data set (furnished flat, 6 anchors, robot-borne tag).

Source: M. Kolakowski, "BLE RSS dataset for fingerprinting radio map
calibration", Zenodo, doi:10.5281/zenodo.5457591, licence CC BY 4.0;
paper: M. Kolakowski, "Automated Calibration of RSS Fingerprinting Based
Systems Using a Mobile Robot and Machine Learning", Sensors 21, 6270 (2021),
doi:10.3390/s21186270. Every file this module writes carries that attribution.

What the data set is, in blepos words (docs/architecture.md, "Words"): the six
anchors are fixed receivers that hear the advertisements of one tag carried at
1.3 m by a LiDAR robot, i.e. a **gateway** site. Each anchor is a gateway
``a1`` .. ``a6`` publishing scans that hear the target ``"tag"``.

Anchor ids: the csv column ``rssi_k`` is the anchor with id ``k`` in
anchors.csv, which blepos calls ``a{k}``; in the raw ``*_ble.txt`` files the
same anchors carry ids 3, 4, 5, 8, 10, 11 (:data:`RAW_BLE_IDS`).

Files used (paths relative to the data set directory, :data:`REQUIRED_FILES`):

- ``anchors.csv``: id, x, y, z (m);
- ``layout.csv``: x, y of consecutive wall vertices. In this data set it is
  **one closed polygon** (38 rows, the last vertex repeats the first, all 37
  edges axis-aligned, no separators): the outline of the flat's free space,
  doorways being where the outline wraps around a wall end. An interior wall
  therefore appears as two parallel faces 0.1-0.2 m apart, an exterior wall as
  one face; a path between two points inside the flat crosses an even number
  of faces. :func:`load_layout` still splits at blank or non-numeric rows, in
  case another version of the file holds several polylines;
- ``calibration/calibration_df.csv``: ``,ts,x,heading,y,rssi_1..rssi_6``
  (4,104 rows in 4 sessions, ts in ns, tag position in m, RSSI in dBm, empty
  = not heard); ``tests/test_robot_df.csv`` (719 rows, same columns);
  ``tests/test_walk_df.csv`` (876 rows, ``,ts,rssi_1..rssi_6``, no
  positions) and ``tests/path_reference.csv`` (segments x0, y0, x1, y1 of the
  walk's reference path).

Choices (the data set does not give these):

- wall attenuation: ``wall_attenuation_db`` (default 5 dB) per *physical*
  wall; because layout.csv draws an interior wall as two faces, each face (one
  blepos ``Wall``) carries half of it;
- times: ``t_s = ts_ns / 1e9`` rounded to the microsecond (the ns values are
  stored as floats, good to about 0.3 us), on the data set's unix clock;
- scans: one ``ScanReport`` per (row, anchor that heard the tag), ``seq`` =
  row number in the csv file (so the (M, 6) matrix can be rebuilt from a
  recording, gaps in an anchor's seq being rows it did not hear);
- the RSSI values are the data set's preprocessed per-row values (averaged
  over the anchors' two modules and a 1/3 s window), copied unrounded.
"""

from __future__ import annotations

import argparse
import csv
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from blepos.core import geometry
from blepos.wire.recording import RecordingWriter
from blepos.wire.schemas import ScanReading, ScanReport
from blepos.wire.site import Anchor, Bounds, Site, Wall, save_site
from blepos.runtime.helpfmt import DefaultsHelpFormatter

__all__ = [
    "ANCHOR_IDS",
    "ATTRIBUTION",
    "DatasetError",
    "RAW_BLE_IDS",
    "REQUIRED_FILES",
    "SITE_ID",
    "TAG_HEIGHT_M",
    "TARGET_ID",
    "FIXTURES",
    "build_site",
    "fixture_path",
    "geometric_labels",
    "import_kolakowski",
    "load_anchors",
    "load_layout",
    "load_reference_path",
    "load_track",
    "load_walls",
    "los_share_per_anchor",
    "main",
    "missing_files",
    "summarize",
    "write_fixtures",
]

SITE_ID = "kolakowski-flat"
TARGET_ID = "tag"
TAG_HEIGHT_M = 1.3  # dataset_description: tag on the robot at 1.3 m
N_ANCHORS = 6
ANCHOR_IDS = tuple(f"a{k}" for k in range(1, N_ANCHORS + 1))
RAW_BLE_IDS = (3, 4, 5, 8, 10, 11)  # SOURCE.txt: raw ids renamed 1..6 in *_df.csv
BOUNDS_MARGIN_M = 0.5
DEFAULT_WALL_ATTENUATION_DB = 5.0  # a guess per physical interior wall; the data set gives none

DOI = "10.5281/zenodo.5457591"
LICENSE_URL = "https://creativecommons.org/licenses/by/4.0/"
ATTRIBUTION = (
    'Derived from "BLE RSS dataset for fingerprinting radio map calibration" by M. Kolakowski '
    "(Warsaw University of Technology), Zenodo, doi:10.5281/zenodo.5457591, "
    "github.com/marckolak/ble-rss-fingerprints-calib2021, licensed CC BY 4.0 "
    f"({LICENSE_URL}). Paper: M. Kolakowski, \"Automated Calibration of RSS Fingerprinting Based "
    'Systems Using a Mobile Robot and Machine Learning", Sensors 21, 6270 (2021), '
    "doi:10.3390/s21186270. Changes: converted to blepos site/recording formats by "
    "blepos.tools.datasets.kolakowski (anchors renamed a1..a6, ns -> s, walls from layout.csv with an "
    "assumed attenuation)."
)

ANCHORS_CSV = "anchors.csv"
LAYOUT_CSV = "layout.csv"
CALIBRATION_CSV = "calibration/calibration_df.csv"
ROBOT_CSV = "tests/test_robot_df.csv"
WALK_CSV = "tests/test_walk_df.csv"
PATH_REFERENCE_CSV = "tests/path_reference.csv"
REQUIRED_FILES = (ANCHORS_CSV, LAYOUT_CSV, CALIBRATION_CSV, ROBOT_CSV, WALK_CSV, PATH_REFERENCE_CSV)
NOTICE_FILES = ("SOURCE.txt", "README.md", "LICENSE.md")  # copied into ATTRIBUTION.md when present

# Copies of the importer's output shipped in blepos/data (see blepos/data/ATTRIBUTION.md).
FIXTURES = {
    "site": "kolakowski_site.json",
    "robot": "kolakowski_robot.jsonl.gz",
    "calibration": "kolakowski_calibration.jsonl.gz",
}

RSSI_COLUMNS = tuple(f"rssi_{k}" for k in range(1, N_ANCHORS + 1))


class DatasetError(ValueError):
    """The data set directory or one of its files is missing or not as expected; the message names it."""


# --------------------------------------------------------------------------- csv reading


def _path(src: str | Path, default_name: str) -> Path:
    """``src`` itself when it is a file, else ``src / default_name``."""
    p = Path(src)
    return p / default_name if p.is_dir() else p


def _read_columns(path: Path) -> dict[str, np.ndarray]:
    """Numeric columns of a csv with a header row; empty cells -> NaN. The unnamed pandas index is ``""``."""
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    if not rows:
        raise DatasetError(f"{path}: empty file")
    header = [h.strip() for h in rows[0]]
    body = [r for r in rows[1:] if any(c.strip() for c in r)]
    out: dict[str, np.ndarray] = {}
    for j, name in enumerate(header):
        values = np.empty(len(body))
        for i, r in enumerate(body):
            if len(r) != len(header):
                raise DatasetError(f"{path}:{i + 2}: {len(r)} fields, header has {len(header)}")
            cell = r[j].strip()
            try:
                values[i] = float(cell) if cell else np.nan
            except ValueError as exc:
                raise DatasetError(f"{path}:{i + 2}: column {name!r}: not a number: {cell!r}") from exc
        out[name] = values
    return out


def _need(cols: dict[str, np.ndarray], names, path: Path) -> None:
    missing = [n for n in names if n not in cols]
    if missing:
        raise DatasetError(f"{path}: missing columns {missing}; has {list(cols)}")


# --------------------------------------------------------------------------- pure loaders


def load_anchors(src: str | Path) -> tuple[tuple[str, ...], np.ndarray]:
    """Anchors from anchors.csv: (ids ``a1`` .. ``a6``, positions (6, 3) m), row k-1 = csv id k = column rssi_k.

    ``src``: the data set directory or the csv file itself.
    """
    path = _path(src, ANCHORS_CSV)
    cols = _read_columns(path)
    _need(cols, ("id", "x", "y", "z"), path)
    ids = cols["id"]
    if sorted(ids.tolist()) != list(range(1, N_ANCHORS + 1)):
        raise DatasetError(f"{path}: expected anchor ids 1..{N_ANCHORS}, got {ids.tolist()}")
    order = np.argsort(ids)
    xyz = np.stack([cols["x"], cols["y"], cols["z"]], axis=1)[order]
    if not np.all(np.isfinite(xyz)):
        raise DatasetError(f"{path}: anchor coordinates must all be given")
    return ANCHOR_IDS, xyz


def load_layout(src: str | Path) -> list[np.ndarray]:
    """Polylines of layout.csv: a list of (n_i, 2) vertex arrays, m.

    A blank row, or a row with a missing or non-numeric coordinate, ends one
    polyline and starts the next (this data set's file has none: one closed
    polygon). Consecutive repeated vertices are dropped.
    """
    path = _path(src, LAYOUT_CSV)
    try:
        with path.open(newline="", encoding="utf-8") as fh:
            rows = list(csv.reader(fh))
    except OSError as exc:
        raise DatasetError(f"{path}: cannot read: {exc}") from exc
    if not rows or [h.strip() for h in rows[0][:2]] != ["x", "y"]:
        raise DatasetError(f"{path}: expected a header 'x,y'")
    polylines: list[list[tuple[float, float]]] = [[]]
    for r in rows[1:]:
        try:
            x, y = float(r[0]), float(r[1])
            ok = math.isfinite(x) and math.isfinite(y)
        except (IndexError, ValueError):
            ok = False
        if not ok:
            if polylines[-1]:
                polylines.append([])
            continue
        if not polylines[-1] or polylines[-1][-1] != (x, y):
            polylines[-1].append((x, y))
    out = [np.asarray(p, dtype=float) for p in polylines if len(p) >= 2]
    if not out:
        raise DatasetError(f"{path}: no polyline with at least two vertices")
    return out


def load_walls(src: str | Path) -> np.ndarray:
    """Wall segments (x1, y1, x2, y2) from layout.csv: (W, 4), m; each polyline's consecutive vertices."""
    segs = [np.hstack([p[:-1], p[1:]]) for p in load_layout(src)]
    return np.vstack(segs)


def load_track(csv_path: str | Path) -> tuple[np.ndarray, np.ndarray | None, np.ndarray]:
    """One *_df.csv file: ``(t_s (M,), xy (M, 2) m or None, rssi_dbm (M, 6))``.

    ``t_s`` is unix time in seconds (ns / 1e9, rounded to 1 us); ``xy`` is the
    tag position, None for a file without positions (the walk); column k-1 of
    ``rssi_dbm`` is anchor ``a{k}`` (csv ``rssi_k``), NaN where not heard.
    """
    path = Path(csv_path)
    cols = _read_columns(path)
    _need(cols, ("ts", *RSSI_COLUMNS), path)
    t_s = np.round(cols["ts"] / 1e9, 6)
    if not np.all(np.isfinite(t_s)):
        raise DatasetError(f"{path}: every row needs a timestamp 'ts'")
    rssi = np.stack([cols[c] for c in RSSI_COLUMNS], axis=1)
    xy = None
    if "x" in cols or "y" in cols:
        _need(cols, ("x", "y"), path)
        xy = np.stack([cols["x"], cols["y"]], axis=1)
        if not np.all(np.isfinite(xy)):
            raise DatasetError(f"{path}: rows without a position")
    return t_s, xy, rssi


def load_reference_path(src: str | Path) -> np.ndarray:
    """The walk's reference path from tests/path_reference.csv: segments (S, 4) = (x0, y0, x1, y1), m.

    The segments do not form one chain: (3.24, 0.9) -> (4.81, 0.9) is a spur,
    and the next segment starts again at (3.24, 0.9).
    """
    path = _path(src, PATH_REFERENCE_CSV)
    cols = _read_columns(path)
    _need(cols, ("x0", "y0", "x1", "y1"), path)
    return np.stack([cols["x0"], cols["y0"], cols["x1"], cols["y1"]], axis=1)


def _session_starts(path: Path) -> np.ndarray:
    """Rows where the data set's own row index restarts (a new recording session): (S,) ints, first is 0."""
    idx = _read_columns(path).get("")
    if idx is None or len(idx) == 0:
        return np.array([0])
    return np.concatenate([[0], np.flatnonzero(np.diff(idx) <= 0) + 1])


# --------------------------------------------------------------------------- LOS / NLOS from geometry


def _walls_of(site_or_walls) -> np.ndarray:
    if isinstance(site_or_walls, Site):
        return site_or_walls.walls_array()
    return np.asarray(site_or_walls, dtype=float).reshape(-1, 4)


def geometric_labels(site_or_walls, tag_xy, anchors_xy=None) -> np.ndarray:
    """Walls crossed by each anchor-tag link in the floor plane: int (M, K).

    site_or_walls: a :class:`~blepos.wire.site.Site` or wall segments (W, 4), m;
    tag_xy: (M, 2), m; anchors_xy: (K, 2) (or (K, 3), z ignored), m, default
    the site's anchors. A link is NLOS when the count is >= 1 (crossing rule of
    :mod:`blepos.core.geometry`). With this data set's walls an interior wall counts
    2 (both faces are drawn).
    """
    walls = _walls_of(site_or_walls)
    if anchors_xy is None:
        if not isinstance(site_or_walls, Site):
            raise ValueError("anchors_xy is needed when walls are given as an array")
        anchors_xy = site_or_walls.anchor_positions()
    tag_xy = np.asarray(tag_xy, dtype=float).reshape(-1, 2)
    anchors_xy = np.asarray(anchors_xy, dtype=float)[:, :2]
    return geometry.walls_crossed(tag_xy[:, None, :], anchors_xy[None, :, :], walls)


def los_share_per_anchor(walls_crossed, heard=None) -> np.ndarray:
    """Share of LOS links (0 walls crossed) per anchor: (K,) in [0, 1], NaN for an anchor with no link.

    walls_crossed: int (M, K) from :func:`geometric_labels`; heard: bool (M, K),
    count only the links where the anchor heard the tag (default: all).
    """
    crossed = np.asarray(walls_crossed)
    mask = np.ones(crossed.shape, dtype=bool) if heard is None else np.asarray(heard, dtype=bool)
    n = mask.sum(axis=0)
    los = ((crossed == 0) & mask).sum(axis=0)
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(n > 0, los / np.maximum(n, 1), np.nan)


# --------------------------------------------------------------------------- site


def build_site(src: str | Path, *, wall_attenuation_db: float = DEFAULT_WALL_ATTENUATION_DB) -> Site:
    """The blepos site of the flat: gateway mode, anchors a1..a6 with z, walls from layout.csv.

    Each layout edge is one ``Wall`` with ``wall_attenuation_db / 2`` (an
    interior wall is drawn as two faces). Bounds: the walls' bounding box grown
    by 0.5 m. ``receiver_height_m`` is the tag height, 1.3 m.
    """
    if not (0.0 <= wall_attenuation_db <= 200.0):
        raise ValueError(f"wall_attenuation_db must be in [0, 200] dB, got {wall_attenuation_db}")
    src = Path(src)
    ids, xyz = load_anchors(src)
    segs = load_walls(src)
    per_face_db = wall_attenuation_db / 2.0
    walls = tuple(
        Wall(x1_m=a, y1_m=b, x2_m=c, y2_m=d, attenuation_db=per_face_db, kind="layout-face")
        for a, b, c, d in segs.tolist()
    )
    lo = segs.reshape(-1, 2).min(axis=0) - BOUNDS_MARGIN_M
    hi = segs.reshape(-1, 2).max(axis=0) + BOUNDS_MARGIN_M
    anchors = tuple(
        Anchor(id=i, x_m=float(x), y_m=float(y), z_m=float(z), role="gateway") for i, (x, y, z) in zip(ids, xyz)
    )
    n_poly = len(load_layout(src))
    description = (
        "Fully furnished flat of the Kolakowski (2021) BLE RSS data set. Gateway mode: anchors a1..a6 "
        f"(anchors.csv ids 1..6 = csv columns rssi_1..rssi_6 = raw *_ble.txt ids {', '.join(map(str, RAW_BLE_IDS))}) "
        f"hear the tag '{TARGET_ID}' carried by a robot at {TAG_HEIGHT_M} m. Walls: the {len(walls)} edges of "
        f"layout.csv ({n_poly} polyline{'s' if n_poly != 1 else ''}; the outline of the free space, so an interior "
        f"wall is two faces), each face {per_face_db:g} dB, i.e. {wall_attenuation_db:g} dB per interior wall "
        "(an assumption: the data set gives no attenuation). Path loss: blepos defaults, not fitted to this flat."
    )
    return Site(
        site_id=SITE_ID,
        name="Kolakowski furnished flat (BLE RSS calibration data set)",
        mode="gateway",
        anchors=anchors,
        bounds=Bounds(xmin_m=float(lo[0]), xmax_m=float(hi[0]), ymin_m=float(lo[1]), ymax_m=float(hi[1])),
        walls=walls,
        receiver_height_m=TAG_HEIGHT_M,
        attribution=ATTRIBUTION,
        description=description,
    )


# --------------------------------------------------------------------------- recordings


def _anchor_meta() -> dict[str, Any]:
    return {
        aid: {"csv_column": col, "anchors_csv_id": k + 1, "raw_ble_id": raw}
        for k, (aid, col, raw) in enumerate(zip(ANCHOR_IDS, RSSI_COLUMNS, RAW_BLE_IDS))
    }


def _write_track(
    out: Path,
    t_s: np.ndarray,
    xy: np.ndarray | None,
    rssi: np.ndarray,
    *,
    description: str,
    meta: dict[str, Any],
) -> int:
    """Write one recording: per row, the truth pose (if any), then one gateway scan per anchor that heard.

    Returns the number of scans written.
    """
    n_scans = 0
    with RecordingWriter(out, site_id=SITE_ID, attribution=ATTRIBUTION, description=description, meta=meta) as w:
        for i in range(len(t_s)):
            t = float(t_s[i])
            if xy is not None:
                w.write_truth(TARGET_ID, t_s=t, x_m=float(xy[i, 0]), y_m=float(xy[i, 1]), z_m=TAG_HEIGHT_M)
            for k, aid in enumerate(ANCHOR_IDS):
                r = rssi[i, k]
                if np.isnan(r):
                    continue
                w.write_scan(
                    ScanReport(
                        source_id=aid,
                        kind="gateway",
                        t_s=t,
                        seq=i,
                        readings=(ScanReading(id=TARGET_ID, rssi_dbm=float(r)),),
                        site_id=SITE_ID,
                    )
                )
                n_scans += 1
    return n_scans


def _track_meta(src_file: str, t_s: np.ndarray, rssi: np.ndarray, **extra: Any) -> dict[str, Any]:
    return {
        "dataset": "kolakowski_ble_calib2021",
        "doi": DOI,
        "source_file": src_file,
        "target_id": TARGET_ID,
        "tag_height_m": TAG_HEIGHT_M,
        "rows": int(len(t_s)),
        "seq": "row number in source_file (0-based); one scan per anchor that heard the tag in that row",
        "anchors": _anchor_meta(),
        "readings_per_anchor": {aid: int(n) for aid, n in zip(ANCHOR_IDS, (~np.isnan(rssi)).sum(axis=0))},
        "t_s": "unix time, s (ts ns / 1e9, rounded to 1 us)",
        **extra,
    }


def missing_files(src_dir: str | Path) -> list[str]:
    """Required files (:data:`REQUIRED_FILES`) absent from ``src_dir``."""
    src = Path(src_dir)
    return [f for f in REQUIRED_FILES if not (src / f).is_file()]


def _attribution_md(src: Path, what: list[str]) -> str:
    parts = [
        "# Attribution",
        "",
        ATTRIBUTION,
        "",
        "Files derived here (by `blepos import kolakowski`, blepos.tools.datasets.kolakowski):",
        "",
        *[f"- {w}" for w in what],
        "",
    ]
    found = False
    for name in NOTICE_FILES:
        p = src / name
        if p.is_file():
            found = True
            parts += [f"## {name} of the source data set (verbatim)", "", p.read_text(encoding="utf-8").rstrip(), ""]
    if not (src / "LICENSE.md").is_file():
        parts += [f"Licence: Creative Commons Attribution 4.0 International, {LICENSE_URL}", ""]
    if not found:
        parts += [f"(no notice files found in {src.name}/)", ""]
    return "\n".join(parts)


def import_kolakowski(
    src_dir: str | Path,
    out_dir: str | Path,
    *,
    wall_attenuation_db: float = DEFAULT_WALL_ATTENUATION_DB,
    progress: Callable[[str], None] | None = None,
) -> dict[str, Path]:
    """Convert the data set into blepos files in ``out_dir`` (created if needed).

    Writes ``site.json``, ``calibration.jsonl.gz`` and ``robot.jsonl.gz``
    (gateway scans and truth poses of ``"tag"``), ``walk.jsonl.gz`` (scans;
    the reference path in the header's ``meta``) and ``ATTRIBUTION.md`` (the
    attribution and the data set's SOURCE/README/LICENSE text). Returns
    ``{"site", "calibration", "robot", "walk", "attribution"}`` -> path.
    Raises :class:`DatasetError` when ``src_dir`` lacks a required file.
    """
    say = progress or (lambda _msg: None)
    src = Path(src_dir)
    if not src.is_dir():
        raise DatasetError(f"{src}: not a directory")
    missing = missing_files(src)
    if missing:
        raise DatasetError(f"{src}: not the Kolakowski data set, missing {', '.join(missing)}")
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    paths = {
        "site": out / "site.json",
        "calibration": out / "calibration.jsonl.gz",
        "robot": out / "robot.jsonl.gz",
        "walk": out / "walk.jsonl.gz",
        "attribution": out / "ATTRIBUTION.md",
    }

    site = build_site(src, wall_attenuation_db=wall_attenuation_db)
    save_site(site, paths["site"])
    say(f"site: {len(site.anchors)} anchors, {len(site.walls)} walls -> {paths['site']}")

    t, xy, rssi = load_track(src / CALIBRATION_CSV)
    starts = _session_starts(src / CALIBRATION_CSV)
    ends = np.append(starts[1:], len(t))
    sessions = [
        {"first_row": int(a), "rows": int(b - a), "t_start_s": float(t[a]), "t_end_s": float(t[b - 1])}
        for a, b in zip(starts, ends)
    ]
    n = _write_track(
        paths["calibration"], t, xy, rssi,
        description=(
            f"Calibration: the robot stops at {len(t):,} points in {len(sessions)} sessions; "
            "true tag positions from LiDAR SLAM."
        ),
        meta=_track_meta(CALIBRATION_CSV, t, rssi, sessions=sessions),
    )
    say(f"calibration: {len(t)} rows, {n} scans -> {paths['calibration']}")

    t, xy, rssi = load_track(src / ROBOT_CSV)
    n = _write_track(
        paths["robot"], t, xy, rssi,
        description=(
            f"Robot test track: the robot moves along a path for {t[-1] - t[0]:.0f} s; "
            "one row per 1/3 s (some rows absent), true positions."
        ),
        meta=_track_meta(ROBOT_CSV, t, rssi),
    )
    say(f"robot: {len(t)} rows, {n} scans -> {paths['robot']}")

    t, _, rssi = load_track(src / WALK_CSV)
    ref = load_reference_path(src)
    breaks = [int(i) for i in np.flatnonzero(np.any(ref[1:, :2] != ref[:-1, 2:], axis=1)) + 1]
    n = _write_track(
        paths["walk"], t, None, rssi,
        description="Walk: a person carries the tag along a reference path; no per-sample positions.",
        meta=_track_meta(
            WALK_CSV, t, rssi,
            reference_path_source=PATH_REFERENCE_CSV,
            reference_path_segments_m=ref.tolist(),
            reference_path_note=(
                "segments (x0, y0, x1, y1), m; indices in reference_path_chain_breaks start away from the "
                "previous segment's end (the path branches: a spur, then back)"
            ),
            reference_path_chain_breaks=breaks,
        ),
    )
    say(f"walk: {len(t)} rows, {n} scans -> {paths['walk']}")

    what = [
        f"{p.name}: from {s}" for p, s in (
            (paths["site"], f"{ANCHORS_CSV}, {LAYOUT_CSV} (assumed {wall_attenuation_db:g} dB per interior wall)"),
            (paths["calibration"], CALIBRATION_CSV),
            (paths["robot"], ROBOT_CSV),
            (paths["walk"], f"{WALK_CSV}, {PATH_REFERENCE_CSV}"),
        )
    ]
    paths["attribution"].write_text(_attribution_md(src, what), encoding="utf-8")
    say(f"attribution -> {paths['attribution']}")
    return paths


def fixture_path(name: str) -> Path:
    """Path of a bundled copy of the importer's output: ``name`` in :data:`FIXTURES` (site, robot, calibration)."""
    if name not in FIXTURES:
        raise KeyError(f"no bundled fixture {name!r}; choose from {', '.join(FIXTURES)}")
    return Path(__file__).resolve().parents[2] / "data" / FIXTURES[name]  # shared/blepos/data


def write_fixtures(src_dir: str | Path, data_dir: str | Path, work_dir: str | Path) -> dict[str, Path]:
    """Regenerate the bundled fixtures: import ``src_dir`` into ``work_dir``, copy :data:`FIXTURES` to ``data_dir``."""
    paths = import_kolakowski(src_dir, work_dir)
    data = Path(data_dir)
    data.mkdir(parents=True, exist_ok=True)
    out = {}
    for key, name in FIXTURES.items():
        out[key] = data / name
        out[key].write_bytes(paths[key].read_bytes())
    return out


# --------------------------------------------------------------------------- summary and CLI


def summarize(src_dir: str | Path, site: Site | None = None) -> dict[str, Any]:
    """Counts and LOS shares of the data set (for the CLI and for reports).

    Returns ``{"layout": ..., "bounds": ..., "tracks": {name: {"rows", "readings_per_anchor",
    "los_share_per_anchor"}}}``; LOS shares over heard links, None for the walk (no positions).
    """
    src = Path(src_dir)
    site = site or build_site(src)
    polys = load_layout(src)
    closed = [bool(np.array_equal(p[0], p[-1])) for p in polys]
    walls = site.walls_array()
    axis_aligned = bool(np.all((walls[:, 0] == walls[:, 2]) | (walls[:, 1] == walls[:, 3])))
    tracks: dict[str, Any] = {}
    for name, rel in (("calibration", CALIBRATION_CSV), ("robot", ROBOT_CSV), ("walk", WALK_CSV)):
        t, xy, rssi = load_track(src / rel)
        heard = ~np.isnan(rssi)
        share = None
        if xy is not None:
            share = dict(zip(ANCHOR_IDS, los_share_per_anchor(geometric_labels(site, xy), heard).tolist()))
        tracks[name] = {
            "rows": int(len(t)),
            "duration_s": float(t[-1] - t[0]),
            "readings_per_anchor": dict(zip(ANCHOR_IDS, heard.sum(axis=0).tolist())),
            "los_share_per_anchor": share,
        }
    return {
        "layout": {
            "polylines": len(polys),
            "vertices": [len(p) for p in polys],
            "closed": closed,
            "walls": len(walls),
            "axis_aligned": axis_aligned,
        },
        "bounds": site.bounds.model_dump(),
        "tracks": tracks,
    }


def _print_summary(s: dict[str, Any], file=None) -> None:
    file = file or sys.stdout  # looked up at call time (tests capture it)
    lay = s["layout"]
    shape = ", ".join(f"{v} vertices {'closed' if c else 'open'}" for v, c in zip(lay["vertices"], lay["closed"]))
    print(f"layout.csv: {lay['polylines']} polyline(s) ({shape}); {lay['walls']} walls"
          f"{', all axis-aligned' if lay['axis_aligned'] else ''}", file=file)
    b = s["bounds"]
    print(f"bounds: x [{b['xmin_m']:g}, {b['xmax_m']:g}] m, y [{b['ymin_m']:g}, {b['ymax_m']:g}] m", file=file)
    print(f"{'track':12s} {'rows':>5s}  " + "  ".join(f"{a:>5s}" for a in ANCHOR_IDS), file=file)
    for name, tr in s["tracks"].items():
        print(f"{name:12s} {tr['rows']:5d}  " + "  ".join(f"{tr['readings_per_anchor'][a]:5d}" for a in ANCHOR_IDS)
              + "   readings per anchor", file=file)
        if tr["los_share_per_anchor"] is not None:
            print(f"{'':12s} {'':5s}  " + "  ".join(f"{tr['los_share_per_anchor'][a]:5.2f}" for a in ANCHOR_IDS)
                  + "   LOS share of heard links (0 walls crossed)", file=file)


def main(argv: list[str] | None = None) -> int:
    """``blepos import kolakowski DIR --out OUT``: convert the data set, print a summary."""
    parser = argparse.ArgumentParser(formatter_class=DefaultsHelpFormatter, 
        prog="blepos import kolakowski",
        description="Convert the Kolakowski BLE RSS calibration data set (doi:10.5281/zenodo.5457591, CC BY 4.0) "
        "into a blepos site file and recordings.",
    )
    parser.add_argument("dir", type=Path, help="the data set directory (anchors.csv, layout.csv, calibration/, tests/)")
    parser.add_argument("--out", type=Path, required=True, help="output directory (created if needed)")
    parser.add_argument(
        "--wall-attenuation-db", type=float, default=DEFAULT_WALL_ATTENUATION_DB,
        help="assumed loss per interior wall, dB (default %(default)s; the data set gives none)",
    )
    args = parser.parse_args(argv)
    src: Path = args.dir
    if not src.is_dir():
        parser.error(f"{src}: not a directory")
    missing = missing_files(src)
    if missing:
        parser.error(
            f"{src} does not look like the Kolakowski data set: missing {', '.join(missing)} "
            "(get it from doi:10.5281/zenodo.5457591 or github.com/marckolak/ble-rss-fingerprints-calib2021)"
        )
    try:
        paths = import_kolakowski(
            src, args.out, wall_attenuation_db=args.wall_attenuation_db, progress=lambda m: print(m, flush=True)
        )
        from blepos.wire.site import load_site

        _print_summary(summarize(src, load_site(paths["site"])))
    except (DatasetError, ValueError, OSError) as exc:
        print(f"blepos import kolakowski: error: {exc}", file=sys.stderr)
        return 1
    return 0

