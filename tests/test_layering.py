"""The import rules of docs/design.md ("Layout and layering"), checked on the source with ``ast``.

Every ``import`` and ``from ... import`` of every module counts, also those inside functions
(a lazy import is still a dependency).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest
from support import ROOT

PACKAGES = ("protocol", "onboard", "gcs", "sitl")
# The pure layers: no IO library, no clock of their own (time and states are arguments).
PURE = ("onboard.mission", "onboard.law", "onboard.agent", "protocol")
PURE_EXCEPT = ("protocol.commander", "protocol.shared")  # they open and use Zenoh sessions
IO_MODULES = ("zenoh", "pymavlink", "mavsdk", "socket", "threading", "subprocess", "asyncio", "selectors")
CLOCKS = ("time", "monotonic", "perf_counter", "sleep")  # time.<these>: a clock read or a wait

# Which of our packages each layer may import (a prefix match on the dotted name).
ALLOWED: dict[str, tuple[str, ...]] = {
    "protocol": ("protocol",),
    "onboard": ("protocol",),  # the package itself (onboard/__init__.py)
    "onboard.mission": ("onboard.mission", "protocol"),
    "onboard.law": ("onboard.law", "onboard.mission", "protocol"),
    "onboard.agent": ("onboard.agent", "onboard.law", "onboard.mission", "protocol"),
    "onboard.adapters": ("onboard", "protocol"),
    "gcs": ("gcs", "protocol"),
    "sitl": ("sitl", "onboard", "protocol"),
}


def _modules() -> list[tuple[str, Path]]:
    out = []
    for pkg in PACKAGES:
        for path in sorted((ROOT / pkg).rglob("*.py")):
            rel = path.relative_to(ROOT).with_suffix("")
            parts = rel.parts[:-1] if rel.name == "__init__" else rel.parts
            out.append((".".join(parts), path))
    return out


def _imports(name: str, path: Path) -> list[tuple[str, set[str]]]:
    """(module imported, names taken from it) for every import in the file, resolved to absolute."""
    tree = ast.parse(path.read_text(), str(path))
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found: list[tuple[str, set[str]]] = []
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.extend((a.name, set()) for a in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join([*up, base] if base else up)
            found.append((base, {a.name for a in node.names}))
    return found


def _layer(name: str) -> str:
    for layer in sorted(ALLOWED, key=len, reverse=True):
        if name == layer or name.startswith(layer + "."):
            return layer
    raise AssertionError(f"{name}: in no layer of docs/design.md")


def _within(name: str, prefixes: tuple[str, ...]) -> bool:
    return any(name == p or name.startswith(p + ".") for p in prefixes)


MODULES = _modules()


def test_every_module_is_in_a_layer() -> None:
    assert len(MODULES) > 40
    for name, _ in MODULES:
        _layer(name)


@pytest.mark.parametrize(("name", "path"), MODULES, ids=[m for m, _ in MODULES])
def test_imports_point_one_way(name: str, path: Path) -> None:
    allowed = ALLOWED[_layer(name)]
    for mod, _ in _imports(name, path):
        if _within(mod, PACKAGES):
            assert _within(mod, allowed), f"{name} imports {mod}: {_layer(name)} may import only {allowed}"


PURE_MODULES = [(m, p) for m, p in MODULES if _within(m, PURE) and not _within(m, PURE_EXCEPT)]


@pytest.mark.parametrize(("name", "path"), PURE_MODULES, ids=[m for m, _ in PURE_MODULES])
def test_pure_layers_do_no_io(name: str, path: Path) -> None:
    for mod, names in _imports(name, path):
        assert not _within(mod, IO_MODULES), f"{name} imports {mod}: the pure layers do no IO"
        assert not (mod == "time" and names & set(CLOCKS)), f"{name} takes {names & set(CLOCKS)} from time"
    tree = ast.parse(path.read_text())
    for node in ast.walk(tree):
        if isinstance(node, ast.Attribute) and isinstance(node.value, ast.Name) and node.value.id == "time":
            assert node.attr not in CLOCKS, f"{name}:{node.lineno} reads time.{node.attr}: take the time as an argument"


def test_nothing_imports_gcs_but_gcs() -> None:
    for name, path in MODULES:
        if not _within(name, ("gcs",)):
            assert not any(_within(m, ("gcs",)) for m, _ in _imports(name, path)), name
