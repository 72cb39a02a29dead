"""ESPresense gateways: MQTT messages -> gateway scans, the companion config.yaml importer, and the
whole MQTT path (real mosquitto, real ingest process, real Zenoh router).

Fixtures (written for blepos, tests/data/): espresense_config.yaml, a three-room ground floor with
four nodes (plus an upstairs node and a moving node that the ground floor must skip), and
espresense_capture.jsonl, 248 messages as those nodes would publish them (240 valid, 8 bad, each
line naming the rejection ingest must give it; written by make_espresense_capture.py). The expected
counts come from the fixture's own annotations, not from the code under test.
"""

from __future__ import annotations

import json
import math
import signal
import threading
import time
from collections import Counter
from pathlib import Path

import numpy as np
import pytest
import zenoh
from tool_helpers import start_mosquitto
from zenoh_helpers import (
    BusRecorder,
    client_config,
    free_port,
    router,  # noqa: F401 - fixture
    service_output,
    start_cli,
    stop_service,
    wait_alive,
    wait_settled,
)

from blepos.runtime.messages import Incoming
from blepos.tools.datasets import cli as datasets_cli
from blepos.tools.datasets.espresense import EspresenseConfigError, load_config, site_from_config, snake_id
from blepos.wire.keys import Keys
from blepos.runtime import espresense
from blepos.runtime.ingest import IngestHandler, IngestSettings
from blepos.services.ingest.mqtt import BrokerUrl, parse_broker_url
from blepos.wire.site import Site, load_site

DATA = Path(__file__).parent / "data"
CONFIG = DATA / "espresense_config.yaml"
CAPTURE = DATA / "espresense_capture.jsonl"
GROUND_NODES = {"kitchen": (1.0, 1.0, 1.2), "living_room": (9.0, 1.0, 1.5), "hall": (1.0, 7.0, 2.0),
                "porch": (9.5, 7.5, 0.5)}


def capture() -> list[dict]:
    return [json.loads(line) for line in CAPTURE.read_text().splitlines() if line.strip()]


def payload_bytes(line: dict) -> bytes:
    return line["payload_text"].encode() if "payload_text" in line else json.dumps(line["payload"]).encode()


# --------------------------------------------------------------------------- messages


def test_message_to_scan():
    topic = "espresense/devices/watch:darrell/kitchen"
    payload = (b'{"mac":"58b1294494d3","id":"watch:darrell","name":"Darrell\'s Watch","idType":250,'
               b'"rssi@1m":-69,"rssi":-68,"raw":0.93,"distance":0.85,"int":628}')
    r = espresense.parse_message(topic, payload)
    assert r == ("kitchen", "watch:darrell", -68.0, -69.0, 0.85)
    scan = espresense.to_scan(r, t_s=1700000000.5, seq=3)
    assert (scan.source_id, scan.kind, scan.t_s, scan.seq) == ("kitchen", "gateway", 1700000000.5, 3)
    assert [(x.id, x.rssi_dbm) for x in scan.readings] == [("watch:darrell", -68.0)]
    # referred to the node's calibration: 1 dB above what the node expects at 1 m, so 1 dB above the
    # site model's 1 m value; Table I at 1 m: -64.53 + 17.2 log10(1.78) = -60.2227 dBm (by hand)
    from blepos.core.pathloss import PathLoss

    ref = espresense.reference_at_1m(PathLoss())
    assert ref == pytest.approx(-60.2227, abs=1e-4)
    scan = espresense.to_scan(r, t_s=1700000000.5, seq=3, ref_1m_dbm=ref)
    assert scan.readings[0].rssi_dbm == pytest.approx(-59.2227, abs=1e-4)
    # no rssi@1m (or a broken one): the reading as sent
    bare = espresense.parse_message(topic, b'{"rssi":-68,"rssi@1m":"x","distance":-1}')
    assert bare.rssi_1m_dbm is None and espresense.to_scan(bare, 0.0, 0, ref_1m_dbm=ref).readings[0].rssi_dbm == -68
    # the node's distance as the measurement: Table I's mean RSSI at 0.85 m,
    # -64.53 - 17.2 log10(0.85 / 1.78) = -59.0088 dBm (by hand); no (or a broken) distance: as sent
    scan = espresense.to_scan(r, 0.0, 0, pathloss=PathLoss())
    assert scan.readings[0].rssi_dbm == pytest.approx(-59.0088, abs=1e-4)
    assert bare.distance_m is None and espresense.to_scan(bare, 0.0, 0, pathloss=PathLoss()).readings[0].rssi_dbm == -68


