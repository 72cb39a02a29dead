"""The services' handlers offline, on a recording: what `blepos eval`, `blepos train` and the experiments run
instead of the bus. Each function feeds messages to the same handler class the service runs, so an offline
result is the live result."""

from __future__ import annotations

import numpy as np

from blepos.engine.fit import CalibTrack
from blepos.engine.los_training import LabelledReadings, link_geometry
from blepos.engine.model import LosModel
from blepos.runtime.messages import Incoming
from blepos.runtime.classifier import ClassifierHandler
from blepos.runtime.ingest import IngestHandler, IngestSettings
from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings
from blepos.wire import codec
from blepos.wire.keys import Keys
from blepos.wire.recording import Recording, read_recording
from blepos.wire.schemas import LosObservations, Observations, PoseEstimate
from blepos.wire.site import Site

__all__ = ["annotate_offline", "calib_track", "ingest_offline", "localize_offline", "readings_from_recording",
           "window_mean_times"]

SESSION_GAP_S = 10.0
"""A gap longer than this between a calibration's epochs starts a new session (a fold of its own)."""


def ingest_offline(rec: Recording, site: Site, keys: Keys, **ingest_kw) -> tuple[list[Observations], int]:
    """Run the ingest handler over a recording's scans; returns (obs in emission order, rejected readings)."""
    h = IngestHandler(site, keys, IngestSettings(max_future_s=None, **ingest_kw))
    outs = []
    for scan in rec.scans:
        item = Incoming(keys.scan(scan.source_id), codec.encode(scan), codec.ENCODING_MSGPACK, scan.t_s)
        outs += h.handle([item], scan.t_s)
    outs += h.tick(float("inf"))
    obs = [o.message for o in outs if isinstance(o.message, Observations)]
    return obs, int(h.counters()["readings_rejected"])


def annotate_offline(obs: list[Observations], model: LosModel, site: Site, keys: Keys) -> list[LosObservations]:
    h = ClassifierHandler(model, site, keys)
    return [h.annotate(o) for o in obs]


def localize_offline(msgs: list, site: Site, keys: Keys, spec: str | None, seed: int, model=None,
                     learned: list | None = None, **loc_kw) -> list[PoseEstimate]:
    """Run the localizer handler over los (or obs) messages in order (``model``: a loaded
    :class:`blepos.engine.model.Model` whose engine parameters and spec it uses). The handler starts cold,
    as a fresh deployment would; ``learned``: a list to which what its self-calibration learned is
    appended at the end (a :class:`blepos.wire.schemas.SelfCalEstimate`, or None without +selfcal)."""
    h = LocalizerHandler(site, keys, LocalizerSettings(spec=spec, **loc_kw), rng=np.random.default_rng(seed),
                         model=model)
    poses = []
    for m in msgs:
        key = m.key_expr(keys)
        out = h.handle([Incoming(key, codec.encode(m), codec.ENCODING_MSGPACK, m.t_s)], m.t_s)
        # obs fed directly (no los twin) are released by the fallback timer
        out += h.tick(m.t_s + 2 * h.settings.fallback_timeout_s) if isinstance(m, Observations) else []
        poses += [o.message for o in out if isinstance(o.message, PoseEstimate)]
    poses += [o.message for o in h.tick(float("inf")) if isinstance(o.message, PoseEstimate)]
    if learned is not None:
        learned.append(h.selfcal_message())
    return poses


