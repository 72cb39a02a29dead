"""Ingest handler without Zenoh: validation, anchors, dedup, re-ordering, windows, medians, ranges.

References: medians by ``statistics.median`` of the raw values, ranges from the
closed-form inverse of the log-distance model d = d0 10^((A - rssi) / (10 gamma))
(Ghaffari Jadidi et al., ICRA 2018, Sec. IV-B; Table I defaults).
"""

from __future__ import annotations

import json
import math
import random
import statistics

import msgpack
import pytest
from hypothesis import HealthCheck, given, settings as hsettings, strategies as st

from blepos.wire import codec
from blepos.runtime.messages import Incoming, Outgoing
from blepos.wire.keys import Keys
from blepos.core.pathloss import PathLoss
from blepos.wire.schemas import ErrorReport, Observations, ScanReading, ScanReport
from blepos.services.ingest import GATEWAY_WINDOW_S, IngestHandler, IngestSettings
from blepos.wire.site import Anchor, Bounds, Site

NOW = 1_700_000_000.0  # wall clock for handle(); scan times are far in its past (replays)
MSGPACK, JSON = codec.ENCODING_MSGPACK, codec.ENCODING_JSON
BOUNDS = Bounds(xmin_m=0, xmax_m=10, ymin_m=0, ymax_m=10)


def receiver_site(**kw) -> Site:
    anchors = (
        Anchor(id="b1", x_m=0, y_m=0, z_m=2),
        Anchor(id="b2", x_m=10, y_m=0, z_m=2, pathloss=PathLoss(a_dbm=-59.0, gamma=2.0, d0_m=1.0)),
        Anchor(id="b3", x_m=0, y_m=10, z_m=2),
    )
    return Site(site_id="lab", mode="receiver", anchors=anchors, bounds=BOUNDS, **kw)


def gateway_site() -> Site:
    anchors = tuple(Anchor(id=f"g{i}", x_m=float(i), y_m=0, z_m=2) for i in (1, 2, 3))
    return Site(site_id="hall", mode="gateway", anchors=anchors, bounds=BOUNDS)


def make(site: Site, **settings) -> IngestHandler:
    return IngestHandler(site, Keys(site.site_id), IngestSettings(**settings))


def ref_range(p: PathLoss, rssi: float) -> float:
    return min(max(p.d0_m * 10 ** ((p.a_dbm - rssi) / (10 * p.gamma)), 0.05), 1000.0)


def scan_msg(h: IngestHandler, source: str, seq: int, t_s: float, readings, *, kind=None,
             encoding=MSGPACK, site_id=None, key=None) -> Incoming:
    """A scan as it arrives; readings are (id, rssi) pairs, encoded raw so invalid values get through."""
    obj = {"schema_version": 1, "source_id": source, "kind": kind or h.mode, "t_s": t_s, "seq": seq,
           "readings": [{"id": i, "rssi_dbm": r} for i, r in readings]}
    if site_id is not None:
        obj["site_id"] = site_id
    payload = json.dumps(obj).encode() if encoding == JSON else msgpack.packb(obj, use_bin_type=True)
    return Incoming(key or h.keys.scan(source), payload, encoding, NOW)


def split(out: list[Outgoing]) -> tuple[list[Observations], list[ErrorReport]]:
    obs = [o.message for o in out if isinstance(o.message, Observations)]
    errs = [o.message for o in out if isinstance(o.message, ErrorReport)]
    assert len(obs) + len(errs) == len(out)
    for o in out:
        assert o.key == o.message.key_expr(Keys(o.key.split("/")[1]))
    return obs, errs


def run(h: IngestHandler, msgs, now=NOW) -> tuple[list[Observations], list[ErrorReport]]:
    """Feed messages one per batch, then flush everything."""
    out: list[Outgoing] = []
    for m in msgs:
        out += h.handle([m], now)
    out += h.tick(math.inf)
    return split(out)


