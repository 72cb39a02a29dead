"""OpenMQTTGateway / Theengs Gateway (docs/gateways.md): their MQTT messages -> gateway scans, the capture
importers on the shipped example captures (docs/examples/*.jsonl, the commands and site files taken from
docs/gateways.md and docs/espresense.md), an import that converts nothing, and the whole path with real
parts: mosquitto -> `blepos ingest --mqtt-url --theengs-base-topic` -> `blepos localizer` -> poses on Zenoh.

The messages are written for blepos in the shape the projects document (an advertisement as a JSON object
on ``home/<gateway>/BTtoMQTT/<MAC>`` with ``id``, ``rssi`` and, for some devices, ``txpower`` or
``distance``); the expected values are worked out by hand from the paper's Table I path loss.
"""

from __future__ import annotations

import json
import math
import re
import shlex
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

from blepos.core.pathloss import PathLoss
from blepos.runtime import espresense, theengs
from blepos.runtime.ingest import IngestHandler, IngestSettings
from blepos.runtime.messages import Incoming
from blepos.services.ingest.mqtt import MqttInput
from blepos.tools.cli import main as blepos_main
from blepos.tools.datasets.espresense_capture import parse_tst
from blepos.wire.keys import Keys
from blepos.wire.recording import read_recording
from blepos.wire.schemas import Observations
from blepos.wire.site import load_site

ROOT = Path(__file__).resolve().parents[1]
GATEWAYS_DOC = (ROOT / "docs" / "gateways.md").read_text()
ESPRESENSE_DOC = (ROOT / "docs" / "espresense.md").read_text()
THEENGS_CAPTURE = ROOT / "docs" / "examples" / "theengs-capture.jsonl"
ESPRESENSE_CAPTURE = ROOT / "docs" / "examples" / "espresense-capture.jsonl"
TAG = "D4:A1:C3:7F:0E:25"
TAG_AT = (2.0, 4.5)  # where the example capture's tag stands (tests/data/make_example_captures.py)
GATEWAYS = {"kitchen_pi", "lounge_pi", "study_esp32", "hall_pi"}

# a Theengs Gateway on a Pi: an advertisement it decoded as an iBeacon; an OpenMQTTGateway ESP32: a raw one
THEENGS_TOPIC = "home/kitchen_pi/BTtoMQTT/D4A1C37F0E25"
THEENGS_PAYLOAD = (b'{"id":"D4:A1:C3:7F:0E:25","name":"keyring","rssi":-70,"brand":"GENERIC","model":"iBeacon",'
                   b'"model_id":"IBEACON","mfid":"4c00","uuid":"2f1b9d3ea6c84e0b9a51c7d2e4f60813","major":3,'
                   b'"minor":17,"txpower":-59}')
OMG_TOPIC = "home/study_esp32/BTtoMQTT/D4A1C37F0E25"
OMG_PAYLOAD = b'{"id":"D4:A1:C3:7F:0E:25","mac_type":0,"adv_type":0,"rssi":-66,"distance":2.24}'


def _block(doc: str, after: str, lang: str) -> str:
    """The first ```lang block of ``doc`` after the text ``after``."""
    m = re.search(re.escape(after) + r".*?```" + lang + r"\n(.*?)```", doc, re.S)
    assert m, f"no ```{lang} block after {after!r}"
    return m.group(1)


def _commands(block: str) -> list[list[str]]:
    """The `blepos ...` lines of a shell block as argument lists (without `blepos`)."""
    out = []
    for line in block.splitlines():
        args = shlex.split(line, comments=True)
        if args and args[0] == "blepos":
            out.append(args[1:])
    return out


@pytest.fixture
def in_repo_copy(tmp_path, monkeypatch):
    """A working directory whose docs/ is the repository's, as 'from the repository's root' asks."""
    (tmp_path / "docs").symlink_to(ROOT / "docs")
    monkeypatch.chdir(tmp_path)
    return tmp_path


def _gateway_site(directory: Path) -> Path:
    path = directory / "site.yaml"
    path.write_text(_block(GATEWAYS_DOC, "save it as `site.yaml`", "yaml"))
    return path


# --------------------------------------------------------------------------- messages


