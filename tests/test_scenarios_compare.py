"""`scenarios compare` (scenarios/compare.py, compare_report.py) and its statistics (scenarios/stats.py)."""
import csv
import math
import subprocess
import sys

import pytest

import itertools

import numpy as np

from scenarios.compare import (FAILURE_M, PAIRS, Chunk, Comparison, Grid, cells, chunks, failed, register_row,
                               run_chunk, select_rows, vehicle_seed)
from scenarios.compare_report import findings
from scenarios.stats import mcnemar, mean_ci, median_ci, paired_t, t_cdf, t_quantile, wilcoxon, wilson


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


def test_wilson_interval_matches_the_published_values():
    # Wilson (1927) / Newcombe (1998) table: 0/30 -> [0, 0.1135], 6/30 -> [0.0951, 0.3731], 30/30 -> [0.8865, 1]
    assert wilson(0, 30) == pytest.approx((0.0, 0.11351), abs=1e-5)
    assert wilson(6, 30) == pytest.approx((0.09505, 0.37306), abs=1e-5)
    assert wilson(30, 30) == pytest.approx((0.88649, 1.0), abs=1e-5)


def test_median_interval_is_the_order_statistic_one_and_counts_failures_as_inf():
    # n = 30: the 10th and 21st smallest (P(Bin(30, 1/2) <= 9) = 0.0214 <= 0.025 < P(<= 10) = 0.0494)
    assert median_ci(np.arange(1.0, 31.0)) == (15.5, 10.0, 21.0)
    med, low, high = median_ci([0.02] * 20 + [math.inf] * 10)
    assert med == 0.02 and low == 0.02 and high == math.inf           # a third failed: the upper bound is one
    assert median_ci([0.02] * 10 + [math.inf] * 20)[0] == math.inf
    assert math.isnan(median_ci([1.0, 2.0, 3.0, 4.0, 5.0])[1])          # below 6 values no 95 % interval exists


def test_mcnemar_and_wilcoxon_are_exact():
    r = mcnemar([False] * 7 + [True] * 3, [True] * 7 + [True] * 3)      # 7 pairs where only B failed
    assert (r["only_a"], r["only_b"]) == (0, 7) and r["p_two_sided"] == pytest.approx(2 * 0.5 ** 7)
    w = wilcoxon(np.arange(1.0, 11.0), np.zeros(10))                    # all 10 differences positive
    assert w["w_plus"] == 55 and w["p_two_sided"] == pytest.approx(2 / 1024) and w["p_less"] == 1.0
    # with ties and a failure (+inf), against every one of the 2^n sign patterns of the observed mid-ranks
    a = np.array([1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0, math.inf])
    b = np.array([2.0, 1.0, 5.0, 3.0, 9.0, 7.0, 11.0, 1.0])
    w = wilcoxon(a, b)
    d = np.where(np.isinf(a), math.inf, a - b)
    order = np.argsort(np.abs(d))
    ranks = np.empty(8)
    ranks[order] = np.arange(1, 9)
    for v in np.unique(np.abs(d)):                                      # mid-ranks
        ranks[np.abs(d) == v] = ranks[np.abs(d) == v].mean()
    observed = ranks[d > 0].sum()
    sums = [sum(r for r, s in zip(ranks, signs) if s) for signs in itertools.product((0, 1), repeat=8)]
    assert w["w_plus"] == observed and w["p_less"] == pytest.approx(np.mean([x <= observed for x in sums]))
    same = wilcoxon([1.0, math.inf], [1.0, math.inf])                  # identical flights, both failures
    assert same["n_nonzero"] == 0 and same["p_less"] == 1.0


def test_paired_rows_fly_the_same_vehicles_with_the_same_noise_and_levels_draw_their_own():
    rows = select_rows(("amrise", "mrise"))
    grid = Grid(rows, levels=(0.0, 0.1), settings=("off", "step"), vehicles=40)
    parts = chunks(grid)
    a = [c for c in parts if c.row.key == "amrise"]
    b = [c for c in parts if c.row.key == "mrise"]
    assert len(a) == len(b) == 2 and all(x.cases == y.cases and x.noise_seed == y.noise_seed for x, y in zip(a, b))
    assert len({c.noise_seed for c in a}) == 2
    s0, s1 = set(grid.seeds_at(0.0)), set(grid.seeds_at(0.1))
    assert not s0 & s1 and len(s0) == len(s1) == 40                     # independent draws per level
    assert vehicle_seed(0.3, 5) == 300005 and not s1 & set(range(1001, 1009))   # not the tuner's
    assert ("amrise", "mrise") in PAIRS and ("amrise", "amrise_atcap") in PAIRS


def test_adaptive_rows_get_a_frozen_at_cap_row_and_the_registry_takes_new_rows():
    from scenarios.compare import ROWS, Row
    keys = [r.key for r in select_rows(None, isolation=False)]
    assert keys[keys.index("amrise") + 1] == "amrise_atcap"              # beside the adaptive row
    assert "paper_atcap" not in keys                                     # the paper's caps are infinite
    cap = next(r for r in select_rows(("amrise_atcap",)))
    assert cap.controller == "mrise" and dict(cap.overrides)["lambda2_0"] == pytest.approx(2.03)
    row = register_row(Row("test_extra", "a test row", "se3"))
    try:
        assert "test_extra" in [r.key for r in select_rows(None, isolation=False)]
        with pytest.raises(ValueError, match="registered already"):
            register_row(Row("test_extra", "again", "se3"))
    finally:
        ROWS.remove(row)


