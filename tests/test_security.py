"""Access control and authentication on a real router (`blepos router` with the generated ACL).

`blepos credentials` makes a password per role; the router runs with its
router.json5 (user/password against credentials.txt, default deny, one
policy per role) and every service with its own client config. Checked:
- the pipeline works under the ACL: a gateway's scans become poses that a
  dashboard and the Home Assistant bridge receive;
- what a role may not do is not delivered: a gateway or the bridge forging
  obs/**, a dashboard publishing scan/**, a gateway subscribing pose/**;
- a wrong password, or none, cannot connect at all.
"""

from __future__ import annotations

import dataclasses
import json
import stat
import time

import pytest
import zenoh
from zenoh_helpers import free_port, messages, service_output, start_cli, stop_service, wait_alive, wait_for, wait_matching

from blepos.wire import codec
from blepos.runtime.session import zenoh_config
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.wire.recording import read_recording
from blepos.tools.replay import replay
from blepos.wire.schemas import Bundle, ObsReading, Observations, PoseEstimate, ScanReading, ScanReport, ServiceStats
from blepos.runtime.security import ROLES, write_credentials
from blepos.wire.site import load_site

pytestmark = pytest.mark.integration


def _session(endpoint: str, cfg_file=None) -> zenoh.Session:
    return zenoh.open(zenoh_config("client", [endpoint], config_file=str(cfg_file) if cfg_file else None))


def _try_session(endpoint: str, user: str | None, password: str | None) -> zenoh.Session:
    """A client that gives up after 3 s (services wait for their router forever instead)."""
    cfg = zenoh.Config()
    cfg.insert_json5("mode", '"client"')
    cfg.insert_json5("scouting/multicast/enabled", "false")
    cfg.insert_json5("connect/endpoints", json.dumps([endpoint]))
    cfg.insert_json5("connect/timeout_ms", "3000")
    if user is not None:
        cfg.insert_json5("transport/auth/usrpwd", json.dumps({"user": user, "password": password}))
    return zenoh.open(cfg)


def test_credentials_files_are_private_and_complete(tmp_path):
    paths = write_credentials(tmp_path / "sec")
    assert set(paths) == {"credentials", "router", *(f"client-{r}" for r in ROLES)}
    for p in paths.values():
        assert stat.S_IMODE(p.stat().st_mode) == 0o600
    users = dict(line.split(":", 1) for line in paths["credentials"].read_text().splitlines())
    assert set(users) == set(ROLES) and len(set(users.values())) == len(ROLES)
    acl = json.loads(paths["router"].read_text())["access_control"]
    assert acl["default_permission"] == "deny"
    assert {s["usernames"][0] for s in acl["subjects"]} == set(ROLES)
    # every policy names rules that exist
    ids = {r["id"] for r in acl["rules"]}
    assert all(set(p["rules"]) <= ids for p in acl["policies"])


