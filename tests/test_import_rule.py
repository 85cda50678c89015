"""The import rules of docs/architecture.md, read from the source with `ast` (no module is imported).

1. The flight path (`offboard --udp`: `offboard.cli`, `offboard.cli.fly`, `offboard.logs.recorder` and what they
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
FLIGHT_ENTRIES = ("offboard.cli.main", "offboard.cli.fly", "offboard.logs.recorder")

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
    assert "sitl_plant.vehicle.params" in reached and "offboard.flight.app" in reached   # the walk does reach the flight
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


# --- offboard's sub-packages (docs/architecture.md, "offboard"; each __init__.py states its rule) ---------------
OFFBOARD_PACKAGES = ("offboard.flight.core", "offboard.flight", "offboard.cli", "offboard.controllers", "offboard.sim",
                     "offboard.logs", "offboard.analysis", "offboard.trajectories")
PHYSICS_IMPORTERS = ("offboard.sim", "offboard.analysis")      # the only offboard packages that import plant physics
NO_IO_IN_CORE = ("asyncio", "socket", "selectors", "time", "threading", "subprocess")


def package_of(module: str) -> str:
    """The sub-package a module of ours belongs to (the innermost of OFFBOARD_PACKAGES), else its top package."""
    return next((p for p in OFFBOARD_PACKAGES if module == p or module.startswith(p + ".")), module.split(".")[0])


def _under(module: str, *packages: str) -> bool:
    return any(module == p or module.startswith(p + ".") for p in packages)


def stdlib_imports_of(module: str) -> set[str]:
    """The top-level names of every import of `module` that is not ours (stdlib and third party), lazy ones too."""
    path = module_file(module)
    out: set[str] = set()
    for node in _import_nodes(ast.parse(path.read_text(), str(path)), lazy=True):
        names = [a.name for a in node.names] if isinstance(node, ast.Import) else \
            [node.module or ""] if not node.level else []
        out.update(n.split(".")[0] for n in names if n.split(".")[0] not in OURS)
    return out


def violations(module: str, ours: set[str], others: set[str]) -> list[str]:
    """Every import rule of offboard's sub-packages that `module`, importing our modules `ours` and the outside
    modules `others` (top-level names), breaks; one line each."""
    found = []
    pkg = package_of(module)
    for target in sorted(ours):
        physics = target.split(".")[0] == "sitl_plant" and not in_vehicle(target)
        if module.startswith("offboard.") and physics and pkg not in PHYSICS_IMPORTERS:
            found.append(f"{module} imports plant physics {target} (only {', '.join(PHYSICS_IMPORTERS)} may)")
        if pkg == "offboard.flight.core" and _under(target, "offboard.flight") and \
                not _under(target, "offboard.flight.core"):
            found.append(f"{module} (core) imports {target} of the asyncio shell")
        if pkg == "offboard.flight.core" and _under(target, "offboard") and \
                not _under(target, "offboard.flight.core", "offboard.controllers", "offboard.trajectories"):
            found.append(f"{module} (core) imports {target}")
        if pkg == "offboard.flight" and _under(target, "offboard.sim", "offboard.logs", "offboard.cli"):
            found.append(f"{module} (flight) imports {target}: a recorder or the sim is handed in by cli")
        if pkg == "offboard.controllers" and _under(target, "offboard") and not _under(target, "offboard.controllers"):
            found.append(f"{module} (controllers) imports {target}")
        if pkg == "offboard.logs" and _under(target, "offboard.flight", "offboard.sim", "offboard.cli"):
            found.append(f"{module} (logs) imports {target}")
        if pkg == "offboard.sim" and _under(target, "offboard.flight", "offboard.cli"):
            found.append(f"{module} (sim) imports {target}")
        if _under(target, "offboard.cli") and _under(module, "offboard") and not _under(module, "offboard.cli"):
            found.append(f"{module} imports {target}: nothing in offboard imports the command (cli composes)")
    if pkg == "offboard.flight.core":
        found += [f"{module} (core) imports {name}: core has no I/O or clock" for name in sorted(others & set(NO_IO_IN_CORE))]
    return found


@pytest.mark.parametrize("module", [m for p in OURS for m in modules_under(p)])
def test_every_module_keeps_its_packages_import_rule(module):
    assert violations(module, imports_of(module, lazy=True), stdlib_imports_of(module)) == []


@pytest.mark.parametrize("module, ours, others", [
    ("offboard.flight.core.guard", {"offboard.flight.app"}, set()),          # core -> shell
    ("offboard.flight.core.guard", set(), {"asyncio"}),                     # core -> I/O
    ("offboard.flight.core.summary", set(), {"time"}),                      # core -> clock
    ("offboard.flight.app", {"offboard.logs.recorder"}, set()),             # flight -> logs
    ("offboard.flight.app", {"offboard.sim.simulate"}, set()),              # flight -> sim
    ("offboard.controllers.se3", {"offboard.flight.core.estimator"}, set()),
    ("offboard.controllers.se3", {"sitl_plant.model"}, set()),              # a law -> plant physics
    ("offboard.logs.recorder", {"offboard.sim.simulate"}, set()),
    ("offboard.cli.main", {"sitl_plant.uncertainty"}, set()),               # cli composes; it does not simulate
    ("offboard.sim.simulate", {"offboard.cli.fly"}, set()),
])
def test_the_rule_catches_a_forbidden_import(module, ours, others):
    assert violations(module, ours, others), f"{module} importing {ours or others} should break a rule"


def test_allowed_imports_pass_the_rule():
    assert violations("offboard.sim.simulate", {"sitl_plant.model", "offboard.controllers.base"}, {"numpy"}) == []
    assert violations("offboard.flight.app", {"offboard.flight.core.guard"}, {"asyncio"}) == []


def _cycles(graph: dict[str, set[str]]) -> list[list[str]]:
    """Strongly connected components of more than one module (Tarjan, iterative)."""
    index, low, on, stack, out, counter = {}, {}, set(), [], [], [0]
    for root in graph:
        if root in index:
            continue
        work = [(root, iter(sorted(graph[root])))]
        index[root] = low[root] = counter[0]
        counter[0] += 1
        stack.append(root)
        on.add(root)
        while work:
            v, children = work[-1]
            w = next((c for c in children if c in graph), None)
            if w is not None:
                if w not in index:
                    index[w] = low[w] = counter[0]
                    counter[0] += 1
                    stack.append(w)
                    on.add(w)
                    work.append((w, iter(sorted(graph[w]))))
                elif w in on:
                    low[v] = min(low[v], index[w])
                continue
            work.pop()
            if work:
                low[work[-1][0]] = min(low[work[-1][0]], low[v])
            if low[v] == index[v]:
                comp = []
                while True:
                    w = stack.pop()
                    on.discard(w)
                    comp.append(w)
                    if w == v:
                        break
                if len(comp) > 1:
                    out.append(sorted(comp))
    return out


def test_no_import_circle_anywhere_in_the_house():
    graph = {m: imports_of(m, lazy=True) - {m} for p in OURS for m in modules_under(p)}
    assert _cycles(graph) == []


def test_the_circle_finder_finds_a_circle():
    assert _cycles({"a": {"b"}, "b": {"c"}, "c": {"a"}, "d": {"a"}}) == [["a", "b", "c"]]


def test_offboard_shows_at_most_twelve_rooms_and_its_package_faces_re_export_nothing():
    rooms = [p for p in (ROOT / "offboard").iterdir() if p.name != "__pycache__" and not p.name.startswith(".")]
    assert len(rooms) <= 12, sorted(p.name for p in rooms)
    for face in sorted((ROOT / "offboard").rglob("__init__.py")):
        tree = ast.parse(face.read_text())
        assert ast.get_docstring(tree), f"{face}: a package face says its role"
        assert not [n for n in tree.body if isinstance(n, (ast.Import, ast.ImportFrom))
                    and not (isinstance(n, ast.ImportFrom) and n.module == "__future__")], f"{face} re-exports"
