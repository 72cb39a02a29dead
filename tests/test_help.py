"""Help that helps: the real commands' --help, and the text log's counters line.

Each service's ``--help`` shows its main flags (at most ~12) with their defaults,
``--site`` as required, nothing like "(default: null)" or "(default factory: ...)";
``--help-all`` adds the advanced ones, which are accepted exactly as before.
``blepos eval`` / ``blepos train`` show every option's default. A service run with
``--log-format text`` logs its counters with their values.
"""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest
from zenoh_helpers import router, service_output, start_cli, stop_service, wait_for  # noqa: F401 - router: fixture

from blepos.tools.demo import bundled
from blepos.runtime.classifier import ClassifierSettings
from blepos.services.dashboard.settings import DashboardSettings
from blepos.services.homeassistant.handler import HomeAssistantSettings
from blepos.runtime.ingest import IngestSettings
from blepos.runtime.localizer import LocalizerSettings
from blepos.runtime.settings import is_advanced, parse_settings

SERVICES = {"ingest": IngestSettings, "classifier": ClassifierSettings, "localizer": LocalizerSettings,
            "homeassistant": HomeAssistantSettings, "dashboard": DashboardSettings}
HELP_FLAGS = {"-h", "--help", "--help-all"}
MAX_MAIN_FLAGS = 12


