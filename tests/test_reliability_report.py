"""scripts/reliability_report.py: the figures docs/reliability.md shows per case (no flights; runs by default)."""
from __future__ import annotations

import importlib.util
from pathlib import Path

SCRIPT = Path(__file__).resolve().parents[1] / "scripts" / "reliability_report.py"
spec = importlib.util.spec_from_file_location("reliability_report", SCRIPT)
report = importlib.util.module_from_spec(spec)
spec.loader.exec_module(report)


def _case(family: str, values, passed=None, notes=None, worst: str = "max") -> dict:
    passed = passed or [True] * len(values)
    notes = notes or [f"run {i}" for i in range(len(values))]
    return {"family": family, "title": "t", "expectation": "e", "figure": "position RMS", "unit": "m",
            "worst": worst, "runs": [{"passed": p, "value": v, "note": n} for v, p, n in zip(values, passed, notes)]}


def _row(text: str, case_id: str) -> str:
    (line,) = [x for x in text.splitlines() if x.startswith(f"| `{case_id}` |")]
    return line


def test_a_few_runs_list_every_figure_many_give_the_median_and_bare_runs_are_counted():
    results = {"machine": "m", "wall_s": 1.0, "cases": {
        "link/a": _case("link", [0.14, 0.12, 0.16]),
        "kill/app": _case("process kills", [float(i) for i in range(1, 21)]),
        "link/b": _case("link", [0.2, None, None], notes=["completed", "failed safe: guard", "failed safe: x"]),
        "link/c": _case("link", [0.1, 0.3], passed=[True, False], notes=["ok", "DIVERGED SILENTLY"]),
        "link/d": _case("link", [None], notes=["failed safe: tilt"]),
    }}
    text = report.render(results)
    assert "position RMS: 0.16 m (all: 0.12 m, 0.14 m, 0.16 m) | worst: run 2 |" in _row(text, "link/a")
    assert "position RMS: 20 m (median 10.5 m of 20) | worst: run 19 |" in _row(text, "kill/app")
    assert "| 3 | 3 | position RMS: 0.2 m | worst: completed; 2 of 3 without a figure: failed safe: guard |" \
        in _row(text, "link/b")
    assert "| 2 | 1 |" in _row(text, "link/c") and "FAILED 1: DIVERGED SILENTLY" in _row(text, "link/c")
    assert "position RMS: - | failed safe: tilt |" in _row(text, "link/d")
    assert "5 cases, 29 runs, 28 passed" in text