@pytest.mark.parametrize("topic, payload, reason", [
    ("espresense/devices/watch:darrell/kitchen", b"rssi=-60", "malformed"),
    ("espresense/devices/watch:darrell/kitchen", b"\xff\xfe", "malformed"),
    ("espresense/devices/watch:darrell/kitchen", b"[1, 2]", "schema"),
    ("espresense/devices/watch:darrell/kitchen", b'{"distance": 1.0}', "schema"),
    ("espresense/devices/watch:darrell/kitchen", b'{"rssi": "loud"}', "schema"),
    ("espresense/devices/watch:darrell/kitchen", b'{"rssi": true}', "schema"),
    ("espresense/devices/watch:darrell/kitchen", b'{"rssi": 45}', "out_of_range"),
    ("espresense/devices/watch:darrell/kitchen", b'{"rssi": -200}', "out_of_range"),
    ("espresense/devices/watch:darrell/kitchen", b'{"rssi": NaN}', "out_of_range"),
    ("espresense/devices/watch:darrell/kitchen", b"{" + b" " * 20000 + b"}", "too_large"),
    ("espresense/devices/watch:darrell", b'{"rssi": -60}', "schema"),
    ("espresense/devices/a/b/c", b'{"rssi": -60}', "schema"),
    ("espresense/rooms/kitchen/status", b'{"rssi": -60}', "schema"),
    ("espresense/devices/my watch/kitchen", b'{"rssi": -60}', "schema"),  # a space: not a key chunk
    ("espresense/devices/@x/kitchen", b'{"rssi": -60}', "schema"),
])
def test_bad_messages_have_a_reason(topic, payload, reason):
    with pytest.raises(espresense.EspresenseError) as err:
        espresense.parse_message(topic, payload)
    assert err.value.reason_code == reason, err.value.detail
    assert err.value.detail


def test_broker_url():
    assert parse_broker_url("mqtt://broker") == BrokerUrl("broker", 1883, False, None, None)
    assert parse_broker_url("mqtts://u%40x:p%3Aw@10.0.0.5:8884") == BrokerUrl("10.0.0.5", 8884, True, "u@x", "p:w")
    assert parse_broker_url("mqtts://broker").port == 8883
    for bad in ("http://broker", "mqtt://", "mqtt://broker/topic", "mqtt://broker:notaport"):
        with pytest.raises(ValueError):
            parse_broker_url(bad)


# --------------------------------------------------------------------------- importer


def test_snake_ids_like_companion():
    assert snake_id("Kitchen") == "kitchen"
    assert snake_id("Living Room") == "living_room"
    assert snake_id("Back Stairs") == "back_stairs"
    assert snake_id("MasterBedroom") == "master_bedroom"
    assert snake_id("VW EOS") == "vw_eos"
    assert snake_id("  Upstairs  Hallway ") == "upstairs_hallway"


def test_import_ground_floor():
    site = site_from_config(load_config(CONFIG), floor="ground", source=str(CONFIG))
    assert site.mode == "gateway" and site.site_id == "espresense" and site.name == "Ground Floor"
    # the four ground-floor nodes (the upstairs-only node and the moving car are not anchors)
    assert {a.id: (a.x_m, a.y_m, a.z_m) for a in site.anchors} == GROUND_NODES
    assert {a.role for a in site.anchors} == {"gateway"}
    b = site.bounds
    assert (b.xmin_m, b.xmax_m, b.ymin_m, b.ymax_m) == (0, 10, 0, 8)
    # 3 rooms x 4 edges = 12; the kitchen/hall edge (0,4)-(4,4) is in both rooms: 11 walls
    assert len(site.walls) == 11
    segs = {frozenset({(w.x1_m, w.y1_m), (w.x2_m, w.y2_m)}) for w in site.walls}
    assert len(segs) == 11 and frozenset({(0.0, 4.0), (4.0, 4.0)}) in segs
    assert {w.attenuation_db for w in site.walls} == {5.0}