def assert_balanced(h: IngestHandler, obs: list[Observations]) -> None:
    c = h.counters()
    assert c["readings_received"] == c["readings_accepted"] + c["readings_rejected"]
    assert c["scans_received"] == c["scans_accepted"] + c["scans_rejected"]
    assert c["pending"] == 0 and c["pending_scans"] == 0 and c["open_windows"] == 0
    assert c["readings_dropped_internal"] == 0
    assert sum(r.count for o in obs for r in o.readings) == c["readings_accepted"]


# --------------------------------------------------------------------------- aggregation


def test_receiver_scan_median_count_range():
    site = receiver_site()
    h = make(site)
    assert h.window_s == 0.0
    rs = [("b1", -60), ("b1", -71), ("b1", -65), ("b1", -66), ("b2", -80), ("b3", 20)]
    obs, errs = run(h, [scan_msg(h, "phone1", 0, 1000.0, rs)])
    assert errs == []
    (o,) = obs
    assert o.target_id == "phone1" and o.t_s == 1000.0 and o.source_ids == ("phone1",)
    by = {r.anchor_id: r for r in o.readings}
    assert by["b1"].count == 4 and by["b1"].rssi_dbm == statistics.median([-60, -71, -65, -66]) == -65.5
    assert by["b1"].range_m == pytest.approx(ref_range(site.pathloss, -65.5), rel=1e-12)
    # b2 has its own path-loss model: -80 dBm at A=-59, gamma=2, d0=1 -> 10^(21/20) m
    assert by["b2"].range_m == pytest.approx(10 ** (21 / 20), rel=1e-12)
    # 20 dBm is far above A: the model gives a few mm, clipped to 5 cm
    assert by["b3"].range_m == 0.05
    assert_balanced(h, obs)
    # the published message survives the codec
    assert codec.decode(Observations, codec.encode(o)) == o


@hsettings(max_examples=150, deadline=None)
@given(st.lists(st.tuples(st.sampled_from(["b1", "b2", "b3"]),
                          st.one_of(st.integers(-127, 20), st.floats(-127.0, 20.0))), min_size=1, max_size=8))
def test_each_scan_is_one_obs_of_medians_counts_and_ranges(rs):
    """Window 0 (each scan its own obs; ingest takes a shortcut when every anchor is heard once): the
    obs against the aggregate computed here, and valid as the schema wants it (ingest does not
    validate what it makes; the classifier does)."""
    site = receiver_site()
    h = make(site)
    obs, errs = run(h, [scan_msg(h, "phone1", 0, 1000.0, rs)])
    assert errs == []
    (o,) = obs
    anchors = sorted({a for a, _ in rs})
    med = {a: float(statistics.median([r for b, r in rs if b == a])) for a in anchors}
    assert o.anchor_ids == tuple(anchors) and o.rssi_dbm == tuple(med[a] for a in anchors)
    assert o.counts == tuple(sum(b == a for b, _ in rs) for a in anchors)
    assert o.range_m == pytest.approx([ref_range(site.pathloss_for(a), med[a]) for a in anchors], rel=1e-12)
    assert o.source_ids == ("phone1",) and o.t_s == 1000.0 and type(o.t_s) is float
    assert codec.decode(Observations, codec.encode(o)) == o
    assert_balanced(h, obs)


def test_range_clipped_at_1000_m():
    site = receiver_site(pathloss=PathLoss(a_dbm=-40.0, gamma=0.5, d0_m=1.0))
    h = make(site)
    (o,), _ = run(h, [scan_msg(h, "p", 0, 5.0, [("b1", -127)])])
    assert o.readings[0].range_m == 1000.0


