"""docker-compose.yml, deploy/Dockerfile, deploy/zenoh/router.json5 and deploy/mosquitto/mosquitto.conf.

No Docker engine runs here or in CI. So: Debian's docker-compose validates the file
(`docker-compose config`, with and without the demo profile); the file's structure is checked
(init, healthchecks, volume, ports, every BLEPOS_* variable a real setting of its service); and
every service of the blepos image runs **natively** with the exact command, environment and
healthcheck command from the file, substituting only what names the container world: the host
names ``router`` and ``mosquitto`` (-> this test's processes on 127.0.0.1), the volume path
``/data/`` (-> a folder holding what the Dockerfile puts there) and the dashboard's bind address
and port (-> 127.0.0.1 and a free port). The router is `blepos router` with deploy/zenoh/router.json5
(zenohd itself is not on this machine, so its REST plugin is not exercised), the broker Debian's
mosquitto with deploy/mosquitto/mosquitto.conf.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

import pytest
import yaml
import zenoh
from tool_helpers import require_tool, start_mosquitto
from zenoh_helpers import BusRecorder, client_config, free_port, service_output, start_cli, start_process
from zenoh_helpers import stop_service, wait_for, wait_settled

from blepos.bus import zenoh_config
from blepos.demo import bundled
from blepos.keys import Keys
from blepos.services.classifier.handler import ClassifierSettings
from blepos.services.dashboard.settings import DashboardSettings
from blepos.services.homeassistant.handler import HomeAssistantSettings
from blepos.services.ingest.handler import IngestSettings
from blepos.services.localizer.handler import LocalizerSettings
from blepos.site import load_site

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
ROUTER_CONF = ROOT / "deploy" / "zenoh" / "router.json5"
MOSQUITTO_CONF = ROOT / "deploy" / "mosquitto" / "mosquitto.conf"
BLEPOS_SERVICES = {"ingest": IngestSettings, "classifier": ClassifierSettings, "localizer": LocalizerSettings,
                   "dashboard": DashboardSettings, "homeassistant": HomeAssistantSettings, "replay": None}
# what the Dockerfile copies into /data: file name -> blepos.demo.bundled() name
DATA_FILES = {"site.json": "site", "model.npz": "model", "demo.jsonl.gz": "robot"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _docker_compose(*args: str) -> subprocess.CompletedProcess:
    exe = require_tool("docker-compose")
    return subprocess.run([exe, "-f", str(COMPOSE), *args], capture_output=True, text=True, timeout=120,
                          cwd=ROOT, stdin=subprocess.DEVNULL)


# --------------------------------------------------------------------------- the files


def test_docker_compose_config_validates():
    r = _docker_compose("config", "-q")
    assert r.returncode == 0, r.stderr
    r = _docker_compose("config")
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    assert set(resolved["services"]) == {"router", "mosquitto", "ingest", "classifier", "localizer", "dashboard",
                                         "homeassistant", "replay"}
    # the replay runs only with --profile demo
    assert resolved["services"]["replay"]["profiles"] == ["demo"]
    assert all("profiles" not in svc for name, svc in resolved["services"].items() if name != "replay")
    r = _docker_compose("config", "--profiles")
    assert r.returncode == 0 and r.stdout.split() == ["demo"], (r.stdout, r.stderr)
    r = _docker_compose("--profile", "demo", "config", "-q")
    assert r.returncode == 0, r.stderr
    # compose resolved the anchors into each service as written (no variable left unset)
    assert resolved["services"]["ingest"]["environment"]["BLEPOS_MQTT_URL"] == "mqtt://mosquitto:1883"
    assert resolved["services"]["router"]["image"] == "eclipse/zenoh:1.10.1" or os.environ.get("ZENOH_VERSION")


def test_compose_structure(compose):
    services = compose["services"]
    assert set(services) == {"router", "mosquitto", *BLEPOS_SERVICES}
    for name, svc in services.items():
        assert svc.get("init") is True, name
        if name != "replay":
            assert svc["healthcheck"]["test"][0] == "CMD", name
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert "./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro" in services["router"]["volumes"]
    assert {"7447:7447", "8000:8000"} <= set(services["router"]["ports"])
    assert services["dashboard"]["ports"] == ["8080:8080"]
    assert services["mosquitto"]["ports"] == ["1883:1883"]
    assert services["replay"]["profiles"] == ["demo"]
    assert "blepos-data" in compose["volumes"]
    for name, cls in BLEPOS_SERVICES.items():
        svc = services[name]
        assert svc["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}, name
        assert (ROOT / svc["build"]["dockerfile"]).is_file()
        assert "blepos-data:/data" in svc["volumes"], name
        assert svc["command"][0] == "blepos" and svc["command"][1] == name, name
        # every variable is one the service reads (pydantic-settings, prefix BLEPOS_)
        for var in svc.get("environment", {}):
            assert var.startswith("BLEPOS_"), (name, var)
            if cls is not None:
                assert var[len("BLEPOS_"):].lower() in cls.model_fields, (name, var)
        for path in re.findall(r"/data/[\w.\-]+", " ".join(map(str, [*svc["command"],
                                                                       *svc.get("environment", {}).values()]))):
            assert Path(path).name in DATA_FILES, (name, path)


def test_dockerfile():
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim-bookworm$", text, re.M)
    for src in re.findall(r"^COPY (.+) \S+$", text, re.M):
        for item in src.split():
            assert (ROOT / item).exists(), item
    assert 'pip install ".[mqtt]"' in text
    for name, key in DATA_FILES.items():
        assert f"('{key}', '{name}')" in text and bundled(key).is_file()
    ignore = (ROOT / ".dockerignore").read_text().split()
    for needed in ("!pyproject.toml", "!README.md", "!LICENSE", "!shared/blepos/", "!services/"):
        assert needed in ignore


def test_router_config_loads_in_zenoh():
    cfg = zenoh_config("router", config_file=str(ROUTER_CONF))
    assert cfg.get_json("mode") == '"router"'
    assert cfg.get_json("scouting/multicast/enabled") == "false"
    assert cfg.get_json("plugins/rest/http_port") == "8000"
    assert cfg.get_json("listen/endpoints") == '["tcp/[::]:7447"]'


# --------------------------------------------------------------------------- natively


def _native_env(svc: dict, subs: dict[str, str], overrides: dict[str, str]) -> dict[str, str]:
    env = {k: v for k, v in os.environ.items() if not k.startswith("BLEPOS_")}
    for k, v in svc.get("environment", {}).items():
        v = str(v)
        for old, new in subs.items():
            v = v.replace(old, new)
        env[k] = overrides.get(k, v)
    return env


def _native_cmd(cmd: list[str], subs: dict[str, str]) -> list[str]:
    out = []
    for i, arg in enumerate(cmd):
        for old, new in subs.items():
            arg = arg.replace(old, new)
        if i == 0 and arg == "blepos":
            arg = shutil.which("blepos") or pytest.fail("the blepos console script is not on PATH")
        if i == 0 and arg == "python":
            arg = sys.executable
        out.append(arg)
    return out


def _healthcheck(svc: dict, env: dict, subs: dict[str, str]) -> subprocess.CompletedProcess:
    test = svc["healthcheck"]["test"]
    assert test[0] == "CMD"
    return subprocess.run(_native_cmd(test[1:], subs), env=env, capture_output=True, text=True, timeout=60,
                          stdin=subprocess.DEVNULL)


@pytest.mark.integration
def test_compose_services_run_natively(compose, tmp_path):
    """Each blepos service of the compose file, started natively with its command and environment,
    passes its own healthcheck command; the demo profile's replay then yields poses on the bus and
    on the dashboard; SIGTERM stops each with exit code 0, after which its healthcheck fails."""
    services = compose["services"]
    data = tmp_path / "data"
    data.mkdir()
    for name, key in DATA_FILES.items():
        shutil.copy(bundled(key), data / name)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    mqtt_port, http_port = free_port(), free_port()
    subs = {"tcp/router:7447": endpoint, "mqtt://mosquitto:1883": f"mqtt://127.0.0.1:{mqtt_port}",
            "/data/": f"{data}/"}
    overrides = {"BLEPOS_HTTP_HOST": "127.0.0.1", "BLEPOS_HTTP_PORT": str(http_port)}
    conf = MOSQUITTO_CONF.read_text()
    assert "listener 1883\n" in conf
    broker = start_mosquitto(conf.replace("listener 1883\n", f"listener {mqtt_port} 127.0.0.1\n"), mqtt_port, tmp_path)
    router = start_cli(["router", "--zenoh-config", str(ROUTER_CONF), "--listen", endpoint, "--log-format", "text"],
                       name="router")
    procs: dict[str, subprocess.Popen] = {}
    envs: dict[str, dict] = {}
    codes: dict[str, int | None] = {}
    keys = Keys(load_site(data / "site.json").site_id)
    try:
        for name in ("ingest", "classifier", "localizer", "dashboard", "homeassistant"):
            envs[name] = _native_env(services[name], subs, overrides)
            procs[name] = start_process(_native_cmd(services[name]["command"], subs), name=name, env=envs[name])
        for name in ("ingest", "classifier", "localizer", "dashboard", "homeassistant"):
            last: list[subprocess.CompletedProcess] = []

            def healthy(name=name, last=last) -> bool:
                if procs[name].poll() is not None:
                    raise AssertionError(f"{name} exited with {procs[name].returncode}:\n"
                                         f"{service_output(procs[name])[-3000:]}")
                last[:] = [_healthcheck(services[name], envs[name], subs)]
                return last[0].returncode == 0

            assert wait_for(healthy, timeout=60, interval=0.5), \
                f"{name} not healthy: {last[0].stderr if last else ''}\n{service_output(procs[name])[-3000:]}"
        assert "MQTT subscribed" in service_output(procs["ingest"])

        with zenoh.open(client_config(endpoint)) as session:
            bus = BusRecorder(session, keys)
            envs["replay"] = _native_env(services["replay"], subs, overrides)
            started = time.time()  # the recording's own times are of 2021; restamped ones are not earlier than this
            procs["replay"] = start_process(_native_cmd(services["replay"]["command"], subs), name="replay",
                                            env=envs["replay"])
            ok, counts = wait_settled(bus.counts, lambda c: c[2] >= 3, quiet_s=0.0, timeout=60)
            assert ok, f"no poses from the replay: {counts}\n" + "\n".join(
                f"--- {n}\n{service_output(p)[-1500:]}" for n, p in procs.items())
            poses = bus.poses()
            bus.close()
        assert {p.target_id for p in poses} == {"tag"}
        assert all(p.t_s >= started - 1.0 for p in poses)  # --restamp: live timestamps, not the recording's

        def dashboard_has_tag() -> bool:
            with urllib.request.urlopen(f"http://127.0.0.1:{http_port}/api/poses", timeout=5) as r:
                return any(t["target_id"] == "tag" for t in json.loads(r.read())["targets"])

        assert wait_for(dashboard_has_tag, timeout=30)
        # stopped, a service fails its healthcheck (its token is gone; the router still runs)
        codes["ingest"] = stop_service(procs["ingest"], timeout=20)
        r = _healthcheck(services["ingest"], envs["ingest"], subs)
        assert r.returncode == 1 and "no liveliness token of ingest" in r.stderr, (r.returncode, r.stderr)
    finally:
        for name, p in procs.items():
            if name not in codes:
                codes[name] = stop_service(p, timeout=20)
        stop_service(router)
        stop_service(broker)
    logs = "\n".join(f"--- {n}\n{service_output(p)[-1500:]}" for n, p in procs.items())
    assert codes == {n: 0 for n in procs}, f"{codes}\n{logs}"
