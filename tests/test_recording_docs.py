"""docs/recording.md has the one table of every entity; it must be the code's, and the blueprint must use it."""
from __future__ import annotations

from pathlib import Path

from offboard.logs.blueprint import default_blueprint
from sitl_plant.vehicle.recording import entity_table

DOC = Path(__file__).resolve().parents[1] / "docs" / "recording.md"


def _doc_rows() -> list[tuple[str, ...]]:
    rows = []
    for line in DOC.read_text().split("## Every entity", 1)[1].splitlines():
        if line.startswith("| `"):
            cells = [c.strip() for c in line.strip().strip("|").split(" | ")]
            rows.append((cells[0].strip("`"), *cells[1:]))
    return rows


def test_the_docs_table_is_the_entity_table_of_the_code():
    assert _doc_rows() == entity_table()


def test_the_screenshot_the_docs_show_exists():
    assert "![default blueprint](img/default-blueprint.png)" in DOC.read_text()
    assert (DOC.parent / "img" / "default-blueprint.png").stat().st_size > 100_000


def _views(container):
    for part in container.contents:
        yield from (_views(part) if hasattr(part, "kind") else [part])


def test_every_entity_the_blueprint_names_is_documented():
    documented = {path for path, *_ in entity_table()}
    named = set()
    for view in _views(default_blueprint().root_container):
        contents = [view.contents] if isinstance(view.contents, str) else view.contents
        named |= {path for path in contents if not path.startswith("$")} | set(view.visualizer_overrides or {})
        if not view.origin.startswith("/") and view.origin not in ("world",):
            named.add(view.origin)
    assert len(named) > 40 and named - documented == set()