def test_a_theengs_message_becomes_a_gateway_scan():
    r = theengs.parse_message(THEENGS_TOPIC, THEENGS_PAYLOAD)
    assert r == ("kitchen_pi", TAG, -70.0, -59.0, None)
    scan = theengs.to_scan(r, t_s=1700000000.5, seq=4)
    assert (scan.source_id, scan.kind, scan.t_s, scan.seq) == ("kitchen_pi", "gateway", 1700000000.5, 4)
    assert [(x.id, x.rssi_dbm) for x in scan.readings] == [(TAG, -70.0)]
    # txpower: rssi - txpower + Table I at 1 m = -70 + 59 + (-64.53 + 17.2 log10 1.78) = -71.2228 dBm (by hand)
    scan = theengs.to_scan(r, 0.0, 0, reference="txpower", pathloss=PathLoss())
    assert scan.readings[0].rssi_dbm == pytest.approx(-71.2228, abs=1e-4)
    # no distance in this message: "distance" keeps the RSSI as heard
    assert theengs.to_scan(r, 0.0, 0, reference="distance", pathloss=PathLoss()).readings[0].rssi_dbm == -70.0


def test_an_openmqttgateway_message_with_a_distance():
    r = theengs.parse_message(OMG_TOPIC, OMG_PAYLOAD)
    assert r == ("study_esp32", TAG, -66.0, None, 2.24)
    # Table I at 2.24 m: -64.53 - 17.2 log10(2.24 / 1.78) = -66.2470 dBm (by hand)
    scan = theengs.to_scan(r, 0.0, 0, reference="distance", pathloss=PathLoss())
    assert scan.readings[0].rssi_dbm == pytest.approx(-66.2470, abs=1e-4)
    # no txpower: "txpower" keeps the RSSI as heard
    assert theengs.to_scan(r, 0.0, 0, reference="txpower", pathloss=PathLoss()).readings[0].rssi_dbm == -66.0


def test_without_an_id_the_topic_names_the_tag_and_a_power_level_is_no_reference():
    r = theengs.parse_message("home/hall_pi/BTtoMQTT/C0FFEE123456", b'{"rssi":-80,"txpower":4}')
    assert (r.gateway_id, r.target_id, r.txpower_dbm) == ("hall_pi", "C0FFEE123456", 4.0)
    # +4 dBm is a transmit power level, not an RSSI at 1 m: the reading stays as heard
    assert theengs.to_scan(r, 0.0, 0, reference="txpower", pathloss=PathLoss()).readings[0].rssi_dbm == -80.0


def test_the_base_topic_is_a_setting():
    assert theengs.topic_filter() == "home/+/BTtoMQTT/+"
    assert theengs.topic_filter("house/ble/") == "house/ble/+/BTtoMQTT/+"
    r = theengs.parse_message("house/ble/kitchen_pi/BTtoMQTT/D4A1C37F0E25", b'{"rssi":-61}', "house/ble")
    assert (r.gateway_id, r.target_id) == ("kitchen_pi", "D4A1C37F0E25")


@pytest.mark.parametrize("topic,payload,reason", [
    (THEENGS_TOPIC, b"\xff\xfe", "malformed"),
    (THEENGS_TOPIC, b'{"id": "D4:A1:C3:7F:0E:25", "rssi": -70', "malformed"),
    (THEENGS_TOPIC, b'[{"rssi": -70}]', "schema"),
    (THEENGS_TOPIC, b'{"id": "D4:A1:C3:7F:0E:25", "name": "keyring"}', "schema"),
    (THEENGS_TOPIC, b'{"rssi": "-70"}', "schema"),
    (THEENGS_TOPIC, b'{"rssi": true}', "schema"),
    (THEENGS_TOPIC, b'{"id": "my keys", "rssi": -70}', "schema"),
    (THEENGS_TOPIC, b'{"id": 17, "rssi": -70}', "schema"),
    ("home/kitchen_pi/BTtoMQTT", b'{"rssi": -70}', "schema"),
    ("home/kitchen_pi/SYStoMQTT/D4A1C37F0E25", b'{"rssi": -70}', "schema"),
    ("espresense/devices/x/kitchen", b'{"rssi": -70}', "schema"),
    (THEENGS_TOPIC, b'{"rssi": -140}', "out_of_range"),
    (THEENGS_TOPIC, b'{"rssi": 35}', "out_of_range"),
    (THEENGS_TOPIC, b'{"rssi": -70, "pad": "' + b"x" * 17000 + b'"}', "too_large"),
])
def test_bad_messages_have_a_reason(topic, payload, reason):
    with pytest.raises(theengs.TheengsError) as e:
        theengs.parse_message(topic, payload)
    assert e.value.reason_code == reason, e.value


