"""Localizer handler without Zenoh (los/obs in, poses out) and the Tracker it drives.

Time is explicit: ``now_s`` and ``t_recv_s`` are fake wall-clock values, so the
fallback and eviction timers are driven by the test, never by the clock.
"""

from __future__ import annotations

import math

import msgpack
import numpy as np
import pytest

from blepos.wire import codec
from blepos.runtime.messages import Incoming
from blepos.wire.keys import Keys
from blepos.core.pf import make_config
from blepos.wire.schemas import UNCLASSIFIED, Bundle, DistanceGrid, ErrorReport, LosObservations, ObsReading, Observations, \
    PoseEstimate
from blepos.runtime.localizer import LocalizerHandler, LocalizerSettings
from blepos.wire.site import Anchor, Bounds, Site
from blepos.core.surface import Grid
from blepos.engine.tracker import Epoch, Tracker

KEYS = Keys("lab")
VERSION = "gpc-test1"
GRID = DistanceGrid(start_m=0.0, stop_m=20.0, n=81)
TRUE_XY = (3.0, 5.0)


@pytest.fixture
def site() -> Site:
    # a 10 m x 8 m room, four beacons near the corners, receiver at 1 m
    corners = [(0.5, 0.5), (9.5, 0.5), (9.5, 7.5), (0.5, 7.5)]
    return Site(site_id="lab", anchors=tuple(Anchor(id=f"b{i + 1}", x_m=x, y_m=y, z_m=2.5)
                                             for i, (x, y) in enumerate(corners)),
                bounds=Bounds(xmin_m=0.0, xmax_m=10.0, ymin_m=0.0, ymax_m=8.0), receiver_height_m=1.0)


def _handler(site, seed, **kw) -> LocalizerHandler:
    settings = LocalizerSettings(**{"spec": "PFG-C", "n_particles": 200, "fallback_timeout_s": 0.5,
                                    "idle_timeout_s": 10.0, "health_interval_s": 0.0, **kw})
    return LocalizerHandler(site, KEYS, settings, rng=np.random.default_rng(seed))


def _ranges(site: Site, xy=TRUE_XY) -> np.ndarray:
    """Exact 3-D ranges from a target at ``xy`` (receiver height) to every anchor: (A,)."""
    A = site.anchor_positions()
    return np.sqrt((A[:, 0] - xy[0]) ** 2 + (A[:, 1] - xy[1]) ** 2 + (A[:, 2] - site.receiver_height_m) ** 2)


def _obs(site: Site, target: str, t_s: float, xy=TRUE_XY) -> Observations:
    return Observations(target_id=target, t_s=t_s, source_ids=(target,), readings=tuple(
        ObsReading(anchor_id=a, rssi_dbm=-70.0, count=1, range_m=float(d))
        for a, d in zip(site.anchor_ids(), _ranges(site, xy))))


def _los(site: Site, target: str, t_s: float, xy=TRUE_XY, version: str = VERSION) -> LosObservations:
    # every reading fully LOS at every distance: the classified filter weighs like the plain one
    obs = _obs(site, target, t_s, xy)
    return LosObservations.from_observations(obs, np.ones((len(obs.readings), GRID.n)), GRID, version)


def _in(msg, t_recv_s: float) -> Incoming:
    return Incoming(msg.key_expr(KEYS), codec.encode(msg), codec.ENCODING_MSGPACK, t_recv_s)


def _poses(out) -> list[PoseEstimate]:
    return [o.message for o in out if isinstance(o.message, PoseEstimate)]


# --------------------------------------------------------------------------- classified path


def test_los_gives_pose_with_model_version(site, seed):
    h = _handler(site, seed)
    out = h.handle([_in(_los(site, "t1", 100.0), t_recv_s=50.0)], now_s=50.02)
    assert len(out) == 1 and out[0].key == KEYS.pose("t1")
    p = out[0].message
    assert isinstance(p, PoseEstimate)
    assert (p.target_id, p.t_s, p.classifier_version, p.spec) == ("t1", 100.0, VERSION, "PFG-C")
    assert p.anchors_used == site.anchor_ids() and p.anchors_nlos == ()  # all curves are 1 > p_los
    assert 1.0 <= p.n_eff <= 200.0 and p.z_m == site.receiver_height_m
    assert p.latency_ms == pytest.approx(20.0)
    b = site.bounds
    assert b.xmin_m <= p.x_m <= b.xmax_m and b.ymin_m <= p.y_m <= b.ymax_m
    assert np.all(np.linalg.eigvalsh(p.cov_array()) >= 0.0)
    c = h.counters()
    assert c["los_received"] == 1 and c["poses_published"] == 1 and c["poses_unclassified"] == 0


