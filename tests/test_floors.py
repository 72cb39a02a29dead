"""Sites with floors: the site model, the engine's fifth state column (the particle's height, moved between
floors by the prediction), the floor in the pose, and the ESPresense user's flow on a simulated two-floor
house (blepos.tools.sim.house): from config.yaml to `blepos eval`, the commands a user runs, and live through a
real mosquitto, ingest and localizer."""

from __future__ import annotations

import json
import math
import subprocess
import sys
import time

import numpy as np
import pytest
import yaml
import zenoh
from tool_helpers import start_mosquitto
from zenoh_helpers import BusRecorder, client_config, free_port, service_output, start_cli, stop_service
from zenoh_helpers import router, wait_alive, wait_for  # noqa: F401 - router: fixture

from blepos.core import pf
from blepos.tools.datasets.espresense_capture import parse_tst
from blepos.wire.keys import Keys
from blepos.engine import FLOOR_DWELL_S, Engine, EngineParams, Geometry
from blepos.wire.site import Anchor, Bounds, Floor, Room, Site, load_site, save_site
from blepos.tools.sim.house import HouseRadio, house_capture, house_config


def _house(**kw) -> Site:
    return Site(site_id="h", mode="gateway", bounds=Bounds(xmin_m=0, xmax_m=10, ymin_m=0, ymax_m=8),
                anchors=(Anchor(id="g1", x_m=1, y_m=1, z_m=1.5), Anchor(id="g2", x_m=9, y_m=1, z_m=2.0),
                         Anchor(id="u1", x_m=5, y_m=5, z_m=4.0)),
                floors=(Floor(id="ground", z_min_m=0.0, z_max_m=3.0), Floor(id="up", z_min_m=3.0, z_max_m=6.0)),
                **kw)


def test_site_floors_are_validated_and_round_trip(tmp_path):
    site = _house(floor_attenuation_db=8.0, rooms=(Room(name="Attic", points=((0, 0), (1, 0), (1, 1)), floor="up"),))
    for suffix in (".json", ".yaml"):
        save_site(site, tmp_path / f"s{suffix}")
        assert load_site(tmp_path / f"s{suffix}") == site
    with pytest.raises(ValueError, match="lowest first without overlap"):
        _house().model_validate({**_house().model_dump(), "floors": [
            {"id": "a", "z_min_m": 0, "z_max_m": 3}, {"id": "b", "z_min_m": 2, "z_max_m": 5}]})
    with pytest.raises(ValueError, match="which the site does not have"):
        _house(rooms=(Room(name="x", points=((0, 0), (1, 0), (1, 1)), floor="cellar"),))
    # a site without floors is written without the new keys
    flat = Site(site_id="f", anchors=(Anchor(id="a", x_m=0, y_m=0, z_m=1),),
                bounds=Bounds(xmin_m=0, xmax_m=1, ymin_m=0, ymax_m=1))
    save_site(flat, tmp_path / "f.json")
    assert not {"floors", "floor_attenuation_db"} & json.loads((tmp_path / "f.json").read_text()).keys()


def test_distances_use_each_particle_height():
    """Five-column particles: the 3-D distance to each anchor from the particle's own z (by hand)."""
    A = np.array([[0.0, 0.0, 1.0], [3.0, 4.0, 5.0]])
    X = np.array([[[0.0, 0, 0.0, 0, 1.0], [3.0, 0, 4.0, 0, 1.0], [0.0, 0, 0.0, 0, 4.0]]])
    d = pf.particle_distances(X, A, receiver_height_m=99.0)
    np.testing.assert_allclose(d[0], [[0.0, math.sqrt(9 + 16 + 16)], [5.0, 4.0], [3.0, math.sqrt(9 + 16 + 1)]])


def test_prediction_moves_particles_between_floors_at_the_dwell_rate():
    """A particle leaves its floor with probability 1 - exp(-dt / FLOOR_DWELL_S) per prediction and lands on
    a floor of the site (the other one, with two floors); x, y move as without floors."""
    site = _house()
    eng = Engine("PFL+per-anchor+relative+tuned", EngineParams.from_site(site), Geometry.of_site(site))
    assert eng.state_dim == 5
    rng = np.random.default_rng(1)
    X, _ = eng.init(4, 20_000, rng)
    assert set(np.unique(X[..., 4])) == {1.0, 4.0}  # floor + receiver height 1.0
    X[..., 4] = 1.0
    dt = np.array([0.0, 1.0, 10.0, 60.0])
    Y = eng.predict_fn(X, dt, rng)
    moved = (Y[..., 4] == 4.0).mean(axis=1)
    want = -np.expm1(-dt / FLOOR_DWELL_S)
    se = np.sqrt(want * (1 - want) / X.shape[1])
    assert np.all(np.abs(moved - want) <= 4 * se + 1e-12), (moved, want)
    assert set(np.unique(Y[..., 4])) <= {1.0, 4.0}
    probs = eng.floor_probs(Y, np.zeros(Y.shape[:2]))
    np.testing.assert_allclose(probs[:, 1], moved)


