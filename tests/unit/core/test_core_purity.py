"""The FCM core stays pure: standard library, numpy and scipy only.

The daemon, the batch engine and outside checks all call :mod:`fcs_companion.core`;
it must never pull in I/O (sockets, asyncio, MAVLink) or the configuration and
plotting stacks. Checked twice: statically, by walking every import statement of
every core module, and dynamically, by importing the core in a fresh interpreter
and looking at what ended up in ``sys.modules``.
"""

from __future__ import annotations

import ast
import json
import subprocess
import sys
from pathlib import Path

import pytest

import fcs_companion.core

CORE_DIR = Path(fcs_companion.core.__file__).parent
CORE_FILES = sorted(CORE_DIR.glob("*.py"))
THIRD_PARTY_ALLOWED = {"numpy", "scipy"}
OWN_ALLOWED = ("fcs_companion.core", "fcs_companion.errors")
# Never loaded at all, by the core or by anything it imports.
FORBIDDEN = ("asyncio", "pymavlink", "mavsdk", "pydantic", "yaml", "matplotlib", "pymap3d", "ssl",
             "serial", "grpc", "aiohttp", "tqdm", "dask", "sitl_harness")
# Never loaded by the core itself. The standard library's email.utils (reached by
# importlib.metadata, which scipy uses too) imports socket and selectors without
# opening anything, so these are checked against what numpy + scipy load alone.
FORBIDDEN_FROM_CORE = ("socket", "selectors", *FORBIDDEN)


# Standard-library modules that do I/O or concurrency: not for the pure core.
STDLIB_IMPURE = frozenset({"socket", "asyncio", "selectors", "ssl", "socketserver", "http", "urllib",
                           "xmlrpc", "ftplib", "smtplib", "poplib", "imaplib", "subprocess",
                           "multiprocessing", "concurrent"})


def _allowed(module: str) -> bool:
    top = module.split(".")[0]
    if top in STDLIB_IMPURE:
        return False
    if top in sys.stdlib_module_names:
        return True
    if top in THIRD_PARTY_ALLOWED:
        return True
    return module == "fcs_companion" or any(module == m or module.startswith(m + ".") for m in OWN_ALLOWED)


def _imports(path: Path) -> list[str]:
    """Fully qualified names of everything a module imports (relative imports resolved)."""
    package = "fcs_companion.core"
    names: list[str] = []
    for node in ast.walk(ast.parse(path.read_text(encoding="utf-8"), filename=str(path))):
        if isinstance(node, ast.Import):
            names.extend(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")[: len(package.split(".")) - (node.level - 1)]
                mod = ".".join(base + ([node.module] if node.module else []))
            else:
                mod = node.module or ""
            # ``from pkg import name`` may import the submodule pkg.name.
            names.append(mod)
            names.extend(f"{mod}.{alias.name}" for alias in node.names if mod == "fcs_companion")
    return names


@pytest.mark.parametrize(
    ("source", "flagged"),
    [
        ("import socket", ["socket"]),
        ("import asyncio.events", ["asyncio.events"]),
        ("from pydantic import BaseModel", ["pydantic"]),
        ("from pymavlink import mavutil", ["pymavlink"]),
        ("import fcs_companion.mission.model", ["fcs_companion.mission.model"]),
        ("from fcs_companion import mission", ["fcs_companion.mission"]),
        ("from .. import mission", ["fcs_companion.mission"]),
        ("from ..mission.model import Mission", ["fcs_companion.mission.model"]),
        ("from . import fcm\nfrom fcs_companion.errors import ParameterError\nimport numpy, math", []),
        ("from scipy.spatial import cKDTree\nfrom __future__ import annotations", []),
    ],
)
def test_checker_flags_impure_imports(tmp_path: Path, source: str, flagged: list[str]) -> None:
    path = tmp_path / "mod.py"
    path.write_text(source + "\n", encoding="utf-8")
    assert [name for name in _imports(path) if not _allowed(name)] == flagged


def test_core_has_modules() -> None:
    assert {p.name for p in CORE_FILES} >= {"__init__.py", "fcm.py", "guide_path.py", "neighbours.py",
                                            "params.py", "plant.py"}


@pytest.mark.parametrize("path", CORE_FILES, ids=lambda p: p.name)
def test_core_module_imports_only_stdlib_numpy_scipy(path: Path) -> None:
    bad = [name for name in _imports(path) if not _allowed(name)]
    assert bad == [], f"{path.name} imports {bad}"


def _modules_after(imports: str) -> list[str]:
    script = f"import json, sys\n{imports}\nprint(json.dumps(sorted(sys.modules)))\n"
    out = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, check=True,
                         timeout=60)
    loaded: list[str] = json.loads(out.stdout)
    return loaded


def _top_in(modules: list[str] | set[str], names: tuple[str, ...]) -> list[str]:
    return sorted(m for m in modules if m.split(".")[0] in names)


def test_importing_core_adds_only_pure_modules() -> None:
    # Baseline: what numpy and scipy (and site start-up) load on their own; whatever
    # fcs_companion.core adds on top must be the standard library or the core itself.
    before = set(_modules_after("import numpy, scipy.spatial"))
    after = set(_modules_after("import numpy, scipy.spatial\nimport fcs_companion.core"))
    added = after - before
    assert "fcs_companion.core.fcm" in added
    assert _top_in(added, FORBIDDEN_FROM_CORE) == []
    assert sorted(m for m in added if not _allowed(m)) == []


def test_bare_core_import_loads_no_forbidden_module() -> None:
    loaded = _modules_after("import fcs_companion.core")
    assert "fcs_companion.core.fcm" in loaded
    assert _top_in(loaded, FORBIDDEN) == []
    assert sorted(m for m in loaded if m.startswith("fcs_companion.") and not _allowed(m)) == []
    # socket / selectors only if scipy alone loads them too (stdlib email.utils).
    scipy_alone = set(_modules_after("import numpy, scipy.spatial"))
    assert [m for m in _top_in(loaded, ("socket", "selectors")) if m not in scipy_alone] == []
