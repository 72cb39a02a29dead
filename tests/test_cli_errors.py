"""Errors a new user meets on the command line say what is wrong in one line, without a traceback and
without advice that does not apply: a site file that does not exist, a site file with a YAML syntax
error (file:line:column), a `--model` file that is not a model (numpy would take it for a pickle and
advise loading it unsafely). Each command runs as a real process on real files."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

from blepos.tools.demo import bundled

NO_ROUTER = ["--connect", "tcp/127.0.0.1:9"]  # never reached: each command stops at its configuration


def blepos(*args: str, timeout: float = 120) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "blepos.tools.cli", *args], capture_output=True, text=True,
                          timeout=timeout, stdin=subprocess.DEVNULL, env={**os.environ, "PYTHONWARNINGS": "ignore"})


def one_clear_line(r: subprocess.CompletedProcess) -> str:
    """The command failed with one line on stderr and no traceback; that line."""
    assert r.returncode != 0, (r.stdout, r.stderr)
    assert "Traceback" not in r.stderr + r.stdout, r.stderr
    lines = [ln for ln in r.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1, r.stderr
    return lines[0]


@pytest.fixture
def garbage(tmp_path) -> Path:
    """Bytes that are not an .npz archive (np.load reads such a file as a pickle)."""
    p = tmp_path / "model.npz"
    p.write_bytes(bytes(range(256)) * 4)
    return p


@pytest.mark.parametrize("service", ["localizer", "classifier", "ingest"])
def test_a_missing_site_file_is_named_as_missing(service):
    line = one_clear_line(blepos(service, "--site", "/nonexistent", *NO_ROUTER))
    assert line == (f"blepos {service}: /nonexistent: no such site file (write one as in docs/formats.md, "
                    "or with `blepos import`)"), line
    line = one_clear_line(blepos(service, "--site", "/nonexistent/site.yaml", *NO_ROUTER))
    assert "/nonexistent/site.yaml: no such site file" in line and "unknown site file type" not in line


def test_bad_yaml_is_one_line_with_file_line_and_column(tmp_path):
    site = tmp_path / "site.yaml"
    site.write_text("site_id: home\nmode: gateway\nanchors: [kitchen, hall\n  bounds: {}\n")
    rec = tmp_path / "calib.jsonl"
    rec.write_text("")
    line = one_clear_line(blepos("train", "--data", str(rec), "--site", str(site), "--out", str(tmp_path / "m.npz")))
    # the ':' of 'bounds:' on line 4, column 9, ends the unclosed flow sequence of line 3
    assert line.startswith(f"blepos train: {site}:4:9: invalid YAML: expected ',' or ']'"), line
    assert "^" not in line and "<unicode string>" not in line
    for service in ("localizer", "ingest"):
        line = one_clear_line(blepos(service, "--site", str(site), *NO_ROUTER))
        assert line.startswith(f"blepos {service}: {site}:4:9: invalid YAML"), line
    dup = tmp_path / "dup.yaml"
    dup.write_text("site_id: a\nmode: gateway\nsite_id: b\n")
    line = one_clear_line(blepos("localizer", "--site", str(dup), *NO_ROUTER))
    assert line == f"blepos localizer: {dup}:3:1: invalid YAML: found duplicate key 'site_id' " \
                   "(while constructing a mapping)", line


@pytest.mark.parametrize("service", ["localizer", "classifier"])
def test_a_garbage_model_file_is_not_a_model(service, garbage):
    line = one_clear_line(blepos(service, "--site", str(bundled("site")), "--model", str(garbage), *NO_ROUTER))
    assert line == f"blepos {service}: {garbage}: not a blepos model file (not an .npz archive; " \
                   "`blepos train` writes one)", line
    assert "pickle" not in line


def test_eval_and_demo_with_a_garbage_model(garbage, tmp_path):
    line = one_clear_line(blepos("eval", str(bundled("robot")), "--site", str(bundled("site")),
                                 "--model", str(garbage)))
    assert f"{garbage}: not a blepos model file" in line and "pickle" not in line, line
    r = blepos("demo", "--model", str(garbage), "--no-dashboard", timeout=300)
    assert r.returncode == 1 and "Traceback" not in r.stderr + r.stdout, r.stderr[-3000:]
    assert f"{garbage}: not a blepos model file (not an .npz archive" in r.stderr and "pickle" not in r.stderr