def test_the_mqtt_input_tells_the_two_formats_apart():
    inp = MqttInput("mqtt://127.0.0.1:9", theengs_base="home")
    assert inp.topics == ["home/+/BTtoMQTT/+", "espresense/devices/#"]
    assert inp.encoding_of(THEENGS_TOPIC) == theengs.ENCODING
    assert inp.encoding_of("espresense/devices/phone:alex/kitchen") == espresense.ENCODING
    assert MqttInput("mqtt://127.0.0.1:9").topics == ["espresense/devices/#"]  # off unless asked


def test_the_example_capture_through_the_ingest_handler(tmp_path):
    """Every advertisement of a known gateway reaches an obs of the tag; a message of a gateway the site does
    not have is rejected as unknown_anchor, under the key of the scan it became."""
    site = load_site(_gateway_site(tmp_path))
    keys = Keys(site.site_id)
    h = IngestHandler(site, keys, IngestSettings(theengs_base_topic="home"))
    lines = [json.loads(x) for x in THEENGS_CAPTURE.read_text().splitlines()]
    adverts = [x for x in lines if "/BTtoMQTT/" in x["topic"]]
    adverts.append({"topic": "home/garage_pi/BTtoMQTT/D4A1C37F0E25", "payload": '{"id":"D4:A1:C3:7F:0E:25","rssi":-88}'})
    out, t = [], 1_700_000_000.0
    for x in adverts:
        t += 0.25
        out += h.handle([Incoming(x["topic"], x["payload"].encode(), theengs.ENCODING, t)], t)
    out += h.tick(math.inf)
    obs = [o.message for o in out if isinstance(o.message, Observations)]
    errors = [o.message for o in out if o.key.startswith(keys.base + "/errors/")]
    assert {o.target_id for o in obs} == {TAG}
    assert {r.anchor_id for o in obs for r in o.readings} == GATEWAYS
    assert sum(r.count for o in obs for r in o.readings) == len(adverts) - 1 == 120
    assert [(e.reason_code, e.key) for e in errors] == [("unknown_anchor", keys.scan("garage_pi"))]
    assert h.counters()["mqtt_messages"] == len(adverts)


def test_theengs_base_topic_needs_mqtt_url(tmp_path):
    proc = start_cli(["ingest", "--site", str(_gateway_site(tmp_path)), "--connect", "tcp/127.0.0.1:9",
                      "--theengs-base-topic", "home"], name="ingest")
    try:
        assert proc.wait(60) == 2, service_output(proc)
    finally:
        stop_service(proc)
    out = service_output(proc)
    assert "--theengs-base-topic reads gateways from an MQTT broker: give --mqtt-url too" in out, out
    assert "Traceback" not in out, out


# --------------------------------------------------------------------------- the importers, as the docs run them


def test_the_theengs_example_as_the_doc_runs_it(in_repo_copy, capsys):
    _gateway_site(in_repo_copy)
    cmds = _commands(_block(GATEWAYS_DOC, "## 5. Try it without hardware", "sh"))
    assert [c[:2] for c in cmds] == [["import", "theengs-capture"], ["eval", "rec.jsonl.gz"]]
    assert blepos_main(cmds[0]) == 0
    text = capsys.readouterr().out
    assert "wrote rec.jsonl.gz: 120 scans of 1 device(s)" in text and "other_topic 1" in text, text
    rec = read_recording(in_repo_copy / "rec.jsonl.gz")
    assert {s.source_id for s in rec.scans} == GATEWAYS and set(rec.truth) == {TAG}
    assert np.allclose(rec.truth_at(TAG, rec.scans[5].t_s), TAG_AT)
    assert blepos_main(cmds[1]) == 0
    rmse = float(re.search(r"RMSE ([\d.]+) ", capsys.readouterr().out).group(1))
    assert rmse < 2.0, rmse  # four gateways on an 8 m x 6 m floor: within a room of the truth


