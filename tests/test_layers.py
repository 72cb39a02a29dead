"""The package's layers hold (docs/architecture.md, section 3): the import-linter contract in .importlinter,
no library module importing a service, and the filter core loading no wire schema."""

from __future__ import annotations

import ast
import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_the_import_linter_contracts_are_kept():
    r = subprocess.run(["lint-imports", str(ROOT / ".importlinter"), "--no-cache"], capture_output=True, text=True,
                       cwd=ROOT)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 kept, 0 broken" in r.stdout, r.stdout


def test_no_library_module_imports_a_service():
    """blepos.services is installed from services/, which import-linter's graph of shared/blepos does not
    hold: read the imports themselves."""
    bad = []
    for path in (ROOT / "shared" / "blepos").rglob("*.py"):
        for node in ast.walk(ast.parse(path.read_text())):
            names = ([a.name for a in node.names] if isinstance(node, ast.Import)
                     else [node.module or ""] if isinstance(node, ast.ImportFrom) else [])
            bad += [f"{path.relative_to(ROOT)}:{node.lineno} {n}" for n in names if n.startswith("blepos.services")]
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Constant) and isinstance(node.value, str) and "blepos.services." in node.value:
                if path.name != "cli.py":  # the command table names the services' entry points
                    bad.append(f"{path.relative_to(ROOT)}:{node.lineno} {node.value!r}")
    assert not bad, bad


def _modules_after(code: str) -> set[str]:
    r = subprocess.run([sys.executable, "-c", code + "\nimport sys\nprint('\\n'.join(sorted(sys.modules)))"],
                       capture_output=True, text=True, check=True)
    return set(r.stdout.split())


def test_the_filter_loads_no_wire_schema_and_no_pydantic():
    """What the filter's modules load beyond numba (whose configuration reader loads yaml where it is
    installed: the engine's compiled kernels, blepos.engine.kernels)."""
    numba = _modules_after("import numba, numba.extending")
    mods = _modules_after("import blepos.engine.tracker, blepos.engine.learn, blepos.engine.model") - numba
    assert "blepos.engine.tracker" in mods
    assert not {m for m in mods if m.startswith(("blepos.wire", "blepos.runtime", "pydantic", "zenoh", "yaml"))}


def test_blepos_help_starts_without_the_wire_schemas():
    mods = _modules_after("import contextlib, io\nfrom blepos.tools.cli import main\n"
                          "with contextlib.redirect_stdout(io.StringIO()):\n    main(['--help'])")
    assert "blepos.tools.cli" in mods
    assert not {m for m in mods if m.startswith(("blepos.wire", "blepos.engine", "pydantic", "zenoh"))}
