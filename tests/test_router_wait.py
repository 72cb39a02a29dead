"""A service started before its router says, every few seconds, that it waits for the router and at
which endpoint (a new user otherwise sees "configured" and then nothing); once a router comes up on
that endpoint it connects and starts. Real service processes, a real Zenoh router started late on a
free port of 127.0.0.1."""

from __future__ import annotations

import json

import pytest
import zenoh
from zenoh_helpers import client_config, free_port, service_output, start_cli, start_router, stop_service
from zenoh_helpers import wait_alive, wait_for

from blepos.tools.datasets.espresense import load_config, site_from_config
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.wire.site import load_site, save_site
from test_espresense import CONFIG


def _waits(text: str, endpoint: str) -> list[dict]:
    out = []
    for line in text.splitlines():
        if line.startswith("{"):
            rec = json.loads(line)
            if rec.get("event") == "waiting_for_router":
                out.append(rec)
    assert all(r["connect"] == [endpoint] and f"waiting for the Zenoh router at {endpoint}" in r["msg"]
               for r in out), out
    return out


@pytest.mark.integration
@pytest.mark.parametrize("service", ["localizer", "homeassistant", "dashboard"])
def test_a_service_says_it_waits_for_the_router_and_where(service, tmp_path):
    if service == "homeassistant":
        site = tmp_path / "site.json"
        save_site(site_from_config(load_config(CONFIG)), site)
        extra = ["--mqtt-url", f"mqtt://127.0.0.1:{free_port()}"]  # no broker either: paho retries by itself
    else:
        site = bundled("site")
        extra = ["--http-port", str(free_port())] if service == "dashboard" else []
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    proc = start_cli([service, "--site", str(site), "--connect", endpoint, "--log-format", "json", *extra],
                     name=service)
    router = None
    try:
        # said more than once while it waits: every few seconds, not once at the start
        assert wait_for(lambda: len(_waits(service_output(proc), endpoint)) >= 2 or proc.poll() is not None,
                        60), service_output(proc)[-3000:]
        waits = _waits(service_output(proc), endpoint)
        assert len(waits) >= 2 and proc.poll() is None, service_output(proc)[-3000:]
        assert waits[1]["waited_s"] > waits[0]["waited_s"] > 0
        router = start_router(endpoint)
        with zenoh.open(client_config(endpoint)) as session:
            wait_alive(session, Keys(load_site(site).site_id), service, timeout=60, proc=proc)
        n_waits = len(_waits(service_output(proc), endpoint))
        assert stop_service(proc) == 0, service_output(proc)[-3000:]
        assert len(_waits(service_output(proc), endpoint)) == n_waits  # connected: no more waiting
    finally:
        stop_service(proc)
        if router is not None:
            stop_service(router)
