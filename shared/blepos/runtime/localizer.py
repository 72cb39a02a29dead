"""Localizer handler: los (or obs, as fallback) -> PoseEstimate per target.

One particle filter per target (:class:`blepos.engine.tracker.Tracker`), created at
the target's first epoch and evicted after ``idle_timeout_s`` without input.
Targets that arrive in the same batch are filtered together.

Scale-out: several localizer instances share the targets of a site, on Zenoh
itself. Each instance holds its liveliness token ``alive/localizer/{id}`` and
watches the others'; a target belongs to the live instance with the highest
rendezvous score ``hash(instance id, target id)`` (highest-random-weight
hashing), so every instance computes the same owner without talking to the
others, and when an instance joins or leaves only the targets it gains or
loses move. Inputs of targets owned by another instance are skipped (counted
``not_owned``); a target handed over is re-initialised by its new owner (global
localisation, as at a first start), its old owner drops its filter.

Fallback: the localizer hears los/** and, when it may need them, obs/**: while
no classifier holds a liveliness token, while no los came for ``obs_watch_s``
(a classifier that is alive but silent), and for ``obs_hold_s`` after either or
after an epoch was filtered unclassified (:meth:`LocalizerHandler.wanted_subscriptions`;
``obs_always`` subscribes all the time). While the classifier keeps up, every
obs would only be the twin of a los: not receiving them spares one message per
scan (a Zenoh delivery and a callback, a sizeable share of the localizer's CPU). What a classifier's death loses is then what was in flight to it
(its queue), as for any process killed. Each obs that does come waits up to
``fallback_timeout_s`` for its los twin (same target and t_s), measured on
the arrival times of the inputs handled since (the wall clock once inputs stop
coming), so that the localizer's own backlog never makes a los late.
If the twin comes, the los is used and the obs dropped; if not, the obs is
filtered with the plain likelihood, the pose is marked "unclassified" and the
target switches to fallback (later obs are used at once). The first los that
arrives switches it back. An epoch is never filtered twice: each target remembers the times of
its last 64 epochs, and an epoch older than all of them is not filtered (``too_old_skipped``).
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import logging
import math
import os
from array import array
from collections import deque
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np
from pydantic import Field

from blepos.wire import codec
from blepos.runtime.bundles import unbundle
from blepos.runtime.messages import (
    LIVELINESS_DELETE,
    LIVELINESS_PUT,
    Incoming,
    Outgoing,
    Rejections,
    decode_incoming,
    incoming_curves,
    incoming_error,
    peek_incoming_t_s,
)
from blepos.wire.keys import KeyParseError, Keys
from blepos.engine import DEFAULT_SPEC, DEFAULT_WALLS_SPEC, Engine, EngineParams, Geometry, default_spec, parse_spec
from blepos.runtime.health import BeaconHealthTracker
from blepos.wire.schemas import (UNCLASSIFIED, BeaconHealth, ClassifierModelInfo, LosObservations, Observations,
                                 PoseEstimate, SelfCalEstimate, trusted)
from blepos.runtime.settings import BusSettings
from blepos.wire.site import Site
from blepos.core.surface import Grid
from blepos.engine.tracker import Epoch, Tracker
from pathlib import Path

CLASSIFIER_SERVICE = "classifier"  # its liveliness tokens alive/classifier/{id} tell whether one is alive

SERVICE = "localizer"
log = logging.getLogger("blepos.localizer")


class LocalizerSettings(BusSettings):
    """
    blepos localizer: one particle filter per target, poses out.

    Subscribes to {prefix}/{site}/los/** (observations annotated by the classifier),
    obs/** (fallback when the classifier is silent) and model/classifier (for the
    model's p_los). Publishes pose/{target}: position, 2x2 covariance, velocity,
    n_eff, the anchors judged NLOS and the classifier version ("unclassified" on the
    fallback path). Every flag is also a BLEPOS_* environment variable.
    """

    model: Path | None = Field(
        None, description="model file from `blepos train`: the learned filter parameters and the spec its "
        "cross-validation chose (default: none, the site file's path loss and general defaults)",
        json_schema_extra={"cli": "main", "metavar": "FILE"})
    model_optional: bool = Field(
        False, description="a --model file that does not exist is no error: the localizer logs it and runs "
        "without a model (the default spec, the site's path loss), as without --model")
    spec: str | None = Field(
        None, description="filter spec, e.g. PFL+wall-loss+walls+tuned or the paper's PFG, PFG-C, PFL, PFL-C "
        f"(default: the model's choice, else {DEFAULT_SPEC}, or {DEFAULT_WALLS_SPEC} on a one-floor site whose "
        "walls leave its rooms connected)", json_schema_extra={"cli": "main", "metavar": "SPEC"})
    n_particles: int | None = Field(
        None, ge=1, description="particles per target (default: 100 for the paper's filters (Table I), the "
        "model's number for +tuned specs)", json_schema_extra={"cli": "main", "metavar": "N"})
    likelihood_dtype: Literal["float32", "float64"] = Field(
        "float32", description="precision of the range likelihood's per-reading arithmetic: float32 is cheaper "
        "and moves a log-likelihood by ~1e-6 of its value, float64 is the paper experiments'; particles, "
        "weights and sums stay float64")
    p_los: float | None = Field(
        None, ge=0.0, le=1.0, description="LOS threshold; default: the model's p_los, else 0.4 (Table I)"
    )
    fallback_timeout_s: float = Field(
        0.5, gt=0.0, description="an obs whose los has not come within this long is used unclassified, s "
        "(on the arrival times of the inputs handled since, the wall clock once none come)"
    )
    switch_log_interval_s: float = Field(
        10.0, ge=0.0, description="targets switching to or from the fallback: the first logged at once, then "
        "one line per N s with their number (counted in fallback_switches / classified_switches)")
    idle_timeout_s: float = Field(60.0, gt=0.0, description="evict a target's filter after this long without input, s")
    max_targets: int = Field(100_000, ge=1, description="filters kept; the least recently updated are evicted")
    seed: int | None = Field(None, description="random seed (default: fresh entropy)")
    health_max_epochs_per_s: int = Field(
        100, ge=1, description="epochs per second of data time that feed the beacon-health numbers "
        "(the rest are filtered as usual, just not counted for health)")
    health_interval_s: float = Field(
        5.0, ge=0.0, description="publish each anchor's BeaconHealth on health/{anchor} every N s (0: never)")
    selfcal_interval_s: float = Field(
        10.0, ge=0.0, description="publish what self-calibration (+selfcal, the default spec) has learned on "
        "selfcal/{instance}, and write --selfcal-state, every N s (0: never)")
    selfcal_state: Path | None = Field(
        None, description="file that keeps self-calibration's estimate across restarts: read at start, "
        "written every selfcal_interval_s (default: none, each start learns from scratch)",
        json_schema_extra={"metavar": "FILE"})
    obs_watch_s: float = Field(
        1.0, gt=0.0, description="subscribe to obs/** (the fallback) when no los came for this long, s (wall clock); "
        "also while no classifier is alive")
    obs_hold_s: float = Field(
        10.0, ge=0.0, description="keep the obs/** subscription this long after it was last needed, s")
    obs_always: bool = Field(
        False, description="subscribe to obs/** all the time (every obs twin delivered: one more message per scan)")
    batch_linger_s: float = Field(
        0.003, ge=0.0,
        description="wall clock: woken from idle by one input, wait this long for more before filtering, s; "
        "targets that arrive together share one filter update, whose fixed cost would otherwise be paid "
        "per scan",
    )


ROWS_CACHE_MAX = 4096  # anchor sets (and grids) remembered by LocalizerHandler._epoch (cleared when full)

# a los coming this long (wall clock) after an obs of its target was used unclassified is looked at
# for being that obs's late twin before it is decoded (a later one is decoded and found out then)
DUPLICATE_LOS_WINDOW_S = 10.0


def rendezvous_owner(target_id: str, instances) -> str:
    """The instance that owns ``target_id``: highest ``blake2b(instance, target)`` score (ties: the id)."""
    def score(inst: str) -> tuple[int, str]:
        h = hashlib.blake2b(f"{inst}\x00{target_id}".encode(), digest_size=8).digest()
        return int.from_bytes(h, "big"), inst

    return max(instances, key=score)


@dataclass(frozen=True)
class _RawObs:
    """An obs twin kept undecoded (only its t_s read): decoded if it is ever used."""

    target_id: str
    t_s: float
    item: Incoming  # as received: a payload, or a bundle's row


class _RecentTimes:
    """The t_s of the last ``n`` epochs filtered, in a preallocated ring of unboxed floats: a target's
    memory is flat from its first epoch (a deque of 64 floats grew by 1.5 kB per target)."""

    __slots__ = ("ts", "next", "newest")

    def __init__(self, n: int = 64) -> None:
        self.ts = array("d", [math.nan]) * n  # nan is never equal to a t_s: an empty slot
        self.next = 0
        self.newest = -math.inf

    def __contains__(self, t_s: float) -> bool:
        # epochs mostly come in time order: a time after the newest is not among them, without a scan
        return t_s <= self.newest and t_s in self.ts

    def forgotten(self, t_s: float) -> bool:
        """Whether ``t_s`` is older than every time the ring holds, the ring being full: an epoch
        that may have been filtered and forgotten since (its twin filtered more than ``n`` epochs ago)."""
        return t_s < self.newest and not math.isnan(self.ts[self.next]) and t_s < min(self.ts)

    def append(self, t_s: float) -> None:
        self.ts[self.next] = t_s
        self.next = (self.next + 1) % len(self.ts)
        self.newest = max(self.newest, t_s)


class _SwitchLog:
    """Fallback/classified switches of targets, logged without a storm: the first of each kind at
    once, then one summary line per ``interval_s`` (an overloaded classifier can switch hundreds of
    targets a second, and a log line for each made the overload worse)."""

    TEXT = {"fallback": "no los for target: using obs unclassified", "classified": "classifier back"}

    def __init__(self, interval_s: float):
        self.interval_s = interval_s
        self.pending = {k: [0, None] for k in self.TEXT}  # kind -> [switches not logged yet, an example]
        self.next_s = {k: float("-inf") for k in self.TEXT}

    def note(self, kind: str, target: str, now_s: float) -> None:
        p = self.pending[kind]
        p[0] += 1
        p[1] = p[1] or target
        if now_s >= self.next_s[kind]:
            self._log(kind, now_s)

    def flush(self, now_s: float) -> None:
        for kind, (n, _) in self.pending.items():
            if n and now_s >= self.next_s[kind]:
                self._log(kind, now_s)

    def _log(self, kind: str, now_s: float) -> None:
        n, example = self.pending[kind]
        self.pending[kind] = [0, None]
        self.next_s[kind] = now_s + self.interval_s
        text = self.TEXT[kind] + ("" if n == 1 else f" ({n} targets since the last such line)")
        (log.warning if kind == "fallback" else log.info)(text, extra={"event": kind, "target": example,
                                                                       "targets": n})


@dataclass
class _Target:
    fallback: bool = False
    last_input_wall: float = 0.0
    unclassified_wall: float = -math.inf  # when an epoch of it was last filtered unclassified
    pending_obs: deque = None  # (Observations or _RawObs, t_recv_s)
    recent_t: _RecentTimes = None  # t_s of epochs already filtered

    def __post_init__(self):
        self.pending_obs = deque()
        self.recent_t = _RecentTimes()


class LocalizerHandler:
    """los/obs in, poses out. Pure: no Zenoh inside."""

    def __init__(self, site: Site, keys: Keys, settings: LocalizerSettings | None = None,
                 rng: np.random.Generator | None = None, model=None):
        self.settings = settings or LocalizerSettings()
        self.keys = keys
        self.site = site
        self.linger_s = self.settings.batch_linger_s  # read by blepos.runtime.service.ServiceRuntime
        if model is None and self.settings.model is not None:
            from blepos.engine.model import Model

            model = Model.load(self.settings.model)
        params = model.params if model is not None and model.params is not None else EngineParams.from_site(site)
        self.spec = parse_spec(self.settings.spec or (model.spec if model is not None and model.spec else None)
                               or default_spec(Geometry.of_site(site)))
        self.spec_name = self.spec.name
        model_p_los = model.los.p_los if model is not None and model.los is not None else None
        self._default_p_los = next(p for p in (self.settings.p_los, model_p_los, 0.4) if p is not None)
        self.engine = Engine(self.spec, params, Geometry.of_site(site), n_particles=self.settings.n_particles,
                             p_los=self._default_p_los, likelihood_dtype=self.settings.likelihood_dtype)
        self.cfg = self.engine.cfg
        # a filter without the classifier filters each obs at once (its los twin would bring nothing)
        self.uses_classifier = self.spec.uses_classifier
        self.anchor_ids = site.anchor_ids()
        self._heights = site.target_heights().tolist()  # the pose's z on each floor
        self._rooms_at = site.rooms_at() if site.rooms else None  # a batch's rooms in one array operation
        self.anchor_index = site.anchor_index()
        self._rows: dict[tuple[str, ...], tuple[np.ndarray, np.ndarray | None]] = {}  # see _anchor_rows
        self._grids: dict[Any, Grid] = {}  # (start_m, stop_m, n) of a DistanceGrid -> Grid
        self.tracker = Tracker.from_engine(self.engine,
                                           rng if rng is not None else np.random.default_rng(self.settings.seed))
        self.targets: dict[str, _Target] = {}
        self._next_selfcal_s: float | None = None
        self._newest_t_s = 0.0  # data time of the newest epoch filtered
        self._load_selfcal()
        self.health = BeaconHealthTracker.for_site(site)
        self._next_health_s: float | None = None
        self._health_sec, self._health_n = None, 0
        self.model_p_los: dict[str, float] = {}
        self.rejections = Rejections(SERVICE, keys)
        self._late_rejections: list[Outgoing] = []  # raw obs found invalid when used (see _used)
        self._pending_order: deque = deque()  # (t_recv_s, target) of every pending obs, oldest first
        self._next_idle_check_s = 0.0
        self._recv_clock = -math.inf  # newest t_recv_s of a los/obs handled
        self._last_handle_s = -math.inf  # now_s of the last handle()
        self._switch_log = _SwitchLog(self.settings.switch_log_interval_s)
        self._now_s = 0.0
        self.instance_id = self.settings.instance_id
        self.members: set[str] = {self.instance_id}  # live localizer instances, this one included
        self.classifiers: set[str] = set()  # live classifier instances (their liveliness tokens)
        self._last_los_wall = -math.inf  # now_s when a los (of any target) last came
        self._obs_until = -math.inf  # keep obs/** subscribed until then
        self._obs_keys = frozenset({keys.obs_all()})
        self._owner: dict[str, bool] = {}  # target -> owned by this instance (cache, cleared on changes)
        self.n = {"los_received": 0, "obs_received": 0, "poses_published": 0, "poses_unclassified": 0,
                  "obs_superseded": 0, "duplicates_skipped": 0, "too_old_skipped": 0, "fallback_switches": 0,
                  "classified_switches": 0, "evicted": 0, "model_infos": 0, "not_owned": 0,
                  "handed_over": 0, "membership_changes": 0, "health_epochs_skipped": 0,
                  "obs_subscription_changes": 0, "internal_errors": 0}
        self._obs_wanted = False

    # --------------------------------------------------------------- inputs
    def _target(self, target_id: str, now_s: float) -> _Target:
        st = self.targets.get(target_id)
        if st is None:
            st = self.targets[target_id] = _Target()
        st.last_input_wall = now_s
        return st

    def _epoch(self, msg: Observations | LosObservations, st: _Target,
               curves: np.ndarray | None = None) -> Epoch | None:
        """The tracker's epoch of ``msg`` (None: a duplicate or too old). ``curves``: its LOS curves
        in the filter's precision when already at hand (a bundle row's), else read from ``msg``."""
        if msg.t_s in st.recent_t:
            self.n["duplicates_skipped"] += 1
            return None
        if st.recent_t.forgotten(msg.t_s):
            # older than the last 64 epochs filtered: maybe the late twin of one of them, and in any
            # case too late for a filter that has moved on; reported, as every input not used
            self.n["too_old_skipped"] += 1
            self._late_rejections.append(self.rejections.reject(
                "stale", f"epoch of {msg.target_id!r} at t_s {msg.t_s:.3f} not filtered: older than the last "
                f"{len(st.recent_t.ts)} the filter used (a twin filtered long ago, or data time went back: a "
                "recording replayed again without --restamp)",
                msg.key_expr(self.keys), self._now_s, source_id=msg.target_id))
            return None
        idx, keep = self._anchor_rows(msg.anchor_ids)
        z = np.array(msg.range_m, float)
        grid = None
        if isinstance(msg, LosObservations):
            if curves is None:
                curves = msg.curves_array(self.cfg.likelihood_dtype)  # the tracker's precision
            g = msg.distance_grid
            gk = (g.start_m, g.stop_m, g.n)  # a tuple hashes in a third of the frozen model's time
            grid = self._grids.get(gk)
            if grid is None:
                if len(self._grids) >= ROWS_CACHE_MAX:
                    self._grids.clear()
                grid = self._grids[gk] = Grid(g.start_m, g.stop_m, g.n)
        else:
            curves = None
        if keep is not None:  # some anchors are not the site's: their readings are left out
            z = z[keep]
            curves = None if curves is None else curves[keep]
        st.recent_t.append(msg.t_s)
        rssi = np.array(msg.rssi_dbm, float)
        if keep is not None:
            rssi = rssi[keep]
        return Epoch(msg.target_id, msg.t_s, idx, z, curves, grid, rssi)

    def _anchor_rows(self, anchor_ids: tuple[str, ...]) -> tuple[np.ndarray, np.ndarray | None]:
        """The site's indices of the known anchors among ``anchor_ids``, and which readings they are
        (None: all). Cached by the tuple (read-only arrays): the same few anchor sets come again and
        again, and building the arrays is a good part of an epoch's preparation."""
        hit = self._rows.get(anchor_ids)
        if hit is None:
            rows = [(k, self.anchor_index[a]) for k, a in enumerate(anchor_ids) if a in self.anchor_index]
            idx = np.array([i for _, i in rows], int)
            keep = None if len(rows) == len(anchor_ids) else np.array([k for k, _ in rows], np.intp)
            for a in (idx, keep):
                if a is not None:
                    a.flags.writeable = False
            if len(self._rows) >= ROWS_CACHE_MAX:
                self._rows.clear()
            hit = self._rows[anchor_ids] = (idx, keep)
        return hit

    # ------------------------------------------------------------ ownership
    def owns(self, target_id: str) -> bool:
        """Whether this instance tracks ``target_id`` among the live instances it knows."""
        o = self._owner.get(target_id)
        if o is None:
            o = self._owner[target_id] = (len(self.members) == 1
                                          or rendezvous_owner(target_id, self.members) == self.instance_id)
            if len(self._owner) > 4 * self.settings.max_targets:
                self._owner.clear()
        return o

    def _on_membership(self, key: str, encoding: str, now_s: float) -> list[Outgoing]:
        try:
            kind, (service, inst) = self.keys.parse(key)
        except (KeyParseError, ValueError) as exc:
            return [self.rejections.reject("schema", f"liveliness: {exc}", key, now_s)]
        if kind == "alive" and service == CLASSIFIER_SERVICE:
            (self.classifiers.add if encoding == LIVELINESS_PUT else self.classifiers.discard)(inst)
            return []
        if kind != "alive" or service != SERVICE or inst == self.instance_id:
            return []
        before = set(self.members)
        if encoding == LIVELINESS_PUT:
            self.members.add(inst)
        else:
            self.members.discard(inst)
        if self.members != before:
            self.n["membership_changes"] += 1
            self._owner.clear()
            lost = [t for t in self.targets if not self.owns(t)]
            for t in lost:
                self._evict(t, handed_over=True)
            log.info("localizer instances changed", extra={
                "event": "membership", "instances": sorted(self.members), "handed_over": len(lost)})
        return []

    def handle(self, batch: list[Incoming], now_s: float) -> list[Outgoing]:
        batch, bad = unbundle(batch, self.keys)
        out = [self.rejections.reject(exc.reason_code, f"bundle: {exc.detail}", inc.key, now_s) for inc, exc in bad]
        self._now_s = now_s
        ready: list[tuple[Epoch, Any, float]] = []  # (epoch, source message, t_recv)
        for item in batch:
            if item.encoding in (LIVELINESS_PUT, LIVELINESS_DELETE):
                out += self._on_membership(item.key, item.encoding, now_s)
                continue
            try:
                kind, rest = self.keys.parse(item.key)
            except KeyParseError as exc:
                # a bundle's row without a usable target id comes on the bundle's key, with its reason
                why = incoming_error(item) or codec.DecodeError("schema", str(exc))
                out.append(self.rejections.reject(why.reason_code, why.detail, item.key, now_s))
                continue
            if kind == "los":
                self._last_los_wall = now_s  # the classifier works, whoever owns the target
            if kind in ("los", "obs") and not self.owns(rest[0]):
                # another instance's target (known from the key: not even decoded)
                self.n["los_received" if kind == "los" else "obs_received"] += 1
                self.n["not_owned"] += 1
                continue
            try:
                if kind in ("los", "obs"):
                    self._recv_clock = max(self._recv_clock, item.t_recv_s)
                if kind == "los":
                    self.n["los_received"] += 1
                    if self._los_duplicate(rest[0], item, now_s):
                        continue
                    msg = decode_incoming(LosObservations, item)
                    if msg.target_id != rest[0]:
                        out.append(self._mismatch(rest[0], msg.target_id, item.key, now_s))
                        continue
                    ready += self._on_los(msg, item.t_recv_s, now_s,
                                          incoming_curves(item, self.cfg.likelihood_dtype))
                elif kind == "obs":
                    self.n["obs_received"] += 1
                    if self.uses_classifier and self._on_obs_lazily(rest[0], item, now_s):
                        continue
                    msg = decode_incoming(Observations, item)
                    if msg.target_id != rest[0]:
                        out.append(self._mismatch(rest[0], msg.target_id, item.key, now_s))
                        continue
                    ready += self._on_obs(msg, item.t_recv_s, now_s)
                elif kind == "model":
                    info = codec.decode(ClassifierModelInfo, item.payload, item.encoding)
                    if info.model_version not in self.model_p_los:
                        log.info(f"classifier model {info.model_version} (p_los {info.p_los:.3f})",
                                 extra={"event": "model", "model_version": info.model_version, "p_los": info.p_los})
                    self.model_p_los[info.model_version] = info.p_los
                    self.n["model_infos"] += 1
            except codec.DecodeError as exc:
                out.append(self.rejections.reject(exc.reason_code, exc.detail, item.key, now_s))
        out += self._filter(ready, now_s)
        self._last_handle_s = now_s
        return self._with_late_rejections(out)

    def wanted_subscriptions(self) -> frozenset[str]:
        """The on-demand subscriptions wanted now (``blepos.runtime.service.ServiceRuntime`` declares and undeclares
        them): obs/** while no classifier is alive, while no los came for ``obs_watch_s``, and for
        ``obs_hold_s`` after that or after an unclassified epoch; always with ``obs_always``."""
        s, now = self.settings, self._now_s
        if not self.uses_classifier:
            return frozenset()  # obs/** is subscribed for good (blepos.services.localizer)
        if not self.classifiers or now - self._last_los_wall > s.obs_watch_s:
            self._obs_until = max(self._obs_until, now + s.obs_hold_s)
        wanted = s.obs_always or now < self._obs_until
        if wanted != self._obs_wanted:
            self._obs_wanted = wanted
            self.n["obs_subscription_changes"] += 1
        return self._obs_keys if wanted else frozenset()

    def _mismatch(self, key_target: str, msg_target: str, key: str, now_s: float) -> Outgoing:
        # as ingest does for scans: what a key may carry is what the access control allows
        return self.rejections.reject("schema", f"target_id {msg_target!r} does not match the key's last chunk "
                                                f"{key_target!r}: publish on {{kind}}/{{target_id}}", key, now_s)

    def _with_late_rejections(self, out: list[Outgoing]) -> list[Outgoing]:
        if self._late_rejections:
            out += self._late_rejections
            self._late_rejections = []
        return out

    def _los_duplicate(self, target_id: str, item: Incoming, now_s: float) -> bool:
        """A los whose epoch was already filtered (its obs twin was used unclassified), known by its
        t_s alone: not decoded (True), only counted, and it switches a target in fallback back, as
        any los does."""
        st = self.targets.get(target_id)
        if st is None or now_s - st.unclassified_wall > DUPLICATE_LOS_WINDOW_S:
            return False  # no obs of it used unclassified lately: a duplicate is unlikely, not worth a peek
        t_s = peek_incoming_t_s(item)
        if t_s is None or t_s not in st.recent_t:
            return False
        st.last_input_wall = now_s
        self.n["duplicates_skipped"] += 1
        self._switch_back(st, target_id, now_s)
        return True

    def _switch_back(self, st: _Target, target_id: str, now_s: float) -> None:
        if st.fallback:
            st.fallback = False
            self.n["classified_switches"] += 1
            self._switch_log.note("classified", target_id, now_s)

    def _on_obs_lazily(self, target_id: str, item: Incoming, now_s: float) -> bool:
        """The common case of an obs twin, by its time alone (True: handled, not decoded).

        While the classifier keeps up, every obs has a los twin and is dropped unused: its los came
        first (superseded), or it waits in ``pending_obs`` for it. Such an obs is only read for its
        t_s; it is decoded (and rejected if invalid) only if it is ever used, on the fallback path.
        Anything else (a target in fallback, an unknown target, a payload whose t_s cannot be read
        cheaply) goes the full way.
        """
        st = self.targets.get(target_id)
        if st is None or st.fallback:
            return False
        t_s = peek_incoming_t_s(item)
        if t_s is None:
            return False
        st.last_input_wall = now_s
        if t_s in st.recent_t:  # its los came first
            self.n["obs_superseded"] += 1
        else:
            st.pending_obs.append((_RawObs(target_id, t_s, item), item.t_recv_s))
            self._pending_order.append((item.t_recv_s, target_id))
        return True

    def _used(self, pending, st: _Target, ready: list) -> None:
        """A pending obs that will be filtered unclassified: decoded now if it was kept raw."""
        obs, tr = pending
        if isinstance(obs, _RawObs):
            try:
                msg = decode_incoming(Observations, obs.item)
            except codec.DecodeError as exc:
                self._late_rejections.append(self.rejections.reject(exc.reason_code, exc.detail, obs.item.key,
                                                                    self._now_s))
                return
            if msg.target_id != obs.target_id:
                self._late_rejections.append(self._mismatch(obs.target_id, msg.target_id, obs.item.key,
                                                            self._now_s))
                return
            obs = msg
        e = self._epoch(obs, st)
        if e is not None:
            ready.append((e, obs, tr))

    def _on_los(self, los: LosObservations, t_recv: float, now_s: float, curves: np.ndarray | None = None):
        st = self._target(los.target_id, now_s)
        ready = []
        self._switch_back(st, los.target_id, now_s)
        # obs older than this los never got a twin: filter them unclassified first (never lost)
        while st.pending_obs and st.pending_obs[0][0].t_s < los.t_s:
            self._used(st.pending_obs.popleft(), st, ready)
        while st.pending_obs and st.pending_obs[0][0].t_s == los.t_s:
            st.pending_obs.popleft()
            self.n["obs_superseded"] += 1
        e = self._epoch(los, st, curves)
        if e is not None:
            ready.append((e, los, t_recv))
        return ready

    def _on_obs(self, obs: Observations, t_recv: float, now_s: float):
        st = self._target(obs.target_id, now_s)
        if obs.t_s in st.recent_t:  # its los came first
            self.n["obs_superseded"] += 1
            return []
        if st.fallback or not self.uses_classifier:
            e = self._epoch(obs, st)
            return [] if e is None else [(e, obs, t_recv)]
        st.pending_obs.append((obs, t_recv))
        self._pending_order.append((t_recv, obs.target_id))
        return []

    def _expiry_clock(self, now_s: float) -> float:
        """The time an obs's wait for its los is measured against: the arrival time of the newest
        input handled while inputs keep coming, the wall clock once none has been handled for
        ``fallback_timeout_s``. A los that arrived right behind its obs is then never late because
        the localizer itself is behind: under a backlog, a wall-clock wait would expire obs whose los
        sit in the queue, the los would come as duplicates and targets flap in and out of fallback."""
        if now_s - self._last_handle_s >= self.settings.fallback_timeout_s:
            return now_s
        return min(now_s, self._recv_clock)

    def _expire_pending(self, now_s: float):
        """Obs whose los twin is ``fallback_timeout_s`` late are used unclassified. Visits only the
        targets with an obs that old (``_pending_order`` holds every pending obs's arrival in order;
        entries whose obs was superseded or used meanwhile are passed over), not all targets."""
        ready = []
        timeout = self.settings.fallback_timeout_s
        order = self._pending_order
        clock = self._expiry_clock(now_s)
        while order and clock - order[0][0] >= timeout:
            _, tid = order.popleft()
            st = self.targets.get(tid)
            while st is not None and st.pending_obs and (clock - st.pending_obs[0][1] >= timeout):
                pending = st.pending_obs.popleft()
                if not st.fallback:
                    st.fallback = True
                    self.n["fallback_switches"] += 1
                    self._switch_log.note("fallback", tid, now_s)
                self._used(pending, st, ready)
        return ready

    # -------------------------------------------------------------- filtering
    def _p_los_for(self, version: str) -> float:
        if self.settings.p_los is not None:
            return self.settings.p_los
        return self.model_p_los.get(version, self._default_p_los)

    def _filter(self, ready, now_s: float) -> list[Outgoing]:
        out: list[Outgoing] = []
        # rounds of at most one epoch per target, in arrival order
        while ready:
            this, rest, seen = [], [], set()
            for r in ready:
                (rest if r[0].target_id in seen else this).append(r)
                seen.add(r[0].target_id)
            ready = rest
            # the classifier threshold is per model version: during a model switch a round holds
            # epochs of two versions, each filtered with its own p_los
            by_version: dict[str | None, list] = {}
            for r in this:
                by_version.setdefault(r[1].model_version if isinstance(r[1], LosObservations) else None, []).append(r)
            for version, part in by_version.items():
                if version is not None:
                    p = self._p_los_for(version)
                    if p != self.tracker.cfg.p_los:
                        self.tracker.cfg = dataclasses.replace(self.tracker.cfg, p_los=p)
                try:
                    results = self.tracker.update([e for e, _, _ in part])
                except Exception as exc:  # noqa: BLE001 - a bug must not kill the service: report it
                    self.n["internal_errors"] += 1
                    log.exception("localizer internal error", extra={"event": "internal_error"})
                    out += [self.rejections.reject("internal", f"filter: {type(exc).__name__}: {exc}",
                                                   msg.key_expr(self.keys), now_s) for _, msg, _ in part]
                    continue
                rooms = self._rooms(results)
                for (e, msg, t_recv), res, room in zip(part, results, rooms):
                    o = self._pose(res, msg, e, now_s, t_recv, room)
                    self._newest_t_s = max(self._newest_t_s, e.t_s)
                    out.append(o)
                    self._update_health(o.message, msg)
        self._evict_over_capacity()
        return out

    def _floor_id(self, res) -> str | None:
        return self.site.floors[res.floor if res.floor is not None else 0].id if self.site.floors else None

    def _rooms(self, results) -> list:
        """The site's room holding each result's (x, y) on its floor (None: none, or a site without rooms)."""
        if self._rooms_at is None or not results:
            return [None] * len(results)
        xy = np.array([r.mean[[0, 2]] for r in results])
        return self._rooms_at(xy[:, 0], xy[:, 1], [self._floor_id(r) for r in results])

    def _pose(self, res, msg, e: Epoch, now_s: float, t_recv: float, room: str | None = None) -> Outgoing:
        classified = isinstance(msg, LosObservations) and res.classified
        version = msg.model_version if isinstance(msg, LosObservations) else UNCLASSIFIED
        x, vx, y, vy = res.mean[:4].tolist()  # one conversion to floats, not one per element
        (c00, c01), (c10, c11) = res.cov_xy.tolist()
        cxy = 0.5 * (c01 + c10)
        f = res.floor if res.floor is not None else 0
        # not validated again (whoever receives a pose validates it): ids of a validated message and of
        # the site, a filter's finite mean, a weighted covariance (symmetrised, PSD), n_eff in [1, N],
        # the epoch's validated t_s, a latency >= 0, a room of the site
        make = trusted if math.isfinite(x + y + vx + vy + c00 + cxy + c11) else _validated  # NaN: rejected
        pose = make(PoseEstimate, {
            "schema_version": 1, "target_id": e.target_id, "t_s": e.t_s, "x_m": x, "y_m": y,
            "z_m": self._heights[f], "floor": self._floor_id(res),
            "cov_xy_m2": ((c00, cxy), (cxy, c11)), "vx_mps": vx, "vy_mps": vy, "n_eff": float(res.n_eff),
            # the epoch's anchors are the message's known ones, in its order: all of them, mostly
            "anchors_used": (tuple(msg.anchor_ids) if len(e.anchor_idx) == len(msg.anchor_ids)
                             else tuple(self.anchor_ids[i] for i in e.anchor_idx.tolist())),
            "anchors_nlos": tuple([self.anchor_ids[i] for i in res.nlos_idx.tolist()]),
            "classifier_version": version,
            "spec": self.spec_name if classified else self.cfg_plain_name(),
            "latency_ms": max(0.0, (now_s - t_recv) * 1e3),
            "room": room,
        })
        self.n["poses_published"] += 1
        if version == UNCLASSIFIED:
            self.n["poses_unclassified"] += 1
            self._obs_until = max(self._obs_until, now_s + self.settings.obs_hold_s)  # still in fallback
            st = self.targets.get(e.target_id)
            if st is not None:
                st.unclassified_wall = now_s
        return Outgoing(pose.key_expr(self.keys), pose)

    def _update_health(self, pose: PoseEstimate, msg) -> None:
        # at most health_max_epochs_per_s epochs per second of data time feed the health numbers: a
        # few hundred readings a second per site are plenty for 30 s averages, and tracking every
        # epoch of a busy site would cost a large share of the localizer's CPU
        sec = int(pose.t_s)
        if sec != self._health_sec:
            self._health_sec, self._health_n = sec, 0
        if self._health_n >= self.settings.health_max_epochs_per_s:
            self.n["health_epochs_skipped"] += 1
            return
        self._health_n += 1
        sd = float(np.sqrt(max(pose.cov_xy_m2[0][0] + pose.cov_xy_m2[1][1], 0.0) / 2.0))
        nlos = set(pose.anchors_nlos) if pose.classifier_version != UNCLASSIFIED else None
        self.health.update(pose.target_id, pose.t_s, pose.x_m, pose.y_m, sd,
                           {a: r for a, r in zip(msg.anchor_ids, msg.rssi_dbm) if a in self.anchor_index}, nlos)

    def health_messages(self) -> list[Outgoing]:
        """Every anchor's BeaconHealth now (what :meth:`tick` publishes every ``health_interval_s``)."""
        out = []
        for a, r in self.health.report().items():
            msg = BeaconHealth(anchor_id=a, t_s=max(self.health.t_s, 0.0), status=r["status"],
                               reasons=tuple(x[:200] for x in r["reasons"][:8]), readings=r["readings"],
                               last_seen_t_s=r["last_seen_t_s"], unheard_expected_s=r["unheard_expected_s"],
                               los_rate=r["los_rate"], los_rate_baseline=r["los_rate_baseline"],
                               residual_db=r["residual_db"], residual_baseline_db=r["residual_baseline_db"],
                               revisit_residual_db=r["revisit_residual_db"],
                               revisit_los_change=r["revisit_los_change"], revisit_cells=r["revisit_cells"])
            out.append(Outgoing(msg.key_expr(self.keys), msg))
        return out

    # ------------------------------------------------------ self-calibration
    SELFCAL_FORMAT = "blepos-selfcal/1"

    def selfcal_message(self) -> SelfCalEstimate | None:
        """What self-calibration has learned from the live targets, None without +selfcal or before the
        first epoch."""
        sc = self.engine.selfcal
        s = None if sc is None else sc.summary("")
        if s is None:
            return None
        gamma0 = float(np.median(self.engine.measurement.mean.line.gamma))
        return SelfCalEstimate(
            instance_id=self.instance_id, t_s=self._newest_t_s, spec=self.spec_name, offset_db=s["offset_db"],
            offset_sd_db=s["offset_sd_db"], gamma=round(gamma0 + s["gamma_delta"], 3), gamma_delta=s["gamma_delta"],
            anchor_ids=tuple(self.anchor_ids), gains_db=tuple(s["gains_db"]),
            epoch_offset_sd_db=s["epoch_offset_sd_db"], epochs=s["epochs"])

    def _load_selfcal(self) -> None:
        path, sc = self.settings.selfcal_state, self.engine.selfcal
        if path is None or sc is None or not path.exists():
            return
        try:
            data = json.loads(path.read_text())
            if data.get("format") != self.SELFCAL_FORMAT:
                raise ValueError(f"format {data.get('format')!r}, not {self.SELFCAL_FORMAT!r}")
            if data.get("anchors") != list(self.anchor_ids) or data.get("spec") != self.spec_name:
                raise ValueError(f"it was learned by {data.get('spec')} on anchors {data.get('anchors')}, "
                                 f"not {self.spec_name} on this site's")
            sc.load_dict(data["state"])
        except (OSError, ValueError, KeyError, TypeError) as exc:
            bad = path.with_name(path.name + ".unusable")
            os.replace(path, bad)
            log.warning(f"self-calibration state {path} not used ({exc}); kept as {bad}, learning from scratch",
                        extra={"event": "selfcal_state_unusable", "path": str(path)})
            return
        s = sc.summary("")
        log.info(f"self-calibration state from {path}: offset {s['offset_db']:+.1f} dB, {s['epochs']} epochs"
                 if s else f"self-calibration state from {path}: nothing learned yet",
                 extra={"event": "selfcal_state_loaded", "path": str(path)})

    def save_selfcal(self) -> None:
        """Write self-calibration's state to ``selfcal_state`` (atomically), when both are there."""
        path, sc = self.settings.selfcal_state, self.engine.selfcal
        if path is None or sc is None:
            return
        data = {"format": self.SELFCAL_FORMAT, "spec": self.spec_name, "anchors": list(self.anchor_ids),
                "state": sc.to_dict()}
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(data))
        os.replace(tmp, path)

    def cfg_plain_name(self) -> str:
        return self.spec.plain.name

    def _evict_over_capacity(self) -> None:
        if len(self.targets) <= self.settings.max_targets:
            return
        for tid, _ in sorted(self.targets.items(), key=lambda kv: kv[1].last_input_wall)[
            : len(self.targets) - self.settings.max_targets
        ]:
            self._evict(tid)

    def _evict(self, tid: str, handed_over: bool = False) -> None:
        self.targets.pop(tid, None)
        self.health.forget(tid)
        if tid in self.tracker:
            self.tracker.evict(tid)
        self.n["handed_over" if handed_over else "evicted"] += 1

    def tick(self, now_s: float) -> list[Outgoing]:
        self._now_s = now_s if np.isfinite(now_s) else self._now_s
        ready = self._expire_pending(now_s)
        out = self._with_late_rejections(self._filter(ready, now_s if np.isfinite(now_s) else 0.0))
        if self.settings.health_interval_s > 0 and np.isfinite(now_s) and self.health.epochs:
            if self._next_health_s is None or now_s >= self._next_health_s:
                out += self.health_messages()
                self._next_health_s = now_s + self.settings.health_interval_s
        if self.settings.selfcal_interval_s > 0 and np.isfinite(now_s) and self.engine.selfcal is not None:
            if self._next_selfcal_s is None:
                self._next_selfcal_s = now_s + self.settings.selfcal_interval_s
            elif now_s >= self._next_selfcal_s:
                self._next_selfcal_s = now_s + self.settings.selfcal_interval_s
                msg = self.selfcal_message()
                if msg is not None:
                    out.append(Outgoing(msg.key_expr(self.keys), msg))
                    try:
                        self.save_selfcal()
                    except OSError as exc:
                        log.warning(f"self-calibration state not written to {self.settings.selfcal_state}: {exc}",
                                    extra={"event": "selfcal_state_not_written"})
        if np.isfinite(now_s):
            self._switch_log.flush(now_s)
            if now_s >= self._next_idle_check_s:  # once a second: a pass over every target
                self._next_idle_check_s = now_s + 1.0
                for tid in [t for t, st in self.targets.items()
                            if now_s - st.last_input_wall > self.settings.idle_timeout_s and not st.pending_obs]:
                    self._evict(tid)
        return out

    def counters(self) -> dict[str, Any]:
        return {**self.n, "targets": len(self.targets), "instances": len(self.members),
                "classifiers": len(self.classifiers), "obs_subscribed": self._obs_wanted,
                "rejected": self.rejections.total,
                "rejected_by_reason": dict(self.rejections.by_reason), "spec": self.spec_name}


def _validated(cls, fields: dict):
    """A message of ``cls`` from ``fields``, validated (what :func:`blepos.wire.schemas.trusted` skips)."""
    return cls(**fields)
