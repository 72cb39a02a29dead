"""A new user's first minute: a fresh clone, a plain venv without any extra, the README's first command
(`pip install -e . && blepos demo`) until the live map answers, and `blepos homeassistant --help`; no
traceback anywhere. The clone is of this checkout's HEAD: what is committed is what is tested (a source
archive without git is copied as it is instead).

What the venv holds: nothing but the core dependencies of the clone's pyproject.toml (and theirs,
resolved from their metadata, markers evaluated), each linked into the venv's site-packages from this
environment so that no test run downloads numpy or scipy; pip sees them as installed. Then the README's
`pip install -e .` runs for real in the clone (pip's build isolation fetches the build backend from the
package index), so a dependency missing from pyproject.toml shows here as a ModuleNotFoundError or a
pip resolution error. The test tools (pytest, playwright, matplotlib: the extras) are checked absent.
"""

from __future__ import annotations

import importlib.metadata as md
import os
import re
import shutil
import signal
import subprocess
import sys
import tomllib
import urllib.request
from pathlib import Path

import pytest
from packaging.requirements import Requirement
from zenoh_helpers import wait_for

ROOT = Path(__file__).resolve().parents[1]
README = (ROOT / "README.md").read_text()

pytestmark = pytest.mark.integration


def _first_command() -> list[str]:
    """The Quick start's first line, as the commands it chains with &&."""
    qs = README[README.index("## Quick start"):]
    line = re.search(r"```sh\n(.*?)\n", qs).group(1)
    return [part.strip() for part in line.split("&&")]


def _closure(requirements: list[str]) -> dict[str, md.Distribution]:
    """The installed distributions that ``requirements`` need, transitively (markers evaluated, a
    requirement's own extras followed); fails naming a requirement this environment does not have."""
    out: dict[str, md.Distribution] = {}
    todo = [(Requirement(r), "") for r in requirements]
    while todo:
        req, extra = todo.pop()
        if req.marker is not None and not req.marker.evaluate({"extra": extra}):
            continue
        try:
            dist = md.distribution(req.name)
        except md.PackageNotFoundError:
            pytest.fail(f"{req} (a core dependency) is not installed here: pip install -e .")
        key = dist.metadata["Name"].lower().replace("_", "-")
        for e in [""] + sorted(req.extras):
            if (key, e) in out:
                continue
            out[(key, e)] = dist
            todo += [(Requirement(r), e) for r in dist.requires or []]
    return {k: d for (k, _), d in out.items()}


def _link_into(dists: dict[str, md.Distribution], site_packages: Path) -> None:
    """Each distribution's top-level files and folders (its packages, .dist-info, .libs) linked into
    ``site_packages``; scripts outside site-packages are left out."""
    for dist in dists.values():
        base = Path(dist.locate_file(""))
        tops = {Path(str(f)).parts[0] for f in dist.files or [] if not str(f).startswith("..")}
        for top in tops:
            src = base / top
            dst = site_packages / top
            if src.exists() and not dst.exists() and not top.endswith(".pth") and top != "__pycache__":
                dst.symlink_to(src)