def test_acl_lets_the_pipeline_work_and_blocks_the_rest(tmp_path):
    sec = write_credentials(tmp_path / "sec")
    site_path, model_path = bundled("site"), bundled("model")
    keys = Keys(load_site(site_path).site_id)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    rec = read_recording(bundled("robot"))
    rec = dataclasses.replace(rec, scans=rec.scans[:600])
    router = start_cli(["router", "--listen", endpoint, "--zenoh-config", str(sec["router"]),
                        "--log-format", "text"], name="router")
    procs = {}
    try:
        assert wait_for(lambda: _accepting(endpoint, router), 30), service_output(router)
        common = ["--site", str(site_path), "--connect", endpoint, "--log-format", "text", "--stats-interval-s", "0"]
        for name, extra in (("ingest", []), ("classifier", ["--model", str(model_path)]), ("localizer", ["--spec", "PFG-C"])):
            procs[name] = start_cli([name, *common, *extra, "--zenoh-config", str(sec[f"client-{name}"])], name=name)

        # no password, or a wrong one: no session at all
        with pytest.raises(zenoh.ZError):
            _try_session(endpoint, None, None).close()
        with pytest.raises(zenoh.ZError):
            _try_session(endpoint, "ops", "guess").close()
        ops_pw = json.loads(sec["client-ops"].read_text())["transport"]["auth"]["usrpwd"]["password"]
        _try_session(endpoint, "ops", ops_pw).close()  # the same client with the right password connects

        with _session(endpoint, sec["client-ops"]) as ops, \
                _session(endpoint, sec["client-dashboard"]) as dash, \
                _session(endpoint, sec["client-gateway"]) as gw, \
                _session(endpoint, sec["client-homeassistant"]) as ha:
            for name, p in procs.items():
                wait_alive(ops, keys, name, proc=p)
            seen_obs, dash_poses, gw_poses, ha_poses = [], [], [], []
            ops.declare_subscriber(keys.obs_all(), lambda s: seen_obs.extend(
                messages(Observations, str(s.key_expr), s.payload.to_bytes())))
            dash.declare_subscriber(keys.pose_all(), lambda s: dash_poses.append(s.payload.to_bytes()))
            gw.declare_subscriber(keys.pose_all(), lambda s: gw_poses.append(s.payload.to_bytes()))
            ha.declare_subscriber(keys.pose_all(), lambda s: ha_poses.append(s.payload.to_bytes()))
            time.sleep(0.5)  # the subscriptions reach the router

            # forbidden: a gateway forging an obs, a dashboard publishing a scan
            forged = Observations(target_id="forged", t_s=1.0, readings=(ObsReading(
                anchor_id="a1", rssi_dbm=-60.0, count=1, range_m=2.0),))
            gw.put(forged.key_expr(keys), codec.encode(forged))
            gw.put(keys.bundle("obs", "gw"), codec.encode(Bundle(items=(("forged", codec.encode(forged)),))))
            ha.put(forged.key_expr(keys), codec.encode(forged))  # the Home Assistant bridge only reads poses
            sneaky = ScanReport(source_id="a1", kind="gateway", t_s=rec.scans[0].t_s, seq=10**9,
                                readings=(ScanReading(id="intruder", rssi_dbm=-60.0),))
            dash.put(sneaky.key_expr(keys), codec.encode(sneaky))

            # allowed: the gateway's scans go through the whole pipeline to the dashboard (first wait
            # until the gateway's session knows ingest's subscription: a client drops unmatched puts)
            probe = gw.declare_publisher(keys.scan(rec.scans[0].source_id))
            wait_matching(probe)
            probe.undeclare()
            assert replay(gw, keys, rec, speed=0) == len(rec.scans)
            assert wait_for(lambda: len(dash_poses) >= 50, 60), \
                str((len(seen_obs), len(dash_poses), _all_stats(ops, keys).get("ingest")))
            time.sleep(1.0)
            stats = _ingest_stats(ops, keys)
            # the localizer may watch the classifiers' liveliness tokens (while it sees none, it
            # subscribes to obs/** as its fallback)
            loc = _all_stats(ops, keys)["localizer"]

        obs = seen_obs
        poses = [codec.decode(PoseEstimate, b) for b in dash_poses]
        assert obs and all(o.target_id == "tag" for o in obs)  # ingest's obs arrive, the forged one does not
        assert {p.target_id for p in poses} == {"tag"}
        assert loc["classifiers"] == 1, loc
        assert any(p.classifier_version != "unclassified" for p in poses)
        assert gw_poses == []  # a gateway may not subscribe pose/**
        assert len(ha_poses) >= 50  # the Home Assistant bridge may
        assert stats["scans_received"] == len(rec.scans)  # the dashboard's scan never reached ingest
        assert all(p.poll() is None for p in procs.values()), {n: service_output(p) for n, p in procs.items()}
    finally:
        codes = {n: stop_service(p) for n, p in procs.items()}
        codes["router"] = stop_service(router)
    assert all(c == 0 for c in codes.values()), (codes, {n: service_output(p)[-2000:] for n, p in procs.items()})


def _accepting(endpoint: str, proc) -> bool:
    import socket

    if proc.poll() is not None:
        raise RuntimeError(service_output(proc))
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    try:
        with socket.create_connection((host, int(port)), timeout=0.5):
            return True
    except OSError:
        return False


def _ingest_stats(session, keys) -> dict:
    for reply in session.get(keys.stats("ingest", "*"), timeout=5.0):
        if reply.ok is not None:
            return codec.decode(ServiceStats, reply.ok.payload.to_bytes()).counters
    raise AssertionError("ingest did not answer its stats query (ACL?)")


def _all_stats(session, keys) -> dict:
    """Each service's counters. One query per service: the ACL lets a query reach a service only
    when its key lies inside what the service may answer (stats/ingest/*, not stats/*/*)."""
    out = {}
    for service in ("ingest", "classifier", "localizer"):
        for r in session.get(keys.stats(service, "*"), timeout=5.0):
            if r.ok is not None:
                out[service] = codec.decode(ServiceStats, r.ok.payload.to_bytes()).counters
    return out