def test_floor_loss_weighs_anchors_on_other_floors():
    """With a floor loss the expected RSSI of an anchor one floor away is that much lower: a particle on the
    wrong floor scores readings worse by the loss's square over 2 sigma^2 (one reading, no offset term)."""
    site = _house(floor_attenuation_db=10.0)
    params = EngineParams.from_site(site)
    eng = Engine("PFL+per-anchor+tuned", params, Geometry.of_site(site))
    flat = Engine("PFL+per-anchor+tuned", params, Geometry.of_site(_house(floor_attenuation_db=0.0)))
    X = np.array([[[5.0, 0, 5.0, 0, 1.0], [5.0, 0, 5.0, 0, 4.0]]])
    idx, mask = np.array([[2]]), np.array([[True]])
    rssi = np.array([[-60.0]])
    ll_loss = eng.loglik(idx, np.ones((1, 1)), rssi, mask)(X)
    ll_flat = flat.loglik(idx, np.ones((1, 1)), rssi, mask)(X)
    assert ll_loss[0, 1] == pytest.approx(ll_flat[0, 1])  # same floor as u1: no loss
    assert ll_loss[0, 0] != pytest.approx(ll_flat[0, 0])


def test_wall_specs_refuse_a_site_with_floors():
    site = _house(walls=())
    with pytest.raises(ValueError, match="2 floors"):
        Engine("PFL+radio-map+tuned", EngineParams.from_site(site), Geometry.of_site(site))


def _run(args, **kw):
    return subprocess.run([sys.executable, "-m", "blepos.tools.cli", *args], capture_output=True, text=True, **kw)


@pytest.mark.parametrize("truth", [(5.0, 3.0, 1.0), (2.5, 5.0, 3.8)], ids=["ground", "upstairs"])
def test_espresense_house_flow_finds_the_floor(tmp_path, truth):
    """The issue's flow on a simulated house: import config.yaml (both floors), import the capture with the
    truth, `blepos eval` with defaults. The poses sit on the truth's floor and the 3-D RMSE is <= 3 m (the
    issue's bar for the real capture); a device standing still, nodes on both floors."""
    cfg = house_config()
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    lines = house_capture(cfg, {"watch:w": truth}, 120.0, np.random.default_rng(7), HouseRadio())
    (tmp_path / "cap.jsonl").write_text("".join(json.dumps(x) + "\n" for x in lines))
    site, rec, res = tmp_path / "site.json", tmp_path / "rec.jsonl.gz", tmp_path / "res.json"
    r = _run(["import", "espresense", str(tmp_path / "config.yaml"), "--out", str(site)])
    assert r.returncode == 0 and "2 floors, 8 anchors" in r.stdout, r.stdout + r.stderr
    r = _run(["import", "espresense-capture", str(tmp_path / "cap.jsonl"), "--site", str(site), "--truth",
              ",".join(map(str, truth)), "--out", str(rec)])
    assert r.returncode == 0, r.stderr
    r = _run(["eval", str(rec), "--site", str(site), "--seeds", "3", "--json", str(res)])
    assert r.returncode == 0, r.stderr
    out = json.loads(res.read_text())
    v = out["specs"][out["default"]]
    print(f"\n{truth}: RMSE {v['rmse_m_mean']:.2f} m, floor {v['floor_hit']:.0%}; baselines "
          + ", ".join(f"{k} {b['rmse_m_mean']:.2f}" for k, b in out["baselines"].items()))
    assert v["floor_hit"] >= 0.9 and v["rmse_m_mean"] <= 3.0, v