@pytest.fixture(scope="module")
def fresh(tmp_path_factory):
    """(clone, venv's bin) after `pip install -e .` in the clone."""
    work = tmp_path_factory.mktemp("fresh")
    clone = work / "blepos"
    if (ROOT / ".git").exists() and shutil.which("git") is not None:
        subprocess.run(["git", "clone", "-q", str(ROOT), str(clone)], check=True, timeout=120)
    else:  # a source archive: its files as they are, without what an install or a test run left
        shutil.copytree(ROOT, clone, ignore=shutil.ignore_patterns("__pycache__", "*.egg-info", ".pytest_cache",
                                                                    "test-artifacts", "build", "dist"))
    venv = work / "venv"
    subprocess.run([sys.executable, "-m", "venv", "--without-pip", str(venv)], check=True, timeout=120)
    site_packages = next((venv / "lib").glob("python3*/site-packages"))
    core = tomllib.loads((clone / "pyproject.toml").read_text())["project"]["dependencies"]
    _link_into(_closure(core), site_packages)
    bin_dir = venv / "bin"
    install = _first_command()[0]
    assert install == "pip install -e .", install
    # this environment's pip, pointed at the venv (a venv of its own pip would install the same)
    r = subprocess.run([sys.executable, "-m", "pip", "--python", str(bin_dir / "python"), "install", "-q",
                        "--disable-pip-version-check", "-e", "."], cwd=clone, capture_output=True, text=True,
                       timeout=300, env=_env(bin_dir))
    assert r.returncode == 0, f"{install} in a fresh clone:\n{r.stdout[-3000:]}\n{r.stderr[-3000:]}"
    assert "Traceback" not in r.stderr, r.stderr
    return clone, bin_dir


def _env(bin_dir: Path) -> dict[str, str]:
    """A shell whose PATH starts at the venv and that knows nothing of this environment's packages."""
    env = {k: v for k, v in os.environ.items() if not k.startswith(("PYTHON", "VIRTUAL_ENV", "BLEPOS_"))}
    env.update(PATH=f"{bin_dir}{os.pathsep}{env.get('PATH', '')}", VIRTUAL_ENV=str(bin_dir.parent),
               PYTHONNOUSERSITE="1", PYTHONUNBUFFERED="1")
    return env


def test_the_venv_has_no_extras_and_the_mqtt_client(fresh):
    """Only the core install, and that holds the MQTT client of ingest --mqtt-url and homeassistant."""
    clone, bin_dir = fresh
    r = subprocess.run([str(bin_dir / "python"), "-c",
                        "import importlib.util as u, blepos; print(blepos.__file__); "
                        "from blepos.services.ingest.mqtt import mqtt_client_module; mqtt_client_module('--mqtt-url'); "
                        "print([m for m in ('pytest', 'playwright', 'matplotlib', 'sklearn', 'GPy') if u.find_spec(m)])"],
                       capture_output=True, text=True, timeout=60, env=_env(bin_dir), cwd=clone)
    assert r.returncode == 0, r.stderr
    where, extras = r.stdout.splitlines()
    assert Path(where).resolve().is_relative_to(clone.resolve()), where  # the clone's code, not this checkout's
    assert extras == "[]", extras


def test_the_first_command_reaches_the_live_map(fresh):
    clone, bin_dir = fresh
    demo = _first_command()[1]
    assert demo == "blepos demo", demo
    log = clone.parent / "demo.log"
    with open(log, "w") as fh:
        proc = subprocess.Popen(demo.split(), cwd=clone, stdout=fh, stderr=subprocess.STDOUT,
                                stdin=subprocess.DEVNULL, env=_env(bin_dir))
    try:
        found = wait_for(lambda: proc.poll() is not None or re.search(r"live map: (http://\S+/)", log.read_text()),
                         timeout=120, interval=0.2)
        text = log.read_text()
        assert found and proc.poll() is None, f"demo exited {proc.returncode} before the live map:\n{text[-3000:]}"
        url = re.search(r"live map: (http://\S+/)", text).group(1)
        with urllib.request.urlopen(url, timeout=10) as page:
            html = page.read().decode()
        assert page.status == 200 and "blepos live map" in html, html[:500]
    finally:
        proc.send_signal(signal.SIGINT)  # Ctrl-C
        try:
            proc.wait(60)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    text = log.read_text()
    assert "Traceback" not in text, text[-3000:]


def test_homeassistant_help(fresh):
    clone, bin_dir = fresh
    r = subprocess.run(["blepos", "homeassistant", "--help"], capture_output=True, text=True, timeout=120,
                       env=_env(bin_dir), cwd=clone)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "Traceback" not in r.stdout + r.stderr and "--mqtt-url" in r.stdout, r.stdout + r.stderr
