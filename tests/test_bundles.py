"""Bundles: the obs (or los) of one handler call for several targets in one Zenoh put.

A bundle carries each message's bytes as they would travel alone, so the references here are
independent of the bundling code: ``codec.encode`` of each message, and the keys the message
builders give. Checked without Zenoh (``plan_puts``, ``unbundle``, both handlers fed bundles
against the same messages one by one), then live: a real runtime in a thread of this process
behind a real router publishes its outputs, and a plain Zenoh subscriber counts the puts.
"""

from __future__ import annotations

import json
import threading

import msgpack
import numpy as np
import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st
from zenoh_helpers import (  # noqa: F401 - router is a fixture
    ProbeHandler, client_config, messages, probe_runtime, router, service_output, start_cli, stop_service, wait_for,
)

from blepos.wire import codec
from blepos.runtime.bundles import BUNDLE_MAX_BYTES, plan_puts, sample_items, unbundle
from blepos.runtime.messages import Incoming, Outgoing
from blepos.wire.keys import Keys, bundle_head
from blepos.wire.schemas import Bundle, DistanceGrid, ErrorReport, LosObservations, Observations

KEYS = Keys("lab")
GRID = DistanceGrid(start_m=0.0, stop_m=4.0, n=5)


def _obs(target: str, t_s: float = 1.0, k: int = 2) -> Observations:
    return Observations(target_id=target, t_s=t_s, anchor_ids=tuple(f"a{i}" for i in range(k)),
                        rssi_dbm=tuple(-60.0 - i % 60 for i in range(k)), counts=(1,) * k,
                        range_m=tuple(2.0 + i for i in range(k)), source_ids=(target,))


def _los(target: str, t_s: float = 1.0) -> LosObservations:
    return LosObservations.from_observations(_obs(target, t_s), np.full((2, GRID.n), 0.75), GRID, "v1")


def _out(msg) -> Outgoing:
    return Outgoing(msg.key_expr(KEYS), msg)


def _error(n: int) -> ErrorReport:
    return ErrorReport(service="ingest", t_s=1.0, reason_code="schema", detail=f"bad {n}", key="",
                       count_rejected_total=n)


def _items(key: str, payload) -> list[tuple[str, bytes]]:
    return sample_items(key, payload if isinstance(payload, bytes) else codec.encode(payload))


# --------------------------------------------------------------------------- keys


def test_bundle_keys_are_told_from_every_other_key():
    assert KEYS.bundle("obs", "ingest-1") == "blepos/lab/obs/bundle/ingest-1"
    assert KEYS.bundle_kind(KEYS.bundle("los", "c1")) == "los"
    assert bundle_head(KEYS.bundle("los", "c1")) == "blepos/lab/los/"
    # a target called "bundle", other kinds, other sites, wildcards: not bundles of this site
    for key in (KEYS.obs("bundle"), KEYS.alive("obs", "bundle"), KEYS.stats("los", "bundle"),
                Keys("other").bundle("obs", "i"), "blepos/lab/obs/bundle/*", "blepos/lab/pose/bundle/i",
                "blepos/lab/obs/bundle/i/x", "obs/bundle/i"):
        assert KEYS.bundle_kind(key) is None, key
    assert bundle_head(Keys("other").bundle("obs", "i")) == "blepos/other/obs/"  # any site, for tools
    with pytest.raises(ValueError, match="does not travel in bundles"):
        KEYS.bundle("pose", "i")


# --------------------------------------------------------------------------- publishing


def test_the_obs_of_one_call_go_in_one_put_where_the_first_was():
    out = [_out(_obs("t1")), _out(_error(1)), _out(_obs("t2")), _out(_los("x")), _out(_obs("t3"))]
    puts = plan_puts(out, KEYS, "ing-1", 256)
    assert [(k, n) for k, _, n in puts] == [
        (KEYS.bundle("obs", "ing-1"), 3), (KEYS.errors("ingest"), 1), (KEYS.los("x"), 1)]
    # each item is the message's own bytes, under the key it would have had alone
    assert _items(puts[0][0], puts[0][1]) == [(KEYS.obs(t), codec.encode(_obs(t))) for t in ("t1", "t2", "t3")]
    assert puts[1][1] == out[1].message and puts[2][1] == out[3].message  # the rest as they were
    # bundling off: every message on its own key, in order
    assert [(k, n) for k, _, n in plan_puts(out, KEYS, "ing-1", 1)] == [(o.key, 1) for o in out]


