"""Tools and services never hang: no router, a signal while connecting, ``tail --count``.

Real processes (``python -m blepos.tools.cli ...``) on free ports. Timeouts are failure bounds only:
no test asserts on how long anything took.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest
import zenoh
from zenoh_helpers import (  # noqa: F401 - router is a fixture
    client_config,
    free_port,
    router,
    service_output,
    start_cli,
    wait_for,
    wait_matching,
)

from blepos.wire import codec
from blepos.tools.demo import bundled
from blepos.wire.keys import Keys
from blepos.wire.schemas import Bundle, Observations

pytestmark = pytest.mark.integration

KEYS = Keys("lab")
EXIT_BOUND_S = 60.0  # how long a process may take to exit before the test calls it hung


def _no_router() -> str:
    return f"tcp/127.0.0.1:{free_port()}"  # nobody listens there


def _wait_exit(proc: subprocess.Popen, timeout: float = EXIT_BOUND_S) -> int:
    try:
        return proc.wait(timeout)
    except subprocess.TimeoutExpired:
        proc.kill()
        proc.wait()
        pytest.fail(f"{proc.args[3:]} still running after {timeout} s:\n{service_output(proc)}")


def _zenoh_started(proc: subprocess.Popen) -> bool:
    """Whether the process runs Zenoh's threads (net-*, app-*, ...): it is opening its session, so
    it is past installing its signal handlers. Linux only (elsewhere: never seen)."""
    task = f"/proc/{proc.pid}/task"
    try:
        names = [open(f"{task}/{t}/comm").read().strip() for t in os.listdir(task)]
    except OSError:
        return False
    return any(n.startswith(("net-", "app-")) for n in names)


def _signal_while_connecting(proc: subprocess.Popen, sig: int) -> int:
    """Send ``sig`` once ``proc`` is connecting (or after a while, if that cannot be seen); its exit code."""
    wait_for(lambda: _zenoh_started(proc) or proc.poll() is not None, timeout=20.0, interval=0.05)
    assert proc.poll() is None, f"exited before the signal:\n{service_output(proc)}"
    time.sleep(0.5)  # inside zenoh.open, not just starting it
    proc.send_signal(sig)
    return _wait_exit(proc, 10.0)


def _assert_no_router(proc: subprocess.Popen, prog: str, endpoint: str, timeout_s: str) -> None:
    rc = _wait_exit(proc)
    out = service_output(proc)
    assert rc == 1, out
    assert f"{prog}: no Zenoh router at {endpoint} after {timeout_s} s" in out, out
    assert "Traceback" not in out, out


# ----------------------------------------------------------------------------- no router


def test_tail_without_router_exits_1_naming_the_address():
    ep = _no_router()
    proc = start_cli(["tail", "pose", "--connect", ep, "--connect-timeout-s", "0.5"], name="tail")
    _assert_no_router(proc, "blepos tail", ep, "0.5")


def test_tail_without_router_gives_up_by_default():
    ep = _no_router()
    proc = start_cli(["tail", "pose", "--connect", ep], name="tail")
    _assert_no_router(proc, "blepos tail", ep, "5")


@pytest.mark.parametrize("tool", ["record", "mark"])
def test_record_and_mark_without_router_exit_1(tool, tmp_path):
    ep = _no_router()
    args = (["record", "--out", str(tmp_path / "r.jsonl")] if tool == "record"
            else ["mark", "1,2", "--target", "phone"])
    proc = start_cli([*args, "--site", str(bundled("site")), "--connect", ep, "--connect-timeout-s", "0.5"], name=tool)
    _assert_no_router(proc, f"blepos {tool}", ep, "0.5")


def test_replay_without_router_exits_1_naming_every_address():
    ep1, ep2 = _no_router(), _no_router()
    proc = start_cli(["replay", str(bundled("robot")), "--connect", ep1, "--connect", ep2,
                      "--connect-timeout-s", "0.5"], name="replay")
    _assert_no_router(proc, "blepos replay", f"{ep1}, {ep2}", "0.5")


# --------------------------------------------------------------- a signal while connecting


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("tool", ["tail", "replay", "record"])
def test_a_tool_stops_on_a_signal_while_connecting(tool, sig, tmp_path):
    args = {"tail": ["tail", "pose"], "replay": ["replay", str(bundled("robot"))],
            "record": ["record", "--site", str(bundled("site")), "--out", str(tmp_path / "r.jsonl")]}[tool]
    proc = start_cli([*args, "--connect", _no_router(), "--connect-timeout-s", "600"], name=tool)
    rc = _signal_while_connecting(proc, sig)
    out = service_output(proc)
    assert rc == 0, out  # as a Ctrl-C of a running tool
    assert "no Zenoh router" not in out and "Traceback" not in out, out


@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
@pytest.mark.parametrize("service", ["ingest", "dashboard"])
def test_a_service_stops_on_a_signal_while_waiting_for_the_router(service, sig):
    extra = ["--http-port", str(free_port())] if service == "dashboard" else []
    proc = start_cli([service, "--site", str(bundled("site")), "--connect", _no_router(),
                      "--log-format", "text", "--stats-interval-s", "0", *extra], name=service)
    rc = _signal_while_connecting(proc, sig)
    out = service_output(proc)
    assert rc == 0, out
    assert "stopped while connecting" in out, out


# ------------------------------------------------------------------------- tail --count


def _obs(target: str) -> Observations:
    return Observations(target_id=target, t_s=1.0, anchor_ids=("a0", "a1"), rssi_dbm=(-60.0, -61.0),
                        counts=(1, 1), range_m=(2.0, 3.0), source_ids=(target,))


@pytest.mark.parametrize("form", ["bundle", "columns"])
def test_tail_count_prints_exactly_n_messages_of_a_bigger_bundle(router, form):  # noqa: F811
    obs = [_obs(f"t{i}") for i in range(7)]
    if form == "bundle":
        payload = codec.encode(Bundle(items=tuple((o.target_id, codec.encode(o)) for o in obs)))
    else:
        payload = codec.encode_columns(obs)
    proc = start_cli(["tail", "obs", "--site-id", "lab", "--connect", router, "--count", "3"], name="tail")
    try:
        with zenoh.open(client_config(router)) as session:
            pub = session.declare_publisher(KEYS.bundle("obs", "ing"))
            wait_matching(pub)  # the tail's subscription is up
            pub.put(payload)
            rc = _wait_exit(proc)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    out = service_output(proc)
    assert rc == 0, out
    lines = [json.loads(x) for x in out.splitlines() if x.startswith("{")]
    assert [d["key"] for d in lines] == [KEYS.obs(t) for t in ("t0", "t1", "t2")], out
    assert [Observations.model_validate(d["msg"]) for d in lines] == obs[:3]
