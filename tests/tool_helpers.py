"""Helpers for tests that need a program from Debian (mosquitto, chromium, docker-compose).

.ci/run installs them with apt-get. A missing one fails the test with the install command: the tests
that drive it test nothing without it, and a skip would read as a pass.
"""

from __future__ import annotations

import shutil
import socket
import subprocess
from pathlib import Path

import pytest
from zenoh_helpers import service_output, start_process, stop_service, wait_for

APT = "apt-get install -y --no-install-recommends chromium chromium-driver mosquitto docker-compose"


def require_tool(name: str, path: str | None = None) -> str:
    """The program's path; fails the test, naming the install command, when it is not installed."""
    found = path if path is not None and Path(path).is_file() else shutil.which(name)
    if found:
        return found
    pytest.fail(f"{name} is not installed (as root: {APT}; .ci/run does this)")


def port_open(port: int, host: str = "127.0.0.1") -> bool:
    try:
        with socket.create_connection((host, port), timeout=0.5):
            return True
    except OSError:
        return False


def start_mosquitto(conf_text: str, port: int, workdir: Path) -> subprocess.Popen:
    """Debian's mosquitto with ``conf_text`` (written to workdir), once it accepts on ``port``."""
    exe = require_tool("mosquitto", "/usr/sbin/mosquitto")
    conf = workdir / "mosquitto.conf"
    conf.write_text(conf_text)
    proc = start_process([exe, "-c", str(conf)], name="mosquitto")
    if not wait_for(lambda: proc.poll() is not None or port_open(port), timeout=20):
        stop_service(proc)
        raise RuntimeError(f"mosquitto did not listen on {port}:\n{service_output(proc)}")
    if proc.poll() is not None:
        raise RuntimeError(f"mosquitto exited with {proc.returncode}:\n{service_output(proc)}")
    return proc