def test_bundles_hold_at_most_max_items_and_about_a_megabyte():
    out = [_out(_obs(f"t{i}", t_s=float(i))) for i in range(600)]
    puts = plan_puts(out, KEYS, "i", 256)
    assert [n for _, _, n in puts] == [256, 256, 88]
    got = [item for k, p, _ in puts for item in _items(k, p)]
    assert got == [(o.key, codec.encode(o.message)) for o in out]  # all, once, in order
    big = [_out(_obs(f"t{i}", k=4000)) for i in range(30)]  # ~95 kB each
    size = len(codec.encode(big[0].message))
    puts = plan_puts(big, KEYS, "i", 256)
    assert sum(n for _, _, n in puts) == 30 and len(puts) >= 3
    assert all(n * size <= BUNDLE_MAX_BYTES for _, _, n in puts)
    assert all(len(p) < codec.DEFAULT_MAX_BYTES for _, p, _ in puts)  # every receiver decodes it


# --------------------------------------------------------------------------- receiving


def test_unbundle_puts_the_items_in_the_bundles_place_with_its_receive_time():
    obs = [_obs(f"t{i}") for i in range(4)]
    bundle = codec.encode(Bundle(items=tuple((o.target_id, codec.encode(o)) for o in obs[1:3])))
    batch = [Incoming(KEYS.obs("t0"), codec.encode(obs[0]), codec.ENCODING_MSGPACK, 1.0),
             Incoming(KEYS.bundle("obs", "i"), bundle, codec.ENCODING_MSGPACK, 2.0),
             Incoming(KEYS.obs("t3"), codec.encode(obs[3]), codec.ENCODING_MSGPACK, 3.0)]
    items, bad = unbundle(batch, KEYS)
    assert bad == []
    assert [(i.key, i.payload, i.t_recv_s) for i in items] == [
        (KEYS.obs(o.target_id), codec.encode(o), t) for o, t in zip(obs, (1.0, 2.0, 2.0, 3.0))]
    plain = batch[::2]
    assert unbundle(plain, KEYS)[0] is plain  # nothing to take apart: the same list


BAD_BUNDLES = [
    (b"\xc1 not msgpack", "malformed"),
    (msgpack.packb([["t1", b"x"]]), "schema"),  # not a map
    (msgpack.packb({"items": []}), "schema"),  # empty
    (msgpack.packb({"items": [["a/b", b"x"]]}, use_bin_type=True), "schema"),  # an id that is no key chunk
    (msgpack.packb({"items": [["t1", "text, not bytes"]]}), "schema"),
    (msgpack.packb({"items": [["t1", b"x"]], "kind": "obs"}, use_bin_type=True), "schema"),  # unknown field
    (msgpack.packb({"items": [["t1", b"x"]] * 4097}, use_bin_type=True), "schema"),  # more than 4,096
]


@pytest.mark.parametrize("payload, reason", BAD_BUNDLES)
def test_a_bundle_that_cannot_be_read_is_set_apart_with_its_reason(payload, reason):
    good = Incoming(KEYS.obs("t1"), codec.encode(_obs("t1")), codec.ENCODING_MSGPACK, 1.0)
    bad_inc = Incoming(KEYS.bundle("obs", "i"), payload, codec.ENCODING_MSGPACK, 1.0)
    items, bad = unbundle([bad_inc, good], KEYS)
    assert items == [good]
    assert len(bad) == 1 and bad[0][0] is bad_inc and bad[0][1].reason_code == reason


@settings(max_examples=200, deadline=None)
@given(st.binary(max_size=300))
def test_any_bytes_as_a_bundle_give_items_or_a_reason(payload):
    inc = Incoming(KEYS.bundle("los", "i"), payload, codec.ENCODING_MSGPACK, 0.0)
    items, bad = unbundle([inc], KEYS)
    assert (items == [] and len(bad) == 1) or (bad == [] and all(i.key.startswith("blepos/lab/los/") for i in items))


# --------------------------------------------------------------------------- live


class _Emitter(ProbeHandler):
    """For each input, ``n`` los of targets e0, e1, ... (the probe runtime hears obs/** only)."""

    def __init__(self, n: int) -> None:
        self.n = n

    def handle(self, batch, now_s):
        self.handled += len(batch)
        return [_out(_los(f"e{i}", t_s=float(self.handled))) for i in range(self.n)]