def test_poses_are_built_unvalidated_but_valid_and_name_their_room(site, seed):
    # the handler makes its poses without validating them (trusted): each decodes, validated, to itself,
    # and its room is the site's room_at of its position (the batched lookup), for plain and classified
    from blepos.wire.site import Room

    site = site.model_copy(update={"rooms": (Room(name="west", points=((0, 0), (5, 0), (5, 8), (0, 8))),
                                             Room(name="east", points=((5, 0), (10, 0), (10, 8), (5, 8))))})
    for spec in ("PFG-C", "PFL+per-anchor+selfcal+tuned"):
        h = _handler(site, seed, spec=spec)
        poses = []
        for k in range(5):
            msgs = [_los(site, f"t{i}", 100.0 + k, xy=(1.0 + 2 * i, 4.0)) for i in range(4)]
            poses += _poses(h.handle([_in(m, 100.0 + k) for m in msgs], now_s=100.0 + k))
        assert len(poses) == 20
        for p in poses:
            assert codec.decode(PoseEstimate, codec.encode(p)) == p
            assert p.room == site.room_at(p.x_m, p.y_m) and p.room in ("west", "east")


def test_readings_of_anchors_the_site_does_not_know_are_left_out(site, seed):
    """A los that also names an anchor the site lacks ('zz', among its own) gives the same poses,
    bit for bit, as the los without it, epoch after epoch (the anchor rows are cached by the
    anchor tuple, so the second and third epochs take the cached path)."""
    def with_stranger(los: LosObservations) -> LosObservations:
        c = los.curves_array()
        rows = list(zip(los.anchor_ids, los.rssi_dbm, los.counts, los.range_m, c))
        rows.insert(2, ("zz", -60.0, 1, 3.0, np.full(GRID.n, 0.25)))
        a, r, n, z, cc = zip(*rows)
        return LosObservations(target_id=los.target_id, t_s=los.t_s, anchor_ids=a, rssi_dbm=r, counts=n,
                               range_m=z, source_ids=los.source_ids, los_curves=np.array(cc),
                               distance_grid=GRID, model_version=VERSION)

    plain, mixed = _handler(site, seed), _handler(site, seed)
    for k in range(3):
        los = _los(site, "t1", 1.0 + k, xy=(3.0 + 0.2 * k, 5.0))
        (a,), (b,) = (_poses(h.handle([_in(m, 10.0 + k)], 10.0 + k))
                      for h, m in ((plain, los), (mixed, with_stranger(los))))
        assert b.anchors_used == a.anchors_used == site.anchor_ids()
        assert (b.x_m, b.y_m, b.cov_xy_m2, b.n_eff) == (a.x_m, a.y_m, a.cov_xy_m2, a.n_eff)


def test_target_created_at_first_reading_and_evicted_when_idle(site, seed):
    h = _handler(site, seed, idle_timeout_s=10.0)
    assert "t1" not in h.targets and "t1" not in h.tracker
    h.handle([_in(_los(site, "t1", 1.0), 100.0)], 100.0)
    assert "t1" in h.targets and h.tracker.last_t("t1") == 1.0
    h.handle([_in(_los(site, "t1", 2.0), 105.0)], 105.0)  # input renews the idle timer
    assert h.tick(114.0) == [] and "t1" in h.targets  # 9 s idle: kept
    assert h.tick(115.5) == []  # 10.5 s idle: evicted, nothing published
    assert "t1" not in h.targets and "t1" not in h.tracker and h.counters()["evicted"] == 1
    # seen again: a new filter from the uniform prior (last time is the new epoch's)
    assert len(_poses(h.handle([_in(_los(site, "t1", 30.0), 130.0)], 130.0))) == 1
    assert h.tracker.last_t("t1") == 30.0 and h.counters()["targets"] == 1


