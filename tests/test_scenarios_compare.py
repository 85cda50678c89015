"""`scenarios compare` (scenarios/compare.py, compare_report.py) and its statistics (scenarios/stats.py)."""
import csv
import math
import subprocess
import sys

import pytest

from scenarios.compare import PAIRS, Grid, chunks, select_rows
from scenarios.stats import mean_ci, paired_t, t_cdf, t_quantile


def test_t_quantiles_match_the_printed_tables():
    # Student-t table, two-sided 95 %: df 1 12.706, df 4 2.776, df 29 2.045, df 120 1.980
    for df, value in ((1, 12.7062047), (4, 2.7764451), (29, 2.0452296), (120, 1.9799304)):
        assert t_quantile(0.975, df) == pytest.approx(value, abs=1e-6)
    assert t_cdf(0.0, 7) == 0.5 and t_cdf(-2.0452296, 29) == pytest.approx(0.025, abs=1e-7)


def test_the_t_interval_matches_a_hand_computation():
    # 1..5: mean 3, s = sqrt(2.5), half-width t_{0.975,4} s / sqrt(5) = 2.7764451 * 1.5811388 / 2.2360680 = 1.9632
    mean, low, high = mean_ci([1.0, 2.0, 3.0, 4.0, 5.0])
    assert mean == 3.0 and low == pytest.approx(1.0367568, abs=1e-6) and high == pytest.approx(4.9632432, abs=1e-6)
    assert math.isnan(mean_ci([2.0])[1]) and math.isnan(mean_ci([])[0])


def test_the_paired_t_test_matches_a_hand_computation():
    # differences -0.5, -0.4, -0.6, -0.2: mean -0.425, s 0.170783, t = -0.425 / (0.170783 / 2) = -4.97709
    r = paired_t([1.0, 2.0, 3.0, 4.0], [1.5, 2.4, 3.6, 4.2])
    assert r["n"] == 4 and r["mean_diff"] == pytest.approx(-0.425)
    assert r["t"] == pytest.approx(-4.977090, abs=1e-5)
    assert r["p_less"] == pytest.approx(0.0077937, abs=1e-6)          # t_cdf(-4.97709, 3)
    assert r["p_two_sided"] == pytest.approx(2 * r["p_less"])
    same = paired_t([1.0, 2.0], [1.0, 2.0])
    assert same["p_less"] == 1.0 and same["mean_diff"] == 0.0


def test_paired_rows_fly_the_same_vehicles_with_the_same_noise():
    rows = select_rows(("amrise", "mrise"))
    grid = Grid(rows, levels=(0.0, 0.1), settings=("off", "step"), vehicles=40)
    parts = chunks(grid)
    a = [c for c in parts if c.row.key == "amrise"]
    b = [c for c in parts if c.row.key == "mrise"]
    assert len(a) == len(b) == 2 and all(x.cases == y.cases and x.noise_seed == y.noise_seed for x, y in zip(a, b))
    assert len({c.noise_seed for c in a}) == 2
    assert min(grid.seeds) >= 1 and max(grid.seeds) < 1000       # disjoint from the tuner's 1001-1008
    assert ("amrise", "mrise") in PAIRS


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "scenarios.cli", "compare", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_compare_on_a_tiny_grid_writes_cis_the_paired_test_and_shows_a_diverged_flight(tmp_path):
    """Two vehicles, one level: the table has t-intervals, the paired test row is there, and the paper gains
    (which diverge on this plant, docs/control-law-choices.md) show as diverged, not as a number."""
    proc = _run("--rows", "amrise,mrise,paper", "--levels", "0.1", "--settings", "step", "--vehicles", "2",
                "--duration", "6", "--jobs", "1", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    md = (tmp_path / "compare.md").read_text()
    assert "Protocol **realistic**" in md
    lines = {line.split(" | ")[0]: line for line in md.splitlines() if line.startswith("| ")}
    assert "[" in lines["| adaptive MRISE, shipped gains (hand-tuned)"]                 # mean [low, high]
    assert "all 2 diverged" in lines["| adaptive MRISE, paper gains"]
    test_row = next(line for line in md.splitlines()
                    if line.startswith("| adaptive MRISE, shipped gains (hand-tuned) vs"))
    assert "| 10 % | step | 2 |" in test_row
    with open(tmp_path / "compare.csv") as f:
        cells = {r["row"]: r for r in csv.DictReader(f)}
    assert cells["paper"]["diverged"] == "2" and cells["paper"]["mean_m"] == ""
    assert cells["amrise"]["diverged"] == "0" and float(cells["amrise"]["ci_low_m"]) < float(cells["amrise"]["mean_m"])
    with open(tmp_path / "compare_flights.csv") as f:
        flights = list(csv.DictReader(f))
    amrise = [float(r["pos_rms_m"]) for r in flights if r["row"] == "amrise"]
    mean, low, high = mean_ci(amrise)                                             # the table's CI, recomputed
    assert float(cells["amrise"]["ci_high_m"]) == pytest.approx(high, rel=1e-4)   # CSV: 6 digits
    assert (tmp_path / "compare.png").stat().st_size > 0


def test_compare_refuses_bad_options_with_one_line_and_exit_2(tmp_path):
    for args, problem in ((["--rows", "nope"], "--rows: unknown 'nope'"),
                          (["--settings", "gust"], "--settings"),
                          (["--protocol", "bogus"], "protocol: unknown 'bogus'")):
        proc = _run(*args, "--jobs", "1", "--out", str(tmp_path), timeout=120)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and problem in lines[0], proc.stderr
