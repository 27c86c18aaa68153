"""The layout's rules (docs/architecture.md, "Rules the layout enforces"), read from the code's imports.

Floors, lowest first: controller < storage < policy < experiment < server. A module may import its own
floor and the floors below; an import of a floor above fails here, wherever it sits (module top,
``if TYPE_CHECKING`` or inside a function: a lazy import is still an arrow running back up). No two
modules import each other, counting ``if TYPE_CHECKING`` imports (a type both sides need gets its own
module, or the lower side states what it needs as a ``Protocol``). The API layer (``server/api/``)
holds no domain logic: it defines no classes but pydantic request/response models and imports no
database, video or array library (the logic it calls lives in ``storage``/``policy``/``server``).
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


def is_type_checking_block(node: ast.stmt) -> bool:
    """``if TYPE_CHECKING:`` or ``if typing.TYPE_CHECKING:``."""
    if not isinstance(node, ast.If):
        return False
    test = node.test
    return (isinstance(test, ast.Name) and test.id == "TYPE_CHECKING") or (
        isinstance(test, ast.Attribute) and test.attr == "TYPE_CHECKING"
    )


def imported_modules(
    path: Path,
    *,
    top_level_only: bool = False,
    with_type_checking: bool = False,
    module: str | None = None,
) -> list[tuple[int, str]]:
    """(line, absolute dotted name) of every import in the file; relative imports are resolved.

    ``top_level_only``: the module top only (what runs at import time), plus the module-top
    ``if TYPE_CHECKING`` blocks when ``with_type_checking``.
    """
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    package = (module or module_name(path)).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    if top_level_only:
        nodes: list[ast.AST] = list(tree.body)
        if with_type_checking:
            for node in tree.body:
                if is_type_checking_block(node):
                    nodes.extend(node.body)  # type: ignore[attr-defined]
    else:
        nodes = list(ast.walk(tree))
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


def module_level_graph(*, with_type_checking: bool = False) -> dict[str, set[str]]:
    """Each module's imports executed at import time (module top, not functions), and with
    ``with_type_checking`` also those only a type checker follows (``if TYPE_CHECKING``)."""
    paths = {module_name(path): path for floor in FLOORS for path in modules_of(floor)}
    return {
        name: {
            n
            for _line, n in imported_modules(path, top_level_only=True, with_type_checking=with_type_checking)
            if n in paths and n != name
        }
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


def test_no_back_references_even_for_type_checking() -> None:
    """A cycle closed only by an ``if TYPE_CHECKING`` import is still two modules knowing each other."""
    assert import_cycles(module_level_graph(with_type_checking=True)) == []


def test_the_check_sees_type_checking_imports(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "import typing\nfrom typing import TYPE_CHECKING\n\nif TYPE_CHECKING:\n    from .station import A\n"
        "if typing.TYPE_CHECKING:\n    import server.cli\n",
        encoding="utf-8",
    )

    def names(**kw: bool) -> set[str]:
        found = imported_modules(probe, module="controller.sim.probe", top_level_only=True, **kw)
        return {name for _line, name in found}

    assert "controller.sim.station" not in names()
    assert {"controller.sim.station", "server.cli"} <= names(with_type_checking=True)


def test_the_cycle_search_finds_a_cycle() -> None:
    assert import_cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": set()}) == [["a", "b", "c"]]


# --- the API layer holds no domain logic ------------------------------------------------------------

API_DIR = ROOT / "server" / "api"
DOMAIN_LIBRARIES = frozenset({"sqlalchemy", "av", "cv2", "numpy", "pyarrow", "torch", "scipy"})
"""Database, video and array libraries: a router that needs one is doing a service's job."""
INDEX_TABLES = frozenset({"storage.index.models", "storage.index.adjudication", "storage.index.repo",
                          "storage.index.db"})
"""The index's tables and transactions: queries belong in storage (``storage/labeling/`` etc.)."""


def non_model_classes(path: Path) -> list[str]:
    """Classes in ``path`` that are not pydantic models (``BaseModel`` or a model class of the file)."""
    tree = ast.parse(path.read_text(encoding="utf-8"), filename=str(path))
    classes = [node for node in ast.walk(tree) if isinstance(node, ast.ClassDef)]
    models: set[str] = set()
    changed = True
    while changed:  # a model may derive from a model defined further down the file
        changed = False
        for node in classes:
            bases = {b.id if isinstance(b, ast.Name) else b.attr if isinstance(b, ast.Attribute) else ""
                     for b in node.bases}
            if node.name not in models and ("BaseModel" in bases or bases & models):
                models.add(node.name)
                changed = True
    return [f"{path.relative_to(ROOT) if path.is_relative_to(ROOT) else path.name}:{node.lineno} "
            f"class {node.name}" for node in classes if node.name not in models]


def domain_imports(path: Path, module: str | None = None) -> list[str]:
    return [f"{path.name}:{line} imports {name}" for line, name in imported_modules(path, module=module)
            if name.split(".")[0] in DOMAIN_LIBRARIES or name in INDEX_TABLES]


def test_api_modules_define_only_request_and_response_models() -> None:
    assert [bad for path in sorted(API_DIR.glob("*.py")) for bad in non_model_classes(path)] == []


def test_api_modules_import_no_database_video_or_array_library() -> None:
    assert [bad for path in sorted(API_DIR.glob("*.py")) for bad in domain_imports(path)] == []


def test_the_api_checks_see_services_and_queries(tmp_path: Path) -> None:
    probe = tmp_path / "probe.py"
    probe.write_text(
        "from dataclasses import dataclass\nfrom pydantic import BaseModel\n\n"
        "class Body(BaseModel):\n    x: int\n\nclass Strict(Body):\n    pass\n\n"
        "@dataclass\nclass Service:\n    n: int\n\n"
        "def route():\n    from sqlalchemy import select\n    from ..index import models\n",
        encoding="utf-8",
    )
    assert [bad.split()[-1] for bad in non_model_classes(probe)] == ["Service"]
    assert [bad.split()[-1] for bad in domain_imports(probe, module="storage.labeling.probe")] == [
        "sqlalchemy", "sqlalchemy.select", "storage.index.models"]
