"""What the dashboard knows, kept apart from Zenoh and HTTP (pure, thread-safe, unit-testable).

- :class:`Inbox`: Zenoh callbacks drop raw samples here, **latest wins per key**
  (a pose that is replaced before it was decoded is only counted), and never
  block: one dict assignment under a lock.
- :class:`DashboardState`: the decoded view: per target the latest pose, its
  2-sigma ellipse and a short trail, the truth when someone publishes it
  (``truth/{target}``: a replayed recording, marked waypoints) and the
  estimate's error against it over time; the classifier model's metadata; service
  health from liveliness tokens; the latest rejection report of each service.
  Readers (HTTP handlers) get plain JSON-ready dicts.
- :func:`apply_samples`: decode a batch taken from the inbox into the state;
  undecodable payloads are counted by reason and returned for reporting.
"""

from __future__ import annotations

import functools
import math
import threading
from collections import OrderedDict, deque
from dataclasses import dataclass
from typing import Any

from blepos.engine.spec import parse_spec
from blepos.wire import codec
from blepos.wire.keys import KeyParseError, Keys
from blepos.wire.schemas import BeaconHealth, ClassifierModelInfo, ErrorReport, PoseEstimate, SelfCalEstimate, TruthPosition
from blepos.wire.site import Site

__all__ = ["DashboardState", "Inbox", "RawSample", "apply_samples", "ellipse_2sigma", "site_json"]

@functools.lru_cache(maxsize=64)
def uses_classifier(spec: str | None) -> bool | None:
    """Whether the filter spec a pose names weighs readings by the classifier (None: a spec this build does not
    know), so that the map can tell "the spec uses no classifier" from "the classifier was silent"."""
    try:
        return bool(parse_spec(spec).uses_classifier) if spec else None
    except (ValueError, TypeError):
        return None


SIGMA_SCALE = 2.0
"""Ellipse scale: the 2-sigma ellipse of a 2-D Gaussian holds 1 - exp(-2) = 86.5 % of its mass."""


def ellipse_2sigma(cov_xy_m2, k: float = SIGMA_SCALE) -> tuple[float, float, float]:
    """Semi-axes and orientation of the k-sigma ellipse of a 2x2 covariance, m^2.

    Returns (a_m, b_m, angle_rad): a >= b >= 0 the semi-major and semi-minor
    axes, k * sqrt(eigenvalue), and the angle of the major axis from +x,
    counter-clockwise, in (-pi/2, pi/2]. Closed form of the symmetric 2x2
    eigenproblem: lambda = (s +/- sqrt(((c_xx - c_yy) / 2)^2 + c_xy^2)),
    s = (c_xx + c_yy) / 2, major-axis angle 0.5 atan2(2 c_xy, c_xx - c_yy).
    """
    (cxx, cxy), (_, cyy) = cov_xy_m2
    s = 0.5 * (cxx + cyy)
    r = math.hypot(0.5 * (cxx - cyy), cxy)
    lam1, lam2 = s + r, max(s - r, 0.0)
    angle = 0.5 * math.atan2(2.0 * cxy, cxx - cyy)
    return k * math.sqrt(max(lam1, 0.0)), k * math.sqrt(lam2), angle


@dataclass(frozen=True)
class RawSample:
    """One sample as the Zenoh callback saw it. kind: pose | model | errors | alive."""

    kind: str
    key: str
    payload: bytes
    encoding: str
    t_recv_s: float


class Inbox:
    """Latest-wins mailbox between Zenoh callbacks (any thread) and one decoding worker.

    ``put`` replaces a not-yet-taken sample of the same (kind, key) and counts
    it in ``replaced``; ``take`` returns everything in arrival order of keys.
    Samples of the kinds in ``keep_every`` (the truth, which the error plot
    interpolates) are all kept, up to ``max_kept`` waiting (beyond, the oldest
    go, counted in ``replaced``).
    """

    def __init__(self, keep_every=("truth",), max_kept: int = 10_000) -> None:
        self._lock = threading.Lock()
        self._items: OrderedDict[tuple, RawSample] = OrderedDict()
        self._ready = threading.Event()
        self.keep_every = frozenset(keep_every)
        self.max_kept = max_kept
        self._kept = 0
        self.put_count = 0
        self.replaced = 0

    def put(self, sample: RawSample) -> None:
        k = (sample.kind, sample.key)
        with self._lock:
            self.put_count += 1
            if sample.kind in self.keep_every:
                self._items[(*k, self.put_count)] = sample
                self._kept += 1
                if self._kept > self.max_kept:
                    old = next(key for key in self._items if len(key) == 3)
                    del self._items[old]
                    self._kept -= 1
                    self.replaced += 1
                self._ready.set()
                return
            if k in self._items:
                self.replaced += 1
                # liveliness changes keep their order; for data the newest simply wins
                self._items.move_to_end(k)
            self._items[k] = sample
        self._ready.set()

    def take(self, timeout_s: float) -> list[RawSample]:
        """Wait up to ``timeout_s`` for samples; return (and remove) all of them."""
        self._ready.wait(timeout_s)
        with self._lock:
            items = list(self._items.values())
            self._items.clear()
            self._kept = 0
            self._ready.clear()
        return items


