"""The sweep on a tiny grid: the right number of cases, paired vehicles, CSV / Markdown of the right shape, the PNG
(or the line saying it was skipped)."""
from __future__ import annotations

import csv
import math
import dataclasses
import sys
from pathlib import Path

import pytest

from scenarios import report, sweep
from scenarios.engine import Engine
from scenarios.schema import find_scenario, load_scenario


@pytest.fixture(scope="module")
def tiny():
    base = load_scenario(find_scenario("paper_sweep"))
    # 6 s of the paper's helix: windows 2-4 s and 4-6 s, the disturbance on from 4 s
    base = dataclasses.replace(base, disturbance={"d1": [{"kind": "paper_sinusoid", "amplitude_n": 0.5, "t0_s": 4.0}]},
                               sweep=dataclasses.replace(base.sweep, windows_s=((2.0, 4.0), (4.0, 6.0))))
    grid = sweep.grid_from_scenario(base, controllers=("amrise", "mrise"), levels=(0.0, 0.1), seeds=2, duration_s=6.0)
    rows, cells, wall = sweep.run_sweep(grid, Engine())
    return grid, rows, cells, wall


def test_grid_and_rows(tiny):
    grid, rows, cells, _ = tiny
    assert grid.windows_s == ((2.0, 4.0), (4.0, 6.0), (2.0, 6.0))     # the bar window spans the others
    assert grid.seeds == (1, 2)
    assert len(rows) == 2 * 2 * 2 * 2                                   # controllers x levels x dist x seeds
    assert len(cells) == 2 * 2 * 2 * len(grid.windows_s)
    assert not any(r["diverged"] for r in rows)
    by = {(r["controller"], r["level"], r["disturbance"], r["seed"]): r for r in rows}
    w = grid.bar_window
    # level 0: every seed is the nominal vehicle, so the seeds agree exactly
    assert by[("amrise", 0.0, "off", 1)][(w, "P")] == by[("amrise", 0.0, "off", 2)][(w, "P")]
    # the disturbance (on from 4 s) leaves the first window alone and changes the second
    first, second = grid.windows_s[0], grid.windows_s[1]
    off, on = by[("mrise", 0.1, "off", 1)], by[("mrise", 0.1, "on", 1)]
    assert off[(first, "P")] == pytest.approx(on[(first, "P")], rel=1e-9)
    assert off[(second, "P")] != on[(second, "P")]
    for r in rows:
        for q, _, _ in sweep.QUANTITIES:
            assert 0 < r[(w, q)] < 1.0