def test_a_flight_that_never_lifts_off_is_grounded_and_failed_whatever_its_rms():
    """Vehicle 500049 at +-50 % (true thrust-to-weight 0.66) never leaves the ground under the realistic protocol:
    its record says grounded and it failed; 500008 (1.60) flies. A grounded flight fails even with an RMS under
    FAILURE_M (a strike in the take-off, recovered from, leaves the window's RMS small); compare.md counts it apart."""
    grid = Grid(select_rows(("amrise",)), levels=(0.5,), settings=("off",), vehicles=2, duration_s=4.0,
                window_s=(1.0, 4.0))
    weak, fine = run_chunk(Chunk(grid, grid.rows[0], ((0.5, "off", 500049), (0.5, "off", 500008)), noise_seed=1))
    assert weak["grounded"] is True and not weak["diverged"] and failed(weak)
    assert fine["grounded"] is False and fine["pos_rms_m"] < FAILURE_M and not failed(fine)
    assert failed({**fine, "grounded": True})
    cell = cells(grid, [weak, fine])[0]
    assert cell["failures"] == 1 and cell["diverged"] == 0
    said = findings(Comparison(grid, [weak, fine], [cell], [], 0.0))           # compare.md's "what the numbers say"
    assert any("1 of 2 flights failed (0 diverged, 1 never lifted off or struck the ground, 0 above 10 cm RMS)" in line
               for line in said)


def _run(*args, timeout=600):
    return subprocess.run([sys.executable, "-m", "scenarios.cli", "compare", *args], capture_output=True, text=True,
                          timeout=timeout)


def test_compare_on_a_tiny_grid_counts_every_flight_and_prints_no_negative_bound(tmp_path):
    """Six vehicles, one level: the cells carry the median with its interval and the failures with theirs, the
    paper gains (which diverge on this plant, docs/control-law-choices.md) show as failed, not as a number, the
    paired tests are McNemar and Wilcoxon, the frozen-at-cap row is beside the adaptive one, and no interval
    anywhere goes below zero."""
    proc = _run("--rows", "amrise,amrise_atcap,mrise,paper", "--levels", "0.1", "--settings", "step", "--vehicles",
                "6", "--duration", "6", "--jobs", "1", "--out", str(tmp_path))
    assert proc.returncode == 0, proc.stderr
    md = (tmp_path / "compare.md").read_text()
    assert "Protocol **realistic**" in md and f"exceeds {100 * FAILURE_M:g} cm" in md
    lines: dict = {}
    for line in md.splitlines():                                                        # the first table's row
        if line.startswith("| "):
            lines.setdefault(line.split(" | ")[0], line)
    assert "[" in lines["| adaptive MRISE, shipped gains (hand-tuned)"]                 # median [low, high]
    assert "all 6 failed" in lines["| adaptive MRISE, paper gains"]
    test_row = next(line for line in md.splitlines()
                    if line.startswith("| adaptive MRISE, shipped gains (hand-tuned) vs MRISE"))
    assert "| 10 % | step | 6 |" in test_row
    assert "lambda-hat-2 on" in md                                                      # share at the cap
    with open(tmp_path / "compare.csv") as f:
        cells = {r["row"]: r for r in csv.DictReader(f)}
    assert cells["paper"]["failures"] == "6" and cells["paper"]["mean_m"] == ""
    assert float(cells["paper"]["failure_ci_low"]) == pytest.approx(wilson(6, 6)[0], rel=1e-4)
    amr = cells["amrise"]
    assert amr["failures"] == "0" and float(amr["ci_low_m"]) < float(amr["mean_m"])
    for row in cells.values():
        for key, value in row.items():
            if key.endswith(("_low", "_low_m", "_high", "_high_m")) and value not in ("", "inf"):
                assert float(value) >= 0.0, (row["row"], key, value)
    with open(tmp_path / "compare_flights.csv") as f:
        flights = list(csv.DictReader(f))
    amrise = [float(r["pos_rms_m"]) for r in flights if r["row"] == "amrise"]
    assert float(amr["median_m"]) == pytest.approx(float(np.median(amrise)), rel=1e-4)
    mean, low, high = mean_ci(amrise)                                             # the table's CI, recomputed
    assert float(amr["ci_high_m"]) == pytest.approx(high, rel=1e-4)              # CSV: 6 digits
    assert {r["seed"] for r in flights} == {str(vehicle_seed(0.1, i)) for i in range(1, 7)}
    assert (tmp_path / "compare.png").stat().st_size > 0


def test_compare_refuses_bad_options_with_one_line_and_exit_2(tmp_path):
    for args, problem in ((["--rows", "nope"], "--rows: unknown 'nope'"),
                          (["--settings", "gust"], "--settings"),
                          (["--protocol", "bogus"], "protocol: unknown 'bogus'")):
        proc = _run(*args, "--jobs", "1", "--out", str(tmp_path), timeout=120)
        lines = proc.stderr.splitlines()
        assert proc.returncode == 2 and len(lines) == 1 and problem in lines[0], proc.stderr