def test_gateway_window_merges_gateways_per_tag():
    site = gateway_site()
    assert make(site).window_s == GATEWAY_WINDOW_S == 1.0
    h = make(site, window_s=0.25, window_expect_s=0.0)  # fixed windows
    msgs = [
        scan_msg(h, "g1", 0, 100.00, [("tagA", -70), ("tagB", -80)]),
        scan_msg(h, "g2", 0, 100.05, [("tagA", -75)]),
        scan_msg(h, "g1", 1, 100.10, [("tagA", -72)]),
        scan_msg(h, "g3", 0, 100.20, [("tagA", -90), ("tagB", -60)]),
        # 100.30 >= 100.00 + 0.25: a new window for tagA
        scan_msg(h, "g2", 1, 100.30, [("tagA", -77)]),
    ]
    obs, errs = run(h, msgs)
    assert errs == []
    a = [o for o in obs if o.target_id == "tagA"]
    b = [o for o in obs if o.target_id == "tagB"]
    assert [o.t_s for o in a] == [100.20, 100.30]
    first = {r.anchor_id: r for r in a[0].readings}
    assert first["g1"].count == 2 and first["g1"].rssi_dbm == -71.0
    assert first["g2"].count == 1 and first["g3"].rssi_dbm == -90
    assert set(a[0].source_ids) == {"g1", "g2", "g3"}
    assert a[1].readings[0].anchor_id == "g2" and a[1].source_ids == ("g2",)
    assert len(b) == 1 and {r.anchor_id for r in b[0].readings} == {"g1", "g3"}
    assert_balanced(h, obs)


def test_gateway_window_closes_once_every_recent_gateway_is_in():
    """A tag's first window lasts window_s (nothing known yet); later windows close at the reading that
    completes the set of gateways heard in the window_expect_s before, and a gateway silent for longer is
    no longer waited for. Times by hand: window 1 s, expect 3 s."""
    h = make(gateway_site(), reorder_s=0.0)
    t = 200.0
    msgs = [scan_msg(h, "g1", 0, t, [("tag", -70)]), scan_msg(h, "g2", 0, t + 0.3, [("tag", -71)]),
            scan_msg(h, "g3", 0, t + 0.6, [("tag", -72)]),
            # first window [200, 201): closed by the next reading past its end
            scan_msg(h, "g2", 1, t + 1.1, [("tag", -73)]), scan_msg(h, "g1", 1, t + 1.2, [("tag", -74)]),
            scan_msg(h, "g3", 1, t + 1.4, [("tag", -75)]),  # complete: closes here, at 201.4
            scan_msg(h, "g1", 2, t + 1.5, [("tag", -76)]),  # a new window, waits for g2 and g3
            scan_msg(h, "g2", 2, t + 1.6, [("tag", -77)]), scan_msg(h, "g3", 2, t + 1.7, [("tag", -78)]),
            # g3 falls silent: the window opened at 202.5 still waits for it (heard 0.8 s before) and
            # ends at 203.5; the one opened at 204.8 no longer does (3.1 s since) and closes with g2
            scan_msg(h, "g1", 3, t + 2.5, [("tag", -79)]), scan_msg(h, "g2", 3, t + 2.6, [("tag", -80)]),
            scan_msg(h, "g1", 4, t + 4.8, [("tag", -81)]), scan_msg(h, "g2", 4, t + 4.9, [("tag", -82)])]
    out = []
    for m in msgs:
        out += h.handle([m], NOW)
    obs, errs = split(out)
    assert errs == []
    assert [(o.t_s, o.anchor_ids) for o in obs] == [
        (200.6, ("g1", "g2", "g3")), (201.4, ("g1", "g2", "g3")), (201.7, ("g1", "g2", "g3")),
        (202.6, ("g1", "g2")), (204.9, ("g1", "g2"))]
    more, _ = split(h.tick(math.inf))
    assert more == []
    assert_balanced(h, obs)


def test_receiver_window_and_watermark_close():
    h = make(receiver_site(), window_s=0.1, reorder_s=0.0)
    out = []
    for k, t in enumerate([0.0, 0.03, 0.06, 0.09, 0.10, 0.13]):
        out += h.handle([scan_msg(h, "p", k, 10.0 + t, [("b1", -60 - k)])], NOW)
    obs, _ = split(out)
    # the window [10.0, 10.1) was emitted when the watermark reached 10.1, before any flush
    assert len(obs) == 1 and obs[0].readings[0].count == 4 and obs[0].t_s == pytest.approx(10.09)
    obs2, _ = split(h.tick(math.inf))
    assert len(obs2) == 1 and obs2[0].readings[0].count == 2
    assert_balanced(h, obs + obs2)