def test_chunks_depend_on_the_grid_only(tiny):
    """Every engine runs the same batches (tests/test_engine.py checks the CSV bit for bit across engines)."""
    grid = tiny[0]
    long = dataclasses.replace(grid, scenario=dataclasses.replace(grid.scenario, duration_s=300.0))
    parts = sweep.chunks(long)
    per = int(sweep.TASK_VEHICLE_S // 300.0)
    assert [len(c.cases) for c in parts] == [per, per, len(grid.cases) - 2 * per] * 2
    assert [c for p in parts[:3] for c in p.cases] == grid.cases            # in grid order, each case once
    assert len({c.sensor_seed for c in parts[:3]}) == 3                      # one spawned seed per chunk
    assert [c.sensor_seed for c in parts[:3]] == [c.sensor_seed for c in sweep.chunks(long)[:3]]


def test_outputs_have_the_right_shape(tiny, tmp_path):
    grid, rows, cells, wall = tiny
    lines = report.write_sweep_outputs(grid, rows, cells, tmp_path, wall_s=wall, command="scenarios sweep (test)")
    with open(tmp_path / "sweep.csv") as f:
        table = list(csv.DictReader(f))
    assert len(table) == len(cells)
    assert {"P_mean_m", "P_std_m", "P_min_m", "P_max_m", "V_mean_m_per_s", "omega_mean_deg", "Omega_mean_rad_per_s",
            "diverged", "vehicles"} <= set(table[0])
    assert {row["window_s"] for row in table} == {"2-4s", "4-6s", "2-6s"}
    assert all(row["vehicles"] == "2" and row["diverged"] == "0" and row["failed"] == "0" for row in table)
    with open(tmp_path / "sweep_vehicles.csv") as f:
        assert len(list(csv.DictReader(f))) == len(rows)
    md = (tmp_path / "sweep.md").read_text()
    assert "| diverged | failed |" in md and "position RMS above 10 cm" in md
    bars = md.split("## Adaptive MRISE / MRISE")[0]                   # the bar-window tables
    assert bars.count("| adaptive MRISE |") == 2 * 2 and bars.count("| MRISE |") == 2 * 2   # disturbance x level
    assert "Adaptive MRISE / MRISE" in md and "`scenarios sweep (test)`" in md
    assert (tmp_path / "sweep.json").exists()
    if "matplotlib" in sys.modules or _has_matplotlib():
        assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not list(Path(tmp_path).glob(".*.tmp"))


def test_a_flight_fails_by_the_comparisons_rule_in_the_windows_it_reaches(tiny):
    """Failed by the end of a window: diverged by then, never lifted off, struck the ground by then, or position
    RMS in the window above 10 cm (or none measured); a divergence or a ground contact after the window's end
    leaves that window alone. The cell counts them beside its means."""
    grid, rows, _, _ = tiny
    first, bar = grid.windows_s[0], grid.bar_window
    good = next(r for r in rows if r["controller"] == "mrise" and r["level"] == 0.1)
    assert not sweep.failed(good, first) and not sweep.failed(good, bar)
    late = {**good, "diverged": True, "t_diverged_s": first[1] + 1.0}
    assert not sweep.failed(late, first) and sweep.failed(late, bar)
    assert sweep.failed({**good, "t_ground_s": first[1] - 0.5}, first)
    assert not sweep.failed({**good, "t_ground_s": first[1] + 0.5}, first)
    assert sweep.failed({**good, "never_lifted": True}, first)
    assert sweep.failed({**good, (first, "P"): 0.1001}, first) and not sweep.failed({**good, (first, "P"): 0.1}, first)
    assert sweep.failed({**good, (first, "P"): math.nan}, first)
    wide = [{**r, (bar, "P"): 0.5} if r["seed"] == 1 else r for r in rows]
    cells = {(c["controller"], c["level"], c["disturbance"], c["window_s"]): c for c in sweep.aggregate(grid, wide)}
    cell = cells[("amrise", 0.1, "on", bar)]
    assert (cell["failed"], cell["diverged"], cell["n"]) == (1, 0, 2)


def test_png_is_skipped_without_matplotlib(tiny, tmp_path, monkeypatch):
    grid, rows, cells, wall = tiny
    monkeypatch.setitem(sys.modules, "matplotlib", None)      # import matplotlib now raises ImportError
    lines = report.write_sweep_outputs(grid, rows, cells, tmp_path, wall_s=wall, command="x")
    assert any(line.startswith("PNG skipped: matplotlib is not installed") for line in lines)
    assert (tmp_path / "sweep.csv").exists() and not (tmp_path / "sweep.png").exists()


def test_png_of_a_row_where_every_vehicle_diverged(tiny, tmp_path):
    """The literal 5 N sweep diverges every vehicle with the disturbance on: no finite bar for a log axis (it
    raised in matplotlib); the panel says so instead."""
    pytest.importorskip("matplotlib")
    grid, _, cells, _ = tiny
    diverged = [{**c, **{k: math.nan for k in c if k.endswith(("_mean", "_std", "_min", "_max"))},
                 "diverged": c["n"]} if c["disturbance"] == "on" else c for c in cells]
    report.sweep_png(grid, diverged, tmp_path / "sweep.png")
    assert (tmp_path / "sweep.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def _has_matplotlib() -> bool:
    try:
        import matplotlib  # noqa: F401
    except ImportError:
        return False
    return True