def test_import_keeps_every_floor_of_a_house():
    """Without --floor a config of two floors is one site: both floors with their z ranges, every enabled,
    stationary node once at its height in the house (the hall node serves both floors), the rooms and
    walls of each floor tagged with it (values from the fixture, by hand)."""
    site = site_from_config(load_config(CONFIG))
    assert [(f.id, f.name, f.z_min_m, f.z_max_m) for f in site.floors] == [
        ("ground", "Ground Floor", 0.0, 2.7), ("upstairs", "Upstairs", 2.7, 5.4)]
    assert {a.id: (a.x_m, a.y_m, a.z_m) for a in site.anchors} == {**GROUND_NODES, "bedroom": (5.0, 5.0, 3.9)}
    assert [(r.name, r.floor) for r in site.rooms] == [("Kitchen", "ground"), ("Hall", "ground"),
                                                       ("Living Room", "ground"), ("Bedroom", "upstairs")]
    assert Counter(w.floor for w in site.walls) == {"ground": 11, "upstairs": 4}
    assert site.room_at(5, 5, "upstairs") == "Bedroom" and site.room_at(5, 5, "ground") == "Living Room"
    np.testing.assert_allclose(site.target_heights(), [1.0, 3.7])  # floor + receiver_height_m 1.0
    assert site.floor_index([0.5, 2.69, 2.7, 4.0]).tolist() == [0, 0, 1, 1]
    # a garden beside the ground floor (same start) is part of that storey; overlapping bounds are cut
    cfg = load_config(CONFIG)
    cfg["floors"].append({"id": "garden", "name": "Garden", "bounds": [[10, 0, 0], [20, 8, 3.5]],
                          "rooms": [{"name": "Lawn", "points": [[10, 0], [20, 0], [20, 8], [10, 8]]}]})
    house = site_from_config(cfg)
    assert [(f.id, f.name, f.z_min_m, f.z_max_m) for f in house.floors] == [
        ("ground", "Ground Floor / Garden", 0.0, 2.7), ("upstairs", "Upstairs", 2.7, 5.4)]
    assert house.room_at(15, 4, "ground") == "Lawn" and house.bounds.xmax_m == 20
    no_bounds = load_config(CONFIG)
    del no_bounds["floors"][1]["bounds"]
    with pytest.raises(EspresenseConfigError, match=r"floors\[1\] \('upstairs'\): no 'bounds'"):
        site_from_config(no_bounds)


def test_import_upstairs_heights_above_its_floor():
    site = site_from_config(load_config(CONFIG), floor="upstairs", site_id="home-up", wall_attenuation_db=3.0)
    # z is absolute in the config; the site wants the height above the floor (upstairs starts at 2.7 m)
    got = {a.id: a.z_m for a in site.anchors}
    assert got.keys() == {"hall", "bedroom"}
    assert math.isclose(got["bedroom"], 3.9 - 2.7) and math.isclose(got["hall"], 2.0 - 2.7)
    assert len(site.walls) == 4 and {w.attenuation_db for w in site.walls} == {3.0}


def test_import_errors_name_the_entry(tmp_path):
    cfg = load_config(CONFIG)
    with pytest.raises(EspresenseConfigError, match="no floor 'attic'"):
        site_from_config(cfg, floor="attic")
    broken = {**cfg, "nodes": [{"name": "Kitchen", "floors": ["ground"]}]}
    with pytest.raises(EspresenseConfigError, match=r"nodes\[0\] \('kitchen'\): no 'point'"):
        site_from_config(broken)
    broken = {**cfg, "nodes": [{"name": "Kitchen", "point": [1, 2], "floors": ["ground"]}]}
    with pytest.raises(EspresenseConfigError, match="expected 3 numbers"):
        site_from_config(broken)
    with pytest.raises(EspresenseConfigError, match="no 'floors'"):
        site_from_config({"nodes": cfg["nodes"]})
    bad = tmp_path / "c.yaml"
    bad.write_text("- just\n- a list\n")
    with pytest.raises(EspresenseConfigError, match="mapping at the top level"):
        load_config(bad)


