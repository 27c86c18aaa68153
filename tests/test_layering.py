"""The layout's rules (docs/architecture.md, "Rules the layout enforces"), read from the code's imports.

Floors, lowest first: controller < storage < policy < experiment < server. A module may import its own
floor and the floors below; an import of a floor above fails here, wherever it sits (module top or
inside a function: a lazy import is still an arrow running back up).
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
FLOORS = ("controller", "storage", "policy", "experiment", "server")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imported_modules(
    path: Path, *, top_level_only: bool = False, module: str | None = None
) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in the file; relative imports are resolved."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = (module or module_name(path)).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    nodes = tree.body if top_level_only else list(ast.walk(tree))
    found: list[tuple[int, str]] = []
    for node in nodes:
        if isinstance(node, ast.Import):
            found.extend((node.lineno, alias.name) for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - (node.level - 1)]
                name = ".".join(base + ([node.module] if node.module else []))
            else:
                name = node.module or ""
            found.append((node.lineno, name))
            # ``from pkg import mod`` may name a submodule: count it too, for the cycle search.
            found.extend((node.lineno, f"{name}.{alias.name}") for alias in node.names)
    return found


def modules_of(floor: str) -> list[Path]:
    return sorted((ROOT / floor).rglob("*.py"))


def upward_imports(floor: str) -> list[str]:
    above = set(FLOORS[FLOORS.index(floor) + 1 :])
    bad = []
    for path in modules_of(floor):
        for line, name in imported_modules(path):
            if name.split(".")[0] in above:
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    return sorted(set(bad))


@pytest.mark.parametrize("floor", FLOORS[:-1])
def test_no_floor_imports_a_floor_above(floor: str) -> None:
    assert upward_imports(floor) == []


def test_the_check_sees_lazy_and_relative_imports(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "from ..storage import writer\n\ndef f():\n    import server.cli\n", encoding="utf-8"
    )
    names = {name for _line, name in imported_modules(probe, module="controller.sim.probe")}
    assert {"controller.storage.writer", "server.cli"} <= names
    top = {n for _line, n in imported_modules(probe, module="controller.sim.probe", top_level_only=True)}
    assert "server.cli" not in top


def module_level_graph() -> dict[str, set[str]]:
    """Each module's imports executed at import time (module top, not ``if TYPE_CHECKING`` or functions)."""
    paths = {module_name(path): path for floor in FLOORS for path in modules_of(floor)}
    return {
        name: {n for _line, n in imported_modules(path, top_level_only=True) if n in paths and n != name}
        for name, path in paths.items()
    }


def import_cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """One cycle per strongly connected group of more than one module (iterative DFS, no recursion)."""
    cycles: list[list[str]] = []
    done: set[str] = set()
    for start in sorted(graph):
        if start in done:
            continue
        stack: list[tuple[str, list[str]]] = [(start, [start])]
        while stack:
            node, path = stack.pop()
            for nxt in sorted(graph[node]):
                if nxt == start:
                    cycles.append(path)
                elif nxt not in path and nxt not in done:
                    stack.append((nxt, [*path, nxt]))
        done.add(start)
        if cycles:
            break  # one is enough to fail with a readable message
    return cycles


def test_no_module_level_import_cycles() -> None:
    assert import_cycles(module_level_graph()) == []


def test_the_cycle_search_finds_a_cycle() -> None:
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]