@pytest.mark.integration
def test_live_services_name_the_floor_of_each_device(router, tmp_path):  # noqa: F811 - fixture
    """The simulated house's MQTT messages, two devices (one a floor) published to a real mosquitto
    at 5x their pace; `blepos ingest --mqtt-url` and `blepos localizer` as processes on a real Zenoh
    router; every device's last poses name its floor and the room of that floor holding them."""
    import paho.mqtt.client as mqtt  # the 'mqtt' extra

    cfg = house_config()
    (tmp_path / "config.yaml").write_text(yaml.safe_dump(cfg))
    site_path = tmp_path / "site.json"
    assert _run(["import", "espresense", str(tmp_path / "config.yaml"), "--out", str(site_path)]).returncode == 0
    site = load_site(site_path)
    keys = Keys(site.site_id)
    truth = {"watch:down": (7.0, 4.0, 1.0), "watch:up": (2.5, 5.0, 3.8)}
    lines = house_capture(cfg, truth, 40.0, np.random.default_rng(3), HouseRadio())
    t_first = parse_tst(lines[0]["tst"])
    port = free_port()
    broker = start_mosquitto(f"listener {port} 127.0.0.1\nallow_anonymous true\npersistence false\n", port, tmp_path)
    procs = []
    try:
        common = ["--site", str(site_path), "--connect", router, "--log-format", "text", "--stats-interval-s", "0"]
        procs.append(start_cli(["ingest", *common, "--mqtt-url", f"mqtt://127.0.0.1:{port}"], name="ingest"))
        procs.append(start_cli(["localizer", *common], name="localizer"))
        with zenoh.open(client_config(router)) as session:
            bus = BusRecorder(session, keys)
            for name, p in zip(("ingest", "localizer"), procs):
                wait_alive(session, keys, name, proc=p)
            pub = mqtt.Client(callback_api_version=mqtt.CallbackAPIVersion.VERSION2, client_id="house")
            pub.connect("127.0.0.1", port)
            pub.loop_start()
            try:
                start = time.monotonic()
                for x in lines:  # the capture's pacing, 5x faster
                    time.sleep(max(0.0, (parse_tst(x["tst"]) - t_first) / 5.0 - (time.monotonic() - start)))
                    pub.publish(x["topic"], x["payload"], qos=1).wait_for_publish(10)
            finally:
                pub.disconnect()
                pub.loop_stop()
            assert wait_for(lambda: {p.target_id for p in bus.poses()} == set(truth), 30), \
                service_output(procs[0])[-2000:] + service_output(procs[1])[-2000:]
            time.sleep(2.0)
            poses = bus.poses()
            bus.close()
    finally:
        for p in procs:
            stop_service(p)
        stop_service(broker)
    for dev, (x, y, z) in truth.items():
        last = [p for p in poses if p.target_id == dev][-10:]
        want = site.floors[int(site.floor_index(z))].id
        assert [p.floor for p in last] == [want] * len(last), (dev, [(p.floor, p.x_m, p.y_m) for p in last])
        assert all(p.room == site.room_at(p.x_m, p.y_m, want) for p in last)
        assert all(p.z_m == pytest.approx(site.target_heights()[int(site.floor_index(z))]) for p in last)


def test_a_site_file_without_a_floor_loss_takes_the_itu_value():
    """ITU-R P.1238, Table 3 (floor penetration loss factor at 2.4 GHz, one floor): house 5 dB, apartment
    10 dB, office 14 dB; a site file that gives none takes the middle one, not 0 dB."""
    from blepos.wire.site import FLOOR_LOSS_PRIOR_DB

    assert FLOOR_LOSS_PRIOR_DB == 10.0
    site = _house()
    assert site.floor_attenuation_db == 10.0
    assert Geometry.of_site(site).floor_db == 10.0


def test_learning_on_two_floors_uses_each_epochs_floor_and_fits_the_floor_loss():
    """Calibration epochs on both floors of a house whose readings lose 12 dB per floor crossed, on a
    log-distance line (a = -60 dBm at d0, gamma 2.5, 2 dB noise): learn_params recovers the floor loss
    and the exponent from each epoch's own floor height (the same data read as one floor would not)."""
    from blepos.engine.fit import CalibTrack
    from blepos.engine.learn import learn_params

    site = _house(floor_attenuation_db=0.0)
    g = Geometry.of_site(site)
    rng = np.random.default_rng(0)
    M = 600
    xy = rng.uniform([0.5, 0.5], [9.5, 7.5], (M, 2))
    floor = rng.integers(0, 2, M)
    z = np.asarray(g.floor_z)[floor]
    A = g.anchors_xyz
    d = np.sqrt(((xy[:, None] - A[None, :, :2]) ** 2).sum(-1) + (z[:, None] - A[None, :, 2]) ** 2)
    crossed = np.abs(floor[:, None] - g.floor_of(A[:, 2])[None])
    rssi = -60.0 - 25.0 * np.log10(d / 1.78) - 12.0 * crossed + 2.0 * rng.standard_normal(d.shape)
    track = CalibTrack(np.arange(M, dtype=float), xy, rssi, np.zeros(M, int), floor)
    p = learn_params(track, site, radio_map=False)
    assert p.floor_db == pytest.approx(12.0, abs=1.0)
    np.testing.assert_allclose(p.anchor_pl.gamma, 2.5, atol=0.15)
    flat = learn_params(CalibTrack(track.t_s, xy, rssi, track.session), site, radio_map=False)
    assert flat.floor_db is None and np.max(np.abs(flat.anchor_pl.gamma - 2.5)) > 0.3
    eng = Engine("PFL+per-anchor+tuned", p, g)
    assert eng.geometry.floor_db == pytest.approx(p.floor_db)  # the engine takes the learned loss