def test_import_command_writes_a_loadable_site(tmp_path, capsys):
    out = tmp_path / "site.json"
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(out), "--site-id", "home"]) == 0
    site = load_site(out)
    assert site.site_id == "home" and site == site_from_config(load_config(CONFIG), site_id="home",
                                                               source=str(CONFIG))
    assert "2 floors, 5 anchors" in capsys.readouterr().out
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(out), "--floor", "ground"]) == 0
    assert "4 anchors" in capsys.readouterr().out
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(out), "--floor", "nope"]) == 1


# --------------------------------------------------------------------------- ingest handler


def _expected():
    lines = capture()
    ok = [x for x in lines if x["expect"] == "ok"]
    bad = Counter(x["expect"] for x in lines if x["expect"] != "ok")
    return lines, ok, bad


def test_handler_counts_add_up(tmp_path):
    """The capture through IngestHandler (no MQTT, no Zenoh): every valid reading reaches an obs,
    every bad message is rejected with the fixture's reason."""
    site = site_from_config(load_config(CONFIG))
    keys = Keys(site.site_id)
    h = IngestHandler(site, keys, IngestSettings())
    lines, ok, bad = _expected()
    out = []
    t = 1_700_000_000.0
    for x in lines:
        t += x["dt_s"]
        out += h.handle([Incoming(x["topic"], payload_bytes(x), espresense.ENCODING, t)], t)
    out += h.tick(math.inf)
    obs = [o.message for o in out if o.key.startswith(keys.base + "/obs/")]
    errors = [o.message for o in out if o.key.startswith(keys.base + "/errors/")]
    assert Counter(e.reason_code for e in errors) == bad
    assert all(e.key.startswith("mqtt:espresense/devices/") for e in errors if e.reason_code != "unknown_anchor")
    assert sum(r.count for o in obs for r in o.readings) == len(ok)
    assert {o.target_id for o in obs} == {"watch:darrell", "phone:ann"}
    assert {r.anchor_id for o in obs for r in o.readings} == set(GROUND_NODES)
    c = h.counters()
    assert c["mqtt_messages"] == c["scans_received"] == len(lines)
    assert c["scans_rejected"] == sum(bad.values()) and c["readings_accepted"] == len(ok)
    assert c["pending"] == 0 and c["rejected_by_reason"] == dict(bad)


# --------------------------------------------------------------------------- the real MQTT path


def _last_json_log(text: str, msg: str) -> dict:
    for line in reversed(text.splitlines()):
        if line.startswith("{"):
            rec = json.loads(line)
            if rec.get("msg") == msg:
                return rec
    raise AssertionError(f"no {msg!r} log record in:\n{text[-3000:]}")


