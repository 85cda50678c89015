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


def test_the_small_fig_1_panels_carry_no_legend_and_the_3d_view_names_the_colours():
    """rerun lists every series of an entity in a legend, the hidden ones too: in the small Fig. 1 panels the
    legends covered about a third of each plot (issue 27 item 8, seen in a headless screenshot of the default
    window, bench/screenshot.py). They are off there, and the colour key is in the 3D view's title, once."""
    from offboard.logs.blueprint import FIG1_KEY, figure_1
    world, grid = figure_1().contents
    assert len(grid.contents) == 6
    for view in grid.contents:
        assert list(view.properties["PlotLegend"].visible.as_arrow_array().to_pylist()) == [False], view.name
        assert FIG1_KEY not in view.name                          # short titles: they were cut off
    assert FIG1_KEY in world.name and FIG1_KEY == "grey desired, blue true, orange estimate"
