"""`blepos homeassistant`: poses on a real Zenoh router -> a real mosquitto, in the shape Home Assistant's
MQTT discovery documents (home-assistant.io, MQTT device tracker and MQTT sensor: a retained config on
``{prefix}/{component}/{object_id}/config`` whose ``state_topic`` is required, ``unique_id`` with a
``device`` holding ``identifiers``; a device tracker's ``source_type`` one of gps, router, bluetooth,
bluetooth_le). The expected states are worked out here from the fixture's rooms."""

from __future__ import annotations

import json
import re
import threading
import time

import pytest
import zenoh
from tool_helpers import start_mosquitto
from zenoh_helpers import client_config, free_port, router, service_output, start_cli, stop_service, wait_alive  # noqa: F401

from blepos.wire import codec
from blepos.tools.datasets import cli as datasets_cli
from blepos.wire.keys import Keys
from blepos.wire.schemas import PoseEstimate
from blepos.services.homeassistant.handler import HomeAssistantHandler, object_id
from blepos.wire.site import load_site
from test_espresense import CONFIG

pytestmark = pytest.mark.integration


def _pose(target, t, x, y):
    return PoseEstimate(target_id=target, t_s=t, x_m=x, y_m=y, z_m=1.0, cov_xy_m2=((0.25, 0.0), (0.0, 0.25)),
                        n_eff=50.0, classifier_version="unclassified", spec="PFL+tuned",
                        room=None)


def _check_discovery(topic: str, cfg: dict, component: str) -> None:
    assert re.fullmatch(rf"homeassistant/{component}/[a-zA-Z0-9_-]+/config", topic), topic
    assert isinstance(cfg["state_topic"], str) and cfg["state_topic"]
    assert cfg["unique_id"] and cfg["device"]["identifiers"]
    if component == "device_tracker":
        assert cfg["source_type"] in ("gps", "router", "bluetooth", "bluetooth_le")
        assert cfg["json_attributes_topic"]


def test_states_from_rooms_and_bounds(tmp_path):
    """The pure handler: room name inside a room, home inside the site but in no room, not_home outside."""
    site_path = tmp_path / "site.json"
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(site_path)]) == 0
    site = load_site(site_path)
    h = HomeAssistantHandler(site, Keys(site.site_id))
    for t, (x, y) in enumerate(((2.0, 2.0), (7.0, 3.0), (50.0, 50.0))):
        p = _pose("watch:darrell", 10.0 * t, x, y)
        h.on_pose(p.model_copy(update={"room": site.room_at(x, y)}))
    states = [p.decode() for topic, p, _ in h.outbox if topic.endswith("/state")]
    rooms = [p.decode() for topic, p, _ in h.outbox if topic.endswith("/room")]
    assert states == ["Kitchen", "Living Room", "not_home"] and rooms == ["Kitchen", "Living Room", "none"]
    configs = [(t, json.loads(p)) for t, p, r in h.outbox if t.endswith("/config")]
    assert len(configs) == 2 and all(r for t, p, r in h.outbox if t.endswith("/config"))
    _check_discovery(*configs[0], "device_tracker")
    _check_discovery(*configs[1], "sensor")
    assert object_id("watch:darrell") == "watch_darrell"


def test_service_publishes_discovery_and_states_to_a_real_broker(router, tmp_path):  # noqa: F811
    import paho.mqtt.client as mqtt

    site_path = tmp_path / "site.json"
    assert datasets_cli.main(["espresense", str(CONFIG), "--out", str(site_path)]) == 0
    site = load_site(site_path)
    keys = Keys(site.site_id)
    port = free_port()
    broker = start_mosquitto(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n", port, tmp_path)
    proc = None
    got: dict[str, list] = {}
    lock = threading.Lock()
    sub = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="ha-test")

    def on_message(_c, _u, msg):
        with lock:
            got.setdefault(msg.topic, []).append((bytes(msg.payload), msg.retain))

    sub.on_message = on_message
    subscribed = threading.Event()
    sub.on_subscribe = lambda *a: subscribed.set()
    try:
        sub.connect("127.0.0.1", port)
        sub.loop_start()
        sub.subscribe([("homeassistant/#", 1), ("blepos/#", 1)])
        assert subscribed.wait(10), "the test's subscriber could not subscribe"
        proc = start_cli(["homeassistant", "--site", str(site_path), "--connect", router, "--log-format", "json",
                          "--stats-interval-s", "0", "--mqtt-url", f"mqtt://127.0.0.1:{port}",
                          "--min-interval-s", "0"], name="homeassistant")
        base = "blepos/espresense/watch_darrell"
        with zenoh.open(client_config(router)) as session:
            wait_alive(session, keys, "homeassistant", proc=proc)
            for k, (x, y) in enumerate(((2.0, 2.0), (2.0, 6.0))):
                p = _pose("watch:darrell", 100.0 + k, x, y).model_copy(
                    update={"room": site.room_at(x, y, "ground"), "floor": "ground"})
                session.put(p.key_expr(keys), codec.encode(p), encoding=codec.ENCODING_MSGPACK)
            deadline = time.monotonic() + 20
            while time.monotonic() < deadline:
                time.sleep(0.2)
                with lock:
                    if len(got.get(f"{base}/room", [])) >= 2:
                        break
        # a second subscriber, after the fact: the discovery configs are retained
        late: dict[str, bytes] = {}
        late_c = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="ha-late")
        late_c.on_message = lambda _c, _u, m: late.__setitem__(m.topic, bytes(m.payload))
        late_c.connect("127.0.0.1", port)
        late_c.loop_start()
        late_c.subscribe("homeassistant/#", 1)
        deadline = time.monotonic() + 10
        while time.monotonic() < deadline and len(late) < 2:
            time.sleep(0.2)
        late_c.disconnect()
        late_c.loop_stop()
        assert stop_service(proc) == 0, service_output(proc)[-3000:]
    finally:
        sub.disconnect()
        sub.loop_stop()
        if proc is not None:
            stop_service(proc)
        stop_service(broker)
    uid = "blepos_espresense_watch_darrell"
    assert set(late) == {f"homeassistant/device_tracker/{uid}/config", f"homeassistant/sensor/{uid}_room/config"}
    tracker = json.loads(late[f"homeassistant/device_tracker/{uid}/config"])
    _check_discovery(f"homeassistant/device_tracker/{uid}/config", tracker, "device_tracker")
    _check_discovery(f"homeassistant/sensor/{uid}_room/config", json.loads(late[f"homeassistant/sensor/{uid}_room/config"]),
                     "sensor")
    assert tracker["state_topic"] == f"{base}/state"
    rooms = [p.decode() for p, _ in got.get(f"{base}/room", [])]
    assert rooms[-2:] == ["Kitchen", "Hall"], got
    attrs = json.loads(got[f"{base}/attributes"][-1][0])
    assert (attrs["x"], attrs["y"], attrs["room"], attrs["floor"]) == (2.0, 6.0, "Hall", "ground")