def window_mean_times(rec: Recording, obs: list[Observations], index: dict) -> list[float]:
    """The mean time of the readings behind each obs of ``rec`` (in the ingest's emission order): a window's
    readings are its target's site readings after the target's previous obs, up to its own ``t_s`` (the
    window's last reading); an obs behind its target's previous one (a late scan) is its own scan's time."""
    times: dict[str, list[float]] = {}
    for scan in rec.scans:
        if scan.kind == "receiver":
            n = sum(1 for r in scan.readings if r.id in index)
            if n:
                times.setdefault(scan.source_id, []).extend([scan.t_s] * n)
        elif scan.source_id in index:
            for r in scan.readings:
                times.setdefault(r.id, []).append(scan.t_s)
    cum: dict[str, tuple[np.ndarray, np.ndarray]] = {}
    for target, t in times.items():
        t = np.sort(np.asarray(t, float))
        cum[target] = (t, np.concatenate([[0.0], np.cumsum(t)]))
    last: dict[str, tuple[float, float]] = {}  # target -> (t_s of its previous obs, that obs' mean time)
    out = []
    for o in obs:
        prev = last.get(o.target_id)
        if prev is not None and o.t_s == prev[0]:  # another part of the same window
            out.append(prev[1])
            continue
        if prev is not None and o.t_s < prev[0] or o.target_id not in cum:
            out.append(o.t_s)
            continue
        t, c = cum[o.target_id]
        lo = 0 if prev is None else int(np.searchsorted(t, prev[0], "right"))
        hi = int(np.searchsorted(t, o.t_s, "right"))
        m = (c[hi] - c[lo]) / (hi - lo) if hi > lo else o.t_s
        last[o.target_id] = (o.t_s, float(m))
        out.append(float(m))
    return out


def calib_track(rec, site) -> CalibTrack | None:
    """Epochs with truth from a recording: its scans through the ingest handler (the live windows), each
    paired with the truth at the mean time of its window's readings (:func:`window_mean_times`; the RSSI
    is the window's median, so its last reading's time would lag) and the time between the truth poses
    that bracket it (``truth_gap_s``), else its calib lines that carry
    positions (one epoch per target and time); None when neither gives a position.

    On a site with floors an epoch's floor is its truth's z (:meth:`Site.floor_index`); when the truth
    gives z, epochs without one are left out; when it never does, every epoch counts as the first floor's.
    """
    index = site.anchor_index()
    if not rec.truth or not rec.scans:
        return _calib_lines_track(rec, index)
    obs, _ = ingest_offline(rec, site, Keys(site.site_id))
    floors = len(site.floors) >= 2 and any(np.isfinite(tr.z_m).any() for tr in rec.truth.values())
    rows_t, rows_xy, rows_r, rows_f, rows_gap = [], [], [], [], []
    for o, t_mean in zip(obs, window_mean_times(rec, obs, index)):
        if o.target_id not in rec.truth:
            continue
        xy = rec.truth_at(o.target_id, t_mean)
        if not np.all(np.isfinite(xy)):
            continue
        poses = rec.truth[o.target_id].t_s  # t_mean lies within them (truth_at is finite)
        j = int(np.searchsorted(poses, t_mean, "left"))
        gap = 0.0 if poses[j] == t_mean else float(poses[j] - poses[j - 1])
        if floors:
            z = float(rec.truth[o.target_id].z_at(t_mean))
            if not np.isfinite(z):
                continue
            rows_f.append(int(site.floor_index(z)))
        r = np.full(len(index), np.nan)
        for a, v in zip(o.anchor_ids, o.rssi_dbm):
            if a in index:
                r[index[a]] = v
        rows_t.append(o.t_s)
        rows_xy.append(xy)
        rows_r.append(r)
        rows_gap.append(gap)
    if not rows_t:
        return _calib_lines_track(rec, index)
    return _track(rows_t, rows_xy, rows_r, rows_f if floors else None, rows_gap)


def _calib_lines_track(rec, index: dict) -> CalibTrack | None:
    """Calib lines with true positions as epochs: the readings of one target at one time (each reading's
    t_s, else its line's) form one epoch; a repeated anchor keeps its median."""
    epochs: dict[tuple[str, float], dict] = {}
    for batch in rec.calib:
        for r in batch.readings:
            if r.x_m is None or r.anchor_id not in index:
                continue
            e = epochs.setdefault((batch.target_id, r.t_s if r.t_s is not None else batch.t_s), {"xy": [], "r": {}})
            e["xy"].append((r.x_m, r.y_m))
            e["r"].setdefault(index[r.anchor_id], []).append(r.rssi_dbm)
    if not epochs:
        return None
    rows_t, rows_xy, rows_r = [], [], []
    for (_, t), e in epochs.items():
        row = np.full(len(index), np.nan)
        for k, v in e["r"].items():
            row[k] = float(np.median(v))
        rows_t.append(t)
        rows_xy.append(np.mean(e["xy"], axis=0))
        rows_r.append(row)
    return _track(rows_t, rows_xy, rows_r)