def test_targets_in_one_batch_are_filtered_in_one_update(site, seed, monkeypatch):
    calls: list[list[str]] = []
    update = Tracker.update

    def counting_update(self, epochs):
        calls.append([e.target_id for e in epochs])
        return update(self, epochs)

    monkeypatch.setattr(Tracker, "update", counting_update)
    h = _handler(site, seed)
    batch = [_in(_los(site, t, 1.0, xy), 10.0) for t, xy in (("t1", (2, 2)), ("t2", (8, 6)), ("t3", (5, 4)))]
    poses = _poses(h.handle(batch, 10.0))
    assert calls == [["t1", "t2", "t3"]]
    assert [p.target_id for p in poses] == ["t1", "t2", "t3"] and h.counters()["targets"] == 3
    # two epochs of one target in a batch: one per target per update, in arrival order
    calls.clear()
    poses = _poses(h.handle([_in(_los(site, "t1", 2.0), 11.0), _in(_los(site, "t2", 2.0), 11.0),
                             _in(_los(site, "t1", 3.0), 11.0)], 11.0))
    assert calls == [["t1", "t2"], ["t1"]]
    assert [(p.target_id, p.t_s) for p in poses] == [("t1", 2.0), ("t2", 2.0), ("t1", 3.0)]


# --------------------------------------------------------------------------- fallback


def test_obs_without_los_falls_back_unclassified_and_los_switches_back(site, seed):
    h = _handler(site, seed, fallback_timeout_s=0.5)
    assert h.handle([_in(_obs(site, "t1", 1.0), 10.0)], 10.0) == []  # waits for its los twin
    assert h.tick(10.4) == []
    (p,) = _poses(h.tick(10.6))
    assert (p.t_s, p.classifier_version, p.spec) == (1.0, UNCLASSIFIED, "PFG")
    assert h.counters()["fallback_switches"] == 1 and h.counters()["poses_unclassified"] == 1
    # in fallback, later obs are used at once
    (p,) = _poses(h.handle([_in(_obs(site, "t1", 2.0), 11.0)], 11.0))
    assert (p.t_s, p.classifier_version) == (2.0, UNCLASSIFIED)
    # the first los switches the target back to classified
    (p,) = _poses(h.handle([_in(_los(site, "t1", 3.0), 12.0)], 12.0))
    assert (p.t_s, p.classifier_version, p.spec) == (3.0, VERSION, "PFG-C")
    assert h.counters()["classified_switches"] == 1
    # and obs wait for their twin again
    assert h.handle([_in(_obs(site, "t1", 4.0), 13.0)], 13.0) == []
    (p,) = _poses(h.handle([_in(_los(site, "t1", 4.0), 13.1)], 13.1))
    assert (p.t_s, p.classifier_version) == (4.0, VERSION)
    assert h.counters()["poses_published"] == 4 and h.counters()["obs_superseded"] == 1


def test_many_targets_falling_back_are_counted_each_but_logged_in_summaries(site, seed, caplog):
    # a classifier that stops for 300 targets at once: every obs used unclassified (one pose each),
    # each switch counted, but the log gets the first switch and then one line per 10 s, not 300
    import logging

    caplog.set_level(logging.INFO, logger="blepos.localizer")
    h = _handler(site, seed, fallback_timeout_s=0.5, switch_log_interval_s=10.0)
    names = [f"t{i:03d}" for i in range(300)]
    assert h.handle([_in(_obs(site, t, 1.0), 10.0 + i * 1e-3) for i, t in enumerate(names)], 10.3) == []
    poses = _poses(h.tick(10.55))  # the first ~50 obs are 0.5 s old
    poses += _poses(h.tick(11.0))
    assert sorted(p.target_id for p in poses) == names and all(p.classifier_version == UNCLASSIFIED for p in poses)
    poses = _poses(h.handle([_in(_los(site, t, 2.0), 11.5) for t in names], 11.5))  # back, all of them
    assert len(poses) == 300 and h.counters()["fallback_switches"] == h.counters()["classified_switches"] == 300
    h.tick(20.0)  # not yet 10 s since the first lines
    lines = [(r.event, r.targets) for r in caplog.records if getattr(r, "event", "") in ("fallback", "classified")]
    assert lines == [("fallback", 1), ("classified", 1)]
    h.tick(21.6)  # the summaries of the other 299 of each
    lines = [(r.event, r.targets) for r in caplog.records if getattr(r, "event", "") in ("fallback", "classified")]
    assert lines == [("fallback", 1), ("classified", 1), ("fallback", 299), ("classified", 299)]
    assert "299 targets" in caplog.records[-1].getMessage()


