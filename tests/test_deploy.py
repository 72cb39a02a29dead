"""docker-compose.yml, docker-compose.demo.yml, deploy/Dockerfile, deploy/zenoh/router.json5 and
deploy/mosquitto/mosquitto.conf.

No Docker engine runs here or in CI. So: Debian's docker-compose validates the files
(`docker-compose config`, docker-compose.yml alone and with docker-compose.demo.yml on top); their
structure is checked (init, healthchecks, volume, ports, every BLEPOS_* variable a real setting of
its service, the bundled model only in the demo); and every service of the blepos image runs
**natively** with the exact command, environment and healthcheck command from the files: your
site without a model (the localizer on its defaults, the classifier waiting for the model until it
comes), and the demo. Substituted is only what names the container world: the host names
``router`` and ``mosquitto`` (-> this test's processes on 127.0.0.1), the paths ``/data/`` (-> a
folder holding the user's files) and ``/opt/blepos/demo/`` (-> a folder holding what the
Dockerfile puts there) and the dashboard's bind address and port (-> 127.0.0.1 and a free port). The router is `blepos router` with deploy/zenoh/router.json5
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

from blepos.runtime.session import zenoh_config
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.wire.schemas import UNCLASSIFIED
from blepos.runtime.classifier import ClassifierSettings
from blepos.services.dashboard.settings import DashboardSettings
from blepos.services.homeassistant.handler import HomeAssistantSettings
from blepos.runtime.ingest import IngestSettings
from blepos.runtime.localizer import LocalizerSettings
from blepos.wire.site import load_site

ROOT = Path(__file__).resolve().parents[1]
COMPOSE = ROOT / "docker-compose.yml"
DEMO_COMPOSE = ROOT / "docker-compose.demo.yml"
DOCKERFILE = ROOT / "deploy" / "Dockerfile"
ROUTER_CONF = ROOT / "deploy" / "zenoh" / "router.json5"
MOSQUITTO_CONF = ROOT / "deploy" / "mosquitto" / "mosquitto.conf"
BLEPOS_SERVICES = {"ingest": IngestSettings, "classifier": ClassifierSettings, "localizer": LocalizerSettings,
                   "dashboard": DashboardSettings, "homeassistant": HomeAssistantSettings}
DEMO_SERVICES = {**BLEPOS_SERVICES, "replay": None}
SERVICES = {"router", "mosquitto", *BLEPOS_SERVICES}
# the user's volume: the site (needed) and its model (optional)
DATA_DIR, DATA_FILES = "/data/", {"site.json", "model.npz"}
# what a service writes into its folder: the localizer's self-calibration state
WRITTEN_FILES = {"selfcal.json"}
# what the Dockerfile copies into the demo folder: file name -> blepos.tools.demo.bundled() name
DEMO_DIR, DEMO_FILES = "/opt/blepos/demo/", {"site.json": "site", "model.npz": "model", "demo.jsonl.gz": "robot"}


@pytest.fixture(scope="module")
def compose() -> dict:
    return yaml.safe_load(COMPOSE.read_text())


def _merged(base: dict, override: dict) -> dict:
    """docker-compose.yml with an override file on top, as compose merges them here: a service's
    environment mapping is updated key by key, other keys replaced, new services added."""
    out = {**base, "services": {n: dict(svc) for n, svc in base["services"].items()}}
    for name, svc in override["services"].items():
        old = out["services"].setdefault(name, {})
        for key, value in svc.items():
            old[key] = {**old.get(key, {}), **value} if key == "environment" else value
    return out


@pytest.fixture(scope="module")
def demo(compose) -> dict:
    return _merged(compose, yaml.safe_load(DEMO_COMPOSE.read_text()))


def _docker_compose(*args: str, files=(COMPOSE,)) -> subprocess.CompletedProcess:
    exe = require_tool("docker-compose")
    return subprocess.run([exe, *(a for f in files for a in ("-f", str(f))), *args], capture_output=True,
                          text=True, timeout=120, cwd=ROOT, stdin=subprocess.DEVNULL)


# --------------------------------------------------------------------------- the files


def test_docker_compose_config_validates(compose, demo):
    r = _docker_compose("config", "-q")
    assert r.returncode == 0, r.stderr
    r = _docker_compose("config")
    assert r.returncode == 0, r.stderr
    resolved = yaml.safe_load(r.stdout)
    assert set(resolved["services"]) == SERVICES
    assert all("profiles" not in svc for svc in resolved["services"].values())
    r = _docker_compose("config", "--profiles")
    assert r.returncode == 0 and r.stdout.split() == [], (r.stdout, r.stderr)
    # compose resolved the anchors into each service as written (no variable left unset)
    assert resolved["services"]["ingest"]["environment"]["BLEPOS_MQTT_URL"] == "mqtt://mosquitto:1883"
    assert resolved["services"]["router"]["image"] == "eclipse/zenoh:1.10.1" or os.environ.get("ZENOH_VERSION")

    files = (COMPOSE, DEMO_COMPOSE)
    r = _docker_compose("config", "-q", files=files)
    assert r.returncode == 0, r.stderr
    r = _docker_compose("config", files=files)
    assert r.returncode == 0, r.stderr
    merged = yaml.safe_load(r.stdout)
    assert set(merged["services"]) == SERVICES | {"replay"}
    # compose merges the demo file as _merged() does, which the native run below uses
    for name in DEMO_SERVICES:
        got, want = merged["services"][name], demo["services"][name]
        assert got["command"] == want["command"], name
        assert got.get("environment", {}) == {k: str(v) for k, v in want.get("environment", {}).items()}, name
    assert merged["services"]["ingest"]["environment"]["BLEPOS_MQTT_URL"] == "mqtt://mosquitto:1883"


def _data_paths(svc: dict) -> list[str]:
    return re.findall(r"/[\w./\-]+", " ".join(map(str, [*svc["command"], *svc.get("environment", {}).values()])))


def test_compose_structure(compose, demo):
    services = compose["services"]
    assert set(services) == SERVICES
    for name, svc in services.items():
        assert svc.get("init") is True, name
        assert svc["healthcheck"]["test"][0] == "CMD", name
    assert services["router"]["image"].startswith("eclipse/zenoh:")
    assert "./deploy/zenoh/router.json5:/etc/zenoh/router.json5:ro" in services["router"]["volumes"]
    assert {"7447:7447", "8000:8000"} <= set(services["router"]["ports"])
    assert services["dashboard"]["ports"] == ["8080:8080"]
    assert services["mosquitto"]["ports"] == ["1883:1883"]
    assert "blepos-data" in compose["volumes"]
    for cfg, names, folder, files in ((compose, BLEPOS_SERVICES, DATA_DIR, DATA_FILES),
                                      (demo, DEMO_SERVICES, DEMO_DIR, DEMO_FILES)):
        for name, cls in names.items():
            svc = cfg["services"][name]
            assert svc["build"] == {"context": ".", "dockerfile": "deploy/Dockerfile"}, name
            assert (ROOT / svc["build"]["dockerfile"]).is_file()
            assert svc["init"] is True, name
            assert svc["command"][0] == "blepos" and svc["command"][1] == name, name
            if name != "replay":
                assert "blepos-data:/data" in svc["volumes"], name
            # every variable is one the service reads (pydantic-settings, prefix BLEPOS_)
            for var in svc.get("environment", {}):
                assert var.startswith("BLEPOS_"), (name, var)
                if cls is not None:
                    assert var[len("BLEPOS_"):].lower() in cls.model_fields, (name, var)
            # your site reads only /data, the demo only the image's demo folder
            for path in _data_paths(svc):
                if path.startswith(("/data/", "/opt/")):
                    assert path.startswith(folder) and path[len(folder):] in {*files, *WRITTEN_FILES}, (name, path)
    # your site: the model is optional (the classifier waits for it, the localizer runs without);
    # the demo: the bundled model, whose absence is an error
    env = {n: services[n]["environment"] for n in ("classifier", "localizer")}
    assert env["classifier"]["BLEPOS_MODEL"] == env["localizer"]["BLEPOS_MODEL"] == "/data/model.npz"
    assert env["classifier"]["BLEPOS_WAIT_FOR_MODEL"] == env["localizer"]["BLEPOS_MODEL_OPTIONAL"] == "true"
    env = {n: demo["services"][n]["environment"] for n in ("classifier", "localizer")}
    assert env["classifier"]["BLEPOS_MODEL"] == env["localizer"]["BLEPOS_MODEL"] == f"{DEMO_DIR}model.npz"
    assert env["classifier"]["BLEPOS_WAIT_FOR_MODEL"] == env["localizer"]["BLEPOS_MODEL_OPTIONAL"] == "false"
    assert all(demo["services"][n]["environment"]["BLEPOS_SITE"] == f"{DEMO_DIR}site.json" for n in BLEPOS_SERVICES)
    assert demo["services"]["replay"]["command"][2] == f"{DEMO_DIR}demo.jsonl.gz"


def test_dockerfile():
    text = DOCKERFILE.read_text()
    assert re.search(r"^FROM python:3\.11-slim-bookworm$", text, re.M)
    for src in re.findall(r"^COPY (.+) \S+$", text, re.M):
        for item in src.split():
            assert (ROOT / item).exists(), item
    assert re.search(r"^RUN pip install \. \\$", text, re.M)  # the MQTT client is a core dependency
    for name, key in DEMO_FILES.items():
        assert f"('{key}', '{name}')" in text and bundled(key).is_file()
    assert f"'{DEMO_DIR}' + n" in text and "'/data/' + n" not in text  # /data starts empty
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


class _NativeStack:
    """The compose file's blepos services started natively beside a router and a broker, as the
    file configures them (only the container world substituted, see the module docstring)."""

    NAMES = ("ingest", "classifier", "localizer", "dashboard", "homeassistant")

    def __init__(self, cfg: dict, tmp_path: Path, data: Path, demo_dir: Path):
        self.services = cfg["services"]
        self.endpoint = f"tcp/127.0.0.1:{free_port()}"
        mqtt_port, self.http_port = free_port(), free_port()
        self.subs = {"tcp/router:7447": self.endpoint, "mqtt://mosquitto:1883": f"mqtt://127.0.0.1:{mqtt_port}",
                     DATA_DIR: f"{data}/", DEMO_DIR: f"{demo_dir}/"}
        self.overrides = {"BLEPOS_HTTP_HOST": "127.0.0.1", "BLEPOS_HTTP_PORT": str(self.http_port)}
        conf = MOSQUITTO_CONF.read_text()
        assert "listener 1883\n" in conf
        self.broker = start_mosquitto(conf.replace("listener 1883\n", f"listener {mqtt_port} 127.0.0.1\n"),
                                      mqtt_port, tmp_path)
        self.router = start_cli(["router", "--zenoh-config", str(ROUTER_CONF), "--listen", self.endpoint,
                                 "--log-format", "text"], name="router")
        self.procs: dict[str, subprocess.Popen] = {}
        self.envs: dict[str, dict] = {}
        self.codes: dict[str, int | None] = {}

    def start(self, name: str) -> None:
        self.envs[name] = _native_env(self.services[name], self.subs, self.overrides)
        self.procs[name] = start_process(_native_cmd(self.services[name]["command"], self.subs), name=name,
                                         env=self.envs[name])

    def healthcheck(self, name: str) -> subprocess.CompletedProcess:
        if self.procs[name].poll() is not None:
            raise AssertionError(f"{name} exited with {self.procs[name].returncode}:\n"
                                 f"{service_output(self.procs[name])[-3000:]}")
        return _healthcheck(self.services[name], self.envs[name], self.subs)

    def wait_healthy(self, name: str, timeout: float = 60) -> None:
        last: list[subprocess.CompletedProcess] = []

        def healthy() -> bool:
            last[:] = [self.healthcheck(name)]
            return last[0].returncode == 0

        assert wait_for(healthy, timeout=timeout, interval=0.5), \
            f"{name} not healthy: {last[0].stderr if last else ''}\n{service_output(self.procs[name])[-3000:]}"

    def stop(self, name: str) -> int | None:
        self.codes[name] = stop_service(self.procs[name], timeout=20)
        return self.codes[name]

    def logs(self) -> str:
        return "\n".join(f"--- {n}\n{service_output(p)[-1500:]}" for n, p in self.procs.items())

    def close(self) -> None:
        for name in self.procs:
            if name not in self.codes:
                self.stop(name)
        stop_service(self.router)
        stop_service(self.broker)


def _folder(path: Path, files: dict[str, str]) -> Path:
    path.mkdir()
    for name, key in files.items():
        shutil.copy(bundled(key), path / name)
    return path


def _poses_of_a_replay(stack: _NativeStack, keys: Keys, cmd: list[str]) -> list:
    with zenoh.open(client_config(stack.endpoint)) as session:
        bus = BusRecorder(session, keys)
        started = time.time()  # the recording's own times are of 2021; restamped ones are not earlier than this
        stack.envs["replay"] = {k: v for k, v in os.environ.items() if not k.startswith("BLEPOS_")}
        stack.procs["replay"] = start_process(_native_cmd(cmd, stack.subs), name="replay", env=stack.envs["replay"])
        ok, counts = wait_settled(bus.counts, lambda c: c[2] >= 3, quiet_s=0.0, timeout=60)
        assert ok, f"no poses from the replay: {counts}\n{stack.logs()}"
        poses = bus.poses()
        bus.close()
    assert {p.target_id for p in poses} == {"tag"}
    assert all(p.t_s >= started - 1.0 for p in poses)  # --restamp: live timestamps, not the recording's
    return poses


@pytest.mark.integration
def test_compose_demo_runs_natively(demo, tmp_path):
    """Each blepos service of docker-compose.yml + docker-compose.demo.yml, started natively with its
    command and environment, passes its own healthcheck command on the bundled site and model (an
    empty /data); the replay then yields poses on the bus and on the dashboard; SIGTERM stops each
    with exit code 0, after which its healthcheck fails."""
    data = tmp_path / "data"
    data.mkdir()
    stack = _NativeStack(demo, tmp_path, data, _folder(tmp_path / "demo", DEMO_FILES))
    keys = Keys(load_site(tmp_path / "demo" / "site.json").site_id)
    try:
        for name in stack.NAMES:
            stack.start(name)
        for name in stack.NAMES:
            stack.wait_healthy(name)
        assert "MQTT subscribed" in service_output(stack.procs["ingest"])
        assert "classifier configured" in service_output(stack.procs["classifier"])
        _poses_of_a_replay(stack, keys, demo["services"]["replay"]["command"])

        def dashboard_has_tag() -> bool:
            with urllib.request.urlopen(f"http://127.0.0.1:{stack.http_port}/api/poses", timeout=5) as r:
                return any(t["target_id"] == "tag" for t in json.loads(r.read())["targets"])

        assert wait_for(dashboard_has_tag, timeout=30)
        # stopped, a service fails its healthcheck (its token is gone; the router still runs)
        stack.stop("ingest")
        r = _healthcheck(stack.services["ingest"], stack.envs["ingest"], stack.subs)
        assert r.returncode == 1 and "no liveliness token of ingest" in r.stderr, (r.returncode, r.stderr)
    finally:
        stack.close()
    assert stack.codes == {n: 0 for n in stack.procs}, f"{stack.codes}\n{stack.logs()}"


@pytest.mark.integration
def test_compose_your_site_without_a_model_runs_natively(compose, tmp_path):
    """docker-compose.yml alone with a site and no model in /data: the localizer passes its
    healthcheck on its default filter and makes poses from the obs, the classifier waits for the
    model (logged, unhealthy) and starts once the file is there; every service stops with 0."""
    from blepos.engine import Geometry, default_spec

    data = tmp_path / "data"
    data.mkdir()
    shutil.copy(bundled("site"), data / "site.json")  # stands for your site: no model of its own
    stack = _NativeStack(compose, tmp_path, data, tmp_path / "no-demo")
    keys = Keys(load_site(data / "site.json").site_id)
    try:
        for name in stack.NAMES:
            stack.start(name)
        for name in ("ingest", "localizer", "dashboard", "homeassistant"):
            stack.wait_healthy(name)
        localizer = service_output(stack.procs["localizer"])
        spec = default_spec(Geometry.of_site(load_site(data / "site.json")))  # the flat's walls connect its rooms
        assert f"no model file {data}/model.npz" in localizer and f"localizer configured: {spec}" in localizer
        assert wait_for(lambda: "waiting for it" in service_output(stack.procs["classifier"]), timeout=30), \
            service_output(stack.procs["classifier"])
        r = stack.healthcheck("classifier")
        assert r.returncode == 1 and "no liveliness token of classifier" in r.stderr, (r.returncode, r.stderr)

        recording = shutil.copy(bundled("robot"), tmp_path / "robot.jsonl.gz")  # a path without /data/ in it
        replay = ["blepos", "replay", str(recording), "--restamp", "--speed", "1", "--connect", stack.endpoint]
        poses = _poses_of_a_replay(stack, keys, replay)
        assert all(p.classifier_version == UNCLASSIFIED for p in poses)  # no classifier in the default filter

        shutil.copy(bundled("model"), data / "model.npz")  # `blepos train` wrote one: the classifier starts
        stack.wait_healthy("classifier")
        assert "classifier configured" in service_output(stack.procs["classifier"])
    finally:
        stack.close()
    assert stack.codes == {n: 0 for n in stack.procs}, f"{stack.codes}\n{stack.logs()}"