def _track(rows_t, rows_xy, rows_r, rows_floor=None, rows_gap=None) -> CalibTrack:
    t = np.asarray(rows_t, float)
    order = np.argsort(t, kind="stable")
    t, xy, R = t[order], np.asarray(rows_xy)[order], np.asarray(rows_r)[order]
    session = np.concatenate([[0], np.cumsum(np.diff(t) > SESSION_GAP_S)])
    floor = None if rows_floor is None else np.asarray(rows_floor, int)[order]
    gap = None if rows_gap is None else np.asarray(rows_gap, float)[order]
    return CalibTrack(t, xy, R, session.astype(int), floor, gap)


def readings_from_recording(path, site: Site) -> LabelledReadings:
    """Extract labelled readings from a recording's calib lines and/or scans with truth."""
    rec = read_recording(path)
    rows = {k: [] for k in ("anchor_id", "target_id", "t_s", "rssi_dbm", "distance_m", "los", "x", "y")}
    need_geom = []  # row indices whose distance/label comes from geometry

    def add(anchor, target, t, rssi, dist, los, x, y):
        for k, v in zip(rows, (anchor, target, t, rssi, dist, los, x, y)):
            rows[k].append(v)

    anchors = set(site.anchor_ids())
    for batch in rec.calib:
        for r in batch.readings:
            if r.anchor_id not in anchors:
                continue
            x = r.x_m if r.x_m is not None else np.nan
            y = r.y_m if r.y_m is not None else np.nan
            if r.distance_m is None or r.los is None:
                need_geom.append(len(rows["t_s"]))
            add(r.anchor_id, batch.target_id, r.t_s if r.t_s is not None else batch.t_s, r.rssi_dbm,
                np.nan if r.distance_m is None else r.distance_m, r.los, x, y)
    for scan in rec.scans:
        for rd in scan.readings:
            anchor, target = (rd.id, scan.source_id) if scan.kind == "receiver" else (scan.source_id, rd.id)
            if anchor not in anchors or target not in rec.truth:
                continue
            xy = rec.truth_at(target, scan.t_s)
            if not np.all(np.isfinite(xy)):
                continue
            need_geom.append(len(rows["t_s"]))
            add(anchor, target, scan.t_s, rd.rssi_dbm, np.nan, None, float(xy[0]), float(xy[1]))
    if not rows["t_s"]:
        raise ValueError(f"{path}: no labelled readings (need calib lines, or scans with truth poses)")
    xy = np.column_stack([np.asarray(rows["x"], float), np.asarray(rows["y"], float)])
    dist = np.asarray(rows["distance_m"], float)
    los = np.array([bool(v) if v is not None else False for v in rows["los"]])
    label_known = np.array([v is not None for v in rows["los"]])
    if need_geom:
        g = np.asarray(need_geom)
        ok = np.all(np.isfinite(xy[g]), axis=1)
        if not site.walls:  # no walls: every link is LOS, a known distance needs no position
            no_pos = g[~ok & np.isfinite(dist[g])]
            los[no_pos], label_known[no_pos] = True, True
        if not np.all(ok | (np.isfinite(dist[g]) & label_known[g])):
            raise ValueError(f"{path}: readings lack a distance/label and a true position to derive them")
        gg = g[ok]
        d_geo, los_geo = link_geometry(site, np.asarray(rows["anchor_id"])[gg], xy[gg])
        dist[gg] = np.where(np.isfinite(dist[gg]), dist[gg], d_geo)
        los[gg] = np.where(label_known[gg], los[gg], los_geo)
    return LabelledReadings(
        np.asarray(rows["anchor_id"]), np.asarray(rows["target_id"]), np.asarray(rows["t_s"], float),
        np.asarray(rows["rssi_dbm"], float), dist, los, xy,
    )