def test_a_backlog_in_the_localizer_does_not_make_los_late(site, seed):
    # obs and los arrived 1 ms apart but the localizer handles them 2 s later, in separate batches with
    # ticks between: the los is not late (it came right behind its obs), so no fallback
    h = _handler(site, seed, fallback_timeout_s=0.5)
    assert h.handle([_in(_obs(site, "t1", 1.0), 10.000)], 12.0) == []
    assert h.tick(12.0) == [] and h.tick(12.2) == []
    (p,) = _poses(h.handle([_in(_los(site, "t1", 1.0), 10.001)], 12.3))
    assert p.classifier_version == VERSION and h.counters()["fallback_switches"] == 0
    # inputs keep coming (other targets) but t1's los never does: expired once inputs that arrived
    # 0.5 s after its obs have been handled, although the wall clock is far ahead
    h.handle([_in(_obs(site, "t1", 2.0), 10.1)], 12.4)
    h.handle([_in(_los(site, "t2", 2.0), 10.5)], 12.5)
    assert h.tick(12.5) == []
    h.handle([_in(_los(site, "t2", 3.0), 10.7)], 12.6)
    (p,) = _poses(h.tick(12.6))
    assert (p.target_id, p.t_s, p.classifier_version) == ("t1", 2.0, UNCLASSIFIED)
    # its los, late, is a duplicate: skipped by its t_s alone, and it switches t1 back
    assert _poses(h.handle([_in(_los(site, "t1", 2.0), 10.8)], 12.7)) == []
    assert h.counters()["duplicates_skipped"] == 1 and h.counters()["classified_switches"] == 1
    assert not h.targets["t1"].fallback


def test_an_epoch_is_never_filtered_twice(site, seed):
    h = _handler(site, seed)
    # los after its obs was used unclassified: no second pose
    h.handle([_in(_obs(site, "t1", 1.0), 10.0)], 10.0)
    assert len(_poses(h.tick(11.0))) == 1
    assert _poses(h.handle([_in(_los(site, "t1", 1.0), 11.1)], 11.1)) == []
    assert h.counters()["duplicates_skipped"] == 1
    # obs after its los: superseded, nothing pending
    assert len(_poses(h.handle([_in(_los(site, "t1", 2.0), 12.0)], 12.0))) == 1
    assert h.handle([_in(_obs(site, "t1", 2.0), 12.1)], 12.1) == []
    assert h.counters()["obs_superseded"] == 1 and h.tick(math.inf) == []
    # obs and its los in one batch: one classified pose
    poses = _poses(h.handle([_in(_obs(site, "t1", 3.0), 13.0), _in(_los(site, "t1", 3.0), 13.0)], 13.0))
    assert [(p.t_s, p.classifier_version) for p in poses] == [(3.0, VERSION)]
    # an obs whose los never comes is still filtered (unclassified, first) when a later los arrives
    h.handle([_in(_obs(site, "t1", 4.0), 14.0)], 14.0)
    poses = _poses(h.handle([_in(_los(site, "t1", 5.0), 14.1)], 14.1))
    assert [(p.t_s, p.classifier_version) for p in poses] == [(4.0, UNCLASSIFIED), (5.0, VERSION)]
    assert h.counters()["poses_published"] == 5


def test_twins_later_than_the_epochs_remembered_are_not_filtered_again(site, seed):
    """150 obs filtered unclassified (no los came in time), then their 150 los twins: still 150
    poses. A target remembers its last 64 epoch times; the 86 los older than all of them are
    skipped as too old, each reported on errors/ (reason "stale"), the other 64 as duplicates (before,
    the 86 were filtered a second time)."""
    h = _handler(site, seed)
    n, now = 0, 100.0
    for k in range(150):
        n += len(_poses(h.handle([_in(_obs(site, "t1", 1.0 + 0.1 * k), now)], now)))
        n += len(_poses(h.tick(now + 1.0)))  # the los is late: the obs is used unclassified
        now += 0.01
    assert n == h.counters()["poses_unclassified"] == 150
    reports = []
    for k in range(150):
        out = h.handle([_in(_los(site, "t1", 1.0 + 0.1 * k), now + 2.0)], now + 2.0)
        n += len(_poses(out))
        reports += [o.message for o in out if isinstance(o.message, ErrorReport)]
        now += 0.01
    c = h.counters()
    assert n == c["poses_published"] == 150
    assert (c["too_old_skipped"], c["duplicates_skipped"]) == (86, 64)
    assert [r.reason_code for r in reports] == ["stale"] * 86 and "older than the last 64" in reports[0].detail


