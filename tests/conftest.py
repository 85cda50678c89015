"""pytest plugin of the reliability suite (tests/test_reliability_*.py, issue 9; docs/reliability.md).

- The suite flies a few hundred real processes (about 5 minutes on the 2-core machine), so a plain `pytest` skips
  its cases (the tests that take the `reliability` fixture; the unit checks in the same files always run); they run
  with `--reliability`, with `--reliability-results DIR`, or when its files are named on the command
  line (`pytest tests/test_reliability_kill.py`).
- `--cpu-hog N` starts N CPU burners (tests/burners.py spin, nice 0) for the whole session and stops them at its
  end, to run the suite on a busy machine (issue 17, item 9). The wall-clock sensitive tests (marker `timing`)
  are deselected by the plain command (pyproject.toml addopts, issue 28) and run with `pytest -m timing`. They die with the session even if it is killed (PR_SET_PDEATHSIG).
- The `reliability` fixture collects one record per run of each case (passed, the case's figure, a note); with
  `--reliability-results DIR` they are written to DIR/reliability-results.json at the end of the session, and
  `scripts/reliability_report.py` turns that file into docs/reliability.md. A run is recorded before the test's
  assertions, so a failing case still shows its runs and passes in the file.
"""
from __future__ import annotations

import json
import math
import os
import platform
import sys
import time
from pathlib import Path

import pytest

RESULTS_FILE = "reliability-results.json"
SUITE_PREFIX = "test_reliability_"
HOG_MAX_S = 6 * 3600            # a burner's own bound, should the session fail to stop it


def pytest_addoption(parser: pytest.Parser) -> None:
    group = parser.getgroup("reliability", "fault-and-abuse suite (tests/test_reliability_*.py)")
    group.addoption("--reliability", action="store_true",
                    help="run tests/test_reliability_*.py (skipped by default: about 4 minutes)")
    group.addoption("--reliability-results", metavar="DIR", default=None,
                    help=f"write DIR/{RESULTS_FILE} (the figures of docs/reliability.md); implies --reliability")
    parser.addoption("--cpu-hog", type=int, default=0, metavar="N",
                     help="load the machine with N CPU burner processes (nice 0) for the session (`-m timing`)")


def pytest_configure(config: pytest.Config) -> None:
    config.addinivalue_line("markers", "timing: wall-clock sensitive; run under load with `-m timing --cpu-hog 2`")
    n = config.getoption("--cpu-hog")
    if n:
        from offboard.cli.children import spawn
        burner = Path(__file__).with_name("burners.py")
        config._cpu_hogs = [spawn([sys.executable, str(burner), "spin", str(HOG_MAX_S)]) for _ in range(n)]


def pytest_unconfigure(config: pytest.Config) -> None:
    for proc in getattr(config, "_cpu_hogs", ()):
        proc.kill()
        proc.wait()


def pytest_report_header(config: pytest.Config) -> str | None:
    n = config.getoption("--cpu-hog")
    return f"cpu-hog: {n} burner processes at nice 0 for the session" if n else None


def _suite_requested(config: pytest.Config) -> bool:
    if config.getoption("--reliability") or config.getoption("--reliability-results"):
        return True
    return any(Path(arg.split("::")[0]).name.startswith(SUITE_PREFIX) for arg in config.args)


def pytest_collection_modifyitems(config: pytest.Config, items: list[pytest.Item]) -> None:
    if _suite_requested(config):
        return
    skip = pytest.mark.skip(reason="reliability suite: run with --reliability or --reliability-results DIR")
    for item in items:   # the cases that fly processes record their runs; the unit checks beside them always run
        if item.path.name.startswith(SUITE_PREFIX) and "reliability" in getattr(item, "fixturenames", ()):
            item.add_marker(skip)


class Results:
    """Per-case records of the reliability suite: `case(...)` describes a case once, `run(...)` adds one run."""

    def __init__(self) -> None:
        self.cases: dict[str, dict] = {}
        self.t0 = time.monotonic()

    def case(self, case_id: str, *, family: str, title: str, expectation: str, figure: str, unit: str,
             worst: str = "max") -> None:
        """Describe a case: `figure` names the number each run reports (e.g. "position RMS"), `worst` says
        whether the largest ("max") or the smallest ("min") is the worst."""
        self.cases.setdefault(case_id, {"family": family, "title": title, "expectation": expectation,
                                        "figure": figure, "unit": unit, "worst": worst, "runs": []})

    def run(self, case_id: str, passed: bool, value: float | None = None, note: str = "") -> None:
        if case_id not in self.cases:
            raise KeyError(f"reliability case {case_id!r} was never described with Results.case()")
        value = None if value is None or not math.isfinite(value) else float(value)
        self.cases[case_id]["runs"].append({"passed": bool(passed), "value": value, "note": note})

    def as_dict(self) -> dict:
        return {"format": 1, "machine": f"{platform.machine()}, {os.cpu_count()} CPUs, Python "
                                        f"{platform.python_version()}",
                "wall_s": round(time.monotonic() - self.t0, 1), "cases": self.cases}


_RESULTS = Results()


@pytest.fixture(scope="session")
def reliability() -> Results:
    return _RESULTS


def pytest_sessionfinish(session: pytest.Session, exitstatus: int) -> None:
    out = session.config.getoption("--reliability-results")
    if not out or not _RESULTS.cases:
        return
    path = Path(out)
    path.mkdir(parents=True, exist_ok=True)
    tmp = path / f".{RESULTS_FILE}.tmp"
    tmp.write_text(json.dumps(_RESULTS.as_dict(), indent=1) + "\n")
    tmp.replace(path / RESULTS_FILE)
