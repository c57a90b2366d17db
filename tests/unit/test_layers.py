"""The import rules of both packages (docs/architecture.md draws them): every import, at the top of a
module or inside a function, runs down the layers and never back up.

A package's own modules may import each other; anything else it imports from the two packages must be
listed here. Imports of third-party MAVLink code are checked as well, because the batch engine must
stay free of it.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

# package -> the packages it may import (besides itself and the standard and third-party libraries).
# fcs_companion's top-level modules (errors, geodesy, clock, cli_args, shipped) are the package "base".
ALLOWED: dict[str, set[str]] = {
    "fcs_companion.base": set(),
    "fcs_companion.core": {"fcs_companion.base"},
    "fcs_companion.mission": {"fcs_companion.base", "fcs_companion.core"},
    "fcs_companion.mavlink": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mission"},
    "sitl_harness": set(),  # the package's __init__: its map, no code
    "sitl_harness.progress": set(),
    "sitl_harness.allocator": set(),
    "sitl_harness.records": {"fcs_companion.base"},
    "sitl_harness.metrics": {"fcs_companion.core"},
    "sitl_harness.radio": {"fcs_companion.base"},
    "sitl_harness.batch": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mission",
                           "sitl_harness.metrics", "sitl_harness.records", "sitl_harness.progress"},
    "sitl_harness.emulator": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mavlink"},
    "sitl_harness.swarm": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mission",
                           "fcs_companion.mavlink", "sitl_harness.emulator", "sitl_harness.radio",
                           "sitl_harness.batch", "sitl_harness.metrics", "sitl_harness.records",
                           "sitl_harness.progress"},
    "sitl_harness.experiments": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mission",
                                 "sitl_harness.batch", "sitl_harness.metrics", "sitl_harness.records",
                                 "sitl_harness.progress"},
    "sitl_harness.bench": {"fcs_companion.base", "fcs_companion.core", "fcs_companion.mission",
                           "fcs_companion.mavlink", "sitl_harness.batch", "sitl_harness.swarm",
                           "sitl_harness.emulator", "sitl_harness.records", "sitl_harness.allocator",
                           "sitl_harness.progress"},
    "sitl_harness.autopilots": {"fcs_companion.base", "fcs_companion.mission", "sitl_harness.radio",
                                "sitl_harness.swarm", "sitl_harness.batch", "sitl_harness.records"},
    "sitl_harness.cli": {"fcs_companion.base", "sitl_harness.allocator"},  # the rest by name, lazily
}
# Third-party modules a package must never import.
FORBIDDEN_EXTERNAL = {
    "fcs_companion.core": {"pymavlink", "mavsdk", "matplotlib", "yaml", "pydantic"},
    "fcs_companion.mission": {"pymavlink", "mavsdk"},
    "sitl_harness.batch": {"pymavlink", "mavsdk"},
    "sitl_harness.metrics": {"pymavlink", "mavsdk", "matplotlib"},
}
_SUBPACKAGES = {"fcs_companion": {"core", "mission", "mavlink", "mission_files"},
                "sitl_harness": {"batch", "emulator", "swarm", "experiments", "bench", "autopilots"}}


def package_of(module: str) -> str:
    """The layer a dotted module name belongs to."""
    parts = module.split(".")
    top = parts[0]
    if len(parts) == 1:
        return f"{top}.base" if top == "fcs_companion" else top
    if top == "fcs_companion" and parts[1] not in _SUBPACKAGES[top]:
        return "fcs_companion.base"
    return f"{top}.{parts[1]}"


def module_name(path: Path) -> str:
    rel = path.relative_to(ROOT).with_suffix("")
    parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
    return ".".join(parts)


def imports_of(path: Path) -> list[tuple[int, str]]:
    """(line, module) of every import in the file, relative imports resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"))
    own = module_name(path).split(".")
    found = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = own if path.name == "__init__.py" else own[:-1]
                base = ".".join(anchor[:len(anchor) - node.level + 1] + ([base] if base else []))
            # `from pkg import module` imports the module; `from module import name`, the module
            for a in node.names:
                sub = f"{base}.{a.name}"
                is_module = (ROOT / sub.replace(".", "/")).with_suffix(".py").exists() or \
                    (ROOT / sub.replace(".", "/") / "__init__.py").exists()
                found.append((node.lineno, sub if is_module else base))
    return found


def _sources() -> list[Path]:
    return sorted(p for top in ("fcs_companion", "sitl_harness") for p in (ROOT / top).rglob("*.py"))


def violations(path: Path) -> list[str]:
    layer = package_of(module_name(path))
    allowed = ALLOWED[layer] | {layer}
    bad = []
    for line, mod in imports_of(path):
        top = mod.split(".")[0]
        if top in ("fcs_companion", "sitl_harness"):
            if package_of(mod) not in allowed:
                bad.append(f"{path.relative_to(ROOT)}:{line}: {layer} imports {mod}")
        elif top in FORBIDDEN_EXTERNAL.get(layer, ()):
            bad.append(f"{path.relative_to(ROOT)}:{line}: {layer} imports {mod}")
    return bad


def test_every_module_belongs_to_a_listed_layer() -> None:
    assert {package_of(module_name(p)) for p in _sources()} <= set(ALLOWED)


@pytest.mark.parametrize("path", _sources(), ids=lambda p: str(p.relative_to(ROOT)))
def test_imports_run_down_the_layers(path: Path) -> None:
    assert violations(path) == []


def test_the_checker_sees_an_import_that_runs_back_up(tmp_path: Path) -> None:
    # A module of the batch engine that imports the emulator inside a function, and MAVLink code.
    probe = ROOT / "sitl_harness" / "batch" / "_layer_probe.py"
    probe.write_text("def f():\n    from sitl_harness.emulator import vehicle\n    import pymavlink\n")
    try:
        found = violations(probe)
    finally:
        probe.unlink()
    assert any("imports sitl_harness.emulator" in v for v in found)
    assert any("imports pymavlink" in v for v in found)


def test_the_layers_have_no_cycle() -> None:
    seen: dict[str, int] = {}  # 1 visiting, 2 done

    def visit(layer: str, trail: list[str]) -> None:
        assert seen.get(layer) != 1, " -> ".join([*trail, layer])
        if seen.get(layer) == 2:
            return
        seen[layer] = 1
        for dep in ALLOWED[layer]:
            visit(dep, [*trail, layer])
        seen[layer] = 2

    for layer in ALLOWED:
        visit(layer, [])


def test_no_two_modules_import_each_other_in_a_circle() -> None:
    names = {module_name(p): p for p in _sources()}
    graph = {m: {dep for _, dep in imports_of(p) if dep in names and dep != m} for m, p in names.items()}
    state: dict[str, int] = {}

    def visit(m: str, trail: list[str]) -> None:
        assert state.get(m) != 1, "import circle: " + " -> ".join([*trail[trail.index(m):], m])
        if state.get(m) == 2:
            return
        state[m] = 1
        for dep in sorted(graph[m]):
            visit(dep, [*trail, m])
        state[m] = 2

    for m in sorted(graph):
        visit(m, [])