def test_tick_inf_flushes_pending_obs(site, seed):
    h = _handler(site, seed, fallback_timeout_s=60.0)
    assert h.handle([_in(_obs(site, t, 1.0), 10.0) for t in ("t1", "t2")], 10.0) == []
    assert h.tick(11.0) == []
    poses = _poses(h.tick(math.inf))
    assert sorted((p.target_id, p.classifier_version) for p in poses) == [("t1", UNCLASSIFIED), ("t2", UNCLASSIFIED)]
    assert all(not st.pending_obs for st in h.targets.values()) and h.tick(math.inf) == []


def test_an_obs_twin_is_decoded_only_if_it_is_used(site, seed):
    # While the classifier keeps up an obs is only read for its t_s (codec.peek_t_s); an invalid one is
    # rejected when it would be used (its los never came), never lost silently, never used.
    h = _handler(site, seed, fallback_timeout_s=0.5)
    assert len(_poses(h.handle([_in(_los(site, "t1", 1.0), 10.0)], 10.0))) == 1

    def raw(t_s, rssi=-70.0, target="t1"):
        d = _obs(site, target, t_s).model_dump()
        d["rssi_dbm"] = (rssi,) + d["rssi_dbm"][1:]
        return Incoming(KEYS.obs("t1"), msgpack.packb(d), codec.ENCODING_MSGPACK, 10.0)

    # invalid (RSSI 99 dBm), but its los twin comes: superseded, never decoded, no error here
    assert h.handle([raw(2.0, rssi=99.0)], 10.0) == []
    assert len(_poses(h.handle([_in(_los(site, "t1", 2.0), 10.1)], 10.1))) == 1
    assert h.counters()["obs_superseded"] == 1 and h.counters()["rejected"] == 0
    # invalid and no los: rejected at the fallback timeout, with the decoder's reason
    assert h.handle([raw(3.0, rssi=99.0)], 10.2) == []
    out = h.tick(10.8)
    errs = [o.message for o in out if isinstance(o.message, ErrorReport)]
    assert _poses(out) == [] and len(errs) == 1
    assert errs[0].reason_code == "schema" and "rssi_dbm" in errs[0].detail and errs[0].key == KEYS.obs("t1")
    # an obs on t1's key naming another target: rejected when used (the key is what access control
    # allows), filtered for neither; in fallback (decoded at once) the same
    assert len(_poses(h.handle([_in(_los(site, "t1", 3.5), 10.9)], 10.9))) == 1  # classified again
    assert h.handle([raw(4.0, target="t2")], 11.0) == []
    errs = [o.message for o in h.tick(math.inf) if isinstance(o.message, ErrorReport)]
    assert len(errs) == 1 and "target_id 't2' does not match the key's last chunk 't1'" in errs[0].detail
    out = h.handle([raw(4.5, target="t2")], 11.5)
    assert [o.message.reason_code for o in out] == ["schema"] and "t2" not in h.targets
    # a valid one in fallback is still used at once, and the books balance
    (p,) = _poses(h.handle([raw(5.0)], 12.0))
    assert (p.t_s, p.classifier_version) == (5.0, UNCLASSIFIED)
    c = h.counters()
    assert (c["obs_received"], c["obs_superseded"], c["rejected"], c["poses_unclassified"]) == (5, 1, 3, 1)


# --------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(("key", "payload", "reason"), [
    (KEYS.los("t1"), b"\xc1 not msgpack", "malformed"),
    (KEYS.obs("t1"), msgpack.packb({"schema_version": 1, "target_id": "t1"}), "schema"),  # no t_s
    ("blepos/elsewhere/los/t1", b"", "schema"),  # not this site's key
])
def test_bad_input_is_an_error_report(site, seed, key, payload, reason):
    h = _handler(site, seed)
    out = h.handle([Incoming(key, payload, codec.ENCODING_MSGPACK, 10.0), _in(_los(site, "t1", 1.0), 10.0)], 10.0)
    errs = [o for o in out if isinstance(o.message, ErrorReport)]
    assert len(errs) == 1 and errs[0].key == KEYS.errors("localizer")
    e = errs[0].message
    assert (e.service, e.reason_code, e.key, e.count_rejected_total) == ("localizer", reason, key, 1)
    assert e.detail
    assert len(_poses(out)) == 1  # the valid message next to it is still used
    assert h.counters()["rejected"] == 1 and h.counters()["rejected_by_reason"] == {reason: 1}


