"""The README says what its commands need and take: the Debian programs of the test command with the
apt line that installs them (the same line the test helpers print and the packages `.ci/run`
installs), `demo --speed 0`, and the Commands table's lists of tail kinds and importers as the code
has them."""

from __future__ import annotations

import re
from pathlib import Path

from tool_helpers import APT

from blepos.tools.datasets.cli import IMPORTERS
from blepos.tools.replay import TAIL_KINDS

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()


def _quick_start() -> str:
    return README[README.index("## Quick start"):README.index("## Results")]


def test_the_test_command_names_its_system_packages_beside_it():
    qs = _quick_start()
    assert 'pip install -e ".[test]" && python -m pytest' in qs
    assert f"`{APT}`" in qs, qs
    ci = (ROOT / ".ci" / "run").read_text()
    ci_pkgs = re.search(r"apt-get install -y -q --no-install-recommends (.+)", ci).group(1).split()
    assert APT.split("--no-install-recommends ")[1].split() == ci_pkgs
    assert "fail and name that line" in qs and "skipped" not in qs  # a missing program fails its tests


def test_demo_speed_zero_is_documented():
    assert "`--speed 0`" in _quick_start()


def test_the_commands_table_lists_what_the_code_takes():
    row = next(ln for ln in README.splitlines() if ln.startswith("| `blepos replay REC` / `blepos tail "))
    kinds = re.search(r"`blepos tail ([\w\\|]+)`", row).group(1).replace("\\", "").split("|")
    assert sorted(kinds) == sorted([*TAIL_KINDS, "alive"]), kinds
    row = next(ln for ln in README.splitlines() if ln.startswith("| `blepos import "))
    assert sorted(re.findall(r"`(?:blepos )?import ([\w-]+) ", row)) == sorted(IMPORTERS), row