def test_the_espresense_example_as_the_doc_runs_it(in_repo_copy, capsys):
    (in_repo_copy / "config.yaml").write_text(_block(ESPRESENSE_DOC, "Save this as\n`config.yaml`:", "yaml"))
    cmds = _commands(_block(ESPRESENSE_DOC, "and run, from the repository's root:", "sh"))
    assert [c[:2] for c in cmds] == [["import", "espresense"], ["import", "espresense-capture"],
                                     ["eval", "rec.jsonl.gz"]]
    assert blepos_main(cmds[0]) == 0
    assert blepos_main(cmds[1]) == 0
    text = capsys.readouterr().out
    assert "wrote rec.jsonl.gz: 120 scans of 1 device(s)" in text and "other_topic 1" in text, text
    assert blepos_main(cmds[2]) == 0
    rmse = float(re.search(r"RMSE ([\d.]+) ", capsys.readouterr().out).group(1))
    assert rmse < 2.0, rmse


def test_the_example_capture_is_in_the_documented_mosquitto_sub_form():
    """`mosquitto_sub -F %j`: one JSON object a line, tst with its UTC offset, the payload as a string."""
    for path in (THEENGS_CAPTURE, ESPRESENSE_CAPTURE):
        for line in path.read_text().splitlines():
            obj = json.loads(line)
            assert set(obj) == {"tst", "topic", "qos", "retain", "payloadlen", "payload"}, obj
            assert re.fullmatch(r"\d{4}-\d\d-\d\dT\d\d:\d\d:\d\d\.\d{6}[+-]\d{4}", obj["tst"]), obj["tst"]
            assert isinstance(obj["payload"], str) and obj["payloadlen"] == len(obj["payload"].encode())