def _run(*args: str) -> str:
    p = subprocess.run([sys.executable, "-m", "blepos.tools.cli", *args], capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    return p.stdout


def _options(text: str) -> dict[str, str]:
    """flag -> its help text (the option lines and their continuation lines, joined)."""
    out: dict[str, str] = {}
    flag = None
    for line in text.splitlines():
        m = re.match(r"^  (-{1,2}[a-z][\w-]*)(?:[ ,]|$)(.*)", line)
        if m:
            flag = m.group(1)
            out[flag] = m.group(2)
        elif flag and line.startswith("      "):
            out[flag] += " " + line.strip()
        elif not line.strip() or not line.startswith("  "):
            flag = None
    return {f: " ".join(h.split()) for f, h in out.items()}


@pytest.fixture(scope="module")
def helps() -> dict[str, tuple[str, str]]:
    return {name: (_run(name, "--help"), _run(name, "--help-all")) for name in SERVICES}


@pytest.mark.parametrize("name", list(SERVICES))
def test_service_help_is_short_and_says_what_matters(name, helps):
    short, full = helps[name]
    main = _options(short)
    assert "(required)" in main["--site"] and "null" not in main["--site"], main["--site"]
    for text in (short, full):
        assert "default: null" not in text and "default factory" not in text, text
        assert "{Path,null}" not in text and ",null}" not in text, text
    flags = set(main) - HELP_FLAGS
    assert 6 <= len(flags) <= MAX_MAIN_FLAGS, sorted(flags)
    assert {"--site", "--connect", "--log-level", "--log-format"} <= flags
    assert "(default: tcp/127.0.0.1:7447)" in main["--connect"]
    assert "(default: INFO)" in main["--log-level"]
    # the internals are not on the first screen, but --help-all lists them, in their own group
    assert not {"--gc-threshold", "--intake", "--queue-capacity", "--batch-interval-s", "--instance-id"} & flags
    assert f"blepos {name} --help-all" in short
    every = _options(full)
    assert flags < set(every)
    assert "advanced options:" in full and full.index("advanced options:") > full.index("--log-format")
    assert "(default: host name and process id" in every["--instance-id"]
    assert "(default: 10000)" in every["--gc-threshold"] and "(default: channel)" in every["--intake"]
    # each field is in exactly one of the two parts
    cls = SERVICES[name]
    advanced = {f"--{n.replace('_', '-')}" for n in cls.model_fields if is_advanced(cls, n)}
    assert advanced == set(every) - set(main)


def test_service_specific_main_flags(helps):
    assert {"--model", "--spec", "--n-particles"} <= set(_options(helps["localizer"][0]))
    assert "(required)" in _options(helps["classifier"][0])["--model"]
    assert "(default: 8080)" in _options(helps["dashboard"][0])["--http-port"]
    assert "(default: mqtt://127.0.0.1:1883)" in _options(helps["homeassistant"][0])["--mqtt-url"]
    assert "--mqtt-url" in _options(helps["ingest"][0])


def test_router_help_is_accepted_both_ways():
    short, full = _run("router", "--help"), _run("router", "--help-all")
    assert short == full and "--help-all" not in short
    assert "(default: tcp/127.0.0.1:7447)" in _options(short)["--listen"]


def _cli_value(value) -> list[str]:
    if value is None:
        return ["null"]
    if isinstance(value, (list, dict)):
        return [json.dumps(value)]
    return [str(value)]


@pytest.mark.parametrize("name", list(SERVICES))
def test_advanced_flags_are_accepted_as_before(name, monkeypatch):
    """Every advanced flag given on the command line (with a value other than its default where one is
    easy to make) reaches the settings; its BLEPOS_* variable too."""
    cls = SERVICES[name]
    argv, want = ["--site", "s.json"], {}
    for field, info in cls.model_fields.items():
        if not is_advanced(cls, field):
            continue
        flag = f"--{field.replace('_', '-')}"
        default = info.get_default(call_default_factory=True)
        if isinstance(default, bool):
            argv.append(flag if not default else f"--no-{field.replace('_', '-')}")
            want[field] = not default
        elif isinstance(default, int):
            argv += [flag, str(default + 1)]
            want[field] = default + 1
        else:
            argv += [flag, *_cli_value(default)]
            want[field] = default
    if "instance_id" in want:
        argv += ["--instance-id", "me-1"]
        want["instance_id"] = "me-1"
    s = parse_settings(cls, argv, f"blepos {name}")
    assert {k: getattr(s, k) for k in want} == want
    monkeypatch.setenv("BLEPOS_GC_THRESHOLD", "1234")
    monkeypatch.setenv("BLEPOS_INTAKE", "callback")
    s = parse_settings(cls, ["--site", "s.json"], f"blepos {name}")
    assert (s.gc_threshold, s.intake) == (1234, "callback")
    assert parse_settings(cls, ["--site", "s.json", "--gc-threshold", "7"], f"blepos {name}").gc_threshold == 7


def test_eval_and_train_help_show_defaults():
    ev = _options(_run("eval", "--help"))
    assert "(default: 5)" in ev["--seeds"], ev
    assert "default" in ev["--site"] and "default" in ev["--model"] and "default" in ev["--spec"]
    tr = _options(_run("train", "--help"))
    for flag in ("--data", "--site", "--out"):
        assert "(required)" in tr[flag], tr[flag]
    assert "(default: 1000)" in tr["--max-train"] and "(default: 0)" in tr["--seed"]
    assert "(default: youden)" in tr["--threshold"] and "(default: 0.3)" in tr["--holdout"]
    assert "(default: 200)" in tr["--inducing"] and "(default: training)" in tr["--surface-domain"]


@pytest.mark.integration
def test_text_log_counters_carry_numbers(router):  # noqa: F811 - pytest fixture
    proc = start_cli(["ingest", "--site", str(bundled("site")), "--connect", router, "--log-format", "text",
                      "--stats-interval-s", "0.2", "--gc-threshold", "5000", "--intake", "callback"], name="ingest")
    pattern = re.compile(r"INFO blepos\S*: counters: .*\breceived=\d+ .*\bqueue_depth=\d+.*")
    try:
        assert wait_for(lambda: pattern.search(service_output(proc)) is not None or proc.poll() is not None, 60), \
            service_output(proc)
        assert proc.poll() is None, service_output(proc)
    finally:
        rc = stop_service(proc)
    out = service_output(proc)
    assert rc == 0, out
    line = pattern.search(out).group(0)
    assert "cpu_s.process=" in line and "busy_share=" in line, line
    assert not re.search(r"counters\s*$", out, re.M), out  # never a bare "counters"


def _command_line(name: str) -> str:
    """The line of `blepos --help` that describes command ``name``."""
    for line in _run("--help").splitlines():
        if line.split()[:1] == [name]:
            return line
    raise AssertionError(f"no {name!r} line in blepos --help")


def test_the_command_list_names_what_the_commands_take():
    """`blepos --help`'s one-liners list what the code accepts: every kind `blepos tail` prints, every
    importer of `blepos import`, and `demo --speed 0`."""
    from blepos.tools.datasets.cli import IMPORTERS
    from blepos.tools.replay import TAIL_KINDS

    kinds = re.search(r"`blepos tail ([\w|]+)`", _command_line("tail")).group(1).split("|")
    assert sorted(kinds) == sorted([*TAIL_KINDS, "alive"]), kinds
    assert set(kinds) >= {"truth", "scan", "calib"}
    tail_help = _run("tail", "--help")
    assert all(k in tail_help for k in kinds)
    line = _command_line("import")
    names = re.search(r"`blepos import ([\w|-]+) ", line).group(1).split("|")
    assert sorted(names) == sorted(IMPORTERS), line
    import_help = _run("import", "--help")
    assert all(re.search(rf"^  {re.escape(n)}\s", import_help, re.M) for n in IMPORTERS), import_help
    assert "0: as fast as possible" in _command_line("demo")
    assert "0 = as fast as possible" in _options(_run("demo", "--help"))["--speed"]