# --------------------------------------------------------------------------- tracker


def _static_run(site, spec: str, seed: int, n_epochs: int = 100, dt_s: float = 0.1) -> list:
    """Tracker results for a static target at TRUE_XY with exact ranges, one epoch per dt_s."""
    cfg = make_config(spec, n_particles=300, receiver_height_m=site.receiver_height_m)
    b = site.bounds
    tr = Tracker(cfg, site.anchor_positions(), (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m), np.random.default_rng(seed))
    idx, z = np.arange(len(site.anchors)), _ranges(site)
    # all-LOS curves for the classified spec
    curves = np.ones((len(idx), GRID.n)) if cfg.use_classifier else None
    grid = Grid(GRID.start_m, GRID.stop_m, GRID.n) if cfg.use_classifier else None
    out = []
    for k in range(n_epochs):
        (res,) = tr.update([Epoch("t1", dt_s * k, idx, z, curves, grid)])
        assert res.classified == cfg.use_classifier and 1.0 <= res.n_eff <= cfg.n_particles
        out.append(res)
    return out


@pytest.mark.parametrize("spec", ["PFG", "PFL"])
def test_tracker_static_target_with_exact_ranges_converges(site, seed, spec):
    """Reference: the true position. Exact ranges put the likelihood's peak there, so from the
    uniform prior the posterior mean must settle near it. Epochs 0.1 s apart: with the CV
    model's per-step velocity noise (Table I) and sparser epochs, phantom velocity makes the
    estimate wander by a similar amount. Measured over 400 seeds (N = 300): the 20-epoch
    average stays within 0.42 m and single estimates within 0.46 m of the truth."""
    results = _static_run(site, spec, seed)
    est = np.array([(r.mean[0], r.mean[2]) for r in results])
    err = np.hypot(est[:, 0] - TRUE_XY[0], est[:, 1] - TRUE_XY[1])
    assert np.hypot(*(est[-20:].mean(axis=0) - TRUE_XY)) < 0.5, np.round(err[-20:], 3)
    assert err[-20:].max() < 0.75, np.round(err[-20:], 3)
    # the cloud shrank from the uniform prior over the room: trace w^2/12 + h^2/12 = 13.7 m^2
    # (measured at the end: about 1 m^2, set by sigma_n = 3 m and the process noise)
    b = site.bounds
    prior_trace = ((b.xmax_m - b.xmin_m) ** 2 + (b.ymax_m - b.ymin_m) ** 2) / 12.0
    assert np.trace(results[-1].cov_xy) < 0.25 * prior_trace