def test_silent_tag_is_not_held_by_a_busy_stream():
    h = make(gateway_site(), reorder_s=0.1)
    out = h.handle([scan_msg(h, "g1", 0, 50.0, [("gone", -70), ("here", -70)])], NOW)
    for k in range(1, 20):  # 1.9 s of data time: past the default window plus the re-order hold
        out += h.handle([scan_msg(h, "g1", k, 50.0 + 0.1 * k, [("here", -70)])], NOW)
    obs, _ = split(out)
    assert "gone" in {o.target_id for o in obs}  # closed by the watermark, no idle flush needed


# --------------------------------------------------------------------------- dedup, order, late


def test_duplicate_rejected_and_seq_reset_accepted():
    h = make(receiver_site())
    m = scan_msg(h, "p", 7, 20.0, [("b1", -60), ("b2", -70)])
    restarted = scan_msg(h, "p", 7, 25.0, [("b1", -61)])  # same seq, other time: the phone restarted
    obs, errs = run(h, [m, m, restarted])
    assert [e.reason_code for e in errs] == ["duplicate"]
    assert "seq 7" in errs[0].detail and errs[0].source_id == "p" and errs[0].key == h.keys.scan("p")
    c = h.counters()
    assert c["rejected_by_reason"] == {"duplicate": 1} and c["readings_rejected"] == 2
    assert c["seq_resets"] == 1 and len(obs) == 2
    assert_balanced(h, obs)


@hsettings(max_examples=200, deadline=None)
@given(st.integers(1, 6), st.lists(st.tuples(st.integers(0, 12), st.floats(0, 100)), max_size=60))
def test_seq_memory_remembers_the_last_n_new_seqs(n, ops):
    """_SeqMemory against a reference written here: an insertion-ordered map of the last n distinct
    seqs added (a seq seen again keeps its place and takes the new time). Counting up, down and
    restarting (seqs 0..12 in any order) all go through both its fast path and its search."""
    from collections import OrderedDict

    from blepos.runtime.ingest import _SeqMemory

    mem, ref = _SeqMemory(n), OrderedDict()
    for seq, t in ops:
        assert mem.seen(seq) == ref.get(seq)
        mem.add(seq, t)
        if seq not in ref and len(ref) == n:
            ref.popitem(last=False)
        ref[seq] = t
    for seq in range(14):
        assert mem.seen(seq) == ref.get(seq)


def test_dedup_memory_is_bounded():
    h = make(receiver_site(), dedup_window=3, max_sources=2)
    msgs = [scan_msg(h, "p", s, 1.0 + s, [("b1", -60)]) for s in range(5)]
    msgs.append(scan_msg(h, "p", 0, 1.0, [("b1", -60)]))  # forgotten: seq 0 fell out of the window
    msgs.append(scan_msg(h, "p", 4, 5.0, [("b1", -60)]))  # remembered
    for src in ("q", "r"):  # evicts "p"
        msgs.append(scan_msg(h, src, 0, 9.0, [("b1", -60)]))
    msgs.append(scan_msg(h, "p", 4, 5.0, [("b1", -60)]))  # "p" was evicted: accepted again
    obs, errs = run(h, msgs)
    assert [e.reason_code for e in errs] == ["duplicate"]
    assert h.counters()["sources_evicted"] == 2
    assert len(h._seqs) <= 2
    assert_balanced(h, obs)


def test_reorder_within_window(rng):
    h = make(receiver_site(), reorder_s=0.1)
    ts = [200.0 + 0.02 * k for k in range(60)]
    order = list(range(60))
    # shuffle within blocks of 4 scans (span 0.06 s < reorder_s)
    for b in range(0, 60, 4):
        block = order[b:b + 4]
        rng.shuffle(block)
        order[b:b + 4] = block
    msgs = [scan_msg(h, "p", k, ts[k], [("b1", -60.0 - k % 7)]) for k in order]
    obs, errs = run(h, msgs)
    assert errs == [] and h.counters()["late"] == 0
    assert [o.t_s for o in obs] == ts