@dataclass
class _Target:
    pose: dict
    trail: deque
    version: int
    t_recv_s: float
    pending: deque = None  # (t_s, x, y) of poses whose truth is not known yet
    errors: deque = None  # (t_s, error_m) against the truth
    trail_t: deque = None  # t_s of the trail's poses

    def __post_init__(self) -> None:
        self.pending = deque(maxlen=ERROR_POINTS)
        self.errors = deque(maxlen=ERROR_POINTS)
        self.trail_t = deque(maxlen=self.trail.maxlen)


ERROR_POINTS = 600
"""Error points kept per target (a minute at 10 poses a second)."""
TRUTH_POINTS = 2000
"""Truth positions kept per target to interpolate the truth at a pose's time."""

class DashboardState:
    """The dashboard's view of one site. All methods take the lock; reads return copies.

    trail_points: poses kept per target for the trail; forget_after_s: a
    target without a pose for this long (wall clock) is dropped;
    expected_services: shown as down until a token of theirs appears.
    """

    def __init__(self, site: Site, keys: Keys, *, trail_points: int = 40, forget_after_s: float = 300.0,
                 max_targets: int = 10_000, expected_services=("ingest", "classifier", "localizer")):
        self.site = site
        self.keys = keys
        self.trail_points = trail_points
        self.forget_after_s = forget_after_s
        self.max_targets = max_targets
        self.expected_services = tuple(expected_services)
        self._lock = threading.Lock()
        self._version = 0
        self._targets: OrderedDict[str, _Target] = OrderedDict()  # LRU by update
        self._removed: OrderedDict[str, int] = OrderedDict()  # target -> version it was removed at
        self._model: dict | None = None
        self._model_version = 0
        self._alive: dict[str, dict[str, float]] = {}  # service -> instance -> since (wall)
        self._last_seen: dict[str, float] = {}  # service -> wall time its last token went away
        self._errors: dict[str, dict] = {}  # service -> latest report summary
        self._beacons: dict[str, dict] = {}  # anchor -> latest BeaconHealth (localizer)
        self._truth: OrderedDict[str, deque] = OrderedDict()  # target -> (t_s, x, y), time order; LRU
        self._selfcal: dict[str, dict] = {}  # localizer instance -> its latest SelfCalEstimate
        self._health_version = 0
        self.counts = {"poses": 0, "models": 0, "alive_events": 0, "error_reports": 0, "rejected": 0,
                       "beacon_health": 0, "truth": 0, "selfcal": 0}
        self.rejected_by_reason: dict[str, int] = {}

    # ------------------------------------------------------------ updates
    def _bump(self) -> int:
        self._version += 1
        return self._version

    def apply_pose(self, pose: PoseEstimate, t_recv_s: float) -> None:
        a, b, angle = ellipse_2sigma(pose.cov_xy_m2)
        d = pose.model_dump(mode="json")
        d["ellipse"] = {"a_m": a, "b_m": b, "angle_rad": angle, "sigma": SIGMA_SCALE}
        d["uses_classifier"] = uses_classifier(pose.spec)
        with self._lock:
            self.counts["poses"] += 1
            v = self._bump()
            t = self._targets.get(pose.target_id)
            if t is None:
                t = self._targets[pose.target_id] = _Target(d, deque(maxlen=self.trail_points), v, t_recv_s)
                self._removed.pop(pose.target_id, None)
                while len(self._targets) > self.max_targets:
                    old, _ = self._targets.popitem(last=False)
                    self._removed[old] = v
            elif pose.t_s < t.pose["t_s"]:
                return  # an older epoch arriving late: the latest stays
            t.pose, t.version, t.t_recv_s = d, v, t_recv_s
            t.trail.append((pose.x_m, pose.y_m))
            t.trail_t.append(pose.t_s)
            t.pending.append((pose.t_s, pose.x_m, pose.y_m))
            self._resolve(pose.target_id, t)
            self._targets.move_to_end(pose.target_id)

    def apply_truth(self, truth: TruthPosition) -> None:
        """Where a target really is: kept to draw it and to score the poses around its time."""
        with self._lock:
            self.counts["truth"] += 1
            tr = self._truth.get(truth.target_id)
            if tr is None or (tr and truth.t_s < tr[-1][0] - 1.0):  # new, or time went back (a replay loop)
                tr = self._truth[truth.target_id] = deque(maxlen=TRUTH_POINTS)
            elif tr and truth.t_s < tr[-1][0]:
                return  # slightly out of order: the newer one stays
            tr.append((truth.t_s, truth.x_m, truth.y_m))
            self._truth.move_to_end(truth.target_id)
            while len(self._truth) > self.max_targets:
                self._truth.popitem(last=False)
            t = self._targets.get(truth.target_id)
            if t is not None:
                self._resolve(truth.target_id, t)
                t.version = self._bump()

    def _resolve(self, target: str, t: _Target) -> None:
        """Score the target's pending poses that the truth now covers (linear interpolation in time); a
        pose before the truth's span, or after a gap over 2 s in it, is dropped unscored."""
        tr = self._truth.get(target)
        if not tr:
            return
        while t.pending:
            ts, x, y = t.pending[0]
            if ts > tr[-1][0]:
                break
            t.pending.popleft()
            if ts < tr[0][0]:
                continue
            i = _bisect_t(tr, ts)
            t0, x0, y0 = tr[i]
            t1, x1, y1 = tr[min(i + 1, len(tr) - 1)]
            if t1 - t0 > 2.0:
                continue
            w = 0.0 if t1 <= t0 else (ts - t0) / (t1 - t0)
            t.errors.append((ts, math.hypot(x - (x0 + w * (x1 - x0)), y - (y0 + w * (y1 - y0)))))

    def apply_model(self, info: ClassifierModelInfo) -> None:
        d = info.model_dump(mode="json", exclude={"surface"})
        with self._lock:
            self.counts["models"] += 1
            self._model = d
            self._model_version = self._bump()

    def apply_alive(self, key: str, alive: bool, t_s: float) -> None:
        """A liveliness token ``{prefix}/{site}/alive/{service}/{instance}`` appeared or went away."""
        try:
            kind, (service, instance) = self.keys.parse(key)
        except (KeyParseError, ValueError):
            return
        with self._lock:
            self.counts["alive_events"] += 1
            inst = self._alive.setdefault(service, {})
            if alive:
                inst.setdefault(instance, t_s)
            elif inst.pop(instance, None) is not None and not inst:
                self._last_seen[service] = t_s
            self._health_version = self._bump()

    def apply_error(self, rep: ErrorReport) -> None:
        with self._lock:
            self.counts["error_reports"] += 1
            self._errors[rep.service] = {"count_rejected_total": rep.count_rejected_total,
                                         "last_reason": rep.reason_code, "last_detail": rep.detail, "t_s": rep.t_s}
            self._health_version = self._bump()

    def apply_beacon(self, h: BeaconHealth) -> None:
        """The localizer's health report of one anchor (the newest wins)."""
        self._keep_newest(self._beacons, h.anchor_id, h, "beacon_health")

    def apply_selfcal(self, est: SelfCalEstimate) -> None:
        """What a localizer's self-calibration learned (the newest of each instance wins)."""
        self._keep_newest(self._selfcal, est.instance_id, est, "selfcal")

    def _keep_newest(self, store: dict, key: str, msg, count: str) -> None:
        """``store[key]`` = msg as JSON unless the one kept is newer (t_s); counted in ``counts[count]``."""
        with self._lock:
            self.counts[count] += 1
            old = store.get(key)
            if old is not None and msg.t_s < old["t_s"]:
                return
            store[key] = msg.model_dump(mode="json")
            self._health_version = self._bump()

    def reject(self, reason: str) -> None:
        with self._lock:
            self.counts["rejected"] += 1
            self.rejected_by_reason[reason] = self.rejected_by_reason.get(reason, 0) + 1

    def forget_idle(self, now_s: float) -> list[str]:
        """Drop targets without a pose for ``forget_after_s``; returns their ids."""
        with self._lock:
            gone = [tid for tid, t in self._targets.items() if now_s - t.t_recv_s > self.forget_after_s]
            for tid in gone:
                del self._targets[tid]
                self._removed[tid] = self._bump()
            while len(self._removed) > self.max_targets:
                self._removed.popitem(last=False)
        return gone

    # ------------------------------------------------------------ reads
    @property
    def version(self) -> int:
        with self._lock:
            return self._version

    def poses(self, since: int = 0, now_s: float | None = None) -> dict:
        """Targets updated after version ``since`` (all with 0), targets removed since, the version now.

        Each target: the PoseEstimate fields, ``ellipse`` {a_m, b_m, angle_rad, sigma},
        ``trail`` [[x_m, y_m], ...] (oldest first, the latest pose last), ``age_s``
        (wall time since it arrived, when ``now_s`` is given); with truth: ``truth``
        {t_s, x_m, y_m} (the latest), ``truth_trail`` [[x_m, y_m], ...] over the
        pose trail's time span, and ``errors`` [[t_s, error_m], ...].
        """
        with self._lock:
            out = []
            for tid, t in self._targets.items():
                if t.version > since:
                    d = dict(t.pose)
                    d["trail"] = [list(p) for p in t.trail]
                    d["version"] = t.version
                    tr = self._truth.get(tid)
                    if tr:
                        ts, x, y = tr[-1]
                        d["truth"] = {"t_s": ts, "x_m": x, "y_m": y}
                        d["truth_trail"] = [[px, py] for pt, px, py in tr if pt >= t.trail_t[0]]
                        d["errors"] = [list(e) for e in t.errors]
                    if now_s is not None:
                        d["age_s"] = max(0.0, now_s - t.t_recv_s)
                    out.append(d)
            removed = [tid for tid, v in self._removed.items() if v > since]
            return {"version": self._version, "targets": out, "removed": removed}

    def model(self) -> dict | None:
        """The latest ClassifierModelInfo without its surface, or None."""
        with self._lock:
            return dict(self._model) if self._model is not None else None

    def model_version_counter(self) -> int:
        with self._lock:
            return self._model_version

    def health_version(self) -> int:
        with self._lock:
            return self._health_version

    def health(self, now_s: float) -> dict:
        """Services (alive from liveliness tokens), their latest rejection totals, this dashboard's counters."""
        with self._lock:
            names = sorted(set(self.expected_services) | set(self._alive) | set(self._errors))
            services = []
            for name in names:
                inst = self._alive.get(name, {})
                services.append({
                    "service": name, "alive": bool(inst), "instances": sorted(inst),
                    "up_s": (now_s - min(inst.values())) if inst else None,
                    "down_since_s": None if inst else self._last_seen.get(name),
                    "errors": self._errors.get(name),
                })
            return {"site_id": self.keys.site, "services": services, "targets": len(self._targets),
                    "beacons": {a: dict(b) for a, b in sorted(self._beacons.items())},
                    "selfcal": {i: dict(e) for i, e in sorted(self._selfcal.items())},
                    "counts": dict(self.counts), "rejected_by_reason": dict(self.rejected_by_reason)}