def test_tracker_all_los_classified_equals_plain(site, seed):
    """With every reading LOS (p(c | z, x) = 1 > p_los) eq. 3 reduces to the plain likelihood:
    PFG-C gives PFG's numbers for the same seed."""
    for c, p in zip(_static_run(site, "PFG-C", seed, n_epochs=30), _static_run(site, "PFG", seed, n_epochs=30)):
        np.testing.assert_allclose(c.mean, p.mean, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(c.cov_xy, p.cov_xy, rtol=1e-12, atol=1e-12)
        assert c.n_eff == pytest.approx(p.n_eff, rel=1e-12)


# --------------------------------------------------------------------------- scale-out


def test_rendezvous_owner_is_stable_balanced_and_moves_only_the_lost_targets():
    from blepos.runtime.localizer import rendezvous_owner

    targets = [f"t{i}" for i in range(2000)]
    three = {t: rendezvous_owner(t, ["a", "b", "c"]) for t in targets}
    assert three == {t: rendezvous_owner(t, ["c", "a", "b"]) for t in targets}  # order does not matter
    share = np.array([sum(o == x for o in three.values()) for x in "abc"]) / len(targets)
    # binomial(2000, 1/3): sd 1.05 %; 6 sd either way
    assert np.all(np.abs(share - 1 / 3) < 0.065), share
    two = {t: rendezvous_owner(t, ["a", "b"]) for t in targets}
    # c left: only c's targets moved, each to a or b; nobody else's changed hands
    assert all(two[t] == three[t] for t in targets if three[t] != "c")


def test_membership_changes_hand_targets_over(site):
    from blepos.runtime.messages import LIVELINESS_DELETE, LIVELINESS_PUT
    from blepos.runtime.localizer import rendezvous_owner

    h = _handler(site, 0, instance_id="me", fallback_timeout_s=0.01)
    targets = [f"p{i}" for i in range(40)]

    def feed(t_s, now):
        batch = [Incoming(KEYS.obs(t), codec.encode(_obs(site, t, t_s)), codec.ENCODING_MSGPACK, now)
                 for t in targets]
        out = h.handle(batch, now)
        return [o for o in out + h.tick(now + 0.05) if isinstance(o.message, PoseEstimate)]

    feed(1.0, 100.0)
    assert len(h.targets) == 40  # alone: owns everything
    h.handle([Incoming(KEYS.alive("localizer", "other"), b"", LIVELINESS_PUT, 101.0)], 101.0)
    mine = {t for t in targets if rendezvous_owner(t, ["me", "other"]) == "me"}
    assert 0 < len(mine) < 40
    assert set(h.targets) == mine and h.counters()["handed_over"] == 40 - len(mine)
    poses = feed(2.0, 102.0)
    assert {o.message.target_id for o in poses} == mine
    assert h.counters()["not_owned"] == 40 - len(mine)
    # the other instance died: its targets come back (filters start afresh at their next input)
    h.handle([Incoming(KEYS.alive("localizer", "other"), b"", LIVELINESS_DELETE, 103.0)], 103.0)
    poses = feed(3.0, 104.0)
    assert {o.message.target_id for o in poses} == set(targets)
    assert h.counters()["instances"] == 1


def test_recent_times_remembers_the_last_epochs_in_any_order():
    # the ring answers "already filtered?" by value; a time after the newest is answered without a scan
    from blepos.runtime.localizer import _RecentTimes

    r = _RecentTimes(4)
    assert 1.0 not in r and math.nan not in r
    for t in (3.0, 1.0, 2.0):
        r.append(t)
    assert all(t in r for t in (1.0, 2.0, 3.0)) and 2.5 not in r and 4.0 not in r and 0.5 not in r
    r.append(5.0)
    r.append(4.0)  # overwrites 3.0, the oldest
    assert 3.0 not in r and all(t in r for t in (1.0, 2.0, 4.0, 5.0)) and 6.0 not in r


def test_obs_are_subscribed_only_while_the_fallback_may_need_them(site, seed):
    # obs/** is wanted while no classifier is alive, while los stop for obs_watch_s, and for obs_hold_s
    # after either or after an unclassified epoch; never while los flow from a live classifier
    from blepos.runtime.messages import LIVELINESS_DELETE, LIVELINESS_PUT

    h = _handler(site, seed, obs_watch_s=1.0, obs_hold_s=5.0)
    obs_key = frozenset({KEYS.obs_all()})
    alive = KEYS.alive("classifier", "c1")
    h.tick(100.0)
    assert h.wanted_subscriptions() == obs_key  # no classifier seen yet
    h.handle([Incoming(alive, b"", LIVELINESS_PUT, 100.1)], 100.1)
    h.handle([_in(_los(site, "t1", 1.0), 100.2)], 100.2)
    assert h.wanted_subscriptions() == obs_key  # held for 5 s after the last need (100.0)
    h.handle([_in(_los(site, "t1", 1.5), 105.1)], 105.1)
    assert h.wanted_subscriptions() == frozenset()  # classifier alive, los flowing, hold over
    h.tick(105.9)
    assert h.wanted_subscriptions() == frozenset()  # 0.8 s without los: not yet
    h.tick(106.2)
    assert h.wanted_subscriptions() == obs_key  # 1.1 s without los: the classifier may be silent
    # the obs that then come are used when their los stays away, and each unclassified epoch
    # holds the subscription
    h.handle([_in(_obs(site, "t1", 2.0), 106.3)], 106.3)
    (p,) = _poses(h.tick(107.0))
    assert p.classifier_version == UNCLASSIFIED
    h.handle([_in(_los(site, "t1", 3.0), 111.5)], 111.5)
    assert h.wanted_subscriptions() == obs_key  # the unclassified epoch at 107.0 holds it to 112.0
    h.handle([_in(_los(site, "t1", 3.5), 112.1)], 112.1)
    assert h.wanted_subscriptions() == frozenset()
    # a classifier's liveliness token goes away: obs at once
    h.handle([Incoming(alive, b"", LIVELINESS_DELETE, 112.2)], 112.2)
    assert h.wanted_subscriptions() == obs_key and h.counters()["classifiers"] == 0
    c = h.counters()
    assert c["obs_subscribed"] is True and c["obs_subscription_changes"] == 5
    # obs_always: the old behaviour, every obs twin received
    h2 = _handler(site, seed, obs_always=True, obs_hold_s=0.0)
    h2.handle([Incoming(alive, b"", LIVELINESS_PUT, 100.0), _in(_los(site, "t1", 1.0), 100.0)], 100.0)
    assert h2.wanted_subscriptions() == obs_key


def test_a_bundle_of_los_is_filtered_as_the_same_los_one_by_one(site, seed):
    los = [_los(site, f"t{i}", 100.0, xy=(2.0 + i, 4.0)) for i in range(6)]
    singles = [_in(m, t_recv_s=50.0) for m in los]
    want = _poses(_handler(site, seed).handle(singles, now_s=50.02))
    bundle = Bundle(items=tuple((m.target_id, codec.encode(m)) for m in los[1:]))
    h = _handler(site, seed)
    batch = [singles[0], Incoming(KEYS.bundle("los", "c1"), codec.encode(bundle), codec.ENCODING_MSGPACK, 50.0),
             Incoming(KEYS.bundle("los", "c1"), msgpack.packb({"items": []}), codec.ENCODING_MSGPACK, 50.0)]
    out = h.handle(batch, now_s=50.02)
    assert _poses(out) == want and len(want) == 6  # same epochs, same random draws: the same poses
    errs = [o.message for o in out if isinstance(o.message, ErrorReport)]
    assert len(errs) == 1 and errs[0].reason_code == "schema" and errs[0].key == KEYS.bundle("los", "c1")
    assert h.counters()["los_received"] == 6


# --------------------------------------------------------------------------- engine specs, guards


def test_two_model_versions_in_one_round_each_use_their_own_p_los(site, seed):
    """During a model switch one round holds los of two versions: each is filtered with its p_los (the
    threshold decides the NLOS set, so the set tells which was used)."""
    h = _handler(site, seed)
    h.model_p_los.update({"gpc-old": 0.99, "gpc-new": 0.01})
    grid_p = np.full(GRID.n, 0.5)  # every reading p(LOS) = 0.5: NLOS under 0.99, LOS under 0.01
    msgs = []
    for target, version in (("t1", "gpc-old"), ("t2", "gpc-new")):
        obs = _obs(site, target, 100.0)
        msgs.append(LosObservations.from_observations(obs, np.tile(grid_p, (len(obs.readings), 1)), GRID, version))
    poses = {p.target_id: p for p in _poses(h.handle([_in(m, 50.0) for m in msgs], now_s=50.01))}
    assert set(poses["t1"].anchors_nlos) == set(site.anchor_ids())
    assert poses["t2"].anchors_nlos == ()


def test_an_exception_in_the_filter_is_reported_and_the_service_goes_on(site, seed, monkeypatch):
    h = _handler(site, seed)
    real = h.tracker.update
    calls = []

    def broken(epochs):
        calls.append(1)
        if len(calls) == 1:
            raise FloatingPointError("injected")
        return real(epochs)

    monkeypatch.setattr(h.tracker, "update", broken)
    out = h.handle([_in(_los(site, "t1", 100.0), 50.0)], now_s=50.01)
    errors = [o.message for o in out if isinstance(o.message, ErrorReport)]
    assert len(errors) == 1 and errors[0].reason_code == "internal" and "injected" in errors[0].detail
    assert h.counters()["internal_errors"] == 1
    assert len(_poses(h.handle([_in(_los(site, "t1", 101.0), 51.0)], now_s=51.01))) == 1


def test_a_plain_spec_filters_obs_at_once(site, seed):
    """Without the classifier an obs is filtered on arrival (no wait for a los twin, no fallback)."""
    h = _handler(site, seed, spec="PFL+per-anchor+relative+tuned")
    assert h.wanted_subscriptions() == frozenset() and not h.uses_classifier
    poses = _poses(h.handle([_in(_obs(site, "t1", 100.0), 50.0)], now_s=50.01))
    assert len(poses) == 1 and poses[0].spec == "PFL+per-anchor+relative+tuned"
    assert h.counters()["fallback_switches"] == 0