def test_late_scan_is_emitted_on_its_own():
    h = make(receiver_site(), reorder_s=0.1)
    out = []
    for k in range(10):
        out += h.handle([scan_msg(h, "p", k, 300.0 + 0.1 * k, [("b1", -60)])], NOW)
    out += h.handle([scan_msg(h, "p", 99, 300.05, [("b2", -70)])], NOW)  # older than emitted obs
    obs, errs = split(out + h.tick(math.inf))
    assert errs == [] and h.counters()["late"] == 1
    late = [o for o in obs if o.readings[0].anchor_id == "b2"]
    assert len(late) == 1 and late[0].t_s == 300.05
    assert_balanced(h, obs)


def test_idle_flush_on_wall_clock():
    h = make(receiver_site(), reorder_s=10.0, idle_flush_s=0.5)
    assert h.handle([scan_msg(h, "p", 0, 1.0, [("b1", -60)])], NOW) == []
    assert h.tick(NOW + 0.4) == []
    assert h.counters()["pending"] == 1
    obs, _ = split(h.tick(NOW + 0.6))
    assert len(obs) == 1 and h.counters()["pending"] == 0
    # data time restarts after the flush: a replay from the beginning is not "late"
    out = h.handle([scan_msg(h, "p", 1, 0.5, [("b1", -60)])], NOW + 1.0)
    obs, _ = split(out + h.tick(math.inf))
    assert len(obs) == 1 and h.counters()["late"] == 0


def test_handle_after_long_gap_flushes_first():
    h = make(receiver_site(), reorder_s=10.0)
    h.handle([scan_msg(h, "p", 0, 1.0, [("b1", -60)])], NOW)
    obs, _ = split(h.handle([scan_msg(h, "p", 1, 2.0, [("b1", -60)])], NOW + 5.0))
    assert len(obs) == 1 and obs[0].t_s == 1.0


# --------------------------------------------------------------------------- rejections


@pytest.mark.parametrize("encoding", [MSGPACK, JSON])
def test_bad_readings_rejected_the_rest_kept(encoding):
    h = make(receiver_site())
    rs = [("b1", -60), ("nope", -70), ("b2", -200), ("b3", float("nan")), ("b2", 50), ("b3", -75)]
    obs, errs = run(h, [scan_msg(h, "p", 0, 1.0, rs, encoding=encoding)])
    (o,) = obs
    assert {(r.anchor_id, r.rssi_dbm) for r in o.readings} == {("b1", -60), ("b3", -75)}
    reasons = {e.reason_code: e for e in errs}
    # -200 and 50 dBm violate a bound; NaN is not a number at all
    assert set(reasons) == {"unknown_anchor", "out_of_range", "schema"}
    assert "'nope'" in reasons["unknown_anchor"].detail
    assert "readings.2" in reasons["out_of_range"].detail and "readings.4" in reasons["out_of_range"].detail
    assert "readings.3" in reasons["schema"].detail
    c = h.counters()
    assert c["rejected_by_reason"] == {"unknown_anchor": 1, "out_of_range": 2, "schema": 1}
    assert c["readings_received"] == 6 and c["readings_accepted"] == 2 and c["readings_rejected"] == 4
    assert errs[-1].count_rejected_total == 4
    assert_balanced(h, obs)


def test_json_and_msgpack_scans_give_the_same_obs():
    got = []
    for enc in (MSGPACK, JSON, None):
        h = make(receiver_site())
        m = scan_msg(h, "p", 0, 1.0, [("b1", -61.5), ("b2", -70)], encoding=enc or JSON)
        if enc is None:  # no encoding: sniffed
            m = Incoming(m.key, m.payload, "zenoh/bytes", NOW)
        obs, errs = run(h, [m])
        assert errs == []
        got.append(obs)
    assert got[0] == got[1] == got[2]


def test_scan_encoded_by_codec_is_accepted():
    h = make(receiver_site())
    scan = ScanReport(source_id="p", kind="receiver", t_s=3.0, seq=1, site_id="lab",
                      readings=(ScanReading(id="b1", rssi_dbm=-60),))
    for enc in (MSGPACK, JSON):
        h = make(receiver_site())
        obs, errs = run(h, [Incoming(h.keys.scan("p"), codec.encode(scan, enc), enc, NOW)])
        assert errs == [] and obs[0].readings[0].rssi_dbm == -60


