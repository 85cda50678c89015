"""The import rules of docs/architecture.md, read from the source with `ast` (no module is imported).

1. The flight path (`offboard --udp`: `offboard.cli`, `offboard.flight_cli`, `offboard.recording` and what they
   import at module level, followed through `offboard`) imports only `sitl_plant.vehicle` of the plant.
2. `sitl_plant.vehicle` imports nothing else of `sitl_plant`.
3. The plant never imports `offboard` or `scenarios`.
"""
from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
OURS = ("offboard", "sitl_plant", "mavlink_bridge", "scenarios")
FLIGHT_ENTRIES = ("offboard.cli", "offboard.flight_cli", "offboard.recording")

def module_file(name: str) -> Path | None:
    base = ROOT.joinpath(*name.split("."))
    for candidate in (base / "__init__.py", base.with_suffix(".py")):
        if candidate.is_file():
            return candidate
    return None


def _is_type_checking(node: ast.If) -> bool:
    return isinstance(node.test, ast.Name) and node.test.id == "TYPE_CHECKING" or \
        isinstance(node.test, ast.Attribute) and node.test.attr == "TYPE_CHECKING"


def _import_nodes(tree: ast.AST, lazy: bool):
    """Import statements of a module: every one (`lazy`), or only those run when it is imported (not in a
    function body, not under `if TYPE_CHECKING`)."""
    stack = [tree]
    while stack:
        node = stack.pop()
        if isinstance(node, (ast.Import, ast.ImportFrom)):
            yield node
            continue
        if not lazy and isinstance(node, (ast.FunctionDef, ast.AsyncFunctionDef, ast.Lambda)):
            continue
        if not lazy and isinstance(node, ast.If) and _is_type_checking(node):
            stack.extend(node.orelse)
            continue
        stack.extend(ast.iter_child_nodes(node))


def imports_of(module: str, lazy: bool = False) -> set[str]:
    """Our modules `module` imports (a `from package import name` counts as the submodule when `name` is one)."""
    path = module_file(module)
    is_package = path is not None and path.name == "__init__.py"
    out: set[str] = set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path)), lazy):
        if isinstance(node, ast.Import):
            targets = [a.name for a in node.names]
        else:
            base = node.module or ""
            if node.level:
                parts = module.split(".")[: len(module.split(".")) - node.level + is_package]
                base = ".".join(parts + ([base] if base else []))
            targets = [f"{base}.{a.name}" if module_file(f"{base}.{a.name}") else base for a in node.names]
        out.update(t for t in targets if t.split(".")[0] in OURS)
    return out


def _with_parents(name: str) -> list[str]:
    """Importing a.b.c runs a/__init__.py and a/b/__init__.py first."""
    parts = name.split(".")
    return [".".join(parts[:i]) for i in range(1, len(parts) + 1)]


def import_edges(entries: tuple[str, ...]) -> set[tuple[str, str]]:
    """(importer, imported) for every module-level import reachable from `entries`, followed through the app,
    the bridge and the vehicle sub-package (an edge out of them is recorded, not followed: it is the leak)."""
    edges: set[tuple[str, str]] = set()
    seen: set[str] = set()
    todo = [m for e in entries for m in _with_parents(e)]
    while todo:
        module = todo.pop()
        if module in seen or module_file(module) is None or not _followed(module):
            continue
        seen.add(module)
        for target in imports_of(module):
            edges.add((module, target))
            todo.extend(_with_parents(target))
    return edges


def _followed(name: str) -> bool:
    return name.split(".")[0] in ("offboard", "mavlink_bridge") or in_vehicle(name)


def in_vehicle(name: str) -> bool:
    return name == "sitl_plant" or name == "sitl_plant.vehicle" or name.startswith("sitl_plant.vehicle.")


def modules_under(package: str) -> list[str]:
    root = ROOT / package.replace(".", "/")
    return [".".join(p.relative_to(ROOT).with_suffix("").parts).removesuffix(".__init__")
            for p in sorted(root.rglob("*.py"))]


def test_the_flight_path_imports_only_the_vehicle_sub_package_of_the_plant():
    edges = import_edges(FLIGHT_ENTRIES)
    reached = {b for _, b in edges}
    assert "sitl_plant.vehicle.params" in reached and "offboard.app" in reached   # the walk does reach the flight
    leaks = {(a, b) for a, b in edges if b.split(".")[0] == "scenarios" or
             b.split(".")[0] == "sitl_plant" and not in_vehicle(b)}
    assert leaks == set(), "the flight path imports the plant beyond sitl_plant.vehicle " \
                                     "(docs/architecture.md, Import rules)"


def test_the_walk_counts_imports_run_at_import_time():
    # The walker itself: a module-level import counts, one inside a function or under TYPE_CHECKING does not.
    tree = ast.parse("import sitl_plant.model\nif TYPE_CHECKING:\n    import sitl_plant.server\n"
                     "def f():\n    import sitl_plant.faults\n")
    eager = {a.name for n in _import_nodes(tree, lazy=False) for a in n.names}
    every = {a.name for n in _import_nodes(tree, lazy=True) for a in n.names}
    assert eager == {"sitl_plant.model"}
    assert every == {"sitl_plant.model", "sitl_plant.server", "sitl_plant.faults"}


@pytest.mark.parametrize("module", modules_under("sitl_plant.vehicle"))
def test_the_vehicle_sub_package_imports_nothing_else_of_the_plant(module):
    outside = {m for m in imports_of(module, lazy=True) if m.split(".")[0] != "mavlink_bridge" and not in_vehicle(m)}
    assert outside == set()


@pytest.mark.parametrize("module", modules_under("sitl_plant"))
def test_the_plant_never_imports_the_app_or_the_scenarios(module):
    assert {m for m in imports_of(module, lazy=True) if m.split(".")[0] in ("offboard", "scenarios")} == set()