@pytest.mark.integration
def test_capture_through_mosquitto_and_ingest(router, tmp_path):  # noqa: F811 - fixture
    """mosquitto (Debian) <- the capture, replayed with its pacing by a paho client; ingest reads it
    with --mqtt-url and publishes obs over a real Zenoh router; every valid reading arrives in an
    obs and every bad message is an ErrorReport with the fixture's reason."""
    import paho.mqtt.client as mqtt

    lines, ok, bad = _expected()
    site_path = tmp_path / "site.json"
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(site_path)]) == 0
    keys = Keys(load_site(site_path).site_id)
    port = free_port()
    broker = start_mosquitto(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n", port, tmp_path)
    ingest = None
    try:
        ingest = start_cli(["ingest", "--site", str(site_path), "--connect", router, "--log-format", "json",
                            "--stats-interval-s", "0", "--mqtt-url", f"mqtt://127.0.0.1:{port}"], name="ingest")
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            wait_alive(session, keys, "ingest", proc=ingest)  # declared once MQTT is subscribed
            assert "MQTT subscribed" in service_output(ingest)

            pub = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="capture-replay")
            connected = threading.Event()
            pub.on_connect = lambda *a: connected.set()
            pub.connect("127.0.0.1", port)
            pub.loop_start()
            try:
                assert connected.wait(10), "publisher could not connect to mosquitto"
                infos = []
                for x in lines:
                    time.sleep(x["dt_s"])
                    infos.append(pub.publish(x["topic"], payload_bytes(x), qos=1))
                for info in infos:
                    info.wait_for_publish(10)
                    assert info.is_published()
            finally:
                pub.disconnect()
                pub.loop_stop()

            def counts():
                o = bus.obs()
                return sum(r.count for m in o for r in m.readings), bus.counts()[3]

            settled, (n_read, n_err) = wait_settled(counts, lambda c: c[0] >= len(ok) and c[1] >= sum(bad.values()),
                                                    quiet_s=1.5, timeout=60)
            obs, errors = bus.obs(), bus.errors()
            bus.close()
        assert settled, f"obs readings {n_read} / {len(ok)}, errors {n_err} / {sum(bad.values())}\n" \
                        f"{service_output(ingest)[-3000:]}"
        rc = stop_service(ingest)
        assert rc == 0, service_output(ingest)[-3000:]
    finally:
        if ingest is not None:
            stop_service(ingest)
        stop_service(broker)

    assert Counter(e.reason_code for e in errors) == bad
    assert max(e.count_rejected_total for e in errors) == sum(bad.values())
    assert sum(r.count for o in obs for r in o.readings) == len(ok)
    assert {o.target_id for o in obs} == {"watch:darrell", "phone:ann"}
    assert {r.anchor_id for o in obs for r in o.readings} <= set(GROUND_NODES)
    # arrival time as t_s: wall-clock times of this run, increasing per target
    now = time.time()
    assert all(now - 120 < o.t_s <= now for o in obs)
    final = _last_json_log(service_output(ingest), "service stopped")
    assert final["mqtt_messages"] == final["scans_received"] == final["received"] == len(lines)
    assert final["scans_rejected"] == sum(bad.values()) and final["readings_accepted"] == len(ok)
    assert final["rejected_by_reason"] == dict(bad) and final["pending"] == 0
    assert final["queue_overflow"] == 0
    print(f"\n{len(lines)} MQTT messages -> {len(obs)} obs holding {len(ok)} readings; rejected {dict(bad)}")


def test_mqtt_needs_a_gateway_site(tmp_path):
    """--mqtt-url with a receiver-mode site is a configuration error (exit 2, reason on stderr)."""
    site = site_from_config(load_config(CONFIG))
    rsite = Site.model_validate({**site.model_dump(mode="json", exclude={"anchors"}), "mode": "receiver",
                                 "anchors": [{"id": a, "x_m": 0.0, "y_m": 0.0, "z_m": 1.0} for a in GROUND_NODES]})
    path = tmp_path / "r.json"
    path.write_text(rsite.model_dump_json())
    proc = start_cli(["ingest", "--site", str(path), "--connect", "tcp/127.0.0.1:9", "--mqtt-url", "mqtt://127.0.0.1:9"])
    try:
        assert proc.wait(60) == 2
    finally:
        if proc.poll() is None:
            proc.send_signal(signal.SIGKILL)
    assert "must be in gateway mode" in service_output(proc)


def test_rooms_come_with_the_site_and_name_the_pose():
    """The config's rooms become the site's; a pose inside one names it (the fixture's ground floor:
    Kitchen [0, 4] x [0, 4], Hall [0, 4] x [4, 8], Living Room [4, 10] x [0, 8]; points chosen by hand)."""
    from blepos.runtime.offline import localize_offline
    from blepos.wire.schemas import ObsReading, Observations

    site = site_from_config(load_config(CONFIG), floor="ground")
    assert [r.name for r in site.rooms] == ["Kitchen", "Hall", "Living Room"]
    assert [site.room_at(x, y) for x, y in ((2, 2), (2, 6), (7, 3), (11, 3))] == ["Kitchen", "Hall", "Living Room",
                                                                                None]
    obs = Observations(target_id="watch", t_s=10.0, source_ids=tuple(site.anchor_ids()), readings=tuple(
        ObsReading(anchor_id=a, rssi_dbm=-70.0, count=1, range_m=3.0) for a in site.anchor_ids()))
    pose = localize_offline([obs], site, Keys(site.site_id), "PFL+per-anchor+relative+tuned", 0)[0]
    assert pose.room == site.room_at(pose.x_m, pose.y_m)