@pytest.mark.parametrize(
    "payload, reason",
    [
        (b"\xc1\xc1garbage", "malformed"),
        (b"{not json", "malformed"),
        (b"", "malformed"),
        (msgpack.packb([1, 2, 3]), "schema"),
        (msgpack.packb({"source_id": "p", "kind": "receiver", "t_s": 1.0}), "schema"),
        (json.dumps({"schema_version": 1, "source_id": "p", "kind": "receiver", "t_s": -1.0, "seq": 0}).encode(),
         "schema"),
    ],
)
def test_malformed_payloads(payload, reason):
    h = make(receiver_site())
    obs, errs = run(h, [Incoming(h.keys.scan("p"), payload, "", NOW)])
    assert obs == [] and [e.reason_code for e in errs] == [reason]
    assert errs[0].service == "ingest" and errs[0].key == h.keys.scan("p") and errs[0].detail
    c = h.counters()
    assert c["scans_rejected"] == 1 and c["rejected_by_reason"] == {reason: 1}


def test_too_large_payload():
    h = make(receiver_site())
    obs, errs = run(h, [Incoming(h.keys.scan("p"), b"\x00" * (codec.DEFAULT_MAX_BYTES + 1), MSGPACK, NOW)])
    assert [e.reason_code for e in errs] == ["too_large"]


def test_scan_level_rejections():
    h = make(receiver_site())
    good = [("b1", -60), ("b2", -65)]
    msgs = [
        scan_msg(h, "p", 0, 1.0, good, site_id="elsewhere"),
        scan_msg(h, "p", 1, 1.0, good, key=h.keys.scan("q")),  # key names another source
        scan_msg(h, "p", 2, 1.0, good, kind="gateway"),
        scan_msg(h, "p", 3, NOW + 301.0, good),  # an hour-ahead clock: in the future
        scan_msg(h, "p", 4, 1.0, good, key="blepos/other/scan/p"),
        scan_msg(h, "p", 5, 1.0, good, site_id="lab"),  # fine
    ]
    obs, errs = run(h, msgs)
    assert [e.reason_code for e in errs] == ["wrong_site", "schema", "schema", "out_of_range", "schema"]
    assert "'elsewhere'" in errs[0].detail
    assert "key's last chunk" in errs[1].detail
    assert "need a gateway-mode site" in errs[2].detail
    assert "ahead of the wall clock" in errs[3].detail
    assert len(obs) == 1
    c = h.counters()
    assert c["readings_rejected"] == 10 and c["readings_accepted"] == 2
    assert_balanced(h, obs)


def test_future_check_can_be_disabled_and_past_is_accepted():
    h = make(receiver_site(), max_future_s=None)
    obs, errs = run(h, [scan_msg(h, "p", 0, NOW + 1e6, [("b1", -60)]), scan_msg(h, "p", 1, 0.0, [("b1", -60)])])
    assert errs == [] and len(obs) == 2


def test_past_check_when_enabled_rejects_stale_clocks():
    h = make(receiver_site(), max_past_s=86400.0)
    obs, errs = run(h, [scan_msg(h, "p", 0, 12.0, [("b1", -60)]),  # a clock that restarted at 1970
                        scan_msg(h, "p", 1, NOW - 3600.0, [("b1", -60), ("b2", -61)])])
    assert [e.reason_code for e in errs] == ["out_of_range"] and "max_past_s" in errs[0].detail
    assert len(obs) == 1 and h.counters()["readings_rejected"] == 1
    assert_balanced(h, obs)


def test_gateway_unknown_gateway_and_allowlist():
    site = gateway_site()
    h = make(site, targets=["tag1", "tag2"])
    msgs = [
        scan_msg(h, "g9", 0, 1.0, [("tag1", -60), ("tag2", -60)]),  # not an anchor: whole scan
        scan_msg(h, "g1", 0, 1.0, [("tag1", -60), ("stranger", -61)]),
        scan_msg(h, "g1", 1, 1.1, [("tag2", -62)], kind="receiver"),  # receiver scan in a gateway site
    ]
    obs, errs = run(h, msgs)
    assert [e.reason_code for e in errs] == ["unknown_anchor", "unknown_target", "schema"]
    assert "'g9'" in errs[0].detail and "'stranger'" in errs[1].detail
    assert "need a receiver-mode site" in errs[2].detail
    assert [o.target_id for o in obs] == ["tag1"] and obs[0].readings[0].anchor_id == "g1"
    assert_balanced(h, obs)