_DECODERS = {"pose": PoseEstimate, "model": ClassifierModelInfo, "errors": ErrorReport, "health": BeaconHealth,
             "truth": TruthPosition, "selfcal": SelfCalEstimate}


def _bisect_t(tr: deque, t_s: float) -> int:
    """The index of the last truth point at or before t_s (tr sorted by time, tr[0] at or before t_s)."""
    lo, hi = 0, len(tr) - 1
    while lo < hi:
        mid = (lo + hi + 1) // 2
        if tr[mid][0] <= t_s:
            lo = mid
        else:
            hi = mid - 1
    return lo


def apply_samples(state: DashboardState, samples: list[RawSample]) -> list[tuple[RawSample, codec.DecodeError]]:
    """Decode samples into ``state``; returns the ones that failed, with the error (counted by reason)."""
    failed = []
    for s in samples:
        if s.kind == "alive":
            state.apply_alive(s.key, s.payload == b"1", s.t_recv_s)
            continue
        try:
            msg = codec.decode(_DECODERS[s.kind], s.payload, s.encoding)
        except codec.DecodeError as exc:
            state.reject(exc.reason_code)
            failed.append((s, exc))
            continue
        if isinstance(msg, PoseEstimate):
            if not s.key.endswith("/" + msg.target_id):
                exc = codec.DecodeError("schema", f"pose of {msg.target_id!r} on key {s.key!r}: "
                                                  "publish a pose on pose/{target_id}")
                state.reject(exc.reason_code)
                failed.append((s, exc))
                continue
            state.apply_pose(msg, s.t_recv_s)
        elif isinstance(msg, ClassifierModelInfo):
            state.apply_model(msg)
        elif isinstance(msg, BeaconHealth):
            state.apply_beacon(msg)
        elif isinstance(msg, TruthPosition):
            state.apply_truth(msg)
        elif isinstance(msg, SelfCalEstimate):
            state.apply_selfcal(msg)
        else:
            state.apply_error(msg)
    return failed


def site_json(site: Site, keys: Keys) -> dict[str, Any]:
    """The site as the page draws it: the site file's fields plus the key base."""
    d = site.model_dump(mode="json")
    d["key_base"] = keys.base
    return d