@pytest.mark.parametrize("importer,capture", [
    ("theengs-capture", ESPRESENSE_CAPTURE),   # another system's capture
    ("espresense-capture", THEENGS_CAPTURE),
    ("espresense-capture", ROOT / "tests" / "data" / "espresense_capture.jsonl"),  # not mosquitto_sub's form
])
def test_an_import_that_converts_nothing_writes_no_file(importer, capture, tmp_path, capsys):
    if importer == "theengs-capture":
        site = _gateway_site(tmp_path)
    else:
        (tmp_path / "config.yaml").write_text(_block(ESPRESENSE_DOC, "Save this as\n`config.yaml`:", "yaml"))
        site = tmp_path / "site.json"
        assert blepos_main(["import", "espresense", str(tmp_path / "config.yaml"), "--out", str(site)]) == 0
    out = tmp_path / "rec.jsonl.gz"
    assert blepos_main(["import", importer, str(capture), "--site", str(site), "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert not out.exists()
    assert f"blepos import {importer}: nothing converted from" in err and "no " + str(out) + " written" in err, err
    assert "lines not converted: " in err, err


def test_an_unknown_gateway_is_named(tmp_path, capsys):
    site = tmp_path / "site.yaml"
    site.write_text(_block(GATEWAYS_DOC, "save it as `site.yaml`", "yaml").replace("kitchen_pi", "kitchen"))
    out = tmp_path / "rec.jsonl.gz"
    assert blepos_main(["import", "theengs-capture", str(THEENGS_CAPTURE), "--site", str(site), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "wrote" in text and "unknown_anchor 30" in text and "'kitchen_pi' is not an anchor of site 'home'" in text
    assert {s.source_id for s in read_recording(out).scans} == GATEWAYS - {"kitchen_pi"}


# --------------------------------------------------------------------------- the real path


@pytest.mark.integration
def test_gateways_through_mosquitto_ingest_and_localizer_to_a_pose(router, tmp_path):  # noqa: F811 - fixture
    """Debian's mosquitto <- the example capture (5x its pace) and two bad messages, published by a paho
    client; `blepos ingest --mqtt-url --theengs-base-topic home` and `blepos localizer` as processes on a
    real Zenoh router; the tag's poses arrive on the bus near where it stood, the bad messages come back as
    ErrorReports with their reasons."""
    import paho.mqtt.client as mqtt

    site_path = _gateway_site(tmp_path)
    keys = Keys(load_site(site_path).site_id)
    lines = [json.loads(x) for x in THEENGS_CAPTURE.read_text().splitlines()]
    t_line = [parse_tst(x["tst"]) for x in lines]
    msgs = [(t - t_line[0], x["topic"], x["payload"].encode()) for t, x in zip(t_line, lines)]
    msgs.insert(40, (msgs[39][0], "home/garage_pi/BTtoMQTT/D4A1C37F0E25", b'{"id":"D4:A1:C3:7F:0E:25","rssi":-90}'))
    msgs.insert(60, (msgs[59][0], "home/hall_pi/BTtoMQTT/D4A1C37F0E25", b'{"id":"D4:A1:C3:7F:0E:25","rssi":'))
    n_adverts = sum("/BTtoMQTT/" in topic for _, topic, _ in msgs) - 2
    port = free_port()
    broker = start_mosquitto(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n", port, tmp_path)
    procs = []
    try:
        common = ["--site", str(site_path), "--connect", router, "--log-format", "json", "--stats-interval-s", "0"]
        procs.append(start_cli(["ingest", *common, "--mqtt-url", f"mqtt://127.0.0.1:{port}",
                                "--theengs-base-topic", "home"], name="ingest"))
        procs.append(start_cli(["localizer", *common], name="localizer"))
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            for name, proc in zip(("ingest", "localizer"), procs):
                wait_alive(session, keys, name, proc=proc)  # ingest: once MQTT is subscribed
            assert "home/+/BTtoMQTT/+" in service_output(procs[0])

            pub = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="gateways")
            connected = threading.Event()
            pub.on_connect = lambda *a: connected.set()
            pub.connect("127.0.0.1", port)
            pub.loop_start()
            try:
                assert connected.wait(10), "publisher could not connect to mosquitto"
                start, infos = time.monotonic(), []
                for dt, topic, payload in msgs:
                    time.sleep(max(0.0, start + dt / 5 - time.monotonic()))
                    infos.append(pub.publish(topic, payload, qos=1))
                for info in infos:
                    info.wait_for_publish(10)
                    assert info.is_published()
            finally:
                pub.disconnect()
                pub.loop_stop()

            def counts():
                o = bus.obs()
                return sum(r.count for m in o for r in m.readings), len(o), len(bus.poses()), bus.counts()[3]

            settled, (n_read, n_obs, n_poses, n_err) = wait_settled(
                counts, lambda c: c[0] >= n_adverts and c[2] >= c[1] > 0 and c[3] >= 2, quiet_s=1.5, timeout=60)
            obs, poses, errors = bus.obs(), bus.poses(), bus.errors()
            bus.close()
        logs = "\n".join(service_output(p)[-2000:] for p in procs)
        assert settled, f"readings {n_read}/{n_adverts}, poses {n_poses}/{n_obs}, errors {n_err}\n{logs}"
        assert [stop_service(p) for p in procs] == [0, 0], logs
    finally:
        for p in procs:
            stop_service(p)
        stop_service(broker)

    assert sum(r.count for o in obs for r in o.readings) == n_adverts
    assert {r.anchor_id for o in obs for r in o.readings} == GATEWAYS
    assert Counter(e.reason_code for e in errors) == {"unknown_anchor": 1, "malformed": 1}
    assert {(e.reason_code, e.key) for e in errors} == {("unknown_anchor", keys.scan("garage_pi")),
                                                        ("malformed", "mqtt:home/hall_pi/BTtoMQTT/D4A1C37F0E25")}
    assert {p.target_id for p in poses} == {TAG} and len(poses) == len(obs) >= 20
    now = time.time()
    assert all(now - 120 < p.t_s <= now for p in poses)  # arrival times: this run's clock
    err = sorted(math.dist((p.x_m, p.y_m), TAG_AT) for p in poses[len(poses) // 2:])
    print(f"\n{len(msgs)} MQTT messages -> {len(obs)} obs -> {len(poses)} poses; median error of the second half "
          f"{err[len(err) // 2]:.2f} m")
    assert err[len(err) // 2] < 1.5, err  # the site's centre (4, 3) is 2.5 m away: the filter found the tag