def test_internal_error_becomes_a_report(monkeypatch):
    h = make(receiver_site())

    def boom(*a, **k):
        raise RuntimeError("kaboom")

    monkeypatch.setattr(h, "_accept", boom)
    obs, errs = run(h, [scan_msg(h, "p", 0, 1.0, [("b1", -60)])])
    assert [e.reason_code for e in errs] == ["internal"] and "kaboom" in errs[0].detail
    assert_balanced(h, obs)


def test_empty_scan_is_accepted():
    h = make(receiver_site())
    obs, errs = run(h, [scan_msg(h, "p", 0, 1.0, [])])
    assert obs == [] and errs == [] and h.counters()["scans_accepted"] == 1


def test_settings_defaults_and_validation():
    s = IngestSettings()
    assert (s.window_s, s.reorder_s, s.idle_flush_s, s.dedup_window, s.max_sources, s.max_future_s, s.targets) == (
        None, 0.1, None, 64, 100_000, 300.0, None)
    # the idle flush waits 0.5 s beyond the window: 0.5 s in receiver mode, 1.5 s in gateway mode
    assert (make(receiver_site()).idle_flush_s, make(gateway_site()).idle_flush_s) == (0.5, 1.5)
    with pytest.raises(ValueError):
        IngestSettings(targets=["a/b"])
    with pytest.raises(ValueError):
        IngestSettings(reorder_s=-1)


def test_main_rejects_missing_site(monkeypatch, tmp_path, capsys):
    from blepos.services import common
    from blepos.services.ingest import __main__ as m

    monkeypatch.setattr(common, "setup_logging", lambda *a, **k: None)
    assert m.main(["--site", str(tmp_path / "nope.json")]) == 2
    assert "nope.json" in capsys.readouterr().err
    bad = tmp_path / "bad.json"
    bad.write_text('{"site_id": "x"}')
    assert m.main(["--site", str(bad)]) == 2
    assert "invalid site" in capsys.readouterr().err
    assert m.main([]) == 2


# --------------------------------------------------------------------------- properties

ANCHOR_IDS = ["b1", "b2", "b3"]
RSSI = st.one_of(
    st.floats(-127, 20),
    st.sampled_from([-200.0, 50.0, float("nan"), float("inf")]),
    st.text(max_size=3),
)
READING = st.tuples(st.sampled_from(ANCHOR_IDS + ["zz", "g1"]), RSSI)
SCAN = st.tuples(
    st.sampled_from(["p1", "p2", "p3"]),  # source
    st.integers(0, 6),  # seq: repeats make duplicates
    st.floats(0, 3),  # t_s
    st.lists(READING, max_size=6),
    st.sampled_from([MSGPACK, JSON]),
    st.sampled_from(["ok", "ok", "ok", "ok", "garbage", "wrong_site", "bad_key"]),
)
STEP = st.one_of(SCAN, st.floats(0, 2).map(lambda dt: ("tick", dt)))


def _message(h: IngestHandler, spec) -> Incoming:
    src, seq, t, rs, enc, what = spec
    if what == "garbage":
        return Incoming(h.keys.scan(src), b"\x93\x01" + bytes(rs and [len(rs)]), enc, NOW)
    m = scan_msg(h, src, seq, t, rs, encoding=enc, site_id="mars" if what == "wrong_site" else None,
                 key=h.keys.scan("other") if what == "bad_key" else None)
    return m


@hsettings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(steps=st.lists(STEP, max_size=40), window_s=st.sampled_from([0.0, 0.05, 0.5]),
       reorder_s=st.sampled_from([0.0, 0.1, 1.0]), batch=st.integers(1, 5))
