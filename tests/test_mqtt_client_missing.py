"""The MQTT client paho-mqtt is a core dependency (ESPresense, OpenMQTTGateway / Theengs and Home
Assistant are the main real-world paths); an environment where it cannot be imported gets one clear
line naming the install command from `blepos ingest --mqtt-url` and `blepos homeassistant`, exit 2,
never a traceback. The import is blocked in a real process (``sys.modules['paho'] = None``)."""

from __future__ import annotations

import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from blepos.tools.datasets.espresense import load_config, site_from_config
from blepos.wire.site import save_site

ROOT = Path(__file__).resolve().parents[1]
CONFIG = Path(__file__).parent / "data" / "espresense_config.yaml"
WITHOUT_PAHO = ("import sys; sys.modules['paho'] = None; from blepos.tools.cli import main; "
                "raise SystemExit(main(sys.argv[1:]))")


def test_paho_is_a_core_dependency():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert any(d.replace(" ", "").startswith("paho-mqtt>=2") for d in project["dependencies"])
    assert not any("paho" in d for extra in project["optional-dependencies"].values() for d in extra)


@pytest.mark.parametrize("command", [["ingest", "--mqtt-url", "mqtt://127.0.0.1:9"],
                                     ["homeassistant", "--mqtt-url", "mqtt://127.0.0.1:9"]])
def test_without_the_client_one_line_names_the_install(command, tmp_path):
    site = tmp_path / "site.json"
    save_site(site_from_config(load_config(CONFIG)), site)
    r = subprocess.run([sys.executable, "-c", WITHOUT_PAHO, *command, "--site", str(site),
                        "--connect", "tcp/127.0.0.1:9"], capture_output=True, text=True, timeout=120,
                       stdin=subprocess.DEVNULL)
    assert r.returncode == 2, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.startswith("blepos ")]  # not the log records before it
    assert len(lines) == 1, r.stderr
    assert lines[0].startswith(f"blepos {command[0]}: ") and "paho-mqtt" in lines[0], lines[0]
    assert lines[0].endswith("install it with: pip install 'paho-mqtt>=2.0'"), lines[0]