def _live(router_ep: str, n: int, bundle_max: int) -> tuple[list[str], list[LosObservations], dict]:
    lock = threading.Lock()
    keys_seen: list[str] = []
    got: list[LosObservations] = []

    def on_sample(s: zenoh.Sample) -> None:
        msgs = messages(LosObservations, str(s.key_expr), s.payload.to_bytes(), str(s.encoding))
        with lock:
            keys_seen.append(str(s.key_expr))
            got.extend(msgs)

    with zenoh.open(client_config(router_ep)) as session:
        sub = session.declare_subscriber(KEYS.los_all(), on_sample)
        with probe_runtime(router_ep, _Emitter(n), bundle_max=bundle_max) as (rt, pub):
            pub.put(b"go")  # (our subscriber was declared at the router before the runtime started)
            assert wait_for(lambda: len(got) >= n, 30), rt.counters()
            counters = {**rt.counters(), "instance_id": rt.settings.instance_id}
        sub.undeclare()
    return keys_seen, got, counters


@pytest.mark.integration
def test_a_runtime_publishes_the_los_of_one_call_in_bundles(router):  # noqa: F811
    keys_seen, got, c = _live(router, 10, bundle_max=4)
    assert keys_seen == [KEYS.bundle("los", c["instance_id"])] * 3  # 4 + 4 + 2
    assert [m.target_id for m in got] == [f"e{i}" for i in range(10)] and got == [_los(f"e{i}") for i in range(10)]
    assert (c["published"], c["bundles_published"], c["publish_errors"]) == (10, 3, 0)
    keys_seen, got, c = _live(router, 10, bundle_max=1)
    assert keys_seen == [KEYS.los(f"e{i}") for i in range(10)] and len(got) == 10
    assert (c["published"], c["bundles_published"]) == (10, 0)


class _Sizes(ProbeHandler):
    def __init__(self) -> None:
        self.sizes: list[int] = []
        self.keys: list[str] = []

    def handle(self, batch, now_s):
        self.sizes.append(len(batch))
        self.keys += [i.key for i in batch]
        self.handled += len(batch)
        return []


@pytest.mark.integration
def test_a_runtime_queues_and_batches_the_messages_a_bundle_carries(router):  # noqa: F811
    h = _Sizes()
    obs = [_obs(f"t{i}") for i in range(10)]
    with probe_runtime(router, h) as (rt, _), zenoh.open(client_config(router)) as session:
        rt.batch_max = 4  # read at every batch
        pub = session.declare_publisher(KEYS.bundle("obs", "x"))
        wait_for(lambda: bool(getattr(pub.matching_status, "matching", pub.matching_status)), 30)
        pub.put(codec.encode(Bundle(items=tuple((o.target_id, codec.encode(o)) for o in obs))))
        pub.put(b"\xc1 not a bundle")  # kept whole: the handler's unbundle rejects it
        assert wait_for(lambda: h.handled == 11, 30), (h.sizes, rt.counters())
        c = rt.counters()
    assert max(h.sizes) <= 4 and sum(h.sizes) == 11
    assert h.keys == [KEYS.obs(f"t{i}") for i in range(10)] + [KEYS.bundle("obs", "x")]
    assert (c["received"], c["bundles_received"], c["queue_overflow"]) == (11, 1, 0)


@pytest.mark.integration
def test_blepos_tail_prints_each_message_of_a_bundle(router):  # noqa: F811
    obs = [_obs(f"t{i}") for i in range(3)]
    proc = start_cli(["tail", "obs", "--site-id", "lab", "--connect", router, "--count", "4"], name="tail")
    try:
        with zenoh.open(client_config(router)) as session:
            pub = session.declare_publisher(KEYS.bundle("obs", "ing"))
            # the tail's subscription is up once our publisher matches it; then one bundle and one alone
            assert wait_for(lambda: bool(getattr(pub.matching_status, "matching", pub.matching_status)), 30), \
                service_output(proc)
            pub.put(codec.encode(Bundle(items=tuple((o.target_id, codec.encode(o)) for o in obs))))
            session.put(KEYS.obs("solo"), codec.encode(_obs("solo")))
            proc.wait(30)
    finally:
        stop_service(proc)
    lines = [json.loads(x) for x in service_output(proc).splitlines() if x.startswith("{")]
    assert [(d["key"], d["msg"]["target_id"]) for d in lines] == \
        [(KEYS.obs(t), t) for t in ("t0", "t1", "t2", "solo")]
    assert Observations.model_validate(lines[0]["msg"]) == obs[0]