def test_property_nothing_lost(steps, window_s, reorder_s, batch):
    h = make(receiver_site(), window_s=window_s, reorder_s=reorder_s)
    now = NOW
    out: list[Outgoing] = []
    pending: list[Incoming] = []
    for step in steps:
        if step[0] == "tick":
            now += step[1]
            out += h.handle(pending, now) if pending else h.tick(now)
            pending = []
        else:
            pending.append(_message(h, step))
            if len(pending) >= batch:
                out += h.handle(pending, now)
                pending = []
    out += h.handle(pending, now)
    out += h.tick(math.inf)
    obs, errs = split(out)
    assert_balanced(h, obs)
    c = h.counters()
    assert sum(c["rejected_by_reason"].values()) == (errs[-1].count_rejected_total if errs else 0)
    assert "internal" not in c["rejected_by_reason"]
    # every rejected scan is reported; every scan with rejected readings is reported
    assert len(errs) >= c["scans_rejected"]
    for o in obs:
        assert len({r.anchor_id for r in o.readings}) == len(o.readings)
        assert all(0.05 <= r.range_m <= 1000.0 for r in o.readings)


@hsettings(max_examples=50, deadline=None)
@given(steps=st.lists(SCAN, max_size=30), window_s=st.sampled_from([0.0, 0.25]))
def test_property_gateway_nothing_lost(steps, window_s):
    h = make(gateway_site(), window_s=window_s, reorder_s=0.1)
    msgs = []
    for src, seq, t, rs, enc, what in steps:
        src = {"p1": "g1", "p2": "g2", "p3": "zz"}[src]  # zz: not a gateway
        rs = [({"b1": "t1", "b2": "t2"}.get(i, i), r) for i, r in rs]
        msgs.append(_message(h, (src, seq, t, rs, enc, what)))
    obs, errs = run(h, msgs)
    assert_balanced(h, obs)


@hsettings(max_examples=200, deadline=None)
@given(payload=st.binary(max_size=200), encoding=st.sampled_from([MSGPACK, JSON, "", "text/plain;x"]),
       key=st.sampled_from(["blepos/lab/scan/p", "blepos/lab/scan/p/q", "blepos/lab/obs/p", "x", ""]))
def test_never_raises_on_random_bytes(payload, encoding, key):
    h = make(receiver_site())
    obs, errs = run(h, [Incoming(key, payload, encoding, NOW)])
    assert len(errs) >= h.counters()["scans_rejected"] == 1 - h.counters()["scans_accepted"]
    assert_balanced(h, obs)


def test_never_raises_on_mutated_scans(rng):
    h = make(receiver_site())
    base = scan_msg(h, "p", 0, 1.0, [("b1", -60), ("b2", -70)]).payload
    r = random.Random(int(rng.integers(2**32)))
    msgs = []
    for k in range(300):
        b = bytearray(base)
        for _ in range(r.randint(1, 4)):
            b[r.randrange(len(b))] = r.randrange(256)
        msgs.append(Incoming(h.keys.scan("p"), bytes(b), MSGPACK, NOW))
    obs, errs = run(h, msgs)
    assert_balanced(h, obs)


@given(st.lists(st.floats(-127.0, 20.0), min_size=1, max_size=12), st.floats(0.3, 6.0), st.floats(-90.0, -30.0))
def test_ranges_equal_the_path_loss_inverse(rssi, gamma, a_dbm):
    # the handler's plain-float ranges against PathLoss.range_m (numpy), clipped to [0.05, 1000] m
    import numpy as np

    site = receiver_site(pathloss=PathLoss(a_dbm=a_dbm, gamma=gamma, d0_m=1.78, sigma_db=3.0))
    h = make(site)
    anchors = ["b1"] * len(rssi)
    want = PathLoss(a_dbm=a_dbm, gamma=gamma, d0_m=1.78, sigma_db=3.0).range_m(rssi, clipped=True)
    assert h._ranges(anchors, rssi) == pytest.approx(want.tolist(), rel=1e-12)
    # again, now from the handler's (anchor, rssi) cache: the same values
    assert h._ranges(anchors, rssi) == pytest.approx(want.tolist(), rel=1e-12)
