"""Every path and module the repository's files name exists: code, docs, compose files and the CI script
(a moved or renamed module leaves no stale reference behind)."""

from __future__ import annotations

import importlib
import re
import subprocess
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".yml", ".yaml", ".toml", ".json5", ".js", ".html", ".cfg", ".txt", "Dockerfile", "run",
        ".importlinter")
PATH_RE = re.compile(r"(?<![\w/.])((?:shared/blepos|services|tests|docs|deploy)/[\w./-]*[\w/])")
MODULE_RE = re.compile(r"(?<![\w.])(?<!getLogger\(\")(?<!logger=\")(blepos(?:\.[A-Za-z_]\w*)+)")
DATASET_FILES = re.compile(r"^tests/\w+\.csv$")  # inside the Kolakowski data set's folder, not this repository
DATASET_COPY = "tests/data/kolakowski_ble_calib2021/"  # the data set's own files and notices, verbatim: its paths
# are the data set's (only our NOTICE.md there is checked)


def _files() -> list[Path]:
    out = subprocess.run(["git", "ls-files", "--cached", "--others", "--exclude-standard"], capture_output=True, text=True, cwd=ROOT, check=True).stdout.split()
    return [ROOT / f for f in out if f.endswith(TEXT) and not f.startswith("docs/results/")
            and f != "tests/test_paths.py" and not (f.startswith(DATASET_COPY) and not f.endswith("/NOTICE.md"))
            and (ROOT / f).is_file()]


def _resolves(dotted: str) -> bool:
    parts = dotted.split(".")
    for n in range(len(parts), 0, -1):
        try:
            obj = importlib.import_module(".".join(parts[:n]))
        except ImportError:
            continue
        try:
            for attr in parts[n:]:
                obj = getattr(obj, attr)
        except AttributeError:
            return False
        return True
    return False


def _refs(pattern: re.Pattern) -> dict[str, list[str]]:
    refs: dict[str, list[str]] = {}
    for f in _files():
        for i, line in enumerate(f.read_text(errors="replace").splitlines(), 1):
            for m in pattern.finditer(line):
                refs.setdefault(m.group(1).rstrip("."), []).append(f"{f.relative_to(ROOT)}:{i}")
    return refs


def test_every_named_path_exists():
    missing = {p: where[:3] for p, where in _refs(PATH_RE).items()
               if "*" not in p and "{" not in p and not DATASET_FILES.match(p) and not (ROOT / p).exists()}
    assert not missing, missing


def test_every_named_module_resolves():
    missing = {m: where[:3] for m, where in _refs(MODULE_RE).items() if not _resolves(m)}
    assert not missing, missing


@pytest.mark.parametrize("old", ["shared/blepos/pf.py", "shared/blepos/bus.py", "blepos.pipeline", "blepos.training"])
def test_an_old_path_would_be_found(old, tmp_path):
    """The patterns see a reference where the docs write one."""
    text = f"see `{old}` and ({old})"
    pattern = PATH_RE if "/" in old else MODULE_RE
    assert [m.group(1) for m in pattern.finditer(text)] == [old, old]
